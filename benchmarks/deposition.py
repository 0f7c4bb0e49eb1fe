"""Two paths to rest compared on the same seeds: the relaxation stage's Cundall damping.

A deposition (``calib/backends/dem/sample.py``) falls with damping 0.3, strikes
off, then relaxes by kinetic-energy quenching until the unbalanced force is
below the fidelity's target. The relaxation's own Cundall damping is a choice
of path, not of the end state (the end state is checked with the real law:
unbalanced force below the target). This benchmark deposits the same seeds
with each damping given (``--dampings``, the first one is the reference),
interleaved seed by seed so that the machine's load falls on all alike, and
runs the study's three lab loads at fixed parameters on every sample:

* per damping: steps (fall, relaxation), wall time, spheres kept, solid
  fraction, coordination, tau_max per load: mean +- se over the seeds;
* paired by seed against the reference: relaxation steps and wall time as
  ratios, tau_max per load and averaged over the loads as % differences,
  solid fraction and coordination as differences: mean +- se (n seeds).

The fall is the same for every damping (same seed, same cloud, same fall
stage), so a pair differs only by the relaxation.

Run:  python benchmarks/deposition.py [--seeds 8] [--dampings 0.1 0.0 0.5] [--jobs 2]
Writes benchmarks/deposition.txt and benchmarks/deposition.json; finished
samples are kept in benchmarks/.cache/deposition-rows.json (git-ignored,
keyed by the engine's sources), so a rerun only adds what is missing.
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

from benchstats import mean_se  # noqa: E402

ROWS = HERE / ".cache" / "deposition-rows.json"
RUNS = HERE / ".cache" / "deposition-runs.json"  # per run: the load and CPU share it had


def one(args: tuple[str, float, int, float, float, float]) -> dict:
    """Deposit one seed with one relaxation damping and run the lab loads on it."""
    study_path, moisture, seed, damping, cohesion_pa, eta = args
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    from calib.backends.dem import DemBackend
    from calib.backends.dem.sample import deposit
    from calib.calibrator import deposit_test
    from calib.study import load_study

    study = load_study(study_path).with_own_samples()  # the moisture's own samples
    case = study.moisture(moisture)
    t0 = time.perf_counter()
    packing = deposit(deposit_test(study, case, seed=seed), relax_damping=damping)
    deposit_s = time.perf_counter() - t0
    backend = DemBackend()
    taus, run_s = [], []
    for point in case.points:
        test = study.shear_test(case, point.normal_stress_kpa, {"cohesion_pa": cohesion_pa, "eta": eta},
                                packing=packing, seed=seed)
        t0 = time.perf_counter()
        taus.append(backend.run(test).tau_max_kpa)
        run_s.append(time.perf_counter() - t0)
    m = packing.meta
    return {
        "seed": seed, "damping": damping, "deposit_s": deposit_s, "run_s": float(np.mean(run_s)),
        "steps": m["steps"], "steps_fall": m["steps_fall"], "steps_relax": m["steps"] - m["steps_fall"],
        "quenches": m["quenches"], "spheres": m["spheres"], "solid_fraction": m["solid_fraction"],
        "coordination": m["coordination"], "unbalanced_force": m["unbalanced_force"],
        "loads_kpa": [p.normal_stress_kpa for p in case.points], "tau_lab_kpa": [p.tau_kpa for p in case.points],
        "tau_max_kpa": taus,
    }


def report(rows: list[dict], args) -> tuple[str, dict]:
    ref = args.dampings[0]
    seeds = sorted({r["seed"] for r in rows if all(any(q["seed"] == r["seed"] and q["damping"] == d for q in rows)
                                                   for d in args.dampings)})
    by = {(r["seed"], r["damping"]): r for r in rows}
    loads = rows[0]["loads_kpa"]
    n = len(seeds)
    out = [
        f"# benchmarks/deposition.py: {Path(args.study).name}, moisture {args.moisture:g} %, deposit to the study's "
        f"unbalanced force; sigma_coh = tau_coh = {args.cohesion_pa:g} Pa, eta = {args.eta:g}; "
        f"{n} seeds ({', '.join(map(str, seeds))}), loads {', '.join(f'{s:g}' for s in loads)} kPa",
        f"# relaxation damping {', '.join(f'{d:g}' for d in args.dampings)}; reference {ref:g}; mean +- se over the seeds",
        "",
        "damping  steps fall   steps relax      quenches      deposit s     spheres       solid fraction    coordination   "
        + "  ".join(f"tau@{s:g} kPa" for s in loads),
    ]
    summary: dict = {"seeds": seeds, "dampings": args.dampings, "per_damping": {}, "paired": {}}
    for d in args.dampings:
        rs = [by[s, d] for s in seeds]
        cols = {k: mean_se([r[k] for r in rs]) for k in ("steps_fall", "steps_relax", "quenches", "deposit_s", "spheres",
                                                        "solid_fraction", "coordination")}
        tau = [mean_se([r["tau_max_kpa"][i] for r in rs]) for i in range(len(loads))]
        summary["per_damping"][f"{d:g}"] = {**cols, "tau_max_kpa": tau}
        out.append(f"{d:<7g}  {cols['steps_fall'][0]:7.0f} +- {cols['steps_fall'][1]:5.0f}  "
                   f"{cols['steps_relax'][0]:7.0f} +- {cols['steps_relax'][1]:5.0f}  "
                   f"{cols['quenches'][0]:5.0f} +- {cols['quenches'][1]:4.0f}  "
                   f"{cols['deposit_s'][0]:5.1f} +- {cols['deposit_s'][1]:4.1f}  "
                   f"{cols['spheres'][0]:5.1f} +- {cols['spheres'][1]:3.1f}  "
                   f"{cols['solid_fraction'][0]:.4f} +- {cols['solid_fraction'][1]:.4f}  "
                   f"{cols['coordination'][0]:.3f} +- {cols['coordination'][1]:.3f}  "
                   + "  ".join(f"{m:5.2f} +- {e:4.2f}" for m, e in tau))
    for d in args.dampings[1:]:
        a = [by[s, d] for s in seeds]
        b = [by[s, ref] for s in seeds]
        tau_d = np.array([[(x["tau_max_kpa"][i] - y["tau_max_kpa"][i]) / y["tau_max_kpa"][i] * 100 for i in range(len(loads))]
                          for x, y in zip(a, b)])
        pair = {
            "relax_steps_ratio": mean_se([x["steps_relax"] / y["steps_relax"] for x, y in zip(a, b)]),
            "total_steps_ratio": mean_se([x["steps"] / y["steps"] for x, y in zip(a, b)]),
            "deposit_s_ratio": mean_se([x["deposit_s"] / y["deposit_s"] for x, y in zip(a, b)]),
            "same_run": all(x.get("run") == y.get("run") for x, y in zip(a, b)),
            "solid_fraction_diff": mean_se([x["solid_fraction"] - y["solid_fraction"] for x, y in zip(a, b)]),
            "coordination_diff": mean_se([x["coordination"] - y["coordination"] for x, y in zip(a, b)]),
            "spheres_diff": mean_se([x["spheres"] - y["spheres"] for x, y in zip(a, b)]),
            "tau_pct_per_load": [mean_se(tau_d[:, i]) for i in range(len(loads))],
            "tau_pct_mean_over_loads": mean_se(tau_d.mean(axis=1)),
            "tau_pct_sd_per_load_over_seeds": [float(tau_d[:, i].std(ddof=1)) for i in range(len(loads))],
        }
        summary["paired"][f"{d:g}"] = pair
        out += ["", f"paired by seed, damping {d:g} against {ref:g} (n = {n}):"]
        out.append(f"  relaxation steps x {pair['relax_steps_ratio'][0]:.2f} +- {pair['relax_steps_ratio'][1]:.2f}, "
                   f"all steps x {pair['total_steps_ratio'][0]:.2f} +- {pair['total_steps_ratio'][1]:.2f}, "
                   f"deposition wall time x {pair['deposit_s_ratio'][0]:.2f} +- {pair['deposit_s_ratio'][1]:.2f}"
                   + ("" if pair["same_run"] else " (not comparable: deposited in another run, under another load)"))
        out.append(f"  solid fraction {pair['solid_fraction_diff'][0]:+.4f} +- {pair['solid_fraction_diff'][1]:.4f}, "
                   f"coordination {pair['coordination_diff'][0]:+.3f} +- {pair['coordination_diff'][1]:.3f}, "
                   f"spheres {pair['spheres_diff'][0]:+.1f} +- {pair['spheres_diff'][1]:.1f}")
        out.append("  tau_max " + ", ".join(f"{s:g} kPa {m:+.1f} +- {e:.1f} %" for s, (m, e) in zip(loads, pair["tau_pct_per_load"]))
                   + f"; mean over the loads {pair['tau_pct_mean_over_loads'][0]:+.1f} +- {pair['tau_pct_mean_over_loads'][1]:.1f} %")
    runs = json.loads(RUNS.read_text()) if RUNS.exists() else {}
    out.append("")
    for run in sorted({r.get("run", "?") for r in rows if r["seed"] in seeds}):
        info = runs.get(run, {})
        dampings = sorted({r["damping"] for r in rows if r.get("run", "?") == run and r["seed"] in seeds})
        out.append(f"# run {run}: dampings {', '.join(f'{d:g}' for d in dampings)}; load average at its end "
                   f"{info.get('load_end', '?')} on {os.cpu_count()} cores; {info.get('jobs', '?')} jobs; "
                   f"CPU share of the benchmark {info.get('cpu_share', '?')}" + (f"; {info['note']}" if info.get("note") else ""))
    return "\n".join(out), summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(HERE.parent / "studies" / "quick.yaml"))
    ap.add_argument("--moisture", type=float, default=18.7)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--dampings", type=float, nargs="+", default=[0.1, 0.0, 0.5], help="the first is the reference")
    ap.add_argument("--cohesion-pa", type=float, default=10e3)
    ap.add_argument("--eta", type=float, default=0.05)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    from calib.backends.dem.config import SOURCE_DIGEST

    key = [Path(args.study).name, args.moisture, args.cohesion_pa, args.eta, SOURCE_DIGEST[:16]]
    rows = [r for r in (json.loads(ROWS.read_text()) if ROWS.exists() else []) if r.get("key") == key]
    have = {(r["seed"], r["damping"]) for r in rows}
    todo = [(args.study, args.moisture, s, d, args.cohesion_pa, args.eta) for s in range(args.seeds)
            for d in args.dampings if (s, d) not in have]
    print(f"load at the start {os.getloadavg()[0]:.2f}; {len(todo)} samples to run", flush=True)
    t0, c0 = time.perf_counter(), time.process_time()
    run = time.strftime("%Y-%m-%dT%H:%M:%S")  # wall times compare only within one run
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for got in pool.map(one, todo):
            got["key"] = key
            got["run"] = run
            rows.append(got)
            ROWS.parent.mkdir(parents=True, exist_ok=True)
            ROWS.write_text(json.dumps(rows))
            print(f"seed {got['seed']} damping {got['damping']:g}: {got['steps']} steps, {got['deposit_s']:.0f} s, "
                  f"tau_max {', '.join(f'{t:.2f}' for t in got['tau_max_kpa'])} kPa", flush=True)
    wall = time.perf_counter() - t0
    children = os.times().children_user + os.times().children_system
    if todo:
        runs = json.loads(RUNS.read_text()) if RUNS.exists() else {}
        load = os.getloadavg()
        runs[run] = {"load_end": f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}", "jobs": args.jobs,
                     "cpu_share": f"{(children + time.process_time() - c0) / max(wall * args.jobs, 1e-9):.0%}"}
        RUNS.write_text(json.dumps(runs))
    text, summary = report(rows, args)
    (HERE / "deposition.txt").write_text(text + "\n")
    (HERE / "deposition.json").write_text(json.dumps({"rows": rows, "summary": summary}, indent=0))
    print(text)


if __name__ == "__main__":
    main()
