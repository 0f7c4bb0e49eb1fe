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

The surrogate's kernel hyper-parameters (amplitude, one length scale per
parameter, noise level) are what made a proposal slow: maximising the
marginal likelihood costs O(n^3) per iteration. They are fitted afresh at every
proposal only while the history is short (fewer than :data:`REFIT_EVERY_BELOW`
trials); after that they are fitted at fixed *checkpoints* (history lengths
24, 32, 48, 64, 96, 128, 192, ...; see :func:`checkpoint`) on the trials
before the checkpoint, told as proposal ``checkpoint`` would tell them, and
every proposal until the next checkpoint reuses them, recomputing only the
GP posterior on the whole history. A checkpoint's fit starts from the
default kernel and from the previous checkpoint's optimum and keeps the one of
higher likelihood. All of it is a function of the trial history alone: fits
are cached in the process only under the exact data they were computed from,
so a resumed study (empty cache) proposes what an uninterrupted one did.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import math
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from threadpoolctl import threadpool_limits

from calib.study import OptimizerSpec, ParameterSpace

#: objective told for a failed trial when no trial before it finished [% error]
FAILED_PENALTY = 100.0


@dataclass(frozen=True)
class Observation:
    """One earlier trial as the optimiser sees it (None: failed or still pending)."""

    values: dict[str, float]
    objective: float | None
    finished: bool
    objective_se: float | None = None  # standard error over replicate samples (None: unknown)
    #: the loads it ran and its tau at each (mean over replicates) with their standard errors; None: not known
    #: (a failed or pending trial, or one stored before they were kept)
    normal_stress_kpa: tuple[float, ...] | None = None
    tau_kpa: tuple[float, ...] | None = None
    tau_se_kpa: tuple[float, ...] | None = None


def _random_state(seed: int, moisture_pct: float) -> int:
    """A stable 31-bit seed per (study seed, moisture content)."""
    blob = f"{seed}:{moisture_pct:.6g}".encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:4], "little") & 0x7FFFFFFF


#: candidates scored by the acquisition function per proposal. Sampling (rather
#: than L-BFGS on the acquisition) keeps a proposal well under a second; the
#: simulated objective is chaotic to a few per cent, so a finer optimum of the
#: acquisition buys nothing (measured in benchmarks/scaling.py).
ACQ_POINTS = 2000


#: below this many trials in the history the kernel hyper-parameters are fitted
#: afresh at every proposal, as skopt does (cheap for short histories): a study
#: of at most this many trials per moisture content proposes as it did before
#: checkpoints existed (checked: the same 23 proposals with the old code).
REFIT_EVERY_BELOW = 24

#: bounds of the kernel hyper-parameters in the fit (skopt's own, cook_estimator)
_AMPLITUDE_BOUNDS = (0.01, 1000.0)
_LENGTH_SCALE_BOUNDS = (0.01, 100.0)
_NOISE_BOUNDS = (1e-5, 1e5)

#: checkpoint fits kept in memory per optimiser (the newest ones)
_FIT_CACHE_SIZE = 16


def checkpoint(n: int) -> int:
    """The history length whose fit gives the hyper-parameters of the proposal after ``n`` trials.

    ``n`` itself below :data:`REFIT_EVERY_BELOW`; from there the largest number
    ``<= n`` of the form 2^j or 3 * 2^j (24, 32, 48, 64, 96, 128, 192, 256, ...):
    the hyper-parameters are refitted each time the history has grown by a
    third or a half, so their cost per proposal stays bounded as the history grows.
    """
    if n < REFIT_EVERY_BELOW:
        return n
    p = 1 << (n.bit_length() - 1)  # the largest power of two <= n
    return 3 * p // 2 if 3 * p // 2 <= n else p


def _previous_checkpoint(c: int) -> int | None:
    """The checkpoint before checkpoint ``c`` (None for the first)."""
    if c <= REFIT_EVERY_BELOW:
        return None
    return checkpoint(c - 1)


@dataclass(frozen=True)
class Hyperparameters:
    """A fitted GP kernel: ``amplitude * Matern52(length_scales) + WhiteKernel(noise)``.

    In skopt's frame: parameters mapped to [0, 1] (log scale where the study
    says so), objective normalised to zero mean and unit variance.
    """

    amplitude: float
    length_scales: tuple[float, ...]
    noise: float
    log_marginal_likelihood: float

    def kernel(self, fixed: bool):
        """The kernel with these values: as a start of a fit, or ``fixed`` for a posterior."""
        from skopt.learning.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel

        n = len(self.length_scales)
        return ConstantKernel(self.amplitude, "fixed" if fixed else _AMPLITUDE_BOUNDS) * Matern(
            length_scale=np.array(self.length_scales),
            length_scale_bounds="fixed" if fixed else [_LENGTH_SCALE_BOUNDS] * n,
            nu=2.5,
        ) + WhiteKernel(self.noise, "fixed" if fixed else _NOISE_BOUNDS)


def _gp(dims, random_state: int, start: Hyperparameters | None = None):
    """skopt's GP (Matern 5/2, fitted noise) with one hyper-parameter fit per ``fit``.

    skopt restarts the kernel fit twice by default; one start is enough here:
    short histories are refitted at every proposal anyway, and a checkpoint fit
    also starts from the previous checkpoint's optimum. ``start``: begin the fit
    there instead of skopt's default kernel.
    """
    from skopt.space import Space
    from skopt.utils import cook_estimator

    gp = cook_estimator("GP", space=Space(dims), random_state=random_state)
    gp.set_params(n_restarts_optimizer=0)
    if start is not None:
        gp.set_params(kernel=start.kernel(fixed=False))
    return gp


def _fitted(gp) -> Hyperparameters:
    """The hyper-parameters a fitted skopt GP ended with."""
    product = gp.kernel_.k1  # ConstantKernel * Matern; k2 is the WhiteKernel skopt zeroes after the fit
    return Hyperparameters(
        amplitude=float(product.k1.constant_value),
        length_scales=tuple(float(v) for v in np.atleast_1d(product.k2.length_scale)),
        noise=float(gp.noise_),
        log_marginal_likelihood=float(gp.log_marginal_likelihood_value_),
    )


def _posterior_gp(hp: Hyperparameters):
    """A GP with the kernel of ``hp`` held fixed: ``fit`` is one Cholesky factorisation."""
    return _fixed_gp_class()(kernel=hp.kernel(fixed=True), normalize_y=True, noise="gaussian", optimizer=None)


@functools.cache
def _fixed_gp_class():
    from skopt.learning import GaussianProcessRegressor

    class FixedKernelGP(_FastStdMixin, GaussianProcessRegressor):
        """skopt's GP, fitted with the kernel it is given (``optimizer=None``), predicting through BLAS."""

    return FixedKernelGP


class _FastStdMixin:
    """skopt's ``predict(X, return_std=True)`` with the variance by one triangular solve.

    skopt evaluates ``einsum('ki,kj,ij->k', K*, K*, K^-1)``, a loop of
    O(points x n^2) without BLAS (0.1 s per call at 200 trials); ``v = L^-1 K*^T``
    and ``var = k** - |v|^2`` is the same quantity (Rasmussen & Williams,
    Algorithm 2.1) through BLAS. gp_hedge asks for the same points three times
    (EI, LCB, PI), so the last answer is kept until the next ``fit``.
    """

    def fit(self, X, y):
        self._std_memo = None
        return super().fit(X, y)  # type: ignore[misc]

    def predict(self, X, return_std=False, return_cov=False, return_mean_grad=False, return_std_grad=False):
        if not return_std or return_cov or return_mean_grad or return_std_grad or not hasattr(self, "X_train_"):
            return super().predict(X, return_std=return_std, return_cov=return_cov,  # type: ignore[misc]
                                   return_mean_grad=return_mean_grad, return_std_grad=return_std_grad)
        from scipy.linalg import solve_triangular
        from sklearn.utils import check_array

        X = check_array(X)
        memo = getattr(self, "_std_memo", None)
        if memo is not None and memo[0].shape == X.shape and np.array_equal(memo[0], X):
            return memo[1].copy(), memo[2].copy()
        k_trans = self.kernel_(X, self.X_train_)
        mean = self.y_train_std_ * (k_trans @ self.alpha_) + self.y_train_mean_
        v = solve_triangular(self.L_, k_trans.T, lower=True, check_finite=False)
        var = self.kernel_.diag(X) - np.einsum("ij,ij->j", v, v)
        std = np.sqrt(np.maximum(var, 0.0) * self.y_train_std_**2)
        self._std_memo = (X.copy(), mean, std)
        return mean.copy(), std.copy()


def known_noise(ses: Sequence[float | None], ys: Sequence[float]) -> np.ndarray | None:
    """The GP's ``alpha``: each observation's known noise variance in skopt's normalised units.

    An observation with a standard error ``se`` adds ``(se / sd(y))^2`` to its
    diagonal (skopt normalises the objective to unit variance); one without
    adds the usual 1e-10. None when no observation knows its error, or the
    objectives do not vary.
    """
    if all(se is None for se in ses):
        return None
    sd = float(np.std(np.asarray(ys, dtype=float)))
    if not sd > 0:
        return None
    return np.array([1e-10 if se is None or not math.isfinite(se) else max((se / sd) ** 2, 1e-10) for se in ses])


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

    def __init__(self, space: ParameterSpace, spec: OptimizerSpec, moisture_pct: float,
                 moisture_range: tuple[float, float] | None = None, *,
                 lab: Sequence[tuple[float, float]] = (), objective: str = "mean",
                 load_range_kpa: tuple[float, float] | None = None) -> None:
        self.space = space
        self.spec = spec
        self.moisture_pct = moisture_pct
        self.moisture_range = moisture_range or (moisture_pct, moisture_pct)
        #: this moisture's lab points (normal stress, tau) [kPa] and the study's objective: ``surrogate: tau``
        #: scores its posterior draws as a trial is scored
        self.lab = tuple((float(s), float(t)) for s, t in lab)
        self.objective = objective
        loads = [s for s, _ in self.lab]
        self.load_range_kpa = load_range_kpa or ((min(loads), max(loads)) if loads else (1.0, 1.0))
        if spec.surrogate == "tau" and not self.lab:
            raise ValueError("optimizer.surrogate 'tau' needs the moisture's lab points (lab=...)")
        self.random_state = _random_state(spec.seed, moisture_pct)
        self._pristine = None  # skopt Optimizer with its initial design drawn, copied per proposal
        # checkpoint fits, keyed by the exact data they were fitted on (a cache, never a source of truth)
        self._fits: OrderedDict[bytes, Hyperparameters] = OrderedDict()
        self._tau_kernels: OrderedDict[bytes, object] = OrderedDict()  # the tau surrogate's, likewise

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

    def pooled(self, history: Sequence[Observation]) -> bool:
        """Whether proposal ``len(history)`` comes from the surrogate shared by every moisture."""
        return self.spec.share_moistures and len(history) >= self.spec.initial_points

    def settled(self, k: int) -> int:
        """How many leading trials proposal ``k`` needs finished (of every moisture, when pooled)."""
        return max(k - self.spec.batch_size + 1, 0)

    def propose(self, history: Sequence[Observation],
                others: Sequence[tuple[float, Observation]] = ()) -> dict[str, float]:
        """Proposal number ``len(history)``, given every earlier trial in order.

        ``others``: with ``share_moistures``, the settled trials of the other
        moisture contents (number < :meth:`settled`), as (moisture_pct, trial).

        Raises:
            ValueError: if :meth:`ready` is false for this history.
        """
        if not self.ready(history):
            raise ValueError("proposal requested before the batch window allows it")
        if self.spec.surrogate == "tau" and len(history) >= self.spec.initial_points:
            with threadpool_limits(limits=1, user_api="blas"):
                proposal = self._propose_tau(history, others)
            if proposal is not None:
                return proposal
        if self.pooled(history):
            with threadpool_limits(limits=1, user_api="blas"):
                return self._propose_pooled(history, others)
        names = self.space.names
        # one BLAS thread: the proposal's matrices are small, and on a machine whose
        # cores run simulations extra threads only fight them (and round differently)
        with threadpool_limits(limits=1, user_api="blas"):
            hp = self.hyperparameters(history)
            opt = self._optimizer(None if hp is None else _posterior_gp(hp))
            if history:
                xs = [[float(h.values[n]) for n in names] for h in history]
                ys = self.told(history)
                alpha = self._alpha(history, ys)
                if alpha is not None:  # the replicates' standard errors: known noise on the diagonal
                    opt.base_estimator_.set_params(alpha=alpha)
                try:
                    self._tell(opt, xs, ys)
                except np.linalg.LinAlgError:
                    # the checkpoint's kernel is singular on this history: fit this one afresh
                    opt = self._optimizer(None)
                    self._tell(opt, xs, ys)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                x = opt.ask()
        return {n: float(v) for n, v in zip(names, x)}

    def hyperparameters(self, history: Sequence[Observation]) -> Hyperparameters | None:
        """The fixed kernel of proposal ``len(history)``; None if it fits its own (or fits no GP).

        From :data:`REFIT_EVERY_BELOW` trials on (and once the initial design is
        told) this is the fit at :func:`checkpoint` of ``len(history)``: a
        function of ``history[:checkpoint]`` only.
        """
        k = len(history)
        if k < REFIT_EVERY_BELOW or k < self.spec.initial_points:
            return None
        return self._checkpoint_fit(history, checkpoint(k))

    def _alpha(self, history: Sequence[Observation], ys: Sequence[float],
               extra: Sequence[float | None] = ()) -> np.ndarray | None:
        """Per-trial noise variance in the GP's normalised units, or None when no trial knows its error.

        A settled trial with a standard error ``se`` adds ``(se / sd(y))^2``
        to its diagonal (skopt normalises the objective to unit variance);
        lies, penalties and trials of unknown error add the usual 1e-10.
        """
        settled = self.settled(len(history))
        ses = [h.objective_se if i < settled and h.objective is not None else None for i, h in enumerate(history)]
        return known_noise(ses + list(extra), ys)

    def _moisture_feature(self, moisture_pct: float) -> float:
        lo, hi = self.moisture_range
        return 0.0 if hi <= lo else (float(moisture_pct) - lo) / (hi - lo)

    def _propose_pooled(self, history: Sequence[Observation], others: Sequence[tuple[float, Observation]]) -> dict[str, float]:
        """Expected improvement at this moisture on one GP over (parameters, moisture).

        Fitted on this moisture's history (told as :meth:`told` tells it) and
        the other moistures' settled COMPLETE trials, moisture scaled to [0, 1]
        over the study's range as one more input with its own length scale: a
        trial at a neighbouring moisture informs this one as far as the fitted
        length scale says the landscape carries over. Candidates: ACQ_POINTS
        random points of the space (seeded by the proposal number) plus every
        other moisture's trial parameters (their optima are the first
        places to look). A function of the trials alone, as the rest.
        """
        from skopt.acquisition import gaussian_ei
        from skopt.space import Real

        names = self.space.names
        space = self._optimizer(None).space
        own_u = self._moisture_feature(self.moisture_pct)
        ys = self.told(history)
        rows = [space.transform([[float(h.values[n]) for n in names]])[0].tolist() + [own_u] for h in history]
        done = [(m, h) for m, h in others if h.finished and h.objective is not None and math.isfinite(h.objective)]
        rows += [space.transform([[float(h.values[n]) for n in names]])[0].tolist() + [self._moisture_feature(m)]
                 for m, h in done]
        y = np.array(list(ys) + [float(h.objective) for _, h in done], dtype=float)
        dims = _dimensions(self.space) + [Real(0.0, 1.0, name="moisture")]
        gp = _gp(dims, self.random_state)
        alpha = self._alpha(history, y, extra=[h.objective_se for _, h in done])
        if alpha is not None:
            gp.set_params(alpha=alpha)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gp.fit(np.array(rows), y)
        seed = int(self.random_state + 7919 * len(history)) & 0x7FFFFFFF
        cand = space.transform(space.rvs(ACQ_POINTS, random_state=seed))
        if done:
            cand = np.vstack([cand, space.transform([[float(h.values[n]) for n in names] for _, h in done])])
        X = np.hstack([np.asarray(cand, dtype=float), np.full((len(cand), 1), own_u)])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ei = gaussian_ei(X, gp, y_opt=float(np.min(ys)), xi=0.01)
        best = space.inverse_transform(np.asarray(cand)[[int(np.argmax(ei))]])[0]
        return {n: float(v) for n, v in zip(names, best)}

    def _propose_tau(self, history: Sequence[Observation],
                     others: Sequence[tuple[float, Observation]]) -> dict[str, float] | None:
        """Expected improvement of the objective through a GP of tau per load (:mod:`calib.tau_surrogate`).

        The model sees this moisture's settled trials (those proposal
        ``len(history)`` may see, as :meth:`told`) and, with
        ``share_moistures``, the other moistures' settled trials, every load a
        row; this moisture's later trials (the batch window) are believed at the
        model's mean, its failed ones keep candidates away. Candidates as in
        :meth:`_propose_pooled`. Beyond ``FIT_ROWS`` rows the kernel is fitted
        on the trials before :func:`checkpoint` of the settled count (each
        moisture's first ones, seeded by the checkpoint) and kept in
        ``self._tau_kernels`` until the next checkpoint. None when no settled trial knows its taus (a
        study whose trials predate them): the caller falls back to the
        objective's surrogate.
        """
        from calib import tau_surrogate as ts

        names = self.space.names
        space = self._optimizer(None).space
        k = len(history)
        settled = self.settled(k)

        def units(hs: Sequence[Observation]) -> list[list[float]]:  # in one call: skopt's transform costs per call
            return [list(map(float, u)) for u in space.transform([[float(h.values[n]) for n in names] for h in hs])] if hs else []

        def known(h: Observation) -> bool:
            return h.finished and h.tau_kpa is not None and h.normal_stress_kpa is not None

        own_u = self._moisture_feature(self.moisture_pct)
        rows: list[ts.Row] = []
        early: list[bool] = []  # per row: its trial is among its moisture's first `c` (the kernel's checkpoint)
        c = checkpoint(settled)
        done_u, pending_u, failed_u = [], [], []
        for i, (h, u) in enumerate(zip(history, units(history))):
            if i >= settled:
                pending_u.append(u)
            elif known(h):
                new = ts.rows_of(u, own_u, h.normal_stress_kpa, h.tau_kpa, h.tau_se_kpa, self.load_range_kpa)
                rows += new
                early += [i < c] * len(new)
                done_u.append(u)
            elif h.objective is None or not math.isfinite(h.objective):
                failed_u.append(u)
        index: dict[float, int] = {}  # trials of each other moisture seen so far, in the order given
        numbered = []
        for m, h in others:
            numbered.append((m, h, index.get(m, 0)))
            index[m] = index.get(m, 0) + 1
        numbered = [t for t in numbered if known(t[1])]
        theirs = sorted(((abs(m - self.moisture_pct), m, u, h, j) for (m, h, j), u in zip(numbered, units([t[1] for t in numbered]))),
                        key=lambda t: t[0])
        for _, m, u, h, j in theirs:
            new = ts.rows_of(u, self._moisture_feature(m), h.normal_stress_kpa, h.tau_kpa, h.tau_se_kpa,
                             self.load_range_kpa)
            rows += new
            early += [j < c] * len(new)
        # a long history fits the kernel on the trials before the checkpoint only, so that the fit is reused
        # (self._tau_kernels) by every proposal until the next checkpoint; a short one on every row, every time
        fit_rows = [r for r, e in zip(rows, early) if e] if len(rows) > ts.FIT_ROWS else None
        if not rows:
            return None
        seed = int(self.random_state + 7919 * k) & 0x7FFFFFFF
        cand = np.asarray(space.transform(space.rvs(ACQ_POINTS, random_state=seed)), dtype=float)
        if theirs:
            cand = np.vstack([cand, np.array([t[2] for t in theirs], dtype=float)])
        loads = np.array([s for s, _ in self.lab], dtype=float)
        features = np.array([ts.load_feature(s, self.load_range_kpa) for s in loads])
        dim = len(names)
        best = ts.propose_unit(rows, np.array(pending_u, dtype=float).reshape(-1, dim),
                               np.array(failed_u, dtype=float).reshape(-1, dim), np.array(done_u, dtype=float).reshape(-1, dim),
                               cand, own_u, features, np.array([t for _, t in self.lab], dtype=float), self.objective, seed,
                               fit_rows, None if fit_rows is None else int(self.random_state + 7919 * c) & 0x7FFFFFFF,
                               self._tau_kernels)
        values = space.inverse_transform(np.asarray(best, dtype=float).reshape(1, -1))[0]
        return {n: float(v) for n, v in zip(names, values)}

    # ------------------------------------------------------------------ internals
    def _optimizer(self, estimator):
        """A fresh skopt Optimizer (initial design drawn, nothing told), with ``estimator`` if given.

        Building one draws the Latin hypercube (1000 maximin iterations, 0.1 s),
        so the first is kept and copied: a copy is in the same state, random
        generator included, as a newly built one.
        """
        if self._pristine is None:
            from skopt import Optimizer

            dims = _dimensions(self.space)
            self._pristine = Optimizer(
                dims,
                base_estimator=_gp(dims, self.random_state),
                n_initial_points=self.spec.initial_points,
                initial_point_generator=self.spec.initial_point_generator,
                acq_func=self.spec.acquisition,
                acq_optimizer="sampling",
                acq_optimizer_kwargs={"n_points": ACQ_POINTS},
                random_state=self.random_state,
            )
        opt = copy.deepcopy(self._pristine)
        if estimator is not None:
            opt.base_estimator_ = estimator  # both are skopt GPs: the space's normalisation is the same
        return opt

    @staticmethod
    def _tell(opt, xs, ys) -> None:
        with warnings.catch_warnings():
            # skopt warns when GP proposes a point it already has; it then
            # picks a random one itself, which is what we want.
            warnings.simplefilter("ignore")
            opt.tell(xs, ys)

    def _checkpoint_fit(self, history: Sequence[Observation], c: int) -> Hyperparameters:
        """Hyper-parameters fitted on the first ``c`` trials, told as proposal ``c`` tells them.

        Two starts, skopt's default kernel and the previous checkpoint's
        optimum (itself a function of the trials before it); the higher
        marginal likelihood wins, the default start on a tie.
        """
        names = self.space.names
        xs = np.array([[float(h.values[n]) for n in names] for h in history[:c]], dtype=float)
        ys = np.array(self.told(history[:c]), dtype=float)
        key = hashlib.sha256(np.int64(c).tobytes() + xs.tobytes() + ys.tobytes()).digest()
        if key in self._fits:
            self._fits.move_to_end(key)
            return self._fits[key]
        prev = _previous_checkpoint(c)
        starts: list[Hyperparameters | None] = [None]
        if prev is not None:
            starts.append(self._checkpoint_fit(history, prev))
        dims = _dimensions(self.space)
        xt = self._optimizer(None).space.transform(xs.tolist())
        best: Hyperparameters | None = None
        for start in starts:
            gp = _gp(dims, self.random_state, start)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # ConvergenceWarning at a bound is skopt's usual
                gp.fit(xt, ys)
            hp = _fitted(gp)
            if best is None or hp.log_marginal_likelihood > best.log_marginal_likelihood:
                best = hp
        assert best is not None
        self._fits[key] = best
        while len(self._fits) > _FIT_CACHE_SIZE:
            self._fits.popitem(last=False)
        return best


def objective_trace(history: Sequence[Observation]) -> np.ndarray:
    """Best-so-far objective after each finished trial (NaN before the first)."""
    best = math.inf
    out = []
    for h in history:
        if h.finished and h.objective is not None:
            best = min(best, h.objective)
        out.append(best if math.isfinite(best) else math.nan)
    return np.asarray(out)
