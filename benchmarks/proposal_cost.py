"""What one proposal costs the coordinator, by surrogate and history length.

Histories of N trials of one moisture (and, with ``--shared``, N trials of each
of the five other moistures told as ``others``) are drawn at random in the
main job's range and scored on the emulator of ``search_emulator.py`` (its
response surface, no noise); then proposal N is timed, each surrogate on the
same history, in one process on one BLAS thread (as the calibrator proposes),
as a running study pays for it: each timing on a fresh optimiser that has
first proposed on the history one trial shorter (every moisture's), so that
what a study carries from proposal N - 1 to N is there and nothing else.
Both surrogates keep the kernel fitted at a checkpoint of a long history
(24, 32, 48, 64, 96, 128, 192, ... trials: ``calib.optimizer.checkpoint``)
for every proposal until the next one, and fit afresh on short histories; a
proposal at a checkpoint (192 here) pays for the fit. Printed: CPU seconds
per proposal, the median of ``--repeats`` timings.

Run:  python benchmarks/proposal_cost.py [--trials 24 48 100 192 200] [--shared] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from benchstats import end_meta, footer, run_meta  # noqa: E402
from search_emulator import SPACE, Surface, read_trials, relative_error  # noqa: E402

from calib.optimizer import CandidateOptimizer, Observation  # noqa: E402
from calib.study import OptimizerSpec  # noqa: E402


def history(surface: Surface, lab: dict, m: float, n: int, rng: np.random.Generator) -> list[Observation]:
    loads = sorted(lab[m])
    tl = np.array([lab[m][s] for s in loads])
    out = []
    for _ in range(n):
        v = {"cohesion_pa": float(np.exp(rng.uniform(np.log(2e3), np.log(2e5)))), "eta": float(rng.uniform(0, 0.15))}
        tau = surface.tau(m, v, loads)
        out.append(Observation(v, relative_error(tau, tl), True, None, normal_stress_kpa=tuple(loads),
                               tau_kpa=tuple(map(float, tau)), tau_se_kpa=tuple(map(float, 0.04 * tau))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, nargs="+", default=[24, 48, 100, 192, 200])
    ap.add_argument("--shared", action="store_true", help="the other five moistures' trials told too (share_moistures)")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    meta = run_meta()
    rows, lab = read_trials()
    surface = Surface(rows)
    moistures = sorted(lab)
    m = moistures[2]
    every = [s for x in moistures for s in lab[x]]
    print(f"# benchmarks/proposal_cost.py --trials {' '.join(map(str, a.trials))}{' --shared' if a.shared else ''} "
          f"--repeats {a.repeats}: CPU s per proposal at moisture {m:g} %, median of {a.repeats}")
    print(f"{'trials':>6} {'rows (tau)':>10} {'objective':>10} {'tau':>10}")
    for n in a.trials:
        rng = np.random.default_rng(n)
        own = history(surface, lab, m, n, rng)
        theirs = {o: history(surface, lab, o, n, rng) for o in moistures if o != m} if a.shared else {}

        def others(k: int) -> list:
            return [(o, h) for o, hs in theirs.items() for h in hs[:k]]

        cost = {}
        for surrogate in ("objective", "tau"):
            spec = OptimizerSpec(initial_points=4, budget=n + 1, seed=0, batch_size=1, share_moistures=a.shared,
                                 surrogate=surrogate)
            times = []
            for _ in range(a.repeats):
                opt = CandidateOptimizer(SPACE, spec, m, (moistures[0], moistures[-1]), lab=sorted(lab[m].items()),
                                         objective="mean", load_range_kpa=(min(every), max(every)))
                opt.propose(own[:-1], others(n - 1))  # proposal N - 1, as a running study made it before
                t0 = time.process_time()
                opt.propose(own, others(n))
                times.append(time.process_time() - t0)
            cost[surrogate] = float(np.median(times))
        rows_tau = min(3 * n * (6 if a.shared else 1), 600)
        print(f"{n:6d} {rows_tau:10d} {cost['objective']:10.3f} {cost['tau']:10.3f}", flush=True)
    end_meta(meta)
    print(footer(meta, 1))


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
