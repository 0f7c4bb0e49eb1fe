"""Scoring over replicate samples and the smoothed peak, against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.scoring import objective_gradient, score_replicates, smoothed_peak

LAB = np.array([14.0, 18.0, 25.0])


def test_one_replicate_has_no_standard_error():
    s = score_replicates([[15.0, 18.0, 24.0]], LAB, "mean")
    assert s.objective_se is None and s.tau_se_kpa is None and s.replicates == 1
    assert s.objective == pytest.approx((1 / 14 + 0 + 1 / 25) * 100 / 3)


def test_mean_objective_se_is_the_exact_se_when_every_error_keeps_its_sign():
    # all taus above the lab: the mean objective is linear in the taus, so the delta method is exact and
    # equals the standard error of the per-replicate objectives, correlations between loads included
    rng = np.random.default_rng(3)
    common = rng.normal(0, 1.0, (5, 1))  # a replicate's packing shifts all its loads together
    taus = LAB * 1.3 + common + rng.normal(0, 0.3, (5, 3))
    s = score_replicates(taus, LAB, "mean")
    per = ((taus - LAB) / LAB * 100).mean(axis=1)
    assert s.objective == pytest.approx(per.mean())
    assert s.objective_se == pytest.approx(per.std(ddof=1) / math.sqrt(5))
    assert s.tau_se_kpa == pytest.approx(taus.std(axis=0, ddof=1) / math.sqrt(5))
    # ignoring the correlation would understate it
    independent = math.sqrt(sum((100 / LAB[i] / 3) ** 2 * taus[:, i].var(ddof=1) / 5 for i in range(3)))
    assert s.objective_se > independent


def test_max_objective_se_follows_the_worst_load():
    taus = np.array([[14.0, 18.0, 30.0], [14.0, 18.0, 32.0], [14.0, 18.0, 34.0]])
    s = score_replicates(taus, LAB, "max")
    assert s.objective == pytest.approx((32 - 25) / 25 * 100)
    assert s.objective_se == pytest.approx(100 / 25 * 2.0 / math.sqrt(3))


def test_rms_gradient_matches_finite_differences():
    tau = np.array([13.0, 19.5, 27.0])
    g = objective_gradient(tau, LAB, "rms")
    f = lambda t: math.sqrt(np.mean(((t - LAB) / LAB * 100) ** 2))  # noqa: E731
    for i in range(3):
        h = np.zeros(3)
        h[i] = 1e-6
        assert g[i] == pytest.approx((f(tau + h) - f(tau - h)) / 2e-6, rel=1e-5)


def test_smoothed_peak_of_a_spike_on_a_plateau():
    d = np.arange(0.0, 3.0001, 0.05)
    s = np.full(d.size, 10.0)
    s[30] = 40.0  # one sample spikes at 1.5 mm
    peak, at = smoothed_peak(d, s, 0.5)  # the window holds 11 samples (+- 0.25 mm)
    assert peak == pytest.approx((40.0 + 10 * 10.0) / 11)
    assert 1.25 <= at <= 1.75


def test_smoothed_peak_of_a_ramp_is_the_value_half_a_window_before_its_end():
    d = np.linspace(0.0, 2.0, 81)
    peak, at = smoothed_peak(d, 5.0 * d, 0.5)
    assert peak == pytest.approx(5.0 * 1.75) and at == pytest.approx(1.75)


@pytest.mark.parametrize("window", [0.0, 3.0, 5.0])
def test_a_window_that_does_not_fit_is_refused(window):
    d = np.linspace(0, 3.0, 31)
    with pytest.raises(ValueError, match="window"):
        smoothed_peak(d, d, window)
