"""The statistics of `calib diagnose`: residuals against scatter, effect screening, refit steps.

Pure numpy on arrays; the runner (:mod:`calib.diagnose.runner`) fills them
from stored runs. Notation: a *point* p is one observable at one moisture
content and load (tau, or a shape feature of the curve when the lab gave one);
``Y`` holds a set's value of every point on every diagnosis sample, shape
(points, samples), NaN where a run failed.

Assumptions (stated in the README):

- the samples are independent draws of the sample-to-sample scatter, and one
  point's sample variance is pooled over every point of its feature (tau: a
  coefficient of variation common to every moisture and load; a shape
  feature: a common variance), because K = 4 samples alone estimate a
  variance poorly and a test whitened by a poor estimate raises false alarms
  (tests/test_diagnose.py checks the level on synthetic data);
- the lab value has the variance ``lab_var`` (0 by default: taken as exact),
  plus, with ``lab_samples`` N > 0, the variance of the mean of N simulated
  samples (a lab that tests one sample per point scatters as one simulated
  sample does: N = 1; a test given as n >= 2 repeated curves, lab.curves
  with a replicate column, has N = n);
- near the calibrated parameters every observable is linear in the searched
  parameters (in the scale they are searched on) and in an effect's strength;
  the refit checks this with real runs.

The residual vector r = mean_j Y - lab is whitened by its standard error and
projected, per moisture content, off the columns of the sensitivity matrix
J = d mean Y / d theta: what is left is the part of the gap that re-tuning
sigma_coh and eta cannot absorb. Its squared length X2 is chi-square with
(points - params per moisture x moistures) degrees of freedom when the model
is right. An effect at strength s moves the per-sample values to
Y0 + t (Ye - Y0) (t = s / probe, Ye its probe runs on the same samples). It
is screened by a score test (:func:`profile`): the projected residual's
component along the effect's signature, with the signature first made
uncorrelated with the residual, so that the statistic is chi-square with one
degree of freedom when the effect is absent however noisy the effect's own
runs are (with a signature drawn from the residual's own runs the level was
12 % at 5 %). The strength's estimate and interval invert the same test;
they stay within MAX_PROBES probe strengths of the calibrated model, where
the linear model is trusted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import stats as sps

TAU = "tau_kpa"
FEATURES = (TAU, "displacement_at_peak_mm", "post_peak_drop", "initial_stiffness_kpa_per_mm", "dilation_mm")


@dataclass(frozen=True)
class Layout:
    """What each point is."""

    block: np.ndarray  # (P,) index of the moisture content
    moisture_pct: np.ndarray  # (P,)
    load_kpa: np.ndarray  # (P,)
    feature: tuple[str, ...]  # (P,)
    lab: np.ndarray  # (P,)
    lab_var: np.ndarray  # (P,) variance of the lab value (given)
    #: > 0: the lab value scatters also like the mean of this many simulated samples (one number, or one per point)
    lab_samples: float | np.ndarray = 0.0
    corr: np.ndarray | None = None  # (P, P) correlation of one sample's deviations between points (None: independent)

    @property
    def size(self) -> int:
        return int(self.lab.shape[0])

    @property
    def blocks(self) -> list[np.ndarray]:
        return [np.flatnonzero(self.block == b) for b in np.unique(self.block)]

    def rows(self, feature: str) -> np.ndarray:
        return np.array([f == feature for f in self.feature])


def pooled_variance(Y: np.ndarray, lay: Layout, at: np.ndarray | None = None) -> np.ndarray:
    """Variance of one sample's value at each point, pooled over every point of its feature.

    tau: a common coefficient of variation (sd proportional to the mean);
    shape features: a common variance. Pooling over every moisture and load
    gives the estimate (points x (samples - 1)) degrees of freedom: with 4
    samples a point's own variance has 3, and a test whitened by it has tails
    far heavier than the chi-square it is read against. A feature without
    two samples anywhere: NaN. ``at``: the means that tau's coefficient of
    variation applies to (default: Y's own), for values of other samples
    (fresh ones) that Y's samples estimate the scatter of.
    """
    n = np.sum(np.isfinite(Y), axis=1)
    mean = _nanmean(Y)
    var = np.full(lay.size, np.nan)
    ok = n >= 2
    var[ok] = np.nanvar(Y[ok], axis=1, ddof=1)
    out = np.full(lay.size, np.nan)
    feats = np.array(lay.feature)
    for f in set(lay.feature):
        g = np.flatnonzero(feats == f)
        use = g[ok[g]]
        if use.size == 0:
            continue
        w = n[use] - 1.0
        if f == TAU:
            cv2 = np.sum(w * var[use] / np.maximum(mean[use] ** 2, 1e-300)) / np.sum(w)
            out[g] = cv2 * (mean if at is None else at)[g] ** 2
        else:
            out[g] = np.sum(w * var[use]) / np.sum(w)
    return out


def _nanmean(Y: np.ndarray) -> np.ndarray:
    n = np.sum(np.isfinite(Y), axis=1)
    s = np.nansum(Y, axis=1)
    return np.where(n > 0, s / np.maximum(n, 1), np.nan)


@dataclass(frozen=True)
class Residuals:
    """The gap of one set of runs at each point."""

    mean: np.ndarray  # mean over samples
    residual: np.ndarray  # mean - lab
    se: np.ndarray  # standard error of the residual (sampling and lab)
    samples: np.ndarray  # samples with a value, per point

    @property
    def z(self) -> np.ndarray:
        return self.residual / self.se


def residuals(Y: np.ndarray, lay: Layout, scatter_of: np.ndarray | None = None) -> Residuals:
    """The gap of ``Y``'s mean; one sample's variance pooled from ``Y``, or from ``scatter_of`` (other runs of the
    same model on other samples: K samples estimate it for H fresh ones, which may be too few, even one)."""
    mean = _nanmean(Y)
    n = np.sum(np.isfinite(Y), axis=1)
    var1 = pooled_variance(Y, lay) if scatter_of is None else pooled_variance(scatter_of, lay, at=mean)
    n_lab = np.asarray(lay.lab_samples, float)
    like_sim = np.where(n_lab > 0, var1 / np.where(n_lab > 0, n_lab, 1.0), 0.0)
    se = np.sqrt(var1 / np.maximum(n, 1) + lay.lab_var + like_sim)
    return Residuals(mean, mean - lay.lab, se, n)


def without_scatter(Y: np.ndarray, lay: Layout) -> bool:
    """True when no tau point of ``Y`` has a standard error (its samples all agree and the lab is exact): a gap
    then cannot be told from noise and every statistic here would divide by zero."""
    res = residuals(Y, lay)
    tau = lay.rows(TAU) & np.isfinite(res.residual)
    return bool(tau.any()) and not bool(np.any(res.se[tau] > 0))


def chi2(Y: np.ndarray, J: np.ndarray, lay: Layout, keep: np.ndarray | None = None) -> tuple[float, int]:
    """X2 of the projected whitened residual of ``Y``, and its degrees of freedom."""
    return _fit(Y, J, lay, keep)


def whitener(lay: Layout, rows: np.ndarray, se: np.ndarray):
    """A function mapping values at ``rows`` (vector or matrix) to whitened ones, and the log-determinant of
    their covariance (corr x se se^T; diagonal when the layout has no correlation)."""
    if lay.corr is None:
        return (lambda x: x / (se[rows][:, None] if np.ndim(x) == 2 else se[rows])), float(np.sum(np.log(se[rows] ** 2)))
    from scipy.linalg import solve_triangular

    C = lay.corr[np.ix_(rows, rows)] * np.outer(se[rows], se[rows])
    L = np.linalg.cholesky(C + 1e-12 * np.diag(np.diag(C)))
    return (lambda x: solve_triangular(L, x, lower=True)), float(2 * np.sum(np.log(np.diag(L))))


def common_se(se_a: np.ndarray, se_b: np.ndarray) -> np.ndarray:
    """One standard error per point for comparing two fits: the root mean square of the two fits' own."""
    return np.sqrt((se_a ** 2 + se_b ** 2) / 2.0)


def pair_chi2(res_a: np.ndarray, res_b: np.ndarray, se: np.ndarray, lay: Layout, rows: np.ndarray) -> tuple[float, float]:
    """The X2 of two residuals (every point of the layout) at ``rows`` of one moisture content, both whitened
    with the one standard error ``se`` (:func:`common_se`)."""
    w, _ = whitener(lay, rows, se)
    return float(np.sum(w(res_a[rows]) ** 2)), float(np.sum(w(res_b[rows]) ** 2))


def _off_span(A: np.ndarray, *xs: np.ndarray) -> tuple[list[np.ndarray], int]:
    """Each vector of ``xs`` less its projection on the column span of ``A`` (whitened J of one moisture), and the
    rank of that span (columns whose QR pivot is below 1e-10 of the largest do not count)."""
    if A.shape[1] == 0:
        return list(xs), 0
    Q, R = np.linalg.qr(A)
    piv = np.abs(np.diag(R))
    Q = Q[:, piv > 1e-10 * max(piv.max(), 1e-300)]
    return [x - Q @ (Q.T @ x) for x in xs], Q.shape[1]


def _fit(Y: np.ndarray, J: np.ndarray, lay: Layout, keep: np.ndarray | None) -> tuple[float, int]:
    res = residuals(Y, lay)
    ok = np.isfinite(res.residual) & np.isfinite(res.se) & (res.se > 0) & np.all(np.isfinite(J), axis=1)
    if keep is not None:
        ok &= keep
    x2, dof = 0.0, 0
    for rows in lay.blocks:
        rows = rows[ok[rows]]
        if rows.size == 0:
            continue
        w, _ = whitener(lay, rows, res.se)
        (rw,), rank = _off_span(w(J[rows]), w(res.residual[rows]))
        dof += rows.size - rank
        x2 += float(np.sum(rw ** 2))
    return x2, dof


def noise_correlation(sets: list[np.ndarray], lay: Layout, shrink: float = 0.5) -> np.ndarray:
    """The correlation between points of one sample's deviation from the mean of its set, pooled.

    Points are matched across moisture contents by (load, feature): every
    moisture and every set of runs on the same samples adds to one estimate
    (the loads of a sample share its packing, and a denser sample is stiffer,
    stronger and dilates more at every load). Few samples estimate it poorly, so
    it is shrunk toward independence: (1 - shrink) R + shrink I.
    """
    keys = list(dict.fromkeys(zip(np.round(lay.load_kpa, 6), lay.feature)))
    kidx = np.array([keys.index(k) for k in zip(np.round(lay.load_kpa, 6), lay.feature)])
    n = len(keys)
    S = np.zeros((n, n))
    for Y in sets:
        var1 = pooled_variance(Y, lay)
        D = (Y - _nanmean(Y)[:, None]) / np.sqrt(np.where(var1 > 0, var1, np.nan))[:, None]
        for rows in lay.blocks:
            Z = np.nan_to_num(D[rows], nan=0.0)
            S[np.ix_(kidx[rows], kidx[rows])] += Z @ Z.T
    d = np.sqrt(np.maximum(np.diag(S), 1e-300))
    R = S / np.outer(d, d)
    R = np.where(np.isfinite(R), R, 0.0)
    np.fill_diagonal(R, 1.0)
    R = (1 - shrink) * R + shrink * np.eye(n)
    full = np.zeros((lay.size, lay.size))
    for rows in lay.blocks:
        full[np.ix_(rows, rows)] = R[np.ix_(kidx[rows], kidx[rows])]
    return full


def sensitivities(Y0: np.ndarray, Yd: list[np.ndarray], steps: list[float | np.ndarray]) -> np.ndarray:
    """J (points x parameters): finite differences of the mean over common samples, per unit of the scale
    (a step per parameter, or per point where each moisture stepped by its own)."""
    cols = []
    for Y, h in zip(Yd, steps):
        both = np.isfinite(Y0) & np.isfinite(Y)
        d = np.where(both, Y - Y0, np.nan)
        cols.append(_nanmean(d) / h)
    return np.column_stack(cols) if cols else np.zeros((Y0.shape[0], 0))


@dataclass
class Profile:
    """The screening of one effect: its score statistic against the strength it is tested at.

    ``score[i]`` is the signed, standardised score of the hypothesis "the effect
    is at strength ``strengths[i]``" (see :func:`profile`): standard normal when
    that hypothesis holds, whatever the scatter of the effect's own runs.
    """

    strengths: np.ndarray
    score: np.ndarray
    chi2_base: float  # X2 of the projected residual at strength 0
    dof: int
    best: float  # the estimate: where the score crosses zero (nearest the one-step estimate from 0)
    side: int = 0  # +1: only strengths of the probe's sign are physical (0 is the range's end), -1 the other; 0 both

    @property
    def stat(self) -> np.ndarray:
        """The score statistic (chi-square with one degree of freedom at the true strength)."""
        return self.score ** 2

    @property
    def delta(self) -> float:
        """The test statistic of "no effect": the score statistic at strength 0."""
        return self.score_at_zero ** 2

    @property
    def chi2_min(self) -> float:
        """X2 of the base residual left once its component along the effect's signature is removed."""
        return max(self.chi2_base - self.delta, 0.0)

    @property
    def score_at_zero(self) -> float:
        i0 = int(np.argmin(np.abs(self.strengths)))
        return float(self.score[i0]) if np.isfinite(self.score[i0]) else 0.0

    @property
    def p_value(self) -> float:
        """Two-sided; one-sided where the range ends at 0 (a switch, a cohesion): a gap that asks for the effect
        with the unphysical sign is not explained by it."""
        if self.side == 0:
            return float(sps.chi2.sf(self.delta, 1))
        # the score is negative at 0 when the data ask for t = s / probe > 0
        return float(sps.norm.cdf(self.side * self.score_at_zero))

    def interval(self, level: float = 0.95) -> tuple[float, float, bool, bool]:
        """(low, high) of the strengths around the estimate not rejected at ``level`` (the score test
        inverted), and whether each end reached the searched range."""
        cut = float(sps.chi2.ppf(level, 1))
        ok = np.isfinite(self.stat) & (self.stat <= cut)
        i = int(np.argmin(np.abs(self.strengths - self.best)))
        if not ok[i]:
            return self.best, self.best, i == 0, i == len(self.strengths) - 1
        lo = hi = i
        while lo > 0 and ok[lo - 1]:
            lo -= 1
        while hi < len(ok) - 1 and ok[hi + 1]:
            hi += 1
        return float(self.strengths[lo]), float(self.strengths[hi]), lo == 0, hi == len(self.strengths) - 1


#: the screening's linear model is trusted up to this many probe strengths from the calibrated model
MAX_PROBES = 2.0


def _regression_on_mixture(M: np.ndarray, D: np.ndarray, var1: np.ndarray, lay: Layout) -> np.ndarray:
    """Per point, the coefficient of one sample's deviation of D on its deviation of M, pooled over every point
    of a feature (deviations scaled by M's pooled sd: for tau, a relative coefficient common to all points)."""
    Md = M - _nanmean(M)[:, None]
    Dd = D - _nanmean(D)[:, None]
    scale = np.where(var1 > 0, var1, np.nan)[:, None]
    num = np.nan_to_num(Md * Dd / scale)
    den = np.nan_to_num(Md * Md / scale)
    out = np.zeros(lay.size)
    feats = np.array(lay.feature)
    for f in set(lay.feature):
        g = feats == f
        out[g] = np.sum(num[g]) / np.sum(den[g]) if np.sum(den[g]) > 0 else 0.0
    return out


def _projected(A: np.ndarray, B: np.ndarray, t: float, J: np.ndarray, lay: Layout,
               keep: np.ndarray | None) -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray]], float, int]:
    """Per moisture (the points used, the signature, the residual), the signature's squared whitened length
    before projection, and the degrees of freedom, at t probes (see :func:`profile`): the decorrelated signature
    and the residual of M = A + t (B - A), whitened and projected off J per moisture."""
    D = B - A
    M = A + t * D
    res = residuals(M, lay)
    var1 = pooled_variance(M, lay)
    n = np.maximum(res.samples, 1)
    k = np.where(res.se > 0, (var1 / n) / res.se ** 2, 0.0)  # the share of the residual's variance the runs give
    beta = _regression_on_mixture(M, D, var1, lay)
    d = _nanmean(D) - beta * k * res.residual  # the signature made uncorrelated with the residual
    ok = np.isfinite(res.residual) & np.isfinite(res.se) & (res.se > 0) & np.isfinite(d) & np.all(np.isfinite(J), axis=1)
    if keep is not None:
        ok &= keep
    out = []
    raw, dof = 0.0, 0
    for rows in lay.blocks:
        rows = rows[ok[rows]]
        if rows.size == 0:
            continue
        w, _ = whitener(lay, rows, res.se)
        delta = w(d[rows])
        raw += float(delta @ delta)
        (rho, delta), rank = _off_span(w(J[rows]), w(res.residual[rows]), delta)
        dof += rows.size - rank
        out.append((rows, delta, rho))
    return out, raw, dof


def _absorbed(length2: float, raw: float) -> bool:
    """Whether a signature whose squared whitened length is ``raw`` before the projection off J and ``length2``
    after it lies in J's span (to rounding): re-tuning absorbs it."""
    return length2 <= 1e-9 * raw


def _score(A: np.ndarray, B: np.ndarray, t: float, J: np.ndarray, lay: Layout, keep: np.ndarray | None):
    """(numerator, denominator, X2, degrees of freedom) of the decorrelated score at t probes (see :func:`profile`)."""
    blocks, raw, dof = _projected(A, B, t, J, lay, keep)
    num = den = x2 = 0.0
    for _, delta, rho in blocks:
        num += float(delta @ rho)
        den += float(delta @ delta)
        x2 += float(rho @ rho)
    if _absorbed(den, raw):  # re-tuning absorbs the signature: the score is undefined
        num = den = 0.0
    return num, den, x2, dof


def signature_beyond_retuning(Y0: np.ndarray, Ye: np.ndarray, J: np.ndarray, lay: Layout,
                              keep: np.ndarray | None = None) -> np.ndarray:
    """What one probe of an effect (runs ``Ye`` on the samples of ``Y0``) changes beyond what re-tuning absorbs:
    its decorrelated signature, whitened (in standard errors of the residual) and projected off J per moisture,
    at every point (0 where either has no run, so that two effects' vectors line up). Its length is the mean of
    the score at one probe; the cosine of two effects' vectors, how alike the screening sees them."""
    both = np.isfinite(Y0) & np.isfinite(Ye)
    blocks, raw, _ = _projected(np.where(both, Y0, np.nan), np.where(both, Ye, np.nan), 0.0, J, lay, keep)
    out = np.zeros(lay.size)
    for rows, delta, _ in blocks:
        out[rows] = delta
    if _absorbed(float(out @ out), raw):
        out[:] = 0.0
    return out


def detectable_strength(length_per_probe: float, probe: float, alpha: float, one_sided: bool,
                        power: float = 0.8) -> float:
    """The smallest strength the score test finds with probability ``power`` at level ``alpha``, when one probe
    moves the projected, whitened residual by ``length_per_probe`` standard errors: the score is then normal
    with mean (strength / probe) x length and sd 1, so the strength is |probe| (z_crit + z_power) / length
    (z_crit: of alpha, or of alpha / 2 two-sided). Infinite where re-tuning absorbs the effect (length 0)."""
    if not length_per_probe > 0:
        return math.inf
    z_crit = float(sps.norm.isf(alpha if one_sided else alpha / 2.0))
    return abs(probe) * (z_crit + float(sps.norm.ppf(power))) / length_per_probe


def profile(Y0: np.ndarray, Ye: np.ndarray, probe: float, J: np.ndarray, lay: Layout, low: float, high: float,
            keep: np.ndarray | None = None, grid: int = 121) -> Profile:
    """The screening of an effect whose probe runs ``Ye`` (strength ``probe``) shear the samples of ``Y0``.

    At t = s / probe the model's samples are M = Y0 + t (Ye - Y0); if the
    effect is at s, the residual r = mean M - lab lies in the span of J (per
    moisture) up to noise. The score of that hypothesis is the projection of
    the whitened residual on the whitened signature d = mean (Ye - Y0), both
    projected off J. The signature is first made uncorrelated with the
    residual (d - beta k r, beta the regression of a sample's deviation of
    Ye - Y0 on its deviation of M, k the runs' share of the residual's
    variance): it shares the runs of M, and a signature correlated with the
    residual raises false alarms (an effect with its own samples, whose
    difference carries minus the base's scatter, did so 12 % of the time at
    5 %). With an uncorrelated signature the standardised score is standard
    normal when the hypothesis holds, however noisy the signature is (the
    conditional score test of weakly identified models); the inverted test
    gives the strength's interval, its zero the estimate.
    """
    both = np.isfinite(Y0) & np.isfinite(Ye)
    A, B = np.where(both, Y0, np.nan), np.where(both, Ye, np.nan)
    reach = MAX_PROBES * abs(probe)
    low, high = max(low, -reach), min(high, reach)
    s = np.unique(np.concatenate([np.linspace(low, high, grid), [0.0, probe]]))
    s = s[(s >= low - 1e-12) & (s <= high + 1e-12)]
    parts = [_score(A, B, v / probe, J, lay, keep) for v in s]
    num = np.array([p[0] for p in parts])
    den = np.array([p[1] for p in parts])
    score = np.where(den > 0, num / np.sqrt(np.where(den > 0, den, 1.0)), np.nan)
    i0 = int(np.argmin(np.abs(s)))
    x2_0, dof = parts[i0][2], parts[i0][3]
    # the estimate: where the score crosses zero upward in t = s / probe (the residual grows with t past it), the
    # crossing nearest the one-step estimate from 0; none in range: the end the score points to
    one_step = s[i0] - (probe * num[i0] / den[i0] if den[i0] > 0 else 0.0)
    order = np.argsort(s / probe)
    ts, sc = s[order], score[order]
    roots = []
    for i in range(len(ts) - 1):
        a, b = sc[i], sc[i + 1]
        if np.isfinite(a) and np.isfinite(b) and a <= 0 < b:
            roots.append(ts[i] + (ts[i + 1] - ts[i]) * (-a) / (b - a))
    if roots:
        best = float(min(roots, key=lambda r: abs(r - one_step)))
    elif np.isfinite(sc).any():
        best = float(ts[-1] if np.nanmean(sc) < 0 else ts[0])
    else:
        best = 0.0
    side = 0
    if low >= 0 or high <= 0:  # the range ends at 0: only one sign of t is physical
        side = 1 if (high > 0) == (probe > 0) else -1
    return Profile(s, score, x2_0, dof, best, side)


def linear_step(r: np.ndarray, se: np.ndarray, J: np.ndarray, lay: Layout,
                lower: np.ndarray | None = None, upper: np.ndarray | None = None) -> np.ndarray:
    """The Gauss-Newton step of every moisture's parameters that best cancels the residual r (points).

    ``lower``/``upper`` (moistures x parameters): bounds on the step (the searched range), honoured by a
    bounded linear least-squares fit rather than by clipping the free step.
    """
    from scipy.optimize import lsq_linear

    ok = np.isfinite(r) & np.isfinite(se) & (se > 0) & np.all(np.isfinite(J), axis=1)
    nb, nd = len(lay.blocks), J.shape[1]
    lower = np.full((nb, nd), -np.inf) if lower is None else lower
    upper = np.full((nb, nd), np.inf) if upper is None else upper
    steps = np.zeros((nb, nd))
    for b, rows in enumerate(lay.blocks):
        rows = rows[ok[rows]]
        if rows.size and nd:
            w, _ = whitener(lay, rows, se)
            A = w(J[rows])
            lo, hi = np.minimum(lower[b], 0.0), np.maximum(upper[b], 0.0)
            hi = np.where(hi <= lo, lo + 1e-12, hi)
            steps[b] = lsq_linear(A, -w(r[rows]), bounds=(lo, hi)).x
    return steps


def leave_one_load_out(Y0: np.ndarray, Ye: np.ndarray | None, probe: float, J: np.ndarray, lay: Layout,
                       low: float, high: float, fixed: float | None = None) -> np.ndarray:
    """Predicted tau error [% of lab] at each tau point when that point is left out of the fit.

    The parameters of its moisture content come from the other points of that
    moisture (linear in J); with an effect, its strength is profiled on every
    other point (``fixed``: a switch held at that strength). Non-tau points: NaN.
    """
    tau = lay.rows(TAU)
    out = np.full(lay.size, np.nan)
    for p in np.flatnonzero(tau):
        keep = np.ones(lay.size, bool)
        keep[p] = False
        if Ye is None:
            t = 0.0
        elif fixed is not None:
            t = fixed / probe
        else:
            t = profile(Y0, Ye, probe, J, lay, low, high, keep=keep, grid=61).best / probe
        Y = Y0 if Ye is None else _mix(Y0, Ye, t)
        res = residuals(Y, lay)
        rows = lay.blocks[int(np.searchsorted(np.unique(lay.block), lay.block[p]))]
        fit = rows[(rows != p) & np.isfinite(res.residual[rows]) & (res.se[rows] > 0)]
        if fit.size == 0:
            continue
        A = J[fit] / res.se[fit][:, None]
        coef, *_ = np.linalg.lstsq(A, -res.residual[fit] / res.se[fit], rcond=1e-10)
        out[p] = 100.0 * (res.residual[p] + J[p] @ coef) / lay.lab[p]
    return out


def _mix(Y0: np.ndarray, Ye: np.ndarray, t: float) -> np.ndarray:
    both = np.isfinite(Y0) & np.isfinite(Ye)
    return np.where(both, (1 - t) * Y0 + t * Ye, np.nan)


def envelope_per_sample(tau: np.ndarray, loads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Friction angle [deg] and cohesion [kPa] of the line through each sample's (load, tau) (tau: loads x samples)."""
    phis, cs = [], []
    for j in range(tau.shape[1]):
        ok = np.isfinite(tau[:, j])
        if ok.sum() < 2:
            phis.append(np.nan)
            cs.append(np.nan)
            continue
        slope, icpt = np.polyfit(loads[ok], tau[ok, j], 1)
        phis.append(float(np.degrees(np.arctan(slope))))
        cs.append(float(icpt))
    return np.array(phis), np.array(cs)


def weighted_trend(x: np.ndarray, y: np.ndarray, se: np.ndarray) -> tuple[float, float, float]:
    """(slope, its standard error, two-sided p) of the weighted line y(x)."""
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(se) & (se > 0)
    if ok.sum() < 3:
        return float("nan"), float("nan"), float("nan")
    w = 1.0 / se[ok] ** 2
    X = np.column_stack([np.ones(ok.sum()), x[ok] - np.average(x[ok], weights=w)])
    cov = np.linalg.inv(X.T @ (w[:, None] * X))
    beta = cov @ X.T @ (w * y[ok])
    slope, sse = float(beta[1]), float(np.sqrt(cov[1, 1]))
    return slope, sse, float(2 * sps.norm.sf(abs(slope / sse)))


@dataclass
class Ranking:
    """One candidate's screening result."""

    name: str
    kind: str
    unit: str
    profile: Profile
    signature: np.ndarray  # d mean / d strength at each point
    signature_se: np.ndarray
    notes: list[str] = field(default_factory=list)
    #: one probe's signature beyond re-tuning, in standard errors (:func:`signature_beyond_retuning`)
    beyond: np.ndarray | None = None


__all__ = [
    "FEATURES",
    "Layout",
    "Profile",
    "Ranking",
    "Residuals",
    "TAU",
    "chi2",
    "common_se",
    "detectable_strength",
    "envelope_per_sample",
    "leave_one_load_out",
    "linear_step",
    "noise_correlation",
    "pair_chi2",
    "pooled_variance",
    "profile",
    "residuals",
    "sensitivities",
    "signature_beyond_retuning",
    "weighted_trend",
]
