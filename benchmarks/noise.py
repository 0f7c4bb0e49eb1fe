"""How noisy one trial's objective is at fixed parameters, and what replicates and smoothing buy.

At the main job's settings (studies/quick.yaml: quick fidelity, its lab data)
and fixed parameters, deposit N samples (seeds 0..N-1) of one moisture
content and run its three lab loads on each. From the stored curves:

* tau per load read as Eq. 2's maximum ("max") and as the peak of the curve
  averaged over a sliding displacement window ("smoothed W mm");
* the seed-to-seed SD of tau per load, and of the trial objective (mean
  Eq. 25 error against the lab) with one sample per trial;
* the SD of the objective of a trial scored on K replicates (the mean tau per
  load over K samples, as ``backend.replicates: K`` scores it), measured over
  every K-subset of the N samples, with the finite-population correction
  sqrt((N-1)/(N-K)) (subsets drawn without replacement from N are less
  spread than fresh draws); beside it the 1/sqrt(K) prediction from K = 1.

Each sample is deposited to two unbalanced-force targets, the paper's 1e-3
and 1e-2 (``--deposit-targets``): the deposition is deterministic, so the
1e-2 packing is an earlier state of the same trajectory as the 1e-3 one, and
the two are compared pairwise, seed by seed.

Run:  python benchmarks/noise.py [--seeds 8] [--moisture 18.7] [--jobs 1]
Writes benchmarks/noise.txt and benchmarks/noise.json; packings are cached
in benchmarks/.cache (git-ignored), so a rerun only adds what is missing.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

CACHE = HERE / ".cache" / "noise"
WINDOWS_MM = (0.25, 0.5, 1.0)


def one(args: tuple[str, float, int, float, float, float]) -> list[dict]:
    study_path, moisture, seed, cohesion_pa, eta, target = args
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    from calib.backends.dem import DemBackend
    from calib.calibrator import deposit_test
    from calib.study import load_study

    study = load_study(study_path)
    study = study.with_overrides(fidelity={"preset": study.fidelity.name.split("+")[0],
                                           "deposit_unbalanced": target})
    case = study.moisture(moisture)
    backend = DemBackend(cache_dir=str(CACHE))
    t0 = time.perf_counter()
    packing = backend.deposit(deposit_test(study, case, seed=seed))
    t_dep = time.perf_counter() - t0
    rows = []
    for point in case.points:
        test = study.shear_test(case, point.normal_stress_kpa, {"cohesion_pa": cohesion_pa, "eta": eta},
                                packing=packing, seed=seed)
        t0 = time.perf_counter()
        r = backend.run(test)
        rows.append({
            "seed": seed, "deposit_unbalanced": target, "deposit_steps": packing.meta["steps"],
            "normal_stress_kpa": point.normal_stress_kpa, "tau_lab_kpa": point.tau_kpa,
            "tau_max_kpa": r.tau_max_kpa, "run_s": time.perf_counter() - t0, "deposit_s": t_dep,
            "displacement_mm": np.asarray(r.displacement_mm).tolist(),
            "shear_stress_kpa": np.asarray(r.shear_stress_kpa).tolist(),
        })
    return rows


def objective_sd(table: np.ndarray, lab: np.ndarray, k: int) -> tuple[float, int]:
    """SD of the mean-error objective of K-replicate trials over every K-subset (finite-population corrected)."""
    n = table.shape[0]
    vals = [float(np.mean(np.abs(table[list(c)].mean(axis=0) - lab) / lab * 100))
            for c in itertools.combinations(range(n), k)]
    if len(vals) < 2 or n == k:
        return math.nan, len(vals)
    return float(np.std(vals, ddof=1) * math.sqrt((n - 1) / (n - k))), len(vals)


def report(all_rows: list[dict], args) -> str:
    out = []
    summary = {}
    for target in args.deposit_targets:
        rows = [r for r in all_rows if r["deposit_unbalanced"] == target]
        if rows:
            text, summary[f"{target:g}"] = report_one(rows, args, target)
            out.append(text)
    out.append(paired(all_rows, args))
    load = os.getloadavg()
    out += [f"# load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores; "
            f"CPU share of the benchmark {args.cpu_share:.0%}"]
    (HERE / "noise.json").write_text(json.dumps({"rows": all_rows, "summary": summary}, indent=0))
    return "\n\n".join(out)


def paired(rows: list[dict], args) -> str:
    """tau at deposit 1e-2 minus tau at 1e-3 on the same seed and load: mean +- se over seeds."""
    hi, lo = max(args.deposit_targets), min(args.deposit_targets)
    out = [f"paired difference, deposit to {hi:g} minus to {lo:g} (same seed, same load; Eq. 2 max):"]
    for s in sorted({r["normal_stress_kpa"] for r in rows}):
        d = []
        for seed in sorted({r["seed"] for r in rows}):
            a = [r for r in rows if r["seed"] == seed and r["normal_stress_kpa"] == s and r["deposit_unbalanced"] == hi]
            b = [r for r in rows if r["seed"] == seed and r["normal_stress_kpa"] == s and r["deposit_unbalanced"] == lo]
            if a and b:
                d.append((a[0]["tau_max_kpa"] - b[0]["tau_max_kpa"]) / b[0]["tau_max_kpa"] * 100)
        if len(d) >= 2:
            out.append(f"  {s:g} kPa: {np.mean(d):+.1f} +- {np.std(d, ddof=1) / math.sqrt(len(d)):.1f} % (n = {len(d)})")
    steps = {t: [r["deposit_steps"] for r in rows if r["deposit_unbalanced"] == t and r["normal_stress_kpa"] == rows[0]["normal_stress_kpa"]]
             for t in (hi, lo)}
    out.append(f"  deposition steps: {hi:g}: {np.mean(steps[hi]):.0f}, {lo:g}: {np.mean(steps[lo]):.0f} (mean)")
    return "\n".join(out)


def report_one(rows: list[dict], args, target: float) -> tuple[str, dict]:
    from calib.scoring import smoothed_peak

    seeds = sorted({r["seed"] for r in rows})
    loads = sorted({r["normal_stress_kpa"] for r in rows})
    lab = np.array([next(r["tau_lab_kpa"] for r in rows if r["normal_stress_kpa"] == s) for s in loads])
    stats = {"max": lambda r: r["tau_max_kpa"]}
    for w in WINDOWS_MM:
        stats[f"smoothed {w:g} mm"] = (lambda w: lambda r: smoothed_peak(r["displacement_mm"], r["shear_stress_kpa"], w)[0])(w)
    n = len(seeds)
    out = [
        f"# deposit to unbalanced force {target:g}",
        f"# benchmarks/noise.py: {Path(args.study).name}, moisture {args.moisture:g} %, sigma_coh = tau_coh = {args.cohesion_pa:g} Pa, "
        f"eta = {args.eta:g}; {n} samples (seeds {seeds[0]}..{seeds[-1]}), loads {', '.join(f'{s:g}' for s in loads)} kPa",
        f"# lab tau: {', '.join(f'{t:g}' for t in lab)} kPa; objective = mean Eq. 25 error over the loads [%]",
        f"# deposition {np.mean([r['deposit_s'] for r in rows]):.0f} s per sample, {np.mean([r['run_s'] for r in rows]):.1f} s per run (mean)",
        "",
        "statistic            " + "  ".join(f"tau@{s:g} mean+-se (sd %)" for s in loads),
    ]
    summary = {}
    for name, f in stats.items():
        table = np.array([[f(next(r for r in rows if r["seed"] == sd and r["normal_stress_kpa"] == s)) for s in loads]
                          for sd in seeds])
        mean, sd = table.mean(axis=0), table.std(axis=0, ddof=1)
        out.append(f"{name:<20} " + "  ".join(f"{m:7.2f} +- {x / math.sqrt(n):4.2f} ({x / m * 100:4.1f})      "
                                             for m, x in zip(mean, sd)))
        summary[name] = {"tau_mean_kpa": mean.tolist(), "tau_sd_kpa": sd.tolist(), "table": table.tolist()}
    out += ["", "objective SD [% points] of one trial scored on K replicates (over every K-subset, corrected)",
            "statistic            objective(K=1) mean    " + "   ".join(f"K={k} (pred.)" for k in (1, 2, 3, 4))]
    for name in stats:
        table = np.array(summary[name]["table"])
        per = np.mean(np.abs(table - lab) / lab * 100, axis=1)
        cells = []
        for k in (1, 2, 3, 4):
            sd_k, combos = objective_sd(table, lab, k)
            summary[name][f"objective_sd_k{k}"] = sd_k
            pred = float(np.std(per, ddof=1) / math.sqrt(k))
            cells.append(f"{sd_k:5.2f} ({pred:4.2f})")
        summary[name]["objective_k1_mean"] = float(per.mean())
        out.append(f"{name:<20} {per.mean():8.2f}              " + "   ".join(cells))
    return "\n".join(out), summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", default=str(HERE.parent / "studies" / "quick.yaml"))
    ap.add_argument("--moisture", type=float, default=18.7)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--deposit-targets", type=float, nargs="+", default=[1e-3, 1e-2])
    ap.add_argument("--cohesion-pa", type=float, default=10e3)
    ap.add_argument("--eta", type=float, default=0.05)
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args()
    store = HERE / ".cache" / "noise-rows.json"
    rows: list[dict] = json.loads(store.read_text()) if store.exists() else []
    key = [Path(args.study).name, args.moisture, args.cohesion_pa, args.eta]
    rows = [r for r in rows if r.get("key") == key]
    have = {(r["seed"], r["deposit_unbalanced"]) for r in rows}
    todo = [(args.study, args.moisture, s, args.cohesion_pa, args.eta, t) for s in range(args.seeds)
            for t in args.deposit_targets if (s, t) not in have]
    print(f"load at the start {os.getloadavg()[0]:.2f}; {len(todo)} samples to run", flush=True)
    t0, c0 = time.perf_counter(), time.process_time()
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for got in pool.map(one, todo):
            for r in got:
                r["key"] = key
            rows += got
            store.parent.mkdir(parents=True, exist_ok=True)
            store.write_text(json.dumps(rows))
            taus = ", ".join(f"{r['tau_max_kpa']:.2f}" for r in got)
            print(f"seed {got[0]['seed']} deposit {got[0]['deposit_unbalanced']:g}: tau_max {taus} kPa", flush=True)
    wall = time.perf_counter() - t0
    children = os.times().children_user + os.times().children_system
    args.cpu_share = (children + time.process_time() - c0) / max(wall * args.jobs, 1e-9) if todo else float("nan")
    text = report(rows, args)
    (HERE / "noise.txt").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
