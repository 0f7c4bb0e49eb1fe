"""Would re-scoring a moisture's best few trials on more samples pick better parameters? A race, checked held out.

The calibrated trial is the lowest objective on the search's replicate samples, so it is partly the luckiest trial
(`benchmarks/selection.txt`: on 8 fresh samples another of the best four scored lower at 9 of 12 moistures, but that
figure was chosen on the very samples it is scored on). This script measures the race honestly, on two disjoint sets
of fresh samples:

1. per moisture, the ``--top`` lowest-objective search trials run on ``--race`` race samples: fresh seeds
   ``validation_seed(eval)`` ... ``validation_seed(eval + race - 1)``, which neither the search nor the evaluation
   uses;
2. each is scored on the mean tau per load over its search replicates and its race samples together (Eq. 25, the
   study's objective) and the lowest wins;
3. the winner and the calibrated trial (the lowest search objective, :func:`calib.results.best_trial`) are scored
   on the ``--eval`` evaluation samples (`calib validate`'s seeds 0 ... eval - 1, already stored after
   `calib validate --samples EVAL`, else run now).

It prints per moisture both trials' held-out errors, their difference paired by moisture (mean +- standard error),
and what the race cost (its runs, their CPU seconds, and the depositions it needed). The runs are kept in the study's
store as validation runs of their trial, so a second call reruns nothing.

Run:  python benchmarks/race.py STUDY.yaml [--top 3] [--race 2] [--eval 8]   (results: benchmarks/race.txt)
Run it on a copy of the folder of a finished, validated main job: it adds runs to the store.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

from benchstats import mean_se
from stored import PlanValidator, open_validated

from calib.executors import make_executor
from calib.results import best_trial, refine_index
from calib.scoring import score_replicates
from calib.store import TrialState
from calib.validate import fresh_table


def table_on(study, store, trial, case, seeds) -> np.ndarray:
    """tau [kPa] of ``trial`` on the fresh samples of ``seeds`` (rows that finished every load)."""
    wanted = set(seeds)
    return fresh_table(study, [r for r in store.validation_runs(trial.id) if r.seed in wanted], case)


def run_plan(study, store, plan) -> tuple[int, float]:
    """Run what ``plan`` [(case, trial, seed)] still misses; (runs done, their CPU seconds)."""
    spec = study.executor
    executor = make_executor(spec.kind, workers=spec.workers, address=spec.address)
    try:
        v = PlanValidator(study, store, executor, plan=plan)
        todo = v.missing_runs()
        print(f"  {len({t.id for _, t, _ in plan})} trials, {len({s for *_, s in plan})} seeds: {todo} runs to do",
              file=sys.stderr, flush=True)
        before = {t.id: {r.id for r in store.validation_runs(t.id)} for _, t, _ in plan}
        if todo:
            v.run()
    finally:
        executor.close()
    new = [r for tid, old in before.items() for r in store.validation_runs(tid) if r.id not in old]
    return len(new), sum(r.wall_s or 0.0 for r in new)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", help="study file of a finished, validated main job (a copy: runs are added)")
    ap.add_argument("--top", type=int, default=3, help="race the TOP lowest-objective search trials (default 3)")
    ap.add_argument("--race", type=int, default=2, help="race samples per trial (default 2)")
    ap.add_argument("--eval", type=int, default=8, help="held-out evaluation samples (default 8)")
    args = ap.parse_args()
    if args.top < 2 or args.race < 1 or args.eval < 2:
        raise SystemExit("--top must be >= 2, --race >= 1, --eval >= 2")
    study, store, study_id = open_validated(args.study)
    b = study.backend
    race_seeds = [b.validation_seed(args.eval + j) for j in range(args.race)]
    eval_seeds = [b.validation_seed(j) for j in range(args.eval)]
    t0, load0 = time.time(), os.getloadavg()

    tops, best = {}, {}
    for case in study.moistures:
        trials = [t for t in store.trials(study_id, case.moisture_pct) if t.state is TrialState.COMPLETE
                  and t.objective is not None and math.isfinite(t.objective) and refine_index(t) is None]
        tops[case.moisture_pct] = sorted(trials, key=lambda t: (t.objective, t.number))[: args.top]
        best[case.moisture_pct] = best_trial(trials)
    race_runs, race_cpu = run_plan(study, store, [(c, t, s) for c in study.moistures for t in tops[c.moisture_pct]
                                                   for s in race_seeds])
    t_race = time.time() - t0

    winner, race_score = {}, {}
    for case in study.moistures:
        m, lab = case.moisture_pct, [p.tau_kpa for p in case.points]
        for t in tops[m]:
            search = np.asarray((t.details or {}).get("tau_replicates_kpa") or [(t.details or {})["tau_sim_kpa"]])
            table = np.vstack([search, table_on(study, store, t, case, race_seeds)])
            race_score[t.id] = (score_replicates(table, lab, study.objective).objective, len(table))
        winner[m] = min(tops[m], key=lambda t: (race_score[t.id][0], t.number))
    run_plan(study, store, [(c, t, s) for c in study.moistures for t in {best[c.moisture_pct].id: best[c.moisture_pct],
                                                                          winner[c.moisture_pct].id: winner[c.moisture_pct]}
                            .values() for s in eval_seeds])

    print(f"# benchmarks/race.py {args.study}: the best {args.top} search trials per moisture raced on {args.race} "
          f"fresh samples (seeds {race_seeds[0]}..{race_seeds[-1]}), scored on search + race samples; the winner and "
          f"the calibrated trial held out on {args.eval} others (seeds {eval_seeds[0]}..{eval_seeds[-1]})")
    print(f"{'moisture':>8}  {'calibrated: trial, search, held out':>36}  {'race winner: trial, race, held out':>36}")
    diffs, changed = [], 0
    for case in study.moistures:
        m, lab = case.moisture_pct, [p.tau_kpa for p in case.points]
        held = {}
        for t in (best[m], winner[m]):
            table = table_on(study, store, t, case, eval_seeds)
            held[t.id] = score_replicates(table, lab, study.objective).objective if len(table) == args.eval else None
        a, w = best[m], winner[m]
        changed += a.id != w.id
        if held[a.id] is not None and held[w.id] is not None:
            diffs.append(held[w.id] - held[a.id])
        fmt = lambda x: "  n/a" if x is None else f"{x:5.2f}"  # noqa: E731
        print(f"{m:7.1f}%  {a.number:>14d} {a.objective:6.2f} % {fmt(held[a.id])} %  "
              f"{w.number:>14d} {race_score[w.id][0]:6.2f} % {fmt(held[w.id])} %")
    mean, se = mean_se(diffs) if len(diffs) > 1 else (float("nan"), float("nan"))
    print(f"the race changed the pick at {changed} of {len(study.moistures)} moistures; held out, winner minus "
          f"calibrated: {mean:+.2f} +- {se:.2f} %-points (n = {len(diffs)} moistures; "
          f"{', '.join(f'{d:+.2f}' for d in diffs)})")
    slots = max(1, study.executor.workers or os.cpu_count() or 1)
    print(f"the race's cost: {race_runs} runs, {race_cpu:.0f} CPU s (about {race_cpu / slots / 60:.1f} min on "
          f"{slots} workers, plus {args.race} depositions when the samples are shared by the moistures, "
          f"{args.race * len(study.moistures)} when not); {t_race:.0f} s of wall time here")
    print(f"# load average {load0[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at the end on {os.cpu_count()} cores; "
          f"{time.time() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
