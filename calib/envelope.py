"""Scoring: relative errors (Eq. 25), objectives, the Mohr–Coulomb envelope.

Pure functions over arrays; stresses in kPa, angles in degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

#: objective kinds over the relative errors of one moisture content's loads
OBJECTIVES = ("mean", "max", "rms")

ArrayLike = Sequence[float] | np.ndarray


def _vector(values: ArrayLike, name: str) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"{name} must be a 1-D sequence of numbers, got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{name} is empty; give at least one value")
    if not np.isfinite(a).all():
        i = int(np.argmax(~np.isfinite(a)))
        raise ValueError(f"{name}[{i}] is not finite ({a[i]})")
    return a


def _same_length(a: np.ndarray, b: np.ndarray, na: str, nb: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{na} and {nb} must have one length, got {a.size} and {b.size}")


def relative_errors_pct(tau_sim_kpa: ArrayLike, tau_lab_kpa: ArrayLike) -> np.ndarray:
    """Eq. 25: |tau_sim - tau_lab| / tau_lab * 100, one value per load.

    Raises:
        ValueError: mismatched lengths, non-finite values, a lab tau <= 0.
    """
    sim = _vector(tau_sim_kpa, "tau_sim_kpa")
    lab = _vector(tau_lab_kpa, "tau_lab_kpa")
    _same_length(sim, lab, "tau_sim_kpa", "tau_lab_kpa")
    if not (lab > 0).all():
        i = int(np.argmax(~(lab > 0)))
        raise ValueError(f"tau_lab_kpa[{i}] must be > 0 (Eq. 25 divides by it), got {lab[i]:g}")
    return np.abs(sim - lab) / lab * 100.0


def objective(errors_pct: ArrayLike, kind: str) -> float:
    """One number to minimise from the per-load relative errors.

    kind: ``mean`` (the default of a study), ``max`` (worst load) or ``rms``.
    """
    if kind not in OBJECTIVES:
        raise ValueError(f"objective kind must be one of {', '.join(OBJECTIVES)}, got {kind!r}")
    e = _vector(errors_pct, "errors_pct")
    if kind == "mean":
        return float(np.mean(e))
    if kind == "max":
        return float(np.max(e))
    return float(np.sqrt(np.mean(e * e)))


@dataclass(frozen=True)
class Envelope:
    """Mohr–Coulomb failure envelope tau = c + sigma tan(phi)."""

    friction_angle_deg: float
    cohesion_kpa: float
    r2: float

    def tau_kpa(self, normal_stress_kpa: ArrayLike | float) -> np.ndarray | float:
        s = np.asarray(normal_stress_kpa, dtype=float)
        t = self.cohesion_kpa + s * math.tan(math.radians(self.friction_angle_deg))
        return float(t) if t.ndim == 0 else t


def _r2(y: np.ndarray, fitted: np.ndarray) -> float:
    ss_res = float(np.sum((y - fitted) ** 2))
    ss_tot = float(np.sum((y - np.mean(y)) ** 2))
    if ss_tot == 0.0:
        # all values equal: a perfect fit explains everything, otherwise nothing
        return 1.0 if ss_res == 0.0 else 0.0
    return 1.0 - ss_res / ss_tot


def fit_envelope(normal_stress_kpa: ArrayLike, tau_kpa: ArrayLike) -> Envelope:
    """Least-squares line through (sigma, tau) points: the slope gives phi, the intercept c.

    Needs two or more distinct normal stresses. Exact for collinear points.
    A negative intercept is returned as it is (the data say so).
    """
    s = _vector(normal_stress_kpa, "normal_stress_kpa")
    t = _vector(tau_kpa, "tau_kpa")
    _same_length(s, t, "normal_stress_kpa", "tau_kpa")
    if np.unique(s).size < 2:
        raise ValueError(f"fit_envelope needs at least two distinct normal stresses, got {s.tolist()}")
    a = np.column_stack([s, np.ones_like(s)])
    (slope, intercept), *_ = np.linalg.lstsq(a, t, rcond=None)
    fitted = slope * s + intercept
    return Envelope(
        friction_angle_deg=math.degrees(math.atan(float(slope))),
        cohesion_kpa=float(intercept),
        r2=_r2(t, fitted),
    )


def polyfit_vs_moisture(moisture_pct: ArrayLike, values: ArrayLike, degree: int = 2) -> dict:
    """Polynomial of ``values`` against moisture (the paper's Fig. 7 fits).

    Returns:
        ``{"degree", "coefficients" (highest power first), "r2"}``.
    Raises:
        ValueError: fewer distinct moistures than ``degree + 1``.
    """
    if isinstance(degree, bool) or not isinstance(degree, int) or degree < 0:
        raise ValueError(f"degree must be an integer >= 0, got {degree!r}")
    x = _vector(moisture_pct, "moisture_pct")
    y = _vector(values, "values")
    _same_length(x, y, "moisture_pct", "values")
    if np.unique(x).size < degree + 1:
        raise ValueError(
            f"a degree-{degree} fit needs at least {degree + 1} distinct moistures, got {np.unique(x).size}"
        )
    # fit in centred units for conditioning, then expand back to powers of x
    x0 = float(np.mean(x))
    p_centred = np.polynomial.Polynomial.fit(x - x0, y, degree, domain=[-1, 1], window=[-1, 1])
    p = p_centred.convert()  # in (x - x0)
    coeffs_low_first = np.zeros(degree + 1)
    # expand sum c_k (x - x0)^k into powers of x
    for k, ck in enumerate(p.coef):
        coeffs_low_first[: k + 1] += ck * np.polynomial.polynomial.polypow([-x0, 1.0], k)[: k + 1]
    coefficients = coeffs_low_first[::-1]
    fitted = np.polyval(coefficients, x)
    return {"degree": degree, "coefficients": [float(c) for c in coefficients], "r2": _r2(y, fitted)}
