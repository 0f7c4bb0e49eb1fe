"""Is the peak of a calibrated run a peak? tau_max within the fidelity's shear distance against a longer shear.

Eq. 2 takes the maximum of the sampled curve. Where the curve still rises at the end of the shear distance,
that maximum is the last sample: a number set by how far the run shears, not by the material. For a study
that has been calibrated and validated (`calib run`, `calib validate`), this script

* counts the stored runs of each moisture's calibrated trial (its search runs on the replicate samples and its
  validation runs on the fresh ones) whose peak is the last sample;
* shears the calibrated parameters again on the stored validation samples, every load, to ``--distance`` mm
  (the same test otherwise, one process per run), and compares tau_max over the first ``fidelity`` mm of that
  run with tau_max over all of it: paired by sample and load, mean +- standard error of the relative
  difference, per moisture and pooled, and where the long run peaks;
* checks that the long run's first part is the stored run (its tau_max over the stored distance against the
  stored validation tau_max: the run is deterministic and the shear distance only decides when it stops).

Run:  python benchmarks/shear_distance.py STUDY.yaml [--distance 4] [--workers 2] [--samples N]
      (studies/quick.yaml after the README's main job; the results are committed in
      benchmarks/shear_distance.txt)
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from calib.calibrator import deposit_test  # noqa: E402
from calib.results import best_trial, peak_at_end, peaks_at_end  # noqa: E402
from calib.shear import ShearResult, ShearTest  # noqa: E402
from calib.store import TrialStore  # noqa: E402
from calib.study import load_study  # noqa: E402
from benchstats import mean_se  # noqa: E402


def _run(test_dict: dict) -> dict:
    from calib.backends.dem import DemBackend

    t0 = time.monotonic()
    r = DemBackend().run(ShearTest.from_dict(test_dict))
    return {"d": np.asarray(r.displacement_mm).tolist(), "tau": np.asarray(r.shear_stress_kpa).tolist(),
            "wall_s": time.monotonic() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study")
    ap.add_argument("--distance", type=float, default=4.0, help="shear distance of the long runs [mm]")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--samples", type=int, default=None, help="validation samples per moisture (default: all stored)")
    args = ap.parse_args()
    study = load_study(args.study)
    short_mm = study.fidelity.shear_distance_mm
    if not args.distance > short_mm:
        raise SystemExit(f"--distance {args.distance:g}: must exceed the study's shear distance, {short_mm:g} mm")
    store = TrialStore(study.storage_url, create=False, readonly=True)
    record = store.find_study(study.name, study.spec(), study.spec_hash())
    if record is None:
        raise SystemExit(f"study '{study.name}' is not in {study.storage_url}: run the README's main job first")
    load0, t0 = os.getloadavg()[0], time.monotonic()
    print(f"benchmarks/shear_distance.py {args.study} --distance {args.distance:g}: fidelity {study.fidelity.name}, "
          f"shear distance {short_mm:g} mm, sampled every {study.fidelity.sample_interval_mm:g} mm")

    jobs, stored_ends = [], {}
    for case in study.moistures:
        best = best_trial(store.trials(record.id, case.moisture_pct))
        if best is None:
            continue
        search = [r for r in store.runs(best.id) if r.status == "COMPLETE"]
        valid = [r for r in store.validation_runs(best.id) if r.status == "COMPLETE"]
        ends_s = peaks_at_end(search, study.fidelity)
        ends_v = sum(peak_at_end(ShearResult.from_dict(r.result_data).displacement_at_peak_mm, study.fidelity)
                     for r in valid)
        stored_ends[case.moisture_pct] = (ends_s, len(search), ends_v, len(valid))
        seeds = sorted({r.seed for r in valid})[: args.samples]
        for r in valid:
            if r.seed not in seeds:
                continue
            packing = store.load_sample(deposit_test(study, case, seed=r.seed).key())
            test = study.shear_test(case, r.normal_stress_kpa, dict(best.params), packing=packing, seed=r.seed)
            long = test.replace(fidelity=dataclasses.replace(test.fidelity, shear_distance_mm=args.distance))
            jobs.append({"moisture": case.moisture_pct, "seed": r.seed, "load": r.normal_stress_kpa,
                         "stored_tau": r.tau_max_kpa, "params": dict(best.params), "test": long.to_dict()})

    print("\nstored runs of each moisture's calibrated trial whose peak is the last sample (still rising at the end):")
    for m, (es, ns, ev, nv) in stored_ends.items():
        print(f"  {m:5.1f} %: search {es} of {ns}, validation {ev} of {nv}")
    tot = np.array(list(stored_ends.values())).sum(axis=0)
    print(f"  all: search {tot[0]} of {tot[1]}, validation {tot[2]} of {tot[3]} "
          f"({100 * (tot[0] + tot[2]) / (tot[1] + tot[3]):.0f} %)")

    print(f"\n{len(jobs)} runs to {args.distance:g} mm on the validation samples, {args.workers} processes ...", flush=True)
    with ProcessPoolExecutor(args.workers) as pool:
        outs = list(pool.map(_run, [j["test"] for j in jobs]))

    rows = collections.defaultdict(list)
    prefix_dev = []
    for j, o in zip(jobs, outs):
        d, tau = np.asarray(o["d"]), np.asarray(o["tau"])
        first = d <= short_mm + 1e-9
        t_short, d_short = ShearResult.peak(d[first], tau[first])
        t_long, d_long = ShearResult.peak(d, tau)
        prefix_dev.append(abs(t_short / j["stored_tau"] - 1.0))
        rows[j["moisture"]].append((j["load"], t_short, t_long, d_long, peak_at_end(d_short, study.fidelity),
                                    o["wall_s"]))
    print(f"check: tau_max over the first {short_mm:g} mm of the long runs against the stored validation runs: "
          f"largest relative difference {max(prefix_dev):.2e} over {len(prefix_dev)} runs")

    print(f"\ntau_max over all {args.distance:g} mm / over the first {short_mm:g} mm - 1, per moisture (mean +- se over "
          f"samples x loads), where the long run peaks, and how many of the short maxima were the last sample")
    print(f"{'moisture':>8s} {'n':>3s} {'params':>26s} {'long/short - 1':>16s} {'max':>7s} {'d_peak long mm':>16s} "
          f"{'short at end':>13s}")
    pooled, by_load = [], collections.defaultdict(list)
    for m, rs in rows.items():
        rel = [100 * (tl / ts - 1.0) for _, ts, tl, _, _, _ in rs]
        pooled += rel
        for (load, ts, tl, _, _, _) in rs:
            by_load[load].append(100 * (tl / ts - 1.0))
        mu, se = mean_se(rel)
        dp = [x[3] for x in rs]
        p = next(j["params"] for j in jobs if j["moisture"] == m)
        ps = ", ".join(f"{k} {v:.3g}" for k, v in p.items())
        print(f"{m:7.1f}% {len(rs):3d} {ps:>26s} {mu:+8.2f} +- {se:4.2f} % {max(rel):+6.1f}% "
              f"{np.median(dp):6.2f} ({min(dp):.1f}-{max(dp):.1f}) {sum(x[4] for x in rs):6d} of {len(rs)}")
    mu, se = mean_se(pooled)
    print(f"{'pooled':>8s} {len(pooled):3d} {'':>26s} {mu:+8.2f} +- {se:4.2f} %")
    for load in sorted(by_load):
        mu, se = mean_se(by_load[load])
        print(f"  at {load:g} kPa: {mu:+.2f} +- {se:.2f} % (n = {len(by_load[load])})")
    walls = [x[5] for rs in rows.values() for x in rs]
    print(f"\n{time.monotonic() - t0:.0f} s; a long run {np.mean(walls):.1f} s on average; load average "
          f"{load0:.2f} -> {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
