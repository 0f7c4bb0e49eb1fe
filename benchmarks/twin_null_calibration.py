"""Why do the null twins calibrate with weaker bonds than their truth? Samples or a flat objective.

A null twin's lab data are made by the base model itself, so `calib run` should find its true parameters up
to noise; in `benchmarks/diagnose_twins.txt` it put sigma_coh at x0.44 of the truth (10 of 12 fits below it).
Two readings, both checked from the twin store that `diagnose_twins.py` keeps (benchmarks/.cache, git-ignored):

* the samples: every twin searches on the same two samples (seeds 0, 1) and is diagnosed on the same four;
  if those were stronger than the lab's, weaker bonds would match the lab. This runs each null twin's TRUE
  parameters on them (the engine, one process) and prints tau against the twin's lab (the study's tau_max
  per moisture and load: the mean of its lab tests' peaks): the mean relative difference over the 9 points, with its standard
  error over the points;
* the objective: how many of a moisture's 8 stored trials score within two standard errors of its best one
  (the larger of the two trials' standard errors), and the parameter range they span.

Run:  python benchmarks/twin_null_calibration.py [--twins 0 6 12 18] [--fidelity smoke]
Prints the figures; the results are committed in benchmarks/twin_null_calibration.txt.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from calib.backends.dem import DemBackend  # noqa: E402
from calib.calibrator import deposit_test  # noqa: E402
from calib.store.store import TrialStore  # noqa: E402
from calib.study import load_study  # noqa: E402
from diagnose_twins import twin_folder  # noqa: E402


def samples_against_lab(index: int, row: dict, folder: Path, store: TrialStore, backend: DemBackend,
                        diagnosis_samples: int) -> list[str]:
    study = load_study(folder / "twin.yaml")
    b = study.backend
    groups = {"search samples": [b.sample_seed(j) for j in range(b.replicates)],
              "diagnosis samples": [b.validation_seed(j) for j in range(diagnosis_samples)]}
    rel: dict[str, list[float]] = collections.defaultdict(list)
    for case in study.moistures:
        params = row["params"][f"{case.moisture_pct:g}"]["true"]
        for group, seeds in groups.items():
            taus: dict[float, list[float]] = collections.defaultdict(list)
            for seed in seeds:
                packing = store.load_sample(deposit_test(study, case, seed=seed).key())
                if packing is None:
                    raise SystemExit(f"twin {index}: no stored sample of seed {seed} at {case.moisture_pct} %")
                for p in case.points:
                    test = study.shear_test(case, p.normal_stress_kpa, params, packing=packing, seed=seed)
                    taus[p.normal_stress_kpa].append(backend.run(test).tau_max_kpa)
            # the lab's tau_max per load: the mean of its tests' peaks (the study reads it from the curves by Eq. 2)
            for p in case.points:
                rel[group].append(float(np.mean(taus[p.normal_stress_kpa])) / p.tau_kpa - 1.0)
    return [f"  {g:18s} ({len(groups[g])} seeds): tau at the true parameters / lab - 1 = {100 * np.mean(v):+5.1f} "
            f"+- {100 * np.std(v, ddof=1) / np.sqrt(len(v)):.1f} % ({len(v)} points)" for g, v in rel.items()]


def flat_objective(name: str, store: TrialStore) -> tuple[list[str], list[int]]:
    study = store.find_study(name)
    by: dict[float, list[tuple[float, float, float, float]]] = collections.defaultdict(list)
    for t in store.trials(study.id, states=("COMPLETE",)):
        by[t.moisture_pct].append((t.objective, t.params["cohesion_pa"], t.params["eta"], t.objective_se or 0.0))
    lines, counts = [], []
    for m, trials in sorted(by.items()):
        best = min(trials)
        close = [t for t in trials if t[0] <= best[0] + 2 * max(best[3], t[3])]
        counts.append(len(close))
        lines.append(f"  {m:4.1f} %: best {best[0]:5.1f} +- {best[3]:4.1f} % at sigma_coh {best[1] / 1e3:5.1f} kPa, eta "
                     f"{best[2]:.3f}; within 2 se of it: {len(close)} of {len(trials)}, sigma_coh "
                     f"{min(t[1] for t in close) / 1e3:.1f}-{max(t[1] for t in close) / 1e3:.1f} kPa, eta "
                     f"{min(t[2] for t in close):.3f}-{max(t[2] for t in close):.3f}")
    return lines, counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--twins", type=int, nargs="*", default=[0, 6, 12, 18], help="null twins of diagnose_twins.py")
    ap.add_argument("--fidelity", default="smoke")
    ap.add_argument("--results", default=str(HERE / "diagnose_twins.json"))
    ap.add_argument("--mean-curve", action="store_true", help="the twins of diagnose_twins.py --mean-curve")
    ap.add_argument("--own-samples", action="store_true", help="the twins of diagnose_twins.py --own-samples "
                    "(give --results the table they were run into, e.g. benchmarks/diagnose_twins-own.json)")
    ap.add_argument("--replicates", type=int, default=4,
                    help="the --replicates the diagnosis of diagnose_twins.py ran with (its fresh samples per moisture)")
    args = ap.parse_args()
    if args.replicates < 1:
        raise SystemExit("--replicates must be >= 1")
    work = HERE / ".cache" / f"twins-{args.fidelity}"
    rows = {r["index"]: r for r in json.loads(Path(args.results).read_text())}
    store = TrialStore(f"sqlite:///{work / 'twins.db'}", create=False, readonly=True)
    backend = DemBackend()
    t0, load0 = time.monotonic(), os.getloadavg()[0]
    print(f"benchmarks/twin_null_calibration.py --twins {' '.join(map(str, args.twins))} --fidelity {args.fidelity}"
          + (" --mean-curve" if args.mean_curve else "") + (" --own-samples" if args.own_samples else "")
          + (f" --replicates {args.replicates}" if args.replicates != 4 else ""))
    counts = []
    for i in args.twins:
        row = rows[i]
        if row["effect"] is not None:
            raise SystemExit(f"twin {i} is not a null twin (its effect: {row['effect']})")
        folder = twin_folder(work, i, row["engine"], args.mean_curve, args.own_samples)
        if not (folder / "twin.yaml").exists():
            raise SystemExit(f"twin {i}: no study in {folder} (run benchmarks/diagnose_twins.py with the same options first)")
        name = load_study(folder / "twin.yaml").name
        print(f"twin {i} ({name}):", flush=True)
        for line in samples_against_lab(i, row, folder, store, backend, args.replicates):
            print(line, flush=True)
        lines, c = flat_objective(name, store)
        counts += c
        print("\n".join(lines), flush=True)
    print(f"trials within 2 se of their moisture's best: {np.mean(counts):.2f} of 8 on average "
          f"({min(counts)}-{max(counts)}, {len(counts)} moistures x twins)")
    print(f"{time.monotonic() - t0:.0f} s on one core; load average {load0:.2f} -> {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
