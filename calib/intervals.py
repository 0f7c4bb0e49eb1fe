"""An interval on every calibrated parameter: the region the surrogate cannot rank below the best trial.

The best trial is one point of a noisy objective; other parameters would
have served as well. The interval of a parameter is the range it spans over
the *indifference region*: every point ``x`` of the searched space where the
Gaussian-process surrogate cannot tell the objective apart from the best
trial's at the 95 % level,

    mu(x) - mu(x_best) <= 1.96 * sqrt(s(x)^2 + s(x_best)^2),

with ``mu`` and ``s`` the posterior mean and standard deviation of the
(noise-free) objective. The GP is the optimiser's (Matern 5/2 with fitted
noise, on the space's own scale: log for a log parameter), fitted on this
moisture's COMPLETE trials, each trial's replicate standard error on its
diagonal when known. Where the trials are sparse ``s`` is large and the
region wide: an interval reaching the edge of the searched range says the
data do not bound the parameter there, which is the honest answer for a
small budget.

Assumptions, stated: the surrogate's covariance between ``x`` and the best
point is ignored (which widens the region); the region is found on
:data:`POINTS` random points of the space plus the trials themselves, so an
interval is as coarse as that sampling. It is not a frequentist confidence
interval of the true parameter; with fewer than :data:`MIN_TRIALS` COMPLETE
trials none is given.
"""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from calib.store import TrialRecord, TrialState
from calib.study import ParameterSpace

POINTS = 20_000
MIN_TRIALS = 5
Z = 1.96


def indifferent(mean: np.ndarray, sd: np.ndarray, best: int) -> np.ndarray:
    """Mask of the points the surrogate cannot rank below point ``best`` at the 95 % level (``best`` included):
    ``mean - mean[best] <= Z * sqrt(sd**2 + sd[best]**2)``."""
    inside = mean - mean[best] <= Z * np.sqrt(sd**2 + sd[best] ** 2)
    inside[best] = True
    return inside


def parameter_intervals(space: ParameterSpace, trials: Sequence[TrialRecord], seed: int = 0
                        ) -> dict[str, tuple[float, float]] | None:
    """``{name: (low, high)}`` of every searched parameter, or None with too few COMPLETE trials."""
    from skopt.space import Space
    from skopt.utils import normalize_dimensions

    from calib.optimizer import _dimensions, _gp, known_noise

    done = [t for t in trials if t.state is TrialState.COMPLETE and t.objective is not None
            and math.isfinite(t.objective)]
    if len(done) < MIN_TRIALS:
        return None
    names = space.names
    dims = _dimensions(space)
    sp = Space(normalize_dimensions(dims))  # [0, 1] per parameter (log scale where searched so), as the optimiser's GP
    x = np.array(sp.transform([[float(t.params[n]) for n in names] for t in done]), dtype=float)
    y = np.array([t.objective for t in done], dtype=float)
    gp = _gp(dims, seed)
    alpha = known_noise([t.objective_se for t in done], y)
    if alpha is not None:
        gp.set_params(alpha=alpha)
    best = min(range(len(done)), key=lambda i: (done[i].objective, done[i].number))
    with threadpool_limits(limits=1, user_api="blas"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gp.fit(x, y)
        cand = np.vstack([np.asarray(sp.transform(sp.rvs(POINTS, random_state=seed)), dtype=float), x])
        mu, sd = gp.predict(cand, return_std=True)
    b = len(cand) - len(done) + best  # the best trial's row
    inside = indifferent(mu, sd, b)
    region = np.array(sp.inverse_transform(np.clip(cand[inside], 0.0, 1.0)), dtype=float).reshape(-1, len(names))
    return {n: (float(region[:, i].min()), float(region[:, i].max())) for i, n in enumerate(names)}
