"""Multi-fidelity refine (``optimizer.refine``): correct a cheap-box calibration with a few large-box trials.

The search of a moisture content runs at the study's fidelity, a small box
that is cheap but biased (``benchmarks/box_size.txt``: tau_max on the smoke
box 17-38 % above the quick box's at equal parameters). Once it has used its
budget, ``optimizer.refine.trials`` more trials of the same moisture run at
``optimizer.refine.fidelity``, a larger box, and correct the cheap result by
**output space mapping**:

1. refine trial 0 runs the search's best parameters on the large box; its
   Eq. 25 error is the "before" figure (the cheap answer judged on the large box);
2. the cheap surrogate: per lab load ``i``, a Gaussian process of tau_i
   (``tau_sim_kpa`` in a trial's details, the mean over replicates) in the
   parameters, fitted on the search's COMPLETE trials (log-scaled parameters
   on a log scale, each mapped to [0, 1]);
3. a per-load correction ratio ``r_i = tau_large_i / tau_cheap_i(x)`` at the
   best COMPLETE refine trial so far ``x`` (the newest one when it improved;
   tau_cheap_i the surrogate's mean there, so that the corrected surrogate
   ``r_i * tau_cheap_i`` passes exactly through that large-box point: the
   zeroth-order consistency of space mapping);
4. refine trial ``k >= 1`` runs the parameters that minimise, on the cheap
   surrogate, the study's objective of the Eq. 25 errors of
   ``r_i * tau_cheap_i(x)`` against the lab: the point where the large box is
   predicted to hit the lab. The minimum is sought within a trust region
   around ``x`` (each parameter within ``radius`` of it on its range mapped to
   [0, 1], :data:`RADIUS` at first, doubled after a refine trial that improved
   on every earlier one, halved after one that did not), because the ratio is
   only known at ``x`` and the cheap surrogate is poorly informed far from the
   search's trials. The trial runs on the large box, which gives the next
   ratio; this repeats until ``trials`` refine trials are done.

The calibrated trial of the moisture is then the refine trial with the
lowest large-box error (:func:`calib.results.best_trial`). Refine trials are
trials of the same study and moisture, numbered after the search budget, with
``{"fidelity": NAME, "refine": k}`` in their details; the search's optimiser
never sees them (:func:`calib.results.observations`).

A proposal is a function of the stored trials alone (the surrogate's fit and
the minimisation are seeded from the study's optimiser seed, the moisture
and ``k``), so a resumed study proposes exactly what an uninterrupted one did.
If the surrogate cannot be fitted (fewer than :data:`MIN_TRIALS` COMPLETE
search trials) or no refine trial has finished yet, the proposal is the
search's best again. A proposal equal to an earlier one reuses its stored runs.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from calib.envelope import objective, relative_errors_pct
from calib.lab import MoistureCase
from calib.results import search_best
from calib.shear import moisture_key
from calib.store import TrialRecord, TrialState
from calib.study import ParameterSpace, Study

#: COMPLETE search trials needed to fit the cheap surrogate
MIN_TRIALS = 3
#: random candidates the corrected surrogate is scored on before the best few are polished
CANDIDATES = 4096
#: how many of the best candidates are polished by Nelder-Mead
POLISHED = 4
#: the first step's trust region: at most this far from refine trial 0 in each parameter, on [0, 1] per range
RADIUS = 0.25


def _to_unit(space: ParameterSpace, values: dict[str, float]) -> np.ndarray:
    out = []
    for d in space.dimensions:
        v = float(values[d.name])
        if d.scale == "log":
            out.append((math.log(v) - math.log(d.low)) / (math.log(d.high) - math.log(d.low)))
        else:
            out.append((v - d.low) / (d.high - d.low))
    return np.array(out, dtype=float)


def _from_unit(space: ParameterSpace, u: np.ndarray) -> dict[str, float]:
    out = {}
    for d, x in zip(space.dimensions, np.clip(np.asarray(u, dtype=float), 0.0, 1.0)):
        if d.scale == "log":
            out[d.name] = float(math.exp(math.log(d.low) + x * (math.log(d.high) - math.log(d.low))))
        else:
            out[d.name] = float(d.low + x * (d.high - d.low))
    return out


def _seed(study: Study, case: MoistureCase, k: int) -> int:
    blob = f"refine:{study.optimizer.seed}:{moisture_key(case.moisture_pct)}:{k}".encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:4], "little") & 0x7FFFFFFF


def _taus(trial: TrialRecord, loads: int) -> np.ndarray | None:
    """The trial's mean tau per load, if it is COMPLETE and has them all."""
    if trial.state is not TrialState.COMPLETE or not trial.details:
        return None
    tau = trial.details.get("tau_sim_kpa")
    if tau is None or len(tau) != loads:
        return None
    t = np.asarray(tau, dtype=float)
    return t if np.isfinite(t).all() else None


class CheapSurrogate:
    """tau per lab load as one Gaussian process each, fitted on the search trials (the cheap box)."""

    def __init__(self, space: ParameterSpace, trials: Sequence[TrialRecord], loads: int, seed: int) -> None:
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

        rows = [(t, tau) for t in trials if (tau := _taus(t, loads)) is not None]
        if len(rows) < MIN_TRIALS:
            raise ValueError(f"{len(rows)} COMPLETE search trials, {MIN_TRIALS} needed to fit the cheap surrogate")
        self.space = space
        x = np.array([_to_unit(space, t.params) for t, _ in rows])
        y = np.array([tau for _, tau in rows])  # trial x load
        n = len(space.dimensions)
        self.models = []
        with threadpool_limits(limits=1, user_api="blas"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for i in range(loads):
                kernel = (ConstantKernel(1.0, (1e-3, 1e3)) * Matern(length_scale=np.full(n, 0.3),
                                                                    length_scale_bounds=(1e-2, 1e1), nu=2.5)
                          + WhiteKernel(1e-2, (1e-6, 1.0)))
                gp = GaussianProcessRegressor(kernel=kernel, normalize_y=True, n_restarts_optimizer=2,
                                              random_state=seed + i)
                gp.fit(x, y[:, i])
                self.models.append(gp)

    def predict_unit(self, u: np.ndarray) -> np.ndarray:
        """Mean tau [kPa], one row per point of the unit cube ``u`` (points x dims), one column per load."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        with threadpool_limits(limits=1, user_api="blas"):
            return np.column_stack([gp.predict(u) for gp in self.models])

    def predict(self, values: dict[str, float]) -> np.ndarray:
        return self.predict_unit(_to_unit(self.space, values)[None, :])[0]

    def predict_unit_std(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and predictive standard deviation of tau [kPa] (points x loads) on the unit cube."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        with threadpool_limits(limits=1, user_api="blas"):
            got = [gp.predict(u, return_std=True) for gp in self.models]
        return np.column_stack([m for m, _ in got]), np.column_stack([sd for _, sd in got])


@dataclass(frozen=True)
class Proposal:
    """Refine trial ``k``'s parameters and how they were chosen (kept in its details)."""

    k: int
    params: dict[str, float]
    ratio: list[float] | None  # r_i used (None: the search's best, no correction yet)
    predicted_error_pct: float | None  # the corrected surrogate's objective at params
    radius: float | None  # the trust region's half-width in the unit cube


def trust_region(refine: Sequence[TrialRecord], loads: int) -> tuple[TrialRecord | None, float]:
    """(centre, half-width) of the next step: the lowest-error COMPLETE refine trial, and a radius that starts at
    :data:`RADIUS` and, replayed over the refine trials in order, doubles (up to 1) after a trial that improved on
    every earlier one and halves after one that did not."""
    centre, radius = None, RADIUS
    for t in refine:
        if _taus(t, loads) is None or t.objective is None:
            if centre is not None:
                radius /= 2
            continue
        if centre is None:
            centre = t
        elif t.objective < centre.objective:
            centre, radius = t, min(1.0, 2 * radius)
        else:
            radius /= 2
    return centre, radius


def ratio(surrogate: CheapSurrogate, trial: TrialRecord, loads: int) -> np.ndarray | None:
    """r_i = tau_large_i / tau_cheap_i at ``trial``'s parameters (None: the trial has no taus)."""
    large = _taus(trial, loads)
    if large is None:
        return None
    cheap = surrogate.predict(trial.params)
    return np.where((cheap > 0) & np.isfinite(cheap), large / np.where(cheap > 0, cheap, 1.0), 1.0)


def corrected_intervals(study: Study, case: MoistureCase, search: Sequence[TrialRecord], best: TrialRecord,
                        points: int | None = None) -> dict[str, tuple[float, float]] | None:
    """``{name: (low, high)}`` for a moisture calibrated by a refine trial ``best`` (None: no surrogate).

    The interval of :mod:`calib.intervals` carried over to the large box: the
    region where the cheap surrogate corrected at ``best`` (tau_i(x) = r_i
    tau_cheap,i(x), r_i = tau_large,i / tau_cheap,i at ``best``) cannot be told
    from ``best`` at the 95 % level,

        f(x) - f(x_best) <= 1.96 * sqrt(s(x)^2 + s(x_best)^2),

    with f the study's objective of the corrected taus against the lab and s
    its standard deviation by first-order propagation of, per load
    (independent), the GP's predictive sd of tau_cheap,i times r_i and the
    standard error of r_i (from the large box's replicate se of tau at
    ``best``, unknown with one replicate and then left out, and the GP's sd at
    ``best``). Same assumptions as the search's interval (covariances
    ignored, which widens it; as coarse as ``points`` random points, by
    default :data:`calib.intervals.POINTS`, plus the trials); the region always
    holds ``best``.
    """
    from calib.intervals import POINTS, indifferent
    from calib.scoring import objective_gradient

    loads = len(case.points)
    large = _taus(best, loads)
    if large is None:
        return None
    try:
        surrogate = CheapSurrogate(study.parameters, search, loads, _seed(study, case, 0))
    except ValueError:
        return None
    r = ratio(surrogate, best, loads)
    lab = np.array([p.tau_kpa for p in case.points], dtype=float)
    ub = _to_unit(study.parameters, best.params)
    cb, sb = (a[0] for a in surrogate.predict_unit_std(ub[None, :]))
    se_large = np.asarray((best.details or {}).get("tau_se_kpa") or [np.nan] * loads, dtype=float)
    rel = np.where(np.isfinite(se_large), se_large / large, 0.0) ** 2 + np.where(cb > 0, sb / np.where(cb > 0, cb, 1.0), 0.0) ** 2
    se_r = r * np.sqrt(rel)
    rng = np.random.default_rng(_seed(study, case, 0))
    n = len(study.parameters.dimensions)
    known = np.array([_to_unit(study.parameters, t.params) for t in search])
    cand = np.vstack([rng.uniform(0.0, 1.0, (POINTS if points is None else points, n)), known, ub[None, :]])
    mu, sd = surrogate.predict_unit_std(cand)
    tau = mu * r[None, :]
    kind = study.objective
    f = np.array([objective(relative_errors_pct(row, lab), kind) for row in tau])
    g = np.array([objective_gradient(row, lab, kind) for row in tau])
    s = np.sqrt((g**2 * ((r[None, :] * sd) ** 2 + (mu * se_r[None, :]) ** 2)).sum(axis=1))
    region = cand[indifferent(f, s, len(cand) - 1)]
    # each parameter maps monotonically from the unit cube, so its span is that of its unit coordinate
    low, high = _from_unit(study.parameters, region.min(axis=0)), _from_unit(study.parameters, region.max(axis=0))
    return {d.name: (low[d.name], high[d.name]) for d in study.parameters.dimensions}


def propose(study: Study, case: MoistureCase, search: Sequence[TrialRecord], refine: Sequence[TrialRecord]) -> Proposal:
    """The parameters of refine trial ``len(refine)`` of ``case``, from the stored trials alone.

    Args:
        search: the moisture's search trials (the study's fidelity), in number order.
        refine: its refine trials so far, in number order, all finished.
    Raises:
        ValueError: no COMPLETE search trial (nothing to refine).
    """
    k = len(refine)
    best = search_best(search)
    if best is None:
        raise ValueError(f"moisture {case.moisture_pct:g} %: no COMPLETE search trial to refine")
    start = Proposal(k, dict(best.params), None, None, None)
    loads = len(case.points)
    centre, radius = trust_region(refine, loads)
    if k == 0 or centre is None:
        return start
    seed = _seed(study, case, k)
    try:
        surrogate = CheapSurrogate(study.parameters, search, loads, seed)
    except ValueError:
        return start
    r = ratio(surrogate, centre, loads)
    lo = np.clip(_to_unit(study.parameters, centre.params) - radius, 0.0, 1.0)
    hi = np.clip(_to_unit(study.parameters, centre.params) + radius, 0.0, 1.0)
    lab = np.array([p.tau_kpa for p in case.points], dtype=float)
    kind = study.objective

    def scores(u: np.ndarray) -> np.ndarray:
        tau = surrogate.predict_unit(u) * r[None, :]
        return np.array([objective(relative_errors_pct(row, lab), kind) for row in tau])

    rng = np.random.default_rng(seed)
    n = len(study.parameters.dimensions)
    known = np.array([_to_unit(study.parameters, t.params) for t in [*search, *refine]])
    known = known[np.all((known >= lo) & (known <= hi), axis=1)]
    cand = np.vstack([lo + (hi - lo) * rng.uniform(0.0, 1.0, (CANDIDATES, n)), known])
    s = scores(cand)
    order = np.argsort(s, kind="stable")[:POLISHED]
    from scipy.optimize import minimize

    best_u, best_s = cand[order[0]], float(s[order[0]])
    for i in order:
        res = minimize(lambda u: float(scores(np.clip(u, lo, hi)[None, :])[0]), cand[i], method="Nelder-Mead",
                       options={"xatol": 1e-4, "fatol": 1e-4, "maxiter": 400})
        u = np.clip(res.x, lo, hi)
        v = float(scores(u[None, :])[0])
        if v < best_s - 1e-12:
            best_u, best_s = u, v
    return Proposal(k, _from_unit(study.parameters, best_u), [float(x) for x in r], best_s, radius)


def details(study: Study, proposal: Proposal) -> dict[str, object]:
    """What a refine trial's details carry: the fidelity it ran at, its index ``k`` and how it was chosen."""
    out: dict[str, object] = {"fidelity": study.optimizer.refine.fidelity.name, "refine": int(proposal.k)}
    if proposal.ratio is not None:
        out["refine_ratio"] = list(proposal.ratio)
        out["refine_predicted_error_pct"] = proposal.predicted_error_pct
        out["refine_radius"] = proposal.radius
    return out


__all__ = ["CheapSurrogate", "Proposal", "corrected_intervals", "details", "propose", "ratio"]
