"""Which trial should a calibration return? Selection rules scored on fresh samples.

A moisture's calibrated trial is the one with the lowest objective on the search samples
(:func:`calib.results.best_trial`). With a trial's objective scattering by several %-points at the main job's
settings (`benchmarks/noise.txt`), that minimum picks the luckiest trial as often as the best one (the winner's
curse). A surrogate that knows the noise can rank the trials by its posterior mean instead. This script measures
which rule returns the parameters that do best on samples the search never saw.

For each study given (calibrated by `calib run` and validated by `calib validate`, so that its fresh samples are
stored), per moisture content:

1. each rule picks one of the COMPLETE search trials:
   - ``observed``: the lowest objective (the rule of :func:`calib.results.best_trial`);
   - ``gp-own``: the lowest posterior mean of a GP fitted on this moisture's trials alone (the optimiser's kernel:
     Matern 5/2 with fitted noise, each trial's replicate standard error on its diagonal; as `calib.intervals`);
   - ``gp-pooled``: the lowest posterior mean of one GP over (parameters, moisture) fitted on every moisture's
     trials (the surrogate `optimizer.share_moistures` proposes from);
2. every trial a rule picked, and the ``--top`` lowest by objective, runs on the study's fresh validation samples
   (the same seeds as `calib validate`; every load on each). The runs are kept in the study's store as validation
   runs of their trial, so a second call reruns nothing;
3. it prints each rule's out-of-sample error per moisture, its mean, and its difference from ``observed`` paired by
   moisture and study (mean +- standard error). ``oracle`` (the lowest out-of-sample error among the trials run on
   fresh samples) is the ceiling of any rule over those trials; it is not a rule, being chosen on the fresh samples.

Run:  python benchmarks/selection.py STUDY.yaml [STUDY.yaml ...] [--top 4] [--samples N]   (results: benchmarks/selection.txt)
Each study is run in place: copy the folder of a finished main job first if its store must stay as it was.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

import numpy as np

from benchstats import mean_se
from stored import PlanValidator, labels_for, open_validated

from calib.executors import make_executor
from calib.optimizer import _dimensions, _gp, known_noise
from calib.results import refine_index, search_best
from calib.scoring import score_replicates
from calib.store import TrialState
from calib.validate import _seeds, fresh_table

RULES = ("observed", "gp-own", "gp-pooled")


def complete(trials):
    return [t for t in trials if t.state is TrialState.COMPLETE and t.objective is not None
            and math.isfinite(t.objective) and refine_index(t) is None]


def _posterior_mean(space, rows: np.ndarray, y: np.ndarray, ses, extra_dims=(), seed: int = 0) -> np.ndarray:
    """Posterior mean of the optimiser's GP at its own training points."""
    from threadpoolctl import threadpool_limits

    gp = _gp(_dimensions(space) + list(extra_dims), seed)
    alpha = known_noise(ses, y)
    if alpha is not None:
        gp.set_params(alpha=alpha)
    with threadpool_limits(limits=1, user_api="blas"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gp.fit(rows, y)
        return np.asarray(gp.predict(rows), dtype=float)


def picks(study, by_moisture: dict[float, list]) -> dict[float, dict[str, object]]:
    """{moisture: {rule: trial}} for every rule of :data:`RULES`."""
    from skopt.space import Real, Space
    from skopt.utils import normalize_dimensions

    space = study.parameters
    names = space.names
    sp = Space(normalize_dimensions(_dimensions(space)))
    xs = [m for m in by_moisture if by_moisture[m]]
    lo, hi = min(xs), max(xs)
    u = {m: 0.0 if hi <= lo else (m - lo) / (hi - lo) for m in xs}
    out: dict[float, dict[str, object]] = {}
    pooled_rows, pooled_y, pooled_se, owner = [], [], [], []
    for m in xs:
        done = by_moisture[m]
        rows = np.array(sp.transform([[float(t.params[n]) for n in names] for t in done]), dtype=float)
        y = np.array([t.objective for t in done], dtype=float)
        ses = [t.objective_se for t in done]
        mu = _posterior_mean(space, rows, y, ses)
        out[m] = {"observed": search_best(done), "gp-own": done[int(np.argmin(mu))]}
        pooled_rows += [np.append(r, u[m]) for r in rows]
        pooled_y += list(y)
        pooled_se += ses
        owner += [(m, t) for t in done]
    mu = _posterior_mean(space, np.array(pooled_rows), np.array(pooled_y), pooled_se,
                         extra_dims=[Real(0.0, 1.0, name="moisture")])
    for m in xs:
        idx = [i for i, (mm, _) in enumerate(owner) if mm == m]
        out[m]["gp-pooled"] = owner[idx[int(np.argmin(mu[idx]))]][1]
    return out


def oos(study, store, trial, case, samples: int):
    """(error, se) of ``trial`` on the first ``samples`` fresh samples; None if one of them lacks a load."""
    table = fresh_table(study, store.validation_runs(trial.id), case, samples)
    if len(table) < samples:
        return None
    sc = score_replicates(table, [p.tau_kpa for p in case.points], study.objective)
    return sc.objective, sc.objective_se


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("studies", nargs="+", help="study files of finished, validated main jobs")
    ap.add_argument("--top", type=int, default=4, help="also run the TOP lowest-objective trials of each moisture")
    ap.add_argument("--samples", type=int, help="fresh samples per moisture (default: the study's validation.samples)")
    ap.add_argument("--labels", nargs="*", help="one label per study (default: the folder's name)")
    args = ap.parse_args()
    labels = labels_for(args.studies, args.labels)
    t0 = time.time()
    load0 = os.getloadavg()
    cpu0 = os.times()
    rows = []  # (label, moisture, {rule: (trial, err, se)}, oracle (trial, err, se), n trials run)
    for path, label in zip(args.studies, labels):
        study, store, study_id = open_validated(path)
        by_m = {c.moisture_pct: complete(store.trials(study_id, c.moisture_pct)) for c in study.moistures}
        chosen_rules = picks(study, by_m)
        chosen: dict[float, list] = {}
        for m, done in by_m.items():
            top = sorted(done, key=lambda t: (t.objective, t.number))[: args.top]
            want = {t.id: t for t in top} | {t.id: t for t in chosen_rules[m].values()}
            chosen[m] = sorted(want.values(), key=lambda t: t.number)
        spec = study.executor
        executor = make_executor(spec.kind, workers=spec.workers, address=spec.address)
        try:
            seeds = _seeds(study, args.samples or study.validation.samples)
            plan = [(case, t, seed) for case in study.moistures for t in chosen.get(case.moisture_pct, [])
                    for seed in seeds]
            v = PlanValidator(study, store, executor, plan=plan, samples=args.samples)
            todo = v.missing_runs()
            print(f"{label}: {sum(len(c) for c in chosen.values())} trials on {v.samples} fresh samples, "
                  f"{todo} runs to do", file=sys.stderr, flush=True)
            if todo:
                v.run()
        finally:
            executor.close()
        for case in study.moistures:
            m = case.moisture_pct
            scored = {t.id: oos(study, store, t, case, v.samples) for t in chosen[m]}
            ran = [t for t in chosen[m] if scored[t.id] is not None]
            if not ran:
                continue
            best = min(ran, key=lambda t: (scored[t.id][0], t.number))
            rule = {r: (t, *scored[t.id]) for r, t in chosen_rules[m].items() if scored[t.id] is not None}
            rows.append((label, m, rule, (best, *scored[best.id]), len(ran)))
        store.close()

    wall = time.time() - t0
    cpu1 = os.times()
    cpu = (cpu1.children_user + cpu1.children_system + cpu1.user + cpu1.system
           - cpu0.children_user - cpu0.children_system - cpu0.user - cpu0.system)
    print("out-of-sample error [%] of the trial each rule picks (trial number, its in-sample objective), per study and "
          "moisture; the fresh samples are the study's validation samples")
    head = f"{'study':<10} {'moisture':>8}" + "".join(f"  {r:>22}" for r in RULES + ("oracle",)) + "   trials run"
    print(head)
    for label, m, rule, best, n in rows:
        cells = ""
        for r in RULES:
            if r in rule:
                t, e, _ = rule[r]
                cells += f"  {e:6.2f} (#{t.number}, {t.objective:5.2f})".rjust(24)
            else:
                cells += f"{'-':>24}"
        t, e, _ = best
        cells += f"  {e:6.2f} (#{t.number}, {t.objective:5.2f})".rjust(24)
        print(f"{label:<10} {m:7.1f}%{cells}   {n}")
    print()
    base = [r[2]["observed"][1] for r in rows]
    for r in RULES + ("oracle",):
        vals = [row[3][1] if r == "oracle" else row[2][r][1] for row in rows]
        mean, se = mean_se(vals)
        diff = np.array(vals) - np.array(base)
        dm, ds = mean_se(diff)
        same = sum(abs(d) < 1e-12 for d in diff)
        line = f"  {r:<10} mean {mean:5.2f} +- {se:4.2f} %   worst {max(vals):5.2f} %"
        if r != "observed":
            line += f"   minus observed: {dm:+5.2f} +- {ds:4.2f} %-points (n = {len(diff)}; the same trial in {same})"
        print(line)
    print()
    load1 = os.getloadavg()
    print(f"# {wall:.0f} s; load average {load0[0]:.2f} -> {load1[0]:.2f} on {os.cpu_count()} cores; "
          f"CPU of this process and its workers {cpu:.0f} s ({cpu / max(wall, 1e-9) / (os.cpu_count() or 1):.0%} of the cores)")


if __name__ == "__main__":
    main()
