"""Bayesian proposals of candidates, one optimiser per moisture content.

The optimiser is a pure function of the history: proposal number ``k`` of a
moisture content is computed by a fresh scikit-optimize ``Optimizer`` (GP,
Latin-hypercube initial design, fixed ``random_state``) that is told, in trial
order, every earlier trial. That makes three promises easy to keep:

* **Resume is exact.** A resumed study rebuilds the same history from the
  store and so proposes exactly what an uninterrupted one would have.
* **Same study and seed, same candidates**, whatever the number of workers:
  proposal ``k`` sees the real objective of trials ``0 .. k - batch_size`` and
  a *constant lie* for the (at most ``batch_size - 1``) trials in between, so
  the calibrator waits for trial ``k - batch_size`` before asking ``k``. With
  ``batch_size = 1`` this is plain sequential Bayesian optimisation; larger
  batches are the constant-liar strategy (lie = best objective seen, "cl_min").
* **A failed trial never poisons the model.** skopt can never be told NaN (every
  later ``tell`` fails). A FAILED trial is told a *penalty*: the worst objective
  among the trials before it, or :data:`FAILED_PENALTY` if none has finished.
  That steers the search away from regions where the simulation breaks without
  inventing a value better than anything observed.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from calib.study import OptimizerSpec, ParameterSpace

#: objective told for a failed trial when no trial before it finished [% error]
FAILED_PENALTY = 100.0


@dataclass(frozen=True)
class Observation:
    """One earlier trial as the optimiser sees it (None: failed or still pending)."""

    values: dict[str, float]
    objective: float | None
    finished: bool


def _random_state(seed: int, moisture_pct: float) -> int:
    """A stable 31-bit seed per (study seed, moisture content)."""
    blob = f"{seed}:{moisture_pct:.6g}".encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:4], "little") & 0x7FFFFFFF


#: candidates scored by the acquisition function per proposal. Sampling (rather
#: than L-BFGS on the acquisition) keeps a proposal well under a second; the
#: simulated objective is chaotic to a few per cent, so a finer optimum of the
#: acquisition buys nothing (measured in benchmarks/scaling.py).
ACQ_POINTS = 2000


def _gp(dims, random_state: int):
    """skopt's GP (Matern 5/2, fitted noise) with one hyper-parameter fit per proposal.

    skopt restarts the kernel fit twice by default; the fit on a history is
    redone at every proposal anyway, so one start is enough and three times cheaper.
    """
    from skopt.space import Space
    from skopt.utils import cook_estimator

    gp = cook_estimator("GP", space=Space(dims), random_state=random_state)
    gp.set_params(n_restarts_optimizer=0)
    return gp


def _dimensions(space: ParameterSpace):
    from skopt.space import Real

    return [
        Real(d.low, d.high, prior="log-uniform" if d.scale == "log" else "uniform", name=d.name)
        for d in space.dimensions
    ]


class CandidateOptimizer:
    """Proposes candidates for one moisture content.

    Args:
        space: the parameter space of the study.
        spec: optimiser settings (initial points, acquisition, seed, batch size).
        moisture_pct: the moisture content this optimiser serves (enters the seed).
    """

    def __init__(self, space: ParameterSpace, spec: OptimizerSpec, moisture_pct: float) -> None:
        self.space = space
        self.spec = spec
        self.moisture_pct = moisture_pct
        self.random_state = _random_state(spec.seed, moisture_pct)

    # ------------------------------------------------------------------ the rule
    def ready(self, history: Sequence[Observation]) -> bool:
        """Whether proposal ``len(history)`` may be made now.

        It may once trial ``k - batch_size`` (and every trial before it) has
        finished; later trials are still allowed to be pending.
        """
        k = len(history)
        settled = k - self.spec.batch_size + 1
        return all(h.finished for h in history[: max(settled, 0)])

    def told(self, history: Sequence[Observation]) -> list[float]:
        """The objective told for each trial of ``history`` (real, penalty or lie)."""
        k = len(history)
        settled = max(k - self.spec.batch_size + 1, 0)
        ys: list[float] = []
        for i, h in enumerate(history):
            if i < settled:
                if not h.finished:
                    raise ValueError(f"trial {i} is not finished; proposal {k} must wait for it")
                if h.objective is not None and math.isfinite(h.objective):
                    ys.append(float(h.objective))
                else:  # FAILED: the worst seen before it, never NaN
                    ys.append(max(ys) if ys else FAILED_PENALTY)
            else:  # pending within the batch window: constant liar (best seen)
                ys.append(min(ys) if ys else FAILED_PENALTY)
        return ys

    def propose(self, history: Sequence[Observation]) -> dict[str, float]:
        """Proposal number ``len(history)``, given every earlier trial in order.

        Raises:
            ValueError: if :meth:`ready` is false for this history.
        """
        from skopt import Optimizer

        if not self.ready(history):
            raise ValueError("proposal requested before the batch window allows it")
        names = self.space.names
        dims = _dimensions(self.space)
        opt = Optimizer(
            dims,
            base_estimator=_gp(dims, self.random_state),
            n_initial_points=self.spec.initial_points,
            initial_point_generator=self.spec.initial_point_generator,
            acq_func=self.spec.acquisition,
            acq_optimizer="sampling",
            acq_optimizer_kwargs={"n_points": ACQ_POINTS},
            random_state=self.random_state,
        )
        if history:
            xs = [[float(h.values[n]) for n in names] for h in history]
            ys = self.told(history)
            with warnings.catch_warnings():
                # skopt warns when GP proposes a point it already has; it then
                # picks a random one itself, which is what we want.
                warnings.simplefilter("ignore")
                opt.tell(xs, ys)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            x = opt.ask()
        return {n: float(v) for n, v in zip(names, x)}

    def best(self, history: Sequence[Observation]) -> tuple[int, Observation] | None:
        """(index, observation) of the best finished trial, or None."""
        scored = [(i, h) for i, h in enumerate(history) if h.finished and h.objective is not None]
        if not scored:
            return None
        return min(scored, key=lambda p: (p[1].objective, p[0]))


def objective_trace(history: Sequence[Observation]) -> np.ndarray:
    """Best-so-far objective after each finished trial (NaN before the first)."""
    best = math.inf
    out = []
    for h in history:
        if h.finished and h.objective is not None:
            best = min(best, h.objective)
        out.append(best if math.isfinite(best) else math.nan)
    return np.asarray(out)
