"""What sharing one set of samples across the moistures costs in tau_max, and what it saves.

By default every moisture content deposits its own samples with its own
material (density, friction angle, time step of ``lab.materials``): six
moistures x K replicates = 6K depositions for the search and as many again
for `calib validate`. With ``backend.shared_samples_moisture_pct: R`` every
moisture runs on the samples deposited with the material of moisture R (one
deposition per seed for the whole study); each run still shears with its
own moisture's material. The samples then differ from a moisture's own only
through the deposit's density and friction angle (its packing).

This benchmark measures that difference on the same seeds: for each moisture
given, each seed is deposited once with its own material and once with the
reference's (the reference's own deposition, the sample the option shares),
and the study's lab loads are run on both at fixed parameters. Reported per
moisture: tau_max per load on own and shared samples (mean +- se over the
seeds), the paired % difference per load and over the loads, the solid
fraction of both, and the deposition wall time.

Run:  python benchmarks/shared_samples.py [--reference 23.6] [--moistures 11.2 28.2] [--seeds 8] [--jobs 2] [--note TEXT]
Writes benchmarks/shared_samples.txt and .json; finished samples are kept in
benchmarks/.cache/shared-samples-rows.json (git-ignored, keyed by the
engine's sources), so a rerun only adds what is missing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from benchstats import end_meta, footer, mean_se, run_meta, write_results  # noqa: E402
from labruns import lab_runs  # noqa: E402

ROWS = HERE / ".cache" / "shared-samples-rows.json"


def deposit_one(args: tuple[str, float, int]) -> dict:
    """Deposit the sample of ``seed`` with the material of ``moisture`` (its own deposition)."""
    study_path, moisture, seed = args
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    from calib.backends.dem.sample import deposit
    from calib.calibrator import deposit_test
    from calib.study import load_study

    study = load_study(study_path).with_own_samples()
    t0 = time.perf_counter()
    packing = deposit(deposit_test(study, study.moisture(moisture), seed=seed))
    m = packing.meta
    return {"kind": "deposit", "moisture": moisture, "seed": seed, "deposit_s": time.perf_counter() - t0,
            "steps": m["steps"], "solid_fraction": m["solid_fraction"], "coordination": m["coordination"],
            "spheres": m["spheres"], "packing": packing.to_dict()}


def run_one(args: tuple[str, float, float, int, dict, float, float]) -> dict:
    """The lab loads of ``moisture`` on one packing deposited with the material of ``deposited``."""
    study_path, moisture, deposited, seed, packing, cohesion_pa, eta = args
    t0 = time.perf_counter()
    points, results = lab_runs(study_path, moisture, packing, seed, cohesion_pa, eta)
    return {"kind": "run", "moisture": moisture, "deposited": deposited, "seed": seed,
            "tau_max_kpa": [r.tau_max_kpa for r in results], "run_s": (time.perf_counter() - t0) / len(results),
            "loads_kpa": [p.normal_stress_kpa for p in points]}


def report(rows: list[dict], args, meta: dict) -> tuple[str, dict]:
    dep = {(r["moisture"], r["seed"]): r for r in rows if r["kind"] == "deposit"}
    run = {(r["moisture"], r["deposited"], r["seed"]): r for r in rows if r["kind"] == "run"}
    ref = args.reference
    out = [f"# benchmarks/shared_samples.py: {Path(args.study).name}; shared samples deposited with the material of "
           f"{ref:g} %; sigma_coh = tau_coh = {args.cohesion_pa:g} Pa, eta = {args.eta:g}; mean +- se over the seeds; "
           "paired: the same seed on its own and on the shared sample", ""]
    summary: dict = {"reference_pct": ref, "per_moisture": {}}
    over_loads: dict[float, np.ndarray] = {}
    for m in args.moistures:
        seeds = [s for s in range(args.seeds) if (m, m, s) in run and (m, ref, s) in run]
        if not seeds:
            continue
        own = np.array([run[m, m, s]["tau_max_kpa"] for s in seeds])
        shared = np.array([run[m, ref, s]["tau_max_kpa"] for s in seeds])
        loads = run[m, m, seeds[0]]["loads_kpa"]
        diff = (shared - own) / own * 100.0
        sf_own = mean_se([dep[m, s]["solid_fraction"] for s in seeds])
        sf_sh = mean_se([dep[ref, s]["solid_fraction"] for s in seeds])
        d_sf = mean_se([dep[ref, s]["solid_fraction"] - dep[m, s]["solid_fraction"] for s in seeds])
        per_load = [mean_se(diff[:, i]) for i in range(len(loads))]
        over = mean_se(diff.mean(axis=1))
        sd_own = [float(own[:, i].std(ddof=1) / own[:, i].mean() * 100) for i in range(len(loads))]
        over_loads[m] = diff.mean(axis=1)  # one point per seed for the pooled line below
        summary["per_moisture"][f"{m:g}"] = {"seeds": seeds, "tau_pct_per_load": per_load, "tau_pct_mean_over_loads": over,
                                             "solid_fraction_own": sf_own, "solid_fraction_shared": sf_sh,
                                             "cv_own_pct_per_load": sd_own}
        out.append(f"moisture {m:g} % (n = {len(seeds)} seeds): solid fraction own {sf_own[0]:.4f} +- {sf_own[1]:.4f}, "
                   f"shared {sf_sh[0]:.4f} +- {sf_sh[1]:.4f} (paired {d_sf[0]:+.4f} +- {d_sf[1]:.4f})")
        for i, s in enumerate(loads):
            out.append(f"  {s:6.2f} kPa: own {own[:, i].mean():6.2f} +- {own[:, i].std(ddof=1) / np.sqrt(len(seeds)):4.2f}  "
                       f"shared {shared[:, i].mean():6.2f} +- {shared[:, i].std(ddof=1) / np.sqrt(len(seeds)):4.2f} kPa  "
                       f"paired {per_load[i][0]:+5.1f} +- {per_load[i][1]:3.1f} %   (one run's cv on own samples {sd_own[i]:.1f} %)")
        out.append(f"  mean over the loads: {over[0]:+.1f} +- {over[1]:.1f} %")
    # pooled: the difference per degree of deposit friction, a line through 0 (the reference's own samples are the
    # shared ones: no difference there); one point per moisture and seed, the mean over the loads
    from calib.study import load_study

    study = load_study(args.study)
    x, y = [], []
    for m in args.moistures:
        per = summary["per_moisture"].get(f"{m:g}")
        if per is None:
            continue
        dphi = study.moisture(ref).friction_deg - study.moisture(m).friction_deg
        per["deposit_friction_shift_deg"] = dphi
        x += [dphi] * len(over_loads[m])
        y += over_loads[m].tolist()
    if len(x) > 2:
        x, y = np.array(x), np.array(y)
        b = float((x * y).sum() / (x * x).sum())
        se = float(np.sqrt(((y - b * x) ** 2).sum() / (len(x) - 1) / (x * x).sum()))
        summary["pct_per_deg"] = [b, se]
        shifts = ", ".join(f"{k} %: {v['deposit_friction_shift_deg']:+.1f} deg" for k, v in summary["per_moisture"].items())
        out += ["", f"pooled (n = {len(x)} moisture x seed points, a line through 0 at the reference): tau_max changes by "
                f"{b:+.2f} +- {se:.2f} % per degree the shared sample's deposit friction lies above the moisture's own "
                f"(shifts here: {shifts})"]
    deps = [r for r in rows if r["kind"] == "deposit"]
    if deps:
        ds = mean_se([r["deposit_s"] for r in deps])
        out += ["", f"deposition: {ds[0]:.0f} +- {ds[1]:.0f} s each ({len(deps)} depositions, "
                f"{mean_se([r['steps'] for r in deps])[0]:.0f} steps on average); a study of M moistures x K samples "
                "deposits M x K of them with its own samples, K with shared ones"]
    out.append(footer(meta, args.jobs))
    return "\n".join(out), summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(HERE.parent / "studies" / "quick.yaml"))
    ap.add_argument("--reference", type=float, default=23.6)
    ap.add_argument("--moistures", type=float, nargs="+", default=[11.2, 28.2])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--cohesion-pa", type=float, default=20e3)
    ap.add_argument("--eta", type=float, default=0.07)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--note", default="", help="a line for the report's footer (for example where cached rows came from)")
    args = ap.parse_args()
    from calib.backends.dem.config import SOURCE_DIGEST

    key = [Path(args.study).name, args.cohesion_pa, args.eta, SOURCE_DIGEST[:16]]
    rows = [r for r in (json.loads(ROWS.read_text()) if ROWS.exists() else []) if r.get("key") == key]

    def save(got: dict) -> None:
        got["key"] = key
        rows.append(got)
        ROWS.parent.mkdir(parents=True, exist_ok=True)
        ROWS.write_text(json.dumps(rows))

    meta = run_meta(args.note)
    have = {(r["moisture"], r["seed"]) for r in rows if r["kind"] == "deposit"}
    todo = [(args.study, m, s) for s in range(args.seeds) for m in [args.reference, *args.moistures] if (m, s) not in have]
    print(f"{len(todo)} depositions to run", flush=True)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for got in pool.map(deposit_one, todo):
            save(got)
            print(f"deposited {got['moisture']:g} % seed {got['seed']}: {got['steps']} steps, {got['deposit_s']:.0f} s", flush=True)
        dep = {(r["moisture"], r["seed"]): r for r in rows if r["kind"] == "deposit"}
        done = {(r["moisture"], r["deposited"], r["seed"]) for r in rows if r["kind"] == "run"}
        jobs = [(args.study, m, d, s, dep[d, s]["packing"], args.cohesion_pa, args.eta) for s in range(args.seeds)
                for m in args.moistures for d in (m, args.reference) if (m, d, s) not in done]
        print(f"{len(jobs)} sets of runs to do", flush=True)
        for got in pool.map(run_one, jobs):
            save(got)
            print(f"{got['moisture']:g} % on the {got['deposited']:g} % sample, seed {got['seed']}: "
                  f"{', '.join(f'{t:.2f}' for t in got['tau_max_kpa'])} kPa", flush=True)
    text, summary = report(rows, args, end_meta(meta))
    write_results(HERE / "shared_samples", text, rows, summary)
    print(text)


if __name__ == "__main__":
    main()
