"""A trial's score over replicate samples: mean tau per load, its standard error, the objective's.

Replicate samples (``backend.replicates: K``) are K packings of one moisture
content, each deposited once and shared by every candidate (common random
numbers per replicate). A trial runs every lab load on every replicate:

* tau per load is the mean over the K replicates;
* its standard error is the replicates' standard deviation over sqrt(K);
* the objective (Eq. 25 errors reduced by mean / max / rms) is computed on the
  mean taus, and its standard error by the delta method,
  ``se^2 = g' C g / K``, with ``g`` the objective's gradient in the mean taus
  and ``C`` the replicates' sample covariance between loads (the loads of one
  replicate share its packing, so their errors are correlated; a plain sum of
  variances would miss that). With one replicate nothing is known: None.

The objective is not differentiable where a relative error is zero (``|x|``)
or at a tie of ``max``; there the one-sided gradient is used, which is the
usual reading of the delta method and errs on the large side.

How tau is read from one curve is the study's ``peak:`` (:class:`PeakSpec`):
Eq. 2's maximum, or the maximum of the curve averaged over a displacement window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from calib.envelope import objective, relative_errors_pct


def smoothed_peak(displacement_mm: Sequence[float], stress_kpa: Sequence[float], window_mm: float) -> tuple[float, float]:
    """(peak, displacement at it) of the curve averaged over a centred window of ``window_mm``.

    Each sample whose whole window lies inside the curve is replaced by the
    mean of the samples within ``window_mm / 2`` of it; the largest of those
    means is the peak. A window as wide as the curve or wider is refused.

    Raises:
        ValueError: fewer than 2 samples, a non-increasing displacement, or a window that does not fit.
    """
    d = np.asarray(displacement_mm, dtype=float)
    s = np.asarray(stress_kpa, dtype=float)
    if d.shape != s.shape or d.ndim != 1 or d.size < 2:
        raise ValueError(f"a curve needs matching 1-D displacement and stress with >= 2 samples, got {d.shape} and {s.shape}")
    if not np.all(np.diff(d) > 0):
        raise ValueError("the displacement must increase along the curve")
    if not (window_mm > 0 and window_mm < d[-1] - d[0]):
        raise ValueError(f"window {window_mm:g} mm does not fit in a curve of {d[-1] - d[0]:g} mm")
    half = 0.5 * window_mm
    tol = 1e-9 * max(1.0, abs(d[-1]))
    centres = np.nonzero((d - half >= d[0] - tol) & (d + half <= d[-1] + tol))[0]
    if centres.size == 0:  # a window fits but no sample sits where its centre must be
        centres = np.array([int(np.argmin(np.abs(d - 0.5 * (d[0] + d[-1]))))])
    c = np.concatenate([[0.0], np.cumsum(s)])
    lo = np.searchsorted(d, d[centres] - half - tol, side="left")
    hi = np.searchsorted(d, d[centres] + half + tol, side="right")
    means = (c[hi] - c[lo]) / (hi - lo)
    k = int(np.argmax(means))
    return float(means[k]), float(d[centres[k]])


def run_tau_kpa(result_data: dict | None, tau_max_kpa: float | None, statistic: str, window_mm: float) -> float:
    """tau of one stored run under the study's peak statistic (``max``: the stored Eq. 2 value)."""
    if statistic == "max" or result_data is None:
        if tau_max_kpa is None:
            raise ValueError("the run has no tau_max")
        return float(tau_max_kpa)
    peak, _ = smoothed_peak(result_data["displacement_mm"], result_data["shear_stress_kpa"], window_mm)
    return peak


@dataclass(frozen=True)
class Score:
    """What a trial is scored on, over its replicate samples."""

    objective: float
    objective_se: float | None  # None: one replicate (unknown)
    tau_kpa: np.ndarray  # mean over replicates, per load
    tau_se_kpa: np.ndarray | None  # per load; None with one replicate
    errors_pct: np.ndarray  # Eq. 25 on the means
    replicates: int


def objective_gradient(tau_kpa: np.ndarray, tau_lab_kpa: np.ndarray, kind: str) -> np.ndarray:
    """d objective / d tau_i at the mean taus (one-sided where |x| or max is not smooth)."""
    e = (tau_kpa - tau_lab_kpa) / tau_lab_kpa * 100.0  # signed errors
    n = e.size
    sign = np.where(e >= 0, 1.0, -1.0)
    de_dtau = sign * 100.0 / tau_lab_kpa  # d|e_i| / d tau_i
    if kind == "mean":
        return de_dtau / n
    if kind == "max":
        g = np.zeros(n)
        i = int(np.argmax(np.abs(e)))
        g[i] = de_dtau[i]
        return g
    rms = math.sqrt(float(np.mean(e * e)))
    if rms == 0:
        return de_dtau / math.sqrt(n)
    return np.abs(e) * de_dtau / (n * rms)


def score_replicates(tau_kpa: np.ndarray, tau_lab_kpa: Sequence[float], kind: str) -> Score:
    """Score a trial from its taus, one row per replicate and one column per load.

    Raises:
        ValueError: a non-finite tau, or shapes that do not match the lab loads.
    """
    t = np.atleast_2d(np.asarray(tau_kpa, dtype=float))
    lab = np.asarray(tau_lab_kpa, dtype=float)
    if t.shape[1] != lab.size:
        raise ValueError(f"{t.shape[1]} loads simulated, {lab.size} in the lab data")
    if not np.isfinite(t).all():
        raise ValueError("a replicate's tau is not finite")
    k = t.shape[0]
    mean = t.mean(axis=0)
    errors = relative_errors_pct(mean, lab)
    value = objective(errors, kind)
    if k < 2:
        return Score(value, None, mean, None, errors, k)
    cov = np.atleast_2d(np.cov(t, rowvar=False, ddof=1))
    g = objective_gradient(mean, lab, kind)
    se = math.sqrt(max(float(g @ cov @ g) / k, 0.0))
    return Score(value, se, mean, np.sqrt(np.diag(cov) / k), errors, k)
