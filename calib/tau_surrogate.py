"""A surrogate of tau per load, and the expected improvement of the objective computed through it.

The objective of a trial (Eq. 25's relative errors, reduced by mean / max /
rms) is a kinked function (``|x|``) of a few smooth responses: the simulated
tau at each lab load. A Gaussian process fitted to the objective itself has
to learn the kinks from a handful of trials; one fitted to the responses only
has to learn how tau moves with the parameters, which is smooth and nearly
monotone (tau grows with sigma_coh and with eta). This module does the second
("Bayesian optimisation of composite functions", Astudillo & Frazier 2019):

* **Model.** One GP over (parameters in the search scale mapped to [0, 1],
  moisture mapped to [0, 1], log normal stress mapped to [0, 1]) for
  ``log tau``: every load of every trial of every moisture it is given is one
  row. Kernel ``amplitude * Matern52(one length scale per input) + white
  noise``, hyper-parameters by maximum marginal likelihood (one restart,
  seeded); a row's known standard error over replicate samples enters the
  diagonal as ``(se / tau)^2`` on the log scale. A short history (at most
  :data:`FIT_ROWS` rows) is fitted afresh at every proposal; a longer one
  fits the kernel on every k-th row of the trials before a checkpoint
  (``calib.optimizer.checkpoint`` of each moisture's trial count: 24, 32,
  48, 64, 96, ...) and reuses that fit, cached under its exact data, until
  the next checkpoint, conditioning on every row each time: the fit, not the
  posterior, was most of a long history's proposal.
* **Acquisition.** At each candidate, the joint posterior of the latent
  ``log tau`` at this moisture's lab loads (the loads of one candidate are
  correlated through the load input) is sampled with fixed normal draws
  (common random numbers across candidates, so the choice is a function of
  the data alone), each draw is scored exactly as a trial is scored, and the
  expected improvement over the incumbent is their mean. The incumbent is the
  best objective of this moisture's trials *as the model smooths them* (the
  objective of the posterior mean at each trial): with noisy trials the best
  raw objective is biased low, and EI against it stops exploring too early.
* **Pending and failed trials.** A trial still running enters as believed
  data (the posterior mean at it, with no noise: "kriging believer"), so a
  batch does not propose the same point twice; a failed trial has no tau and
  keeps candidates within :data:`FAILED_EXCLUSION` of it out.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from calib.envelope import OBJECTIVES

#: Monte Carlo draws of the posterior per candidate
DRAWS = 128
#: candidates closer than this (unit-cube distance) to a failed trial of the moisture are not proposed
FAILED_EXCLUSION = 0.03
#: rows (trial x load) the GP is fitted on at most: the proposing moisture's rows first, then the other
#: moistures' nearest in moisture (O(rows^3) per fit)
MAX_ROWS = 600
#: rows the kernel's hyper-parameters are fitted on at most (every k-th row of those given); the posterior then
#: conditions on all rows with that kernel fixed: one O(rows^3) factorisation instead of one per likelihood step
FIT_ROWS = 240
#: fitted kernels kept in memory per optimiser (the newest ones)
KERNEL_CACHE_SIZE = 8
#: local candidates drawn around the most promising ones (unit-cube standard deviation)
LOCAL_POINTS = 300
LOCAL_SD = 0.04

_AMPLITUDE_BOUNDS = (0.01, 1000.0)
_LENGTH_SCALE_BOUNDS = (0.01, 100.0)
_NOISE_BOUNDS = (1e-6, 1.0)


@dataclass(frozen=True)
class Row:
    """One trial's tau at one load: inputs in [0, 1] and the response."""

    x: tuple[float, ...]  # parameters (unit scale), moisture (unit), log load (unit)
    log_tau: float
    var: float  # known noise variance of log_tau (0: unknown, the fitted white noise covers it)


def load_feature(load_kpa: float, load_range_kpa: tuple[float, float]) -> float:
    """log normal stress mapped to [0, 1] over the study's loads."""
    lo, hi = (math.log(v) for v in load_range_kpa)
    return 0.0 if hi <= lo else (math.log(load_kpa) - lo) / (hi - lo)


def rows_of(u_params: Sequence[float], u_moisture: float, loads_kpa: Sequence[float], tau_kpa: Sequence[float],
            tau_se_kpa: Sequence[float] | None, load_range_kpa: tuple[float, float]) -> list[Row]:
    """The rows of one finished trial (loads whose tau is not a positive finite number are skipped)."""
    out = []
    for i, (s, t) in enumerate(zip(loads_kpa, tau_kpa)):
        if not (t is not None and math.isfinite(t) and t > 0 and s > 0):
            continue
        se = None if tau_se_kpa is None else tau_se_kpa[i]
        var = (se / t) ** 2 if se is not None and math.isfinite(se) and se > 0 else 0.0
        out.append(Row(tuple(float(v) for v in u_params) + (float(u_moisture), load_feature(s, load_range_kpa)),
                       math.log(t), var))
    return out


def _kernel(dim: int):
    from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

    return ConstantKernel(1.0, _AMPLITUDE_BOUNDS) * Matern(length_scale=np.ones(dim), length_scale_bounds=[
        _LENGTH_SCALE_BOUNDS] * dim, nu=2.5) + WhiteKernel(1e-3, _NOISE_BOUNDS)


class TauModel:
    """The fitted GP of log tau (see the module docstring).

    ``fit_rows``: the rows the kernel's hyper-parameters are fitted on (every
    k-th of them, at most :data:`FIT_ROWS`; default ``rows``); the posterior
    conditions on every row of ``rows`` with that kernel. ``kernels``: a cache
    of fitted kernels keyed by the exact data of their fit (a cache, never a
    source of truth: a fit is a function of its rows and ``random_state``).
    """

    def __init__(self, rows: Sequence[Row], random_state: int, fit_rows: Sequence[Row] | None = None,
                 kernels: "OrderedDict[bytes, object] | None" = None) -> None:
        if not rows:
            raise ValueError("a tau model needs at least one row")
        self.X, y, var = _arrays(rows)
        sd = _sd(y)
        alpha = np.maximum(var / sd**2, 1e-10)
        if fit_rows is None:
            step = -(-len(y) // FIT_ROWS)  # ceil: every step-th row enters the hyper-parameter fit
            fx, fy, fa = self.X[::step], y[::step], alpha[::step]
        else:
            fx, fy, fvar = _arrays(fit_rows)
            step = -(-len(fy) // FIT_ROWS)
            fx, fy, fvar = fx[::step], fy[::step], fvar[::step]
            fa = np.maximum(fvar / _sd(fy) ** 2, 1e-10)
        key = hashlib.sha256(np.int64(random_state).tobytes() + fx.tobytes() + fy.tobytes() + fa.tobytes()).digest()
        kernel = None if kernels is None else kernels.get(key)
        gp = None
        if kernel is None:
            from sklearn.gaussian_process import GaussianProcessRegressor

            fit = GaussianProcessRegressor(kernel=_kernel(self.X.shape[1]), alpha=fa, normalize_y=True,
                                           n_restarts_optimizer=1, random_state=random_state)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # ConvergenceWarning at a bound
                fit.fit(fx, fy)
            kernel = fit.kernel_
            if kernels is not None:
                kernels[key] = kernel
                while len(kernels) > KERNEL_CACHE_SIZE:
                    kernels.popitem(last=False)
            if fit_rows is None and step == 1:  # the fit itself is the posterior on every row
                gp = fit
        self.gp = gp if gp is not None else _conditioned(kernel, self.X, y, alpha)
        self._y, self._alpha = y, alpha

    def believe(self, X_pending: np.ndarray) -> "TauModel":
        """This model with rows at ``X_pending`` told their own posterior mean, without noise (kernel kept)."""
        if len(X_pending) == 0:
            return self
        twin = object.__new__(TauModel)
        twin.X = np.vstack([self.X, X_pending])
        twin._y = np.concatenate([self._y, self.mean(X_pending)])
        twin._alpha = np.concatenate([self._alpha, np.full(len(X_pending), 1e-10)])
        twin.gp = _conditioned(self.gp.kernel_, twin.X, twin._y, twin._alpha)
        return twin

    @property
    def _latent(self):
        """The fitted kernel without its white noise: the covariance of the noise-free response."""
        return self.gp.kernel_.k1

    def mean(self, X: np.ndarray) -> np.ndarray:
        return self._mean_of(self.cross(X))

    def cross(self, X: np.ndarray) -> np.ndarray:
        """The latent covariances of the points ``X`` with the training rows."""
        return self._latent(X, self.gp.X_train_)

    def _mean_of(self, k: np.ndarray) -> np.ndarray:
        """The posterior mean from the latent covariances ``k`` of the points with the training rows."""
        return self.gp._y_train_std * (k @ self.gp.alpha_) + self.gp._y_train_mean

    def joint(self, cand_u: np.ndarray, u_moisture: float, lab_features: np.ndarray,
              k: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Posterior of the latent log tau of each candidate at each lab load.

        Returns (mean (C, loads), covariance (C, loads, loads)). The prior
        block is the same for every candidate: its rows differ only in the
        load input, by the same amounts for all, and the kernel is
        stationary; so it is computed once. ``k``: the candidates' grid's
        :meth:`cross` if the caller has it already.
        """
        from scipy.linalg import solve_triangular

        gp = self.gp
        c, per = len(cand_u), len(lab_features)
        X = _grid(cand_u, u_moisture, lab_features)
        if k is None:
            k = self.cross(X)
        v = solve_triangular(gp.L_, k.T, lower=True, check_finite=False)  # (n, C * per)
        vb = v.T.reshape(c, per, -1)
        prior = self._latent(X[:per])
        cov = (prior[None, :, :] - np.einsum("cin,cjn->cij", vb, vb)) * gp._y_train_std**2
        return self._mean_of(k).reshape(c, per), cov


def _arrays(rows: Sequence[Row]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inputs, log tau, known variance) of rows."""
    return (np.array([r.x for r in rows], dtype=float), np.array([r.log_tau for r in rows], dtype=float),
            np.array([r.var for r in rows], dtype=float))


def _sd(y: np.ndarray) -> float:
    """The spread that scales the known variances into the GP's normalised units (1 when there is none)."""
    return float(np.std(y)) if len(y) > 1 and np.std(y) > 0 else 1.0


def _conditioned(kernel, X: np.ndarray, y: np.ndarray, alpha: np.ndarray):
    """A GP with ``kernel`` held fixed, conditioned on (X, y) with noise ``alpha``: one factorisation."""
    from sklearn.gaussian_process import GaussianProcessRegressor

    gp = GaussianProcessRegressor(kernel=kernel, alpha=alpha, normalize_y=True, optimizer=None)
    return gp.fit(X, y)


def scores(log_tau: np.ndarray, tau_lab_kpa: np.ndarray, kind: str) -> np.ndarray:
    """The objective of each draw: ``log_tau`` (..., loads) -> (...,), as :func:`calib.envelope.objective`."""
    e = np.abs(np.exp(log_tau) - tau_lab_kpa) / tau_lab_kpa * 100.0
    if kind == "mean":
        return e.mean(axis=-1)
    if kind == "max":
        return e.max(axis=-1)
    if kind == "rms":
        return np.sqrt((e * e).mean(axis=-1))
    raise ValueError(f"objective kind must be one of {', '.join(OBJECTIVES)}, got {kind!r}")


def _cholesky(cov: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors of a stack of small covariance blocks, with jitter where needed."""
    per = cov.shape[-1]
    scale = np.maximum(np.einsum("cii->c", cov) / per, 1e-12)
    eye = np.eye(per)
    for jitter in (1e-10, 1e-8, 1e-6, 1e-4):
        try:
            return np.linalg.cholesky(cov + (jitter * scale)[:, None, None] * eye)
        except np.linalg.LinAlgError:
            continue
    # a block that is still not positive definite: its diagonal only
    return np.sqrt(np.maximum(np.einsum("cii->ci", cov), 0.0))[..., None] * eye


def expected_improvement(model: TauModel, cand_u: np.ndarray, u_moisture: float, lab_features: np.ndarray,
                         tau_lab_kpa: np.ndarray, kind: str, incumbent: float, draws: np.ndarray,
                         k: np.ndarray | None = None) -> np.ndarray:
    """EI of each candidate (rows of ``cand_u``, parameters in [0, 1]) at this moisture's lab loads (``k``: see
    :meth:`TauModel.joint`)."""
    mean, cov = model.joint(cand_u, u_moisture, lab_features, k)
    chol = _cholesky(cov)
    samples = mean[:, None, :] + np.einsum("cij,sj->csi", chol, draws)  # (C, S, loads)
    f = scores(samples, tau_lab_kpa, kind)
    return np.maximum(incumbent - f, 0.0).mean(axis=1)


def predicted_objective(model: TauModel, cand_u: np.ndarray, u_moisture: float, lab_features: np.ndarray,
                        tau_lab_kpa: np.ndarray, kind: str, k: np.ndarray | None = None) -> np.ndarray:
    """The objective of the posterior mean of tau at each candidate (``k``: see :meth:`TauModel.joint`)."""
    per = len(lab_features)
    if k is None:
        k = model.cross(_grid(cand_u, u_moisture, lab_features))
    return scores(model._mean_of(k).reshape(len(cand_u), per), tau_lab_kpa, kind)


def _grid(cand_u: np.ndarray, u_moisture: float, lab_features: np.ndarray) -> np.ndarray:
    """Each candidate at each lab load: rows (candidate-major) of parameters, moisture, load."""
    c, per = len(cand_u), len(lab_features)
    rep = np.repeat(np.asarray(cand_u, dtype=float), per, axis=0)
    return np.column_stack([rep, np.full(c * per, u_moisture), np.tile(lab_features, c)])


def propose_unit(rows: Sequence[Row], pending_u: np.ndarray, failed_u: np.ndarray, own_u: np.ndarray,
                 cand_u: np.ndarray, u_moisture: float, lab_features: np.ndarray, tau_lab_kpa: np.ndarray, kind: str,
                 random_state: int, fit_rows: Sequence[Row] | None = None, fit_seed: int | None = None,
                 kernels: "OrderedDict[bytes, object] | None" = None) -> np.ndarray:
    """The next trial's parameters in [0, 1] (see the module docstring).

    ``rows``: the finished trials' rows (at most :data:`MAX_ROWS` are used,
    in the order given: put the proposing moisture's first); ``pending_u``:
    this moisture's trials still running; ``failed_u``: its failed trials;
    ``own_u``: its finished trials (the incumbent's places); ``cand_u``: random
    candidates in [0, 1]. Local candidates around the five most promising are
    added (seeded by ``random_state``). ``fit_rows``, ``kernels``: see
    :class:`TauModel` (``fit_rows`` at most :data:`MAX_ROWS` as well); the
    kernel's fit is seeded by ``fit_seed`` (default ``random_state``).
    """
    rng = np.random.default_rng(random_state)
    model = TauModel(list(rows)[:MAX_ROWS], random_state if fit_seed is None else fit_seed,
                     None if fit_rows is None else list(fit_rows)[:MAX_ROWS], kernels)
    per = len(lab_features)
    if len(pending_u):
        model = model.believe(_grid(np.asarray(pending_u, dtype=float), u_moisture, lab_features))
    k_rand = model.cross(_grid(cand_u, u_moisture, lab_features))  # computed once: the ranking below and the EI use it
    pred = predicted_objective(model, cand_u, u_moisture, lab_features, tau_lab_kpa, kind, k_rand)
    centres = np.asarray(cand_u)[np.argsort(pred, kind="stable")[:5]]
    if len(own_u):
        own = np.asarray(own_u, dtype=float)
        own_pred = predicted_objective(model, own, u_moisture, lab_features, tau_lab_kpa, kind)
        incumbent = float(np.min(own_pred))
        centres = np.vstack([centres, own[[int(np.argmin(own_pred))]]])
    else:
        incumbent = float(np.min(pred))
    local = np.clip(np.repeat(centres, LOCAL_POINTS // len(centres) + 1, axis=0)[:LOCAL_POINTS]
                    + rng.normal(0.0, LOCAL_SD, (LOCAL_POINTS, cand_u.shape[1])), 0.0, 1.0)
    allc = np.vstack([cand_u, local])
    k = np.vstack([k_rand, model.cross(_grid(local, u_moisture, lab_features))])
    if len(failed_u):
        d = np.sqrt(((allc[:, None, :] - np.asarray(failed_u, dtype=float)[None, :, :]) ** 2).sum(axis=-1)).min(axis=1)
        keep = d >= FAILED_EXCLUSION
        if keep.any():
            allc = allc[keep]
            k = k[np.repeat(keep, per)]
    draws = rng.standard_normal((DRAWS, per))
    ei = expected_improvement(model, allc, u_moisture, lab_features, tau_lab_kpa, kind, incumbent, draws, k)
    if not np.any(ei > 0):  # nothing expected to improve: the lowest predicted objective
        ei = -predicted_objective(model, allc, u_moisture, lab_features, tau_lab_kpa, kind, k)
    return allc[int(np.argmax(ei))]
