"""What a larger mass scaling moves in tau_max, and what it saves, on the same samples.

Mass scaling multiplies every inertia by a factor m (gravity's force is kept),
so the critical time step grows by sqrt(m) and a run of the same shear needs
1/sqrt(m) of the steps; the price is a larger inertial number
I = gamma_dot d sqrt(m rho / sigma_n), that is a less quasi-static shear. The
quick preset shears at m = 100 (benchmarks/fidelity.txt: -2.5 % in tau_max
against the paper's physics on the same box). This benchmark measures larger
factors against it, paired: each seed is deposited once (the study's
deposition; it uses real inertia whatever m, so the sample does not depend
on m) and every moisture's lab loads are sheared on it at each factor.

Reported per moisture and load: tau_max at each factor (mean +- se over the
seeds) and the paired % difference against the first factor; over the
loads and moistures, the pooled paired difference (from the third setting
on, also against the second); the run time per factor;
the seed-to-seed SD of one trial's objective (mean Eq. 25 error over the
loads) scored on K samples (over every K-subset of the seeds, corrected
for drawing without replacement, as benchmarks/noise.py does); and the main
job's scatter against one sample's: the SD of a trial's objective on
``--k`` samples at each factor over its SD on one sample at the first factor.
A setting is a mass scaling M, or M/F: M with the shear's time step at F x
Eq. 23 instead of the fidelity's (the deposition keeps its own).

Run:  python benchmarks/mass_scale.py [--factors 100 400 1600 400/0.8] [--moistures 11.2 18.7 28.2] [--seeds 8] [--k 4 6] [--jobs 2]
Writes benchmarks/mass_scale.txt and .json (mass_scale{--suffix}.*); finished rows are kept in
benchmarks/.cache/mass-scale-rows.json (git-ignored, keyed by the engine's
sources and the parameters), so a rerun only adds what is missing.
"""

from __future__ import annotations

import argparse
import dataclasses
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
from noise import objective_sd  # noqa: E402

ROWS = HERE / ".cache" / "mass-scale-rows.json"


def deposit_one(args: tuple[str, int]) -> dict:
    """The study's sample of ``seed`` (shared by the moistures if the study shares them)."""
    study_path, seed = args
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    from calib.backends.dem.sample import deposit
    from calib.calibrator import deposit_test
    from calib.study import load_study

    study = load_study(study_path)
    t0 = time.perf_counter()
    packing = deposit(deposit_test(study, study.moistures[0], seed=seed))
    return {"kind": "deposit", "seed": seed, "deposit_s": time.perf_counter() - t0, "steps": packing.meta["steps"],
            "packing": packing.to_dict()}


def label(factor: float, dt_factor: float | None) -> str:
    """A setting's name: "M", or "M/F" when the shear's time step factor F replaces the fidelity's."""
    return f"{factor:g}" + (f"/{dt_factor:g}" if dt_factor is not None else "")


def parse_setting(text: str) -> tuple[float, float | None]:
    """(mass scaling, time step factor or None) of "M" or "M/F"."""
    mass, _, dt = text.partition("/")
    return float(mass), (float(dt) if dt else None)


def setting(text: str) -> str:
    """A setting of ``--factors``, checked: "M" (mass scaling M) or "M/F" (and the time step F x Eq. 23 instead of the fidelity's)."""
    try:
        m, f = parse_setting(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not M or M/F (mass scaling, time step factor), e.g. 400 or 400/0.8")
    if m < 1 or (f is not None and not 0 < f <= 2):
        raise argparse.ArgumentTypeError(f"{text!r} needs a mass scaling >= 1 and a time step factor in (0, 2]")
    return label(m, f)


def row_setting(row: dict) -> str:
    """The setting a stored run row was sheared at (rows before time step factors have none)."""
    return label(row["factor"], row.get("dt_factor"))


def run_one(args: tuple[str, float, int, dict, str, float, float]) -> dict:
    """The lab loads of ``moisture`` on one packing at a setting (mass scaling, and maybe a time step factor)."""
    study_path, moisture, seed, packing, label, cohesion_pa, eta = args
    factor, dt_factor = parse_setting(label)

    def scaled(test):
        fid = dataclasses.replace(test.fidelity, mass_scale=factor)
        if dt_factor is not None:
            fid = dataclasses.replace(fid, timestep_factor=dt_factor)
        return test.replace(fidelity=fid)

    points, results = lab_runs(study_path, moisture, packing, seed, cohesion_pa, eta, scaled)
    return {"kind": "run", "moisture": moisture, "seed": seed, "factor": factor, "dt_factor": dt_factor,
            "tau_max_kpa": [r.tau_max_kpa for r in results],
            "run_s": [r.wall_s["total"] for r in results],
            "inertial_number": [r.diagnostics["inertial_number"] for r in results],
            "loads_kpa": [p.normal_stress_kpa for p in points], "tau_lab_kpa": [p.tau_kpa for p in points]}


def scatter_ratio(tables: dict, factor: str, base: str, k: int) -> tuple[float, float, dict[float, float]]:
    """sqrt(mean over moistures of SD_K(factor)^2 / mean of SD_1(base)^2), with its jackknife se over the seeds.

    Every moisture is run on the same seeds (the samples are shared), so a seed
    is left out of all moistures at once.
    """
    def ratio(keep: list[int]) -> tuple[float, dict[float, float]]:
        num, den, per = [], [], {}
        for m, (tau, lab) in tables.items():
            a = objective_sd(tau[factor][keep], lab, k)[0]
            b = objective_sd(tau[base][keep], lab, 1)[0]
            num.append(a * a)
            den.append(b * b)
            per[m] = a / b
        return float(np.sqrt(np.mean(num) / np.mean(den))), per

    n = min(tau[base].shape[0] for tau, _ in tables.values())
    whole, per = ratio(list(range(n)))
    leave = np.array([ratio([j for j in range(n) if j != i])[0] for i in range(n)])
    se = float(np.sqrt((n - 1) / n * ((leave - leave.mean()) ** 2).sum()))
    return whole, se, per


def report(rows: list[dict], args, meta: dict) -> tuple[str, dict]:
    run = {(r["moisture"], r["seed"], row_setting(r)): r for r in rows if r["kind"] == "run"}
    base = args.factors[0]
    out = [f"# benchmarks/mass_scale.py: {Path(args.study).name} (its samples and fidelity, mass scaling replaced); "
           f"sigma_coh = tau_coh = {args.cohesion_pa:g} Pa, eta = {args.eta:g}; mean +- se over the seeds; paired: the same "
           f"sample sheared at each factor; differences against x{base}", ""]
    summary: dict = {"factors": args.factors, "per_moisture": {}, "pooled_pct": {}, "run_s": {}, "objective_sd": {}}
    pooled: dict[str, list[float]] = {f: [] for f in args.factors[1:]}
    # from the third setting on, each is also paired against the second (for example a time step against
    # the mass scaling it is applied to)
    second = args.factors[1] if len(args.factors) > 2 else None
    pooled2: dict[str, list[float]] = {f: [] for f in args.factors[2:]}
    tables: dict[float, tuple[dict[str, np.ndarray], np.ndarray]] = {}
    for m in args.moistures:
        seeds = [s for s in range(args.seeds) if all((m, s, f) in run for f in args.factors)]
        if not seeds:
            continue
        tau = {f: np.array([run[m, s, f]["tau_max_kpa"] for s in seeds]) for f in args.factors}
        first = run[m, seeds[0], base]
        loads, lab = first["loads_kpa"], np.array(first["tau_lab_kpa"])
        per = {"seeds": seeds, "tau_kpa": {}, "paired_pct": {}}
        out.append(f"moisture {m:g} % (n = {len(seeds)} seeds); lab tau {', '.join(f'{t:.2f}' for t in lab)} kPa")
        head = "  load kPa " + "".join(f"      x{f:<5} tau kPa" for f in args.factors) + "".join(
            f"   x{f} vs x{base}" for f in args.factors[1:])
        out.append(head)
        for i, s in enumerate(loads):
            cells = "".join(f"  {tau[f][:, i].mean():7.2f} +- {tau[f][:, i].std(ddof=1) / np.sqrt(len(seeds)):4.2f}  "
                            for f in args.factors)
            diffs = ""
            for f in args.factors[1:]:
                d = mean_se((tau[f][:, i] - tau[base][:, i]) / tau[base][:, i] * 100.0)
                diffs += f"   {d[0]:+5.1f} +- {d[1]:3.1f} %"
            out.append(f"  {s:8.2f}{cells}{diffs}")
        for f in args.factors:
            per["tau_kpa"][f] = tau[f].tolist()
        for f in args.factors[1:]:
            over = (tau[f] - tau[base]) / tau[base] * 100.0
            per["paired_pct"][f] = mean_se(over.mean(axis=1))
            pooled[f] += over.mean(axis=1).tolist()
            if f in pooled2:
                pooled2[f] += ((tau[f] - tau[second]) / tau[second] * 100.0).mean(axis=1).tolist()
            out.append(f"  x{f} vs x{base}, mean over the loads: {per['paired_pct'][f][0]:+.1f} +- "
                       f"{per['paired_pct'][f][1]:.1f} %")
        sds = {}
        for f in args.factors:
            ks = [k for k in (1, 2, 4) if k < len(seeds)]
            sds[f] = {k: objective_sd(tau[f], lab, k)[0] for k in ks}
        per["objective_sd_pct_points"] = sds
        out.append("  objective SD [%-points] of one trial on K samples: " + "; ".join(
            f"x{f}: " + ", ".join(f"K={k} {v:.2f}" for k, v in d.items()) for f, d in sds.items()))
        summary["per_moisture"][f"{m:g}"] = per
        tables[m] = (tau, lab)
        out.append("")
    n_seeds = min(len(tau[base]) for tau, _ in tables.values()) if tables else 0
    for k in [k for k in args.k if k < n_seeds]:
        out.append(f"one trial's objective SD on K = {k} samples at each factor over its SD on one sample at x{base} "
                   f"(the main job's scatter against one sample's); jackknife se over the seeds, which the moistures share:")
        ratios = {}
        for f in args.factors:
            r, se, per_m = scatter_ratio(tables, f, base, k)
            ratios[f] = [r, se]
            out.append(f"  K = {k} at x{f}: {r:.2f} +- {se:.2f} over the moistures ({', '.join(f'{m:g} %: {v:.2f}' for m, v in per_m.items())})")
        summary.setdefault("scatter_ratio", ratios)  # the first K's (the key of the earlier reports)
        summary.setdefault("scatter_ratio_by_k", {})[str(k)] = ratios
        out.append("")
    out.append("pooled over moistures (one point per moisture x seed, the mean over the loads):")
    for f in args.factors[1:]:
        if pooled[f]:
            summary["pooled_pct"][f] = mean_se(pooled[f])
            out.append(f"  x{f} vs x{base}: {mean_se(pooled[f])[0]:+.2f} +- {mean_se(pooled[f])[1]:.2f} % "
                       f"(n = {len(pooled[f])})")
    for f, vals in pooled2.items():
        if vals:
            summary.setdefault("pooled_vs_second_pct", {})[f] = mean_se(vals)
            out.append(f"  x{f} vs x{second}: {mean_se(vals)[0]:+.2f} +- {mean_se(vals)[1]:.2f} % (n = {len(vals)})")
    out.append("")
    out.append("per run (one load), wall s and inertial number (mean over the runs):")
    for f in args.factors:
        rs = [r for r in rows if r["kind"] == "run" and row_setting(r) == f]
        if rs:
            secs = [x for r in rs for x in r["run_s"]]
            inert = [x for r in rs for x in r["inertial_number"]]
            summary["run_s"][f] = mean_se(secs)
            out.append(f"  x{f:<5} {mean_se(secs)[0]:5.2f} +- {mean_se(secs)[1]:.2f} s   I = {np.mean(inert):.1e} "
                       f"({min(inert):.1e}..{max(inert):.1e})   ({len(secs)} runs)")
    deps = [r for r in rows if r["kind"] == "deposit"]
    if deps:
        out.append(f"deposition: {mean_se([r['deposit_s'] for r in deps])[0]:.0f} s each ({len(deps)})")
    out.append(footer(meta, args.jobs))
    return "\n".join(out), summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(HERE.parent / "studies" / "quick.yaml"))
    ap.add_argument("--factors", type=setting, nargs="+", default=["100", "400", "1600"],
                    help="settings: M (mass scaling) or M/F (and time step factor F); the first is the base")
    ap.add_argument("--moistures", type=float, nargs="+", default=[11.2, 18.7, 28.2])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--cohesion-pa", type=float, default=10e3)
    ap.add_argument("--eta", type=float, default=0.12)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--k", type=int, nargs="+", default=[4],
                    help="samples per trial of the scatter ratio (the main job's replicates); several: one block each")
    ap.add_argument("--note", default="")
    ap.add_argument("--report", action="store_true", help="report the stored rows only, run nothing")
    ap.add_argument("--sources", default="", help="with --report: the rows of the engine sources of this digest "
                    "(its first 16 hex digits) instead of the present ones")
    ap.add_argument("--suffix", default="", help="written to benchmarks/mass_scale{SUFFIX}.txt and .json")
    args = ap.parse_args()
    from calib.backends.dem.config import SOURCE_DIGEST

    if args.sources and not args.report:
        sys.exit("--sources: only with --report (new runs are made by the engine's own sources)")
    # a row's parameters are in the row (runs) or none (depositions)
    key = [Path(args.study).name, (args.sources or SOURCE_DIGEST)[:16]]
    stored = json.loads(ROWS.read_text()) if ROWS.exists() else []
    params = [args.cohesion_pa, args.eta]
    rows = [r for r in stored if r.get("key") == key and (r["kind"] == "deposit" or r.get("params") == params)]

    def save(got: dict) -> None:
        got["key"] = key
        if got["kind"] == "run":
            got["params"] = params
        rows.append(got)
        stored.append(got)
        ROWS.parent.mkdir(parents=True, exist_ok=True)
        ROWS.write_text(json.dumps(stored))

    meta = run_meta(args.note)
    have = {r["seed"] for r in rows if r["kind"] == "deposit"}
    todo = [] if args.report else [(args.study, s) for s in range(args.seeds) if s not in have]
    print(f"{len(todo)} depositions to run", flush=True)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for got in pool.map(deposit_one, todo):
            save(got)
            print(f"deposited seed {got['seed']}: {got['steps']} steps, {got['deposit_s']:.0f} s", flush=True)
        dep = {r["seed"]: r for r in rows if r["kind"] == "deposit"}
        done = {(r["moisture"], r["seed"], row_setting(r)) for r in rows if r["kind"] == "run"}
        jobs = [(args.study, m, s, dep[s]["packing"], f, args.cohesion_pa, args.eta) for s in range(args.seeds)
                for m in args.moistures for f in args.factors if (m, s, f) not in done and not args.report]
        print(f"{len(jobs)} sets of runs to do", flush=True)
        for got in pool.map(run_one, jobs):
            save(got)
            print(f"{got['moisture']:g} % seed {got['seed']} x{row_setting(got)}: "
                  f"{', '.join(f'{t:.2f}' for t in got['tau_max_kpa'])} kPa, {np.mean(got['run_s']):.1f} s/run", flush=True)
    text, summary = report(rows, args, end_meta(meta))
    write_results(HERE / f"mass_scale{args.suffix}", text, rows, summary)
    print(text)


if __name__ == "__main__":
    main()
