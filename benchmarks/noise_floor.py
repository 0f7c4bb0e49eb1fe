"""How much of the out-of-sample error is the samples' scatter? The noise floor and the noise-corrected error.

`calib validate` scores the calibrated parameters on K fresh samples: the Eq. 25 error of the mean tau per load over
the K samples against the lab. Even a model whose mean tau equals the lab's at every load shows an error there,
because the mean of K samples scatters about the model's mean. For one point (one moisture, one load) with a run's
standard deviation ``s`` (``cv`` times tau), an exact model's expected relative error is the mean of a half-normal,

    E|tau_bar - tau_lab| / tau_lab = sqrt(2 / pi) * cv / sqrt(K),

and Eq. 25's mean over the loads has the mean of those as its expectation (a mean is linear: the correlation between
the loads of one sample does not enter). That is the *noise floor*: no calibration scores below it on K fresh
samples except by luck. What is left beyond it is the model's error against the lab, estimated without the noise by

    b^2 = ((tau_bar - tau_lab)^2 - (cv tau_bar)^2 / K) / tau_lab^2          (unbiased for the squared relative bias)

per point; the *noise-corrected error* of a study is sqrt(mean b^2) over its moistures and loads (an RMS, not Eq. 25's
mean: only a square can be corrected for the noise without knowing the bias), with the standard error of mean b^2
over the moistures (the loads of one moisture share samples, so a moisture is the independent unit); with several
studies, the same over the moistures of all of them.

``cv`` is pooled over every point of the study (one squared coefficient of variation, its degrees of freedom the sum
of (samples - 1) over the points), from the fresh samples of the calibrated trials; ``--pool all`` also pools every
other trial that was run on the fresh samples (`benchmarks/selection.py` runs the best few of each moisture), which
gives more degrees of freedom at parameters near the calibrated ones. The degrees of freedom are nominal: every point
of a study is run on the same K fresh seeds (a seed's packing differs between moistures, whose materials differ, but
it starts from the same generated spheres), and the other trials of ``--pool all`` on the very same samples, so part
of the scatter (a denser sample is stronger at every load) is estimated from K draws, and the +- on ``cv`` and on the
floor is too small by an unknown factor.

Run:  python benchmarks/noise_floor.py STUDY.yaml [STUDY.yaml ...] [--labels ...] [--samples N]   (results: benchmarks/noise_floor.txt)
Each study must have been calibrated (`calib run`) and validated (`calib validate`).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from benchstats import mean_se
from stored import labels_for, open_validated

from calib.results import best_trial
from calib.store import TrialState
from calib.validate import fresh_table as validated_table, noise_floor_pct, pooled_cv2

def fresh_table(study, store, trial, case, samples: int) -> np.ndarray | None:
    """tau [kPa] of ``trial`` on the first ``samples`` fresh samples, a row per sample with every load (None: < 2)."""
    t = validated_table(study, store.validation_runs(trial.id), case, samples)
    return t if len(t) >= 2 else None


def corrected(t: np.ndarray, lab: np.ndarray, cv2: float) -> tuple[float, float]:
    """(Eq. 25 error [%] of the mean tau over the rows of ``t``, mean b^2 over the loads)."""
    n = t.shape[0]
    tb = t.mean(axis=0)
    b2 = ((tb - lab) ** 2 - cv2 * tb**2 / n) / lab**2
    return float(np.mean(np.abs(tb - lab) / lab) * 100), float(b2.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("studies", nargs="+")
    ap.add_argument("--labels", nargs="*")
    ap.add_argument("--samples", type=int, help="fresh samples per moisture to use (default: the study's "
                    "validation.samples; more once `calib validate --samples N` has run them)")
    ap.add_argument("--each", action="store_true", help="also every other trial run on as many fresh samples, "
                    "under its moisture's calibrated trial (benchmarks/selection.py --samples N runs them)")
    ap.add_argument("--pool", choices=("calibrated", "all"), default="calibrated",
                    help="the trials whose fresh samples give the scatter (default: the calibrated trials)")
    args = ap.parse_args()
    labels = labels_for(args.studies, args.labels)
    summary = []
    for path, label in zip(args.studies, labels):
        study, store, study_id = open_validated(path)
        k = args.samples or study.validation.samples
        cal, pool = [], []
        for case in study.moistures:
            trials = store.trials(study_id, case.moisture_pct)
            best = best_trial(trials)
            if best is None:
                continue
            t = fresh_table(study, store, best, case, k)
            if t is None:
                continue
            cal.append((case, best, t))
            if args.pool == "all":
                pool += [x for x in (fresh_table(study, store, o, case, k) for o in trials
                                     if o.state is TrialState.COMPLETE and o.id != best.id) if x is not None]
        if not cal:
            raise SystemExit(f"{path}: no calibrated trial has two fresh samples; run calib validate first")
        cv2, dof = pooled_cv2([t for _, _, t in cal] + pool)  # type: ignore[misc]: cal has 2+ samples each
        cv = math.sqrt(cv2)
        cv_rse = 1.0 / math.sqrt(2.0 * dof)  # relative se of a standard deviation from dof degrees of freedom
        print(f"{label}: {len(cal)} moistures, {k} fresh samples each; one run's scatter (pooled) cv = "
              f"{100 * cv:.1f} +- {100 * cv * cv_rse:.1f} % (nominal: {dof} dof, from the "
              f"{'calibrated trials' if args.pool == 'calibrated' else f'calibrated and {len(pool)} other trials'})")
        print("  noise floor of Eq. 25 (an exact model's expected error) with K samples: "
              + ", ".join(f"K={n} {noise_floor_pct(cv, n):.2f}" for n in (1, 2, 3, 4, 8)) + " %")
        print(f"  {'moisture':>8}  {'out of sample':>13}  {'floor (K=' + str(k) + ')':>12}  {'noise-corrected RMS':>19}")
        b2_m, oos = [], []
        for case, best, t in cal:
            lab = np.array([p.tau_kpa for p in case.points])
            err, b2 = corrected(t, lab, cv2)
            floor = noise_floor_pct(cv, t.shape[0])
            b2_m.append(b2)
            oos.append(err)
            print(f"  {case.moisture_pct:7.1f}%  {err:12.2f}%  {floor:11.2f}%  {100 * math.sqrt(max(b2, 0.0)):18.2f}%")
            if args.each:
                for o in store.trials(study_id, case.moisture_pct):
                    ot = None if o.id == best.id or o.state is not TrialState.COMPLETE else fresh_table(study, store, o, case, k)
                    if ot is not None and ot.shape[0] == t.shape[0]:
                        e, b = corrected(ot, lab, cv2)
                        print(f"  {'':8}  {e:12.2f}%  {'':12}  {100 * math.sqrt(max(b, 0.0)):18.2f}%   trial {o.number} "
                              f"(in sample {o.objective:.2f} %; " + ", ".join(f"{n} {v:.4g}" for n, v in o.params.items()) + ")")
        m, se = mean_se(b2_m)
        lo, hi = max(m - 1.96 * se, 0.0), max(m + 1.96 * se, 0.0)
        floor = noise_floor_pct(cv, k)
        om, ose = mean_se(oos)
        print(f"  out of sample {om:.2f} +- {ose:.2f} % against a floor of {floor:.2f} +- {floor * cv_rse:.2f} %; "
              f"noise-corrected RMS error {100 * math.sqrt(max(m, 0.0)):.2f} % "
              f"(95 %: {100 * math.sqrt(lo):.2f}-{100 * math.sqrt(hi):.2f} %; mean b^2 {m:+.5f} +- {se:.5f})")
        summary.append((label, om, floor, b2_m))
        store.close()
    if len(summary) > 1:
        b = [v for s in summary for v in s[3]]
        m, se = mean_se(b)
        lo, hi = max(m - 1.96 * se, 0.0), max(m + 1.96 * se, 0.0)
        print(f"\nover the {len(summary)} studies: out of sample {np.mean([s[1] for s in summary]):.2f} %, floor "
              f"{np.mean([s[2] for s in summary]):.2f} %, noise-corrected RMS {100 * math.sqrt(max(m, 0.0)):.2f} % "
              f"(95 %: {100 * math.sqrt(lo):.2f}-{100 * math.sqrt(hi):.2f} %; mean b^2 {m:+.5f} +- {se:.5f} over the "
              f"{len(b)} moistures of all studies)")


if __name__ == "__main__":
    main()
