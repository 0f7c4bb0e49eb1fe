"""Parameter intervals from the surrogate's indifference region."""

from __future__ import annotations

from datetime import datetime, timezone

import numpy as np

from calib.intervals import parameter_intervals
from calib.store import TrialRecord, TrialState
from calib.study.specs import Dimension, ParameterSpace

SPACE = ParameterSpace((Dimension("cohesion_pa", 1e3, 1e6, "log"), Dimension("eta", 0.0, 0.3, "linear")))
NOW = datetime(2026, 1, 1, tzinfo=timezone.utc)


def trials(n: int, noise: float, seed: int = 0, se: float | None = None):
    """A bowl with its minimum at cohesion 3e4 Pa, eta 0.1 (objective 2 %)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        c = 10 ** rng.uniform(3, 6)
        e = rng.uniform(0, 0.3)
        f = 2.0 + 40.0 * (np.log10(c) - np.log10(3e4)) ** 2 + 2000.0 * (e - 0.1) ** 2 + noise * rng.standard_normal()
        out.append(TrialRecord(i, 1, 11.2, i, {"cohesion_pa": c, "eta": e}, TrialState.COMPLETE, float(f), None, None,
                               NOW, NOW, NOW, se))
    return out


def test_many_precise_trials_bound_the_optimum_tightly():
    iv = parameter_intervals(SPACE, trials(60, noise=0.2, se=0.2))
    lo, hi = iv["cohesion_pa"]
    assert lo < 3e4 < hi and hi / lo < 10  # within a decade of the three searched
    lo, hi = iv["eta"]
    assert lo < 0.1 < hi and hi - lo < 0.15


def test_noisier_trials_give_wider_intervals():
    tight = parameter_intervals(SPACE, trials(60, noise=0.2, se=0.2))
    loose = parameter_intervals(SPACE, trials(60, noise=8.0, se=8.0))
    assert loose["eta"][1] - loose["eta"][0] > tight["eta"][1] - tight["eta"][0]
    assert loose["cohesion_pa"][1] / loose["cohesion_pa"][0] > tight["cohesion_pa"][1] / tight["cohesion_pa"][0]


def test_too_few_trials_give_none():
    assert parameter_intervals(SPACE, trials(4, noise=0.2)) is None
