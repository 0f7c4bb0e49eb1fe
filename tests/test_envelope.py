"""Scoring: Eq. 25, objectives, the Mohr–Coulomb fit and the moisture polynomials."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from calib.envelope import OBJECTIVES, Envelope, fit_envelope, objective, polyfit_vs_moisture, relative_errors_pct

DATA = Path(__file__).resolve().parents[1] / "calib" / "data"


def test_eq25_single_value_from_the_paper() -> None:
    # Table 2, row 1: measured 14.42 kPa, simulated 13.86 kPa, relative error 3.9 %
    (e,) = relative_errors_pct([13.86], [14.42])
    assert round(e, 1) == 3.9
    assert e == pytest.approx(abs(13.86 - 14.42) / 14.42 * 100, rel=1e-15)


def test_eq25_reproduces_table2_within_rounding() -> None:
    with (DATA / "hulled_millet_shear_strength.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 18
    lab = np.array([float(r["tau_measured_kpa"]) for r in rows])
    sim = np.array([float(r["tau_simulated_paper_kpa"]) for r in rows])
    paper = np.array([float(r["rel_error_paper_pct"]) for r in rows])
    ours = relative_errors_pct(sim, lab)
    # the table rounds its errors to 0.05 and its stresses to 0.005 kPa;
    # d(error)/d(tau) is 100/lab (sim) and 100 sim/lab^2 (lab)
    bound = 0.05 + 100 * 0.005 * (1 / lab + sim / lab**2) + 1e-9
    assert np.all(np.abs(ours - paper) <= bound), np.c_[ours, paper, bound]
    # and the paper's worst case is the one it names: x = 24.1 %, 11.96 kPa
    worst = int(np.argmax(ours))
    assert (rows[worst]["moisture_pct"], rows[worst]["normal_stress_kpa"]) == ("24.1", "11.96")


def test_eq25_is_symmetric_in_sign() -> None:
    assert relative_errors_pct([9.0, 11.0], [10.0, 10.0]) == pytest.approx([10.0, 10.0])
    assert relative_errors_pct([10.0], [10.0])[0] == 0.0


@pytest.mark.parametrize(
    "sim, lab, fragment",
    [
        ([1.0, 2.0], [1.0], "one length"),
        ([1.0], [0.0], "tau_lab_kpa[0] must be > 0"),
        ([1.0, 1.0], [2.0, -1.0], "tau_lab_kpa[1] must be > 0"),
        ([], [], "empty"),
        ([float("nan")], [1.0], "tau_sim_kpa[0] is not finite"),
        ([[1.0]], [[1.0]], "1-D"),
    ],
)
def test_eq25_bad_input(sim: list, lab: list, fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment.replace("[", r"\[").replace("]", r"\]")):
        relative_errors_pct(sim, lab)


def test_objective_kinds() -> None:
    e = [3.0, 4.0, 12.0]
    assert OBJECTIVES == ("mean", "max", "rms")
    assert objective(e, "mean") == pytest.approx(19.0 / 3.0)
    assert objective(e, "max") == 12.0
    assert objective(e, "rms") == pytest.approx(math.sqrt(169.0 / 3.0))
    # rms lies between mean and max for unequal errors, all equal for equal ones
    assert objective(e, "mean") < objective(e, "rms") < objective(e, "max")
    assert objective([5.0] * 3, "mean") == objective([5.0] * 3, "rms") == objective([5.0] * 3, "max") == 5.0


def test_objective_bad_input() -> None:
    with pytest.raises(ValueError, match="one of mean, max, rms, got 'median'"):
        objective([1.0], "median")
    with pytest.raises(ValueError, match="empty"):
        objective([], "mean")


def test_envelope_of_collinear_points_is_exact() -> None:
    phi, c = 35.0, 4.2
    sigma = np.array([11.96, 19.61, 29.42])
    tau = c + sigma * math.tan(math.radians(phi))
    env = fit_envelope(sigma, tau)
    assert env.friction_angle_deg == pytest.approx(phi, abs=1e-10)
    assert env.cohesion_kpa == pytest.approx(c, abs=1e-10)
    assert env.r2 == pytest.approx(1.0, abs=1e-12)
    assert env.tau_kpa(sigma) == pytest.approx(tau)
    assert env.tau_kpa(0.0) == pytest.approx(c)


def test_envelope_two_points() -> None:
    env = fit_envelope([10.0, 20.0], [10.0, 20.0])  # tau = sigma: 45 degrees, no cohesion
    assert env.friction_angle_deg == pytest.approx(45.0)
    assert env.cohesion_kpa == pytest.approx(0.0, abs=1e-12)


def test_envelope_least_squares_closed_form() -> None:
    # slope = cov(s, t) / var(s), intercept = mean(t) - slope mean(s)
    s = np.array([11.96, 19.61, 29.42])
    t = np.array([12.58, 17.78, 25.06])  # Table 2, x = 18.7 %
    slope = np.sum((s - s.mean()) * (t - t.mean())) / np.sum((s - s.mean()) ** 2)
    intercept = t.mean() - slope * s.mean()
    env = fit_envelope(s, t)
    assert env.friction_angle_deg == pytest.approx(math.degrees(math.atan(slope)), rel=1e-12)
    assert env.cohesion_kpa == pytest.approx(intercept, rel=1e-12)
    resid = t - (intercept + slope * s)
    assert env.r2 == pytest.approx(1 - np.sum(resid**2) / np.sum((t - t.mean()) ** 2), rel=1e-12)
    assert 0.9 < env.r2 < 1.0


def test_envelope_r2_zero_when_the_line_explains_nothing() -> None:
    env = fit_envelope([0.0, 1.0, 2.0], [0.0, 1.0, 0.0])
    assert env.friction_angle_deg == pytest.approx(0.0, abs=1e-12)
    assert env.cohesion_kpa == pytest.approx(1.0 / 3.0)
    assert env.r2 == pytest.approx(0.0, abs=1e-12)


def test_envelope_bad_input() -> None:
    with pytest.raises(ValueError, match="two distinct normal stresses"):
        fit_envelope([10.0, 10.0], [5.0, 6.0])
    with pytest.raises(ValueError, match="one length"):
        fit_envelope([10.0, 20.0], [5.0])
    assert isinstance(fit_envelope([1.0, 2.0], [1.0, 2.0]), Envelope)


def test_polyfit_recovers_an_exact_quadratic() -> None:
    x = np.array([11.2, 16.1, 18.7, 23.6, 24.1, 28.2])
    y = 2.0 * x**2 - 3.0 * x + 1.0
    fit = polyfit_vs_moisture(x, y)
    assert fit["degree"] == 2
    assert fit["coefficients"] == pytest.approx([2.0, -3.0, 1.0], rel=1e-9, abs=1e-8)
    assert fit["r2"] == pytest.approx(1.0, abs=1e-12)
    lin = polyfit_vs_moisture(x, 5.0 - 0.5 * x, degree=1)
    assert lin["coefficients"] == pytest.approx([-0.5, 5.0])


def test_polyfit_bad_input() -> None:
    with pytest.raises(ValueError, match="at least 3 distinct moistures"):
        polyfit_vs_moisture([1.0, 2.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="degree must be an integer"):
        polyfit_vs_moisture([1.0, 2.0], [1.0, 2.0], degree=1.5)  # type: ignore[arg-type]
