"""An interval on every calibrated parameter: the surrogate's region of indifference.

The best trial is one point of a noisy objective; other parameters would
have served as well. The interval of a parameter is the range it spans over
the *indifference region*: every point of the searched space where the
Gaussian-process surrogate's posterior mean objective is within

    z * sqrt(2) * noise_sd

of the surrogate's own minimum (z = 1.96), with ``noise_sd`` the standard
deviation of one trial's objective: the best trial's standard error over
its replicates when it has one, else the noise level the GP fitted to the
trials (its white-noise term). Two trials whose true objectives differ by
less than that could not be told apart by one trial each at the 95 % level,
so the region holds the parameters the data cannot rank below the optimum.

Assumptions, stated: the surrogate is the same GP the optimiser uses
(Matern 5/2 with fitted noise, on the space's own scale: log for a log
parameter), fitted on this moisture's COMPLETE trials; the region is found
on :data:`POINTS` random points of the space plus the trials themselves, so
an interval is as coarse as that sampling; an interval at the edge of the
searched range means the data do not bound the parameter there. It is not a
frequentist confidence interval of the true parameter; with fewer than
:data:`MIN_TRIALS` trials none is given.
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


def parameter_intervals(space: ParameterSpace, trials: Sequence[TrialRecord], seed: int = 0
                        ) -> dict[str, tuple[float, float]] | None:
    """``{name: (low, high)}`` of every searched parameter, or None with too few COMPLETE trials."""
    from skopt.space import Space

    from calib.optimizer import _dimensions, _gp

    done = [t for t in trials if t.state is TrialState.COMPLETE and t.objective is not None
            and math.isfinite(t.objective)]
    if len(done) < MIN_TRIALS:
        return None
    names = space.names
    dims = _dimensions(space)
    sp = Space(dims)
    x = np.array(sp.transform([[float(t.params[n]) for n in names] for t in done]), dtype=float)
    y = np.array([t.objective for t in done], dtype=float)
    gp = _gp(dims, seed)
    ses = [t.objective_se for t in done]
    sd_y = float(np.std(y))
    if sd_y > 0 and any(se is not None for se in ses):
        gp.set_params(alpha=np.array([1e-10 if se is None else max((se / sd_y) ** 2, 1e-10) for se in ses]))
    with threadpool_limits(limits=1, user_api="blas"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gp.fit(x, y)
        cand = np.vstack([np.asarray(sp.transform(sp.rvs(POINTS, random_state=seed)), dtype=float), x])
        mu = gp.predict(cand)
    best = min(done, key=lambda t: (t.objective, t.number))
    if best.objective_se is not None and math.isfinite(best.objective_se):
        noise_sd = float(best.objective_se)
    else:
        noise_sd = math.sqrt(max(float(getattr(gp, "noise_", 0.0) or 0.0), 0.0)) * (sd_y if sd_y > 0 else 1.0)
    inside = mu <= float(mu.min()) + Z * math.sqrt(2.0) * noise_sd
    region = np.array(sp.inverse_transform(np.clip(cand[inside], 0.0, 1.0)), dtype=float).reshape(-1, len(names))
    return {n: (float(region[:, i].min()), float(region[:, i].max())) for i, n in enumerate(names)}
