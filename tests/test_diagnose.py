"""`calib diagnose`: its statistics on synthetic data, twins of the closed-form double, refusals, resume.

The statistics are checked where the answer is known in closed form: Gaussian
samples around a linear model, whose screening statistic must be chi-square
with one degree of freedom when no effect is present. The whole command is
checked on twins made by the analytic double (tests/fakes.py), whose
wall-friction effect bends the envelope by a known amount; a reduced twin
check on the real engine is tests/test_diagnose_twins.py (slow), the full
twins are benchmarks/diagnose_twins.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats as sps

from calib.calibrator import run_study
from calib.diagnose import Options, diagnose_study
from calib.diagnose import stats as st
from calib.errors import CalibError, StudyError
from calib.store import TrialStore
from calib.study import study_from_dict
from calib.validate import validate_study
from tests import fakes
from tests.cli_driver import calib
from tests.test_cli import write_study

LOADS = (11.96, 19.61, 29.42)
CASES = {11.2: (1379, 42.2, 4.7), 18.7: (1393, 41.6, 4.8), 28.2: (1410, 37.5, 5.0)}
TRUE = {11.2: (2.0e4, 0.10), 18.7: (1.0e4, 0.12), 28.2: (5.0e3, 0.08)}  # the twins' base parameters
NOISE_KPA = 0.3  # the double's sample-to-sample scatter of tau
LAB_SAMPLES = 4


# --------------------------------------------------------------------------- statistics on synthetic data


def synthetic(rng, lab_shift: np.ndarray, k: int = 4, blocks: int = 6, probe: float = 1.0, own: str = "common"):
    """Samples around a linear model: tau = a + b sigma per block, noise 1; the effect adds g.

    ``own``: how the effect's runs scatter: "common" (the same samples, a little scatter of their own), "noisy"
    (the same samples, as much scatter of their own as the samples have), "redeposited" (samples of their own,
    as the packing-density effect has)."""
    loads = np.tile(LOADS, blocks)
    block = np.repeat(np.arange(blocks), len(LOADS))
    truth = 5.0 + 0.7 * loads
    lay = st.Layout(block, np.repeat(np.arange(blocks, dtype=float), 3), loads, (st.TAU,) * loads.size,
                    truth + lab_shift, np.zeros(loads.size))
    J = np.column_stack([np.ones(loads.size), loads])  # d tau / d (a, b): the envelope's intercept and slope
    noise = rng.standard_normal((loads.size, k))
    g = ((loads - 20.0) / 10.0) ** 2  # a curvature: not in J's span
    Y0 = truth[:, None] + noise
    own_noise = rng.standard_normal((loads.size, k))
    Ye = {"common": Y0 + 0.3 * own_noise, "noisy": Y0 + own_noise, "redeposited": truth[:, None] + own_noise}[own]
    return lay, Y0, Ye + probe * g[:, None], J, g


@pytest.mark.parametrize("own", ["common", "noisy", "redeposited"])
def test_screening_statistic_is_chi2_with_one_degree_of_freedom_without_an_effect(own):
    # the effect's runs share the residual's samples: a signature taken as Ye - Y0 carries minus the base's scatter,
    # which alone gave 12 % (noisy, redeposited) false alarms at 5 % before the signature was decorrelated
    rng = np.random.default_rng(1)
    p = []
    for _ in range(300):
        lay, Y0, Ye, J, _ = synthetic(rng, np.zeros(18), own=own)
        p.append(st.profile(Y0, Ye, 1.0, J, lay, -3.0, 3.0, grid=5).p_value)  # the test reads strength 0 only
    alarms = np.mean(np.array(p) < 0.05)
    assert 0.02 <= alarms <= 0.08, alarms  # the test's level is what it says (binomial sd 1.3 %)


@pytest.mark.parametrize("own,power", [("common", 0.9), ("redeposited", 0.8)])
def test_screening_finds_the_effect_and_its_strength(own, power):
    rng = np.random.default_rng(2)
    found = []
    for _ in range(40):
        lay, Y0, Ye, J, g = synthetic(rng, np.zeros(18), probe=2.0, own=own)
        # the lab has 3 x the effect (sim - lab = -3 g): about 2 standard errors per moisture once projected
        lay = st.Layout(lay.block, lay.moisture_pct, lay.load_kpa, lay.feature, lay.lab + 3.0 * g, lay.lab_var)
        prof = st.profile(Y0, Ye, 2.0, J, lay, -6.0, 6.0, grid=121)
        lo, hi, *_ = prof.interval()
        found.append((prof.p_value < 0.01, prof.best, lo <= 3.0 <= hi))
    assert np.mean([f[0] for f in found]) >= power  # a signature from samples of its own is noisier
    assert np.median([f[1] for f in found]) == pytest.approx(3.0, abs=0.3)
    assert np.mean([f[2] for f in found]) >= 0.85  # the 95 % interval covers the truth


def test_the_detectable_strength_is_found_with_the_power_it_states():
    # one probe moves the projected, whitened residual by L standard errors: at strength s the score is normal
    # with mean (s / probe) L, so the strength detectable with 80 % power at level alpha is
    # probe (z_alpha/2 + z_0.8) / L; an effect at that strength must be found about 80 % of the time
    rng = np.random.default_rng(5)
    alpha, probe = 0.05 / 8, 2.0
    lengths = []
    for _ in range(40):
        lay, Y0, Ye, J, _ = synthetic(rng, np.zeros(18), probe=probe)
        lengths.append(float(np.linalg.norm(st.signature_beyond_retuning(Y0, Ye, J, lay))))
    s = st.detectable_strength(float(np.mean(lengths)), probe, alpha, one_sided=False, power=0.8)
    assert s == pytest.approx(probe * (sps.norm.isf(alpha / 2) + sps.norm.ppf(0.8)) / np.mean(lengths))
    found, scores = [], []
    for _ in range(300):
        lay, Y0, Ye, J, g = synthetic(rng, np.zeros(18), probe=probe)
        lay = st.Layout(lay.block, lay.moisture_pct, lay.load_kpa, lay.feature, lay.lab + s * g, lay.lab_var)
        prof = st.profile(Y0, Ye, probe, J, lay, -2 * probe, 2 * probe, grid=5)
        found.append(prof.p_value < alpha)
        scores.append(-prof.score_at_zero)
    assert 0.72 <= np.mean(found) <= 0.88, np.mean(found)  # binomial sd 2.3 %
    assert np.mean(scores) == pytest.approx(s / probe * np.mean(lengths), rel=0.1)


def test_an_effect_that_retuning_absorbs_cannot_be_detected():
    rng = np.random.default_rng(6)
    lay, Y0, _, J, _ = synthetic(rng, np.zeros(18))
    absorbed = Y0 + 2.0 + 0.1 * lay.load_kpa[:, None]  # a shift of the envelope: in J's span
    v = st.signature_beyond_retuning(Y0, absorbed, J, lay)
    assert np.all(v == 0.0)
    assert st.detectable_strength(float(np.linalg.norm(v)), 1.0, 0.05, one_sided=True) == np.inf
    # two effects the screening sees alike: one the other's double plus what re-tuning absorbs
    g = synthetic(rng, np.zeros(18))[4]
    a = st.signature_beyond_retuning(Y0, Y0 + g[:, None], J, lay)
    b = st.signature_beyond_retuning(Y0, Y0 + 2.0 * g[:, None] + 1.0 + 0.05 * lay.load_kpa[:, None], J, lay)
    assert a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) == pytest.approx(1.0, abs=1e-9)
    assert np.linalg.norm(b) == pytest.approx(2.0 * np.linalg.norm(a), rel=1e-9)


def test_fresh_samples_are_read_with_the_scatter_of_the_diagnosis_samples():
    # one fresh sample cannot estimate its own scatter: its standard error comes from the K diagnosis samples'
    # coefficient of variation, applied to its own mean
    lay = st.Layout(np.zeros(3, int), np.zeros(3), np.array(LOADS), (st.TAU,) * 3, np.ones(3), np.zeros(3))
    Y = np.array([[9.0, 11.0], [18.0, 22.0], [27.0, 33.0]])  # cv 0.1414 at every load
    F = np.array([[12.0], [20.0], [35.0]])
    assert np.all(np.isnan(st.residuals(F, lay).se))
    assert st.residuals(F, lay, scatter_of=Y).se == pytest.approx(0.1 * np.sqrt(2) * F[:, 0])


def _refit(model: str, in_chi2: float, fresh_chi2: float | None) -> dict:
    def fit(x2):
        return {"tau_kpa": [10.0 + np.sqrt(x2 / 3.0)] * 3, "se": [1.0] * 3, "deviance": x2, "mean_error_pct": 1.0}
    return {"model": model, "in_sample": fit(in_chi2), "fresh": None if fresh_chi2 is None else fit(fresh_chi2)}


@pytest.mark.parametrize("fresh,named", [(None, "a"), (30.0, "a"), (45.0, None), (60.0, None)])
def test_a_refit_gain_that_the_fresh_samples_do_not_repeat_names_nothing(fresh, named):
    from calib.diagnose import analysis

    lay = st.Layout(np.zeros(3, int), np.zeros(3), np.array(LOADS), (st.TAU,) * 3, np.full(3, 10.0), np.zeros(3))
    ranking = [{"effect": "a", "significant": True, "score_stat": 12.0, "p": 0.0005, "strength": 1.0, "unit": "on",
                "interval": [0.5, 1.5]}]
    # the base model's refit: X2 50 in sample and on the fresh samples; the effect's: 30 in sample (a gain of 20)
    refits = [_refit("base", 50.0, None if fresh is None else 45.0), _refit("a", 30.0, fresh)]
    effect, confirmed, alike, why = analysis.answer(ranking, refits, lay, 0.05 / 8)
    assert alike == []
    assert effect == named and confirmed is (named is not None)
    assert refits[1]["chi2_gain"] == pytest.approx(20.0)
    if fresh is not None:
        assert refits[1]["fresh_chi2_gain"] == pytest.approx(45.0 - fresh)
    if named is None:
        assert why.startswith("no effect confirmed")


@pytest.mark.parametrize("b_in,b_fresh,alike", [
    (26.5, 42.0, ["b"]),  # b's in-sample gain 23.5 within 3.84 of a's 25
    (35.0, 36.0, ["b"]),  # b gains less in sample (15 against 25) but more on the fresh samples (9 against 7)
    (35.0, 42.0, []),  # a beats b by 10 in sample and by 4 on the fresh samples: told apart
    (35.0, 46.0, []),  # b's refit is vetoed by the fresh samples (it raises X2 there): not a confirmed rival
])
def test_two_confirmed_candidates_that_fit_alike_are_reported_as_not_told_apart(b_in, b_fresh, alike):
    from calib.diagnose import analysis

    lay = st.Layout(np.zeros(3, int), np.zeros(3), np.array(LOADS), (st.TAU,) * 3, np.full(3, 10.0), np.zeros(3))
    ranking = [{"effect": e, "significant": True, "score_stat": 12.0, "p": 0.0005, "strength": 1.0, "unit": "on",
                "interval": [0.5, 1.5]} for e in ("a", "b")]
    # the base model's refit: X2 50 in sample, 45 on the fresh samples; a's: 25 (a gain of 25) and 38 (7)
    refits = [_refit("base", 50.0, 45.0), _refit("a", 25.0, 38.0), _refit("b", b_in, b_fresh)]
    effect, confirmed, got, why = analysis.answer(ranking, refits, lay, 0.05 / 8)
    assert effect == "a" and confirmed is True
    assert got == alike
    assert ("not told apart from b" in why) is bool(alike)


def test_two_rivals_far_apart_differ_by_chance_by_twice_their_distance():
    # Vuong's statistic in closed form: y = lab + noise, two fits m_a, m_b; X2_b - X2_a has the standard deviation
    # 2 |m_a - m_b| where both are equally far from the truth. Checked on draws, and on two rivals whose X2 differ
    # by 4.75 (beyond CONFIRM_GAIN) at a distance of 6.4 standard errors: not told apart.
    from calib.diagnose import analysis

    lay = st.Layout(np.zeros(3, int), np.zeros(3), np.array(LOADS), (st.TAU,) * 3, np.full(3, 10.0), np.zeros(3))

    def fit(offsets):
        return {"tau_kpa": list(10.0 + np.asarray(offsets, float)), "se": [1.0] * 3}

    a, b = fit([2.0, -2.0, 0.0]), fit([-2.5, 2.5, 0.5])
    diff, sd = analysis.rival_difference(a, b, lay)
    assert diff == pytest.approx(12.75 - 8.0) and sd == pytest.approx(2.0 * np.sqrt(4.5 ** 2 + 4.5 ** 2 + 0.5 ** 2))
    rng = np.random.default_rng(5)
    truth_a, truth_b = np.array([1.0, -1.0, 0.0]), np.array([-1.0, 1.0, 0.0])  # the truth halfway: 10 + 0
    diffs = []
    for _ in range(4000):
        y = rng.standard_normal(3)
        diffs.append(np.sum((y - truth_b) ** 2) - np.sum((y - truth_a) ** 2))
    assert np.mean(diffs) == pytest.approx(0.0, abs=0.15)
    assert np.std(diffs) == pytest.approx(analysis.rival_difference(fit(truth_a), fit(truth_b), lay)[1], rel=0.05)
    base = {"model": "base", "in_sample": {"tau_kpa": [17.0] * 3, "se": [1.0] * 3, "deviance": 147.0, "mean_error_pct": 70.0},
            "fresh": None}
    refits = [base, {"model": "a", "in_sample": dict(a, deviance=8.0, mean_error_pct=1.0), "fresh": None},
              {"model": "b", "in_sample": dict(b, deviance=12.75, mean_error_pct=1.0), "fresh": None}]
    ranking = [{"effect": e, "significant": True, "score_stat": 12.0, "p": 0.0005, "strength": 1.0, "unit": "on",
                "interval": [0.5, 1.5]} for e in ("a", "b")]
    effect, confirmed, alike, why = analysis.answer(ranking, refits, lay, 0.05 / 8)
    assert effect == "a" and alike == ["b"], why
    # gains are measured against the base model on each pair's own yardstick: b, whose runs scatter three times as
    # much, gains 28.5 against a's 145, yet compared directly the two fit alike (X2 0.4 against 0.9)
    a2 = {"tau_kpa": [11.0, 9.0, 10.0], "se": [1.0] * 3, "deviance": 2.0, "mean_error_pct": 1.0}
    b2 = {"tau_kpa": [11.5, 8.5, 10.0], "se": [3.0] * 3, "deviance": 4.5, "mean_error_pct": 1.0}
    refits = [{"model": "base", "in_sample": {"tau_kpa": [17.0] * 3, "se": [1.0] * 3, "deviance": 147.0,
                                              "mean_error_pct": 70.0}, "fresh": None},
              {"model": "a", "in_sample": a2, "fresh": None}, {"model": "b", "in_sample": b2, "fresh": None}]
    effect, confirmed, alike, why = analysis.answer(ranking, refits, lay, 0.05 / 8)
    assert refits[1]["chi2_gain"] == pytest.approx(145.0) and refits[2]["chi2_gain"] == pytest.approx(28.5)
    assert effect == "a" and alike == ["b"], why


@pytest.mark.parametrize("in_chi2,every,named", [(30.0, False, None), (30.0, True, "a"), (44.0, True, None)])
def test_with_every_candidate_refitted_the_refit_alone_names_at_the_bonferroni_price(in_chi2, every, named):
    # a candidate the screening did not find significant: named only where every candidate is refitted, and then
    # only for an X2 gain beyond chi-square 1's point at the screening's level (0.05 / 8: 7.48), not 3.84
    from calib.diagnose import analysis

    lay = st.Layout(np.zeros(3, int), np.zeros(3), np.array(LOADS), (st.TAU,) * 3, np.full(3, 10.0), np.zeros(3))
    ranking = [{"effect": "a", "significant": False, "score_stat": 2.0, "p": 0.08, "strength": 1.0, "unit": "on",
                "interval": [0.0, 1.5]}]
    refits = [_refit("base", 50.0, 45.0), _refit("a", in_chi2, 40.0)]
    effect, confirmed, alike, why = analysis.answer(ranking, refits, lay, 0.05 / 8, every=every)
    assert alike == []
    assert effect == named, why
    assert confirmed is (True if named else (False if every else None))


def test_a_switch_is_not_significant_for_a_gap_that_asks_for_it_with_the_wrong_sign():
    # a switch's strength runs from 0 (off) up: the test is one-sided; a gap of the opposite sign is not explained
    rng = np.random.default_rng(4)
    wrong, right, null = [], [], []
    for _ in range(200):
        lay, Y0, Ye, J, g = synthetic(rng, np.zeros(18))
        null.append(st.profile(Y0, Ye, 1.0, J, lay, 0.0, 2.0, grid=5).p_value)
        for sign, out in ((-1.0, wrong), (1.0, right)):
            shifted = st.Layout(lay.block, lay.moisture_pct, lay.load_kpa, lay.feature, lay.lab + sign * 1.5 * g, lay.lab_var)
            out.append(st.profile(Y0, Ye, 1.0, J, shifted, 0.0, 2.0, grid=5).p_value)
    assert 0.02 <= np.mean(np.array(null) < 0.05) <= 0.09  # one-sided, still its level
    assert np.mean(np.array(right) < 0.01) >= 0.9
    assert np.mean(np.array(wrong) < 0.05) == 0.0


def test_the_residual_that_retuning_absorbs_is_projected_away():
    rng = np.random.default_rng(3)
    lay, Y0, _, J, _ = synthetic(rng, np.zeros(18))
    shifted = st.Layout(lay.block, lay.moisture_pct, lay.load_kpa, lay.feature, lay.lab + 2.0 + 0.1 * lay.load_kpa,
                        lay.lab_var)
    assert st.chi2(Y0, J, shifted)[0] == pytest.approx(st.chi2(Y0, J, lay)[0], rel=1e-9)
    assert st.chi2(Y0, J, lay)[1] == 6 * (3 - 2)


def test_pooled_variance_is_a_common_coefficient_of_variation_for_tau():
    lay = st.Layout(np.zeros(3, int), np.zeros(3), np.array(LOADS), (st.TAU,) * 3, np.ones(3), np.zeros(3))
    Y = np.array([[9.0, 11.0], [18.0, 22.0], [27.0, 33.0]])  # cv 0.1414 at every load
    assert st.pooled_variance(Y, lay) == pytest.approx((0.1 * np.sqrt(2) * Y.mean(axis=1)) ** 2)


def test_a_lab_test_with_repeats_is_described_as_the_mean_of_its_curves_and_scatters_like_that_many_samples():
    """Like with like: the simulated side averages each run's shape over samples, so the lab side averages each
    repeat's shape, not the shape of the mean curve; a test of n repeats scatters like the mean of n samples."""
    from types import SimpleNamespace

    from calib.diagnose.analysis import layout
    from calib.lab import LabPoint, MoistureCase
    from calib.lab_curves import LabCurve

    h = np.linspace(0.0, 6.0, 61)
    def curve(peak_mm: float, label: str | None) -> LabCurve:
        tau = np.interp(h, [0.0, peak_mm, peak_mm + 1.0, 6.0], [0.0, 10.0, 8.0, 8.0])
        return LabCurve(18.7, 11.96, h, tau, None, 10.0, "c.csv", replicate=label)

    repeats = (curve(1.0, "1"), curve(3.0, "2"))
    case = MoistureCase(18.7, 1393, 41.6, 4.8e-6, (LabPoint(11.96, 10.0, curves=repeats),
                                                    LabPoint(19.61, 10.0, curves=(curve(2.0, None),))))
    d = SimpleNamespace(cases=[case], opts=SimpleNamespace(lab_cv_pct=0.0, lab_samples=1.0))
    lay = layout(d, shear_distance_mm=6.0)
    at = {(l, f): i for i, (l, f) in enumerate(zip(lay.load_kpa, lay.feature))}
    # each repeat peaks at its place and drops by 20 %: the mean of the shapes; the mean curve peaks lower (9 kPa
    # at 1 and 3 mm between two ramps), drops less and elsewhere
    assert lay.lab[at[(11.96, "displacement_at_peak_mm")]] == pytest.approx(2.0, abs=1e-12)
    assert lay.lab[at[(11.96, "post_peak_drop")]] == pytest.approx(0.2, abs=1e-12)
    mean_curve = np.mean([c.shear_stress_kpa for c in repeats], axis=0)
    assert 1.0 - mean_curve[-1] / mean_curve.max() < 0.15
    assert lay.lab_samples[at[(11.96, st.TAU)]] == 2.0 and lay.lab_samples[at[(11.96, "post_peak_drop")]] == 2.0
    assert lay.lab_samples[at[(19.61, st.TAU)]] == 1.0  # one curve: the option's number
    # the residual's standard error carries the lab's share: var / n_lab
    Y = np.tile(np.array([0.0, 2.0, 4.0, 6.0]), (lay.size, 1))
    var1 = st.pooled_variance(Y, lay)
    res = st.residuals(Y, lay)
    np.testing.assert_allclose(res.se ** 2, var1 / 4 + var1 / lay.lab_samples, rtol=1e-12)


def test_bounded_step_stays_inside_the_range():
    lay = st.Layout(np.zeros(3, int), np.zeros(3), np.array(LOADS), (st.TAU,) * 3, np.zeros(3), np.zeros(3))
    J = np.column_stack([np.ones(3), np.array(LOADS)])
    r = np.array([10.0, 10.0, 10.0])  # cancelled by an intercept step of -10
    free = st.linear_step(r, np.ones(3), J, lay)
    assert free[0] == pytest.approx([-10.0, 0.0], abs=1e-9)
    bounded = st.linear_step(r, np.ones(3), J, lay, lower=np.array([[-4.0, -1.0]]), upper=np.array([[1.0, 1.0]]))
    assert bounded[0, 0] >= -4.0 - 1e-9 and bounded[0, 1] <= 1.0 + 1e-9
    assert abs(bounded[0, 0] + 4.0) < 1e-6  # at the bound, the slope does what it can
    assert bounded[0, 1] < 0


def test_the_secant_update_answers_the_step_taken_and_keeps_the_other_directions():
    from calib.diagnose.analysis import secant_update

    rng = np.random.default_rng(4)
    loads = np.tile(LOADS, 2)
    lay = st.Layout(np.repeat(np.arange(2), 3), np.repeat([1.0, 2.0], 3), loads, (st.TAU,) * 6, loads, np.zeros(6))
    J = rng.standard_normal((6, 2))
    dx = np.array([[0.3, -0.05], [0.0, 0.0]])  # the second moisture did not move
    scale = np.array([[0.4, 0.045], [0.4, 0.045]])
    dy = rng.standard_normal(6)
    new = secant_update(J, dx, dy, lay, scale)
    assert new[:3] @ dx[0] == pytest.approx(dy[:3])  # the step's change, exactly
    other = np.array([dx[0, 1] / scale[0, 1] ** 2, -dx[0, 0] / scale[0, 0] ** 2])  # orthogonal in the scaled metric
    assert new[:3] @ other == pytest.approx(J[:3] @ other)
    assert np.array_equal(new[3:], J[3:])


def test_the_search_judges_a_point_by_its_moistures_x2_with_a_fixed_yardstick():
    from calib.diagnose import search

    lay = st.Layout(np.repeat([0, 1], 3), np.repeat([11.2, 28.2], 3), np.tile(LOADS, 2), (st.TAU,) * 6,
                    np.array([10.0, 12.0, 14.0, 20.0, 22.0, 24.0]), np.zeros(6))
    Y = np.array([[11.0, 11.0], [12.0, 12.0], [13.0, 15.0], [20.0, 20.0], [22.0, 22.0], [24.0, np.nan]])
    se = np.full(6, 0.5)
    x2 = search.block_chi2(Y, lay, se)
    assert x2[0] == pytest.approx((1.0 / 0.5) ** 2 + 0.0 + 0.0)  # the means 11, 12, 14 against 10, 12, 14
    assert x2[1] == pytest.approx(0.0)  # a point with one sample of two: its mean is told
    Y[5] = np.nan
    assert np.isnan(search.block_chi2(Y, lay, se)[1])  # a point without a run: the moisture is not judged
    cases = [type("Case", (), {"moisture_pct": m})() for m in (11.2, 28.2)]
    p1 = {11.2: {"cohesion_pa": 1e4, "eta": 0.1}, 28.2: {"cohesion_pa": 2e4, "eta": 0.2}}
    p2 = {11.2: {"cohesion_pa": 3e4, "eta": 0.1}, 28.2: {"cohesion_pa": 2e4, "eta": 0.2}}
    good = np.array([[10.0, 10.0], [12.0, 12.0], [14.0, 14.0], [20.0, 20.0], [22.0, 22.0], [24.0, 24.0]])
    points = search.told([(Y, p1), (good, p2), (good, p1)], cases, ["cohesion_pa", "eta"], lay, se)
    assert [q.values for q in points[0]] == [(1e4, 0.1), (3e4, 0.1)]  # p1 once: a point told twice is told once
    assert [q.values for q in points[1]] == [(2e4, 0.2)]  # 28.2 %: incomplete in the first set, then p2 (= p1)
    assert points[0][0].tau_kpa == (11.0, 12.0, 14.0) and points[0][0].tau_se_kpa[2] == pytest.approx(1.0)
    best = search.best(cases, ["cohesion_pa", "eta"], points, p1)
    assert best[11.2]["cohesion_pa"] == 3e4 and best[28.2] == p1[28.2]


def test_the_shifted_starts_keep_per_moisture_the_set_nearer_the_lab_on_one_yardstick():
    from calib.diagnose import shift

    lab = np.array([10.0, 12.0, 14.0, 20.0, 22.0, 24.0])
    lay = st.Layout(np.repeat([0, 1], 3), np.repeat([11.2, 28.2], 3), np.tile(LOADS, 2), (st.TAU,) * 6, lab,
                    np.zeros(6))
    rng = np.random.default_rng(3)
    noise = rng.standard_normal((6, 4))
    noise -= noise.mean(axis=1, keepdims=True)  # every set's mean is exactly its offset from the lab
    off1 = np.array([1.0, 1.0, 1.0, 0.3, 0.3, 0.3])  # misses at 11.2 %, nearly right at 28.2 %
    off2 = np.array([0.2, -0.2, 0.0, 1.5, 1.5, 1.5])  # the other way round
    cases = [type("Case", (), {"moisture_pct": m})() for m in (11.2, 28.2)]
    p = [{11.2: {"eta": e}, 28.2: {"eta": e + 0.01}} for e in (0.1, 0.2, 0.3)]
    sets = [((lab + off1)[:, None] + noise, p[0]), ((lab + off2)[:, None] + 0.5 * noise, p[1])]
    kept, took = shift.keep_lowest(cases, lay, sets)
    assert took == [1, 0] and kept == {11.2: p[1][11.2], 28.2: p[0][28.2]}
    # one yardstick for both: a set that misses a little less is better though it scatters a tenth as much (its
    # own standard errors would make its X2 many times the first's), and one that misses a little more is not
    for scale, kept in ((0.95, 1), (1.05, 0)):
        tight = ((lab + scale * off1)[:, None] + 0.1 * noise, p[2])
        assert shift.keep_lowest(cases, lay, [sets[0], tight])[1] == [kept, kept]
    # nor one with a point missing
    holed = sets[1][0].copy()
    holed[0] = np.nan
    assert shift.keep_lowest(cases, lay, [sets[0], (holed, p[1])])[1] == [0, 0]
    x_a, x_b = shift._pair_x2(st.residuals(sets[0][0], lay), st.residuals(sets[1][0], lay), lay, lay.blocks[0])
    se = np.sqrt((st.residuals(sets[0][0], lay).se[:3] ** 2 + st.residuals(sets[1][0], lay).se[:3] ** 2) / 2)
    assert x_a == pytest.approx(float(np.sum((off1[:3] / se) ** 2)))
    assert x_b == pytest.approx(float(np.sum((off2[:3] / se) ** 2)))


def test_a_surrogate_told_at_most_some_rows_is_told_every_moistures_groups_in_turn():
    from calib.diagnose import search

    each = [[["a1", "a1'"], ["a2", "a2'"], ["a3", "a3'"]], [["b1", "b1'"]], []]
    assert search.in_turn(each) == ["a1", "a1'", "b1", "b1'", "a2", "a2'", "a3", "a3'"]
    assert search.in_turn([]) == []


def test_the_search_shares_one_strength_across_moistures_and_profiles_it():
    """A strength effect's strength is one for every moisture: the search keeps the strength whose moistures'
    best points fit best together, even where one moisture alone would take another; a point's X2 relaxed along the
    sensitivities keeps only what re-tuning cannot remove."""
    from calib.diagnose import search

    def pt(values, x2, strength):
        return search.Point(values, x2, (1.0,), (0.1,), strength)

    cases = [type("Case", (), {"moisture_pct": m})() for m in (11.2, 28.2)]
    p0 = {11.2: {"cohesion_pa": 1e3, "eta": 0.0}, 28.2: {"cohesion_pa": 1e3, "eta": 0.0}}
    points = [[pt((1e4, 0.1), 5.0, -10.0), pt((2e4, 0.1), 1.0, -20.0), pt((5e4, 0.1), 0.5, 7.0)],
              [pt((1e4, 0.2), 1.0, -10.0), pt((3e4, 0.2), 9.0, -20.0), pt((4e4, 0.2), 2.0, -10.0)]]
    # 7 deg ran at 11.2 % only: not a strength of every moisture, not profiled
    assert search.strength_profile(points) == [(-20.0, 10.0), (-10.0, 6.0)]
    assert search.shared_strength(points, 0.0) == (-10.0, 6.0)
    best = search.best(cases, ["cohesion_pa", "eta"], points, p0, -10.0)
    assert best[11.2]["cohesion_pa"] == 1e4 and best[28.2]["cohesion_pa"] == 1e4  # each moisture's best at -10
    assert search.shared_strength([[], []], 3.0) == (3.0, None)  # nothing told: the fallback
    # a point's X2 relaxed along the sensitivities: a residual along J's span costs nothing, one off it does
    lay1 = st.Layout(np.zeros(3, int), np.full(3, 11.2), np.array(LOADS), (st.TAU,) * 3, np.full(3, 10.0), np.zeros(3))
    J = np.column_stack([np.ones(3), np.array(LOADS)])
    along = search.Point((1e4, 0.1), 50.0, (1.0,), (0.1,), 0.0, tuple(0.5 + 0.1 * np.array(LOADS)))
    off = search.Point((1e4, 0.1), 50.0, (1.0,), (0.1,), 0.0, (0.0, 1.0, 0.0))
    (x_along, x_off), = search.relaxed([[along, off]], lay1, np.full(3, 0.5), J)
    assert x_along == pytest.approx(0.0, abs=1e-9) and x_off > 0.5
    # the same parameters at two strengths are two points
    lay = st.Layout(np.repeat([0, 1], 3), np.repeat([11.2, 28.2], 3), np.tile(LOADS, 2), (st.TAU,) * 6,
                    np.array([10.0, 12.0, 14.0, 20.0, 22.0, 24.0]), np.zeros(6))
    Y = np.array([[10.0, 10.5], [12.0, 12.5], [14.0, 14.5], [20.0, 20.5], [22.0, 22.5], [24.0, 24.5]])
    told = search.told([(Y, p0, -15.0), (Y, p0, 5.0), (Y, p0, 5.0)], cases, ["cohesion_pa", "eta"], lay,
                       np.full(6, 0.5))
    assert [q.strength for q in told[0]] == [-15.0, 5.0] and [q.strength for q in told[1]] == [-15.0, 5.0]
    # the spread's strengths: one in each third of the range
    s3 = search.spread_strengths(-40.0, 30.0, 7)
    assert sorted(int((v + 40.0) // (70.0 / 3)) for v in s3) == [0, 1, 2]


def test_the_profiled_interval_of_a_quadratic_profile_is_its_closed_form():
    """X2(s) = X2min + ((s - s0) / sd)^2 is the profile of a strength estimated at s0 with standard error sd (a
    model linear in its parameters): its 95 % interval is s0 +- 1.96 sd, cut by the range's ends. The fitted
    parabola gives it from any three tried strengths or more, whichever they are; the profile steps go to the ends
    where nothing near them was tried."""
    from calib.diagnose import search

    s0, sd, rng_, dof = 2.0, 0.7, (0.0, 10.0), 10
    z = float(np.sqrt(search.CHI2_95))

    def prof(strengths, noise=()):
        return [(float(s), 30.0 + ((s - s0) / sd) ** 2 + (noise[i] if noise else 0.0))
                for i, s in enumerate(sorted(strengths))]

    for tried in ([s0, 0.5, 4.9], [0.0, 1.5, 2.5, 9.0], [3.0, 6.0, 8.0], [0.2, 1.6, 2.3, 3.0, 5.0]):
        assert search.profile_interval(prof(tried), rng_, dof) == pytest.approx((s0 - z * sd, s0 + z * sd, False, False))
    # the lowest beyond the range: the interval runs from the range's end to where the profile is 3.84 above it
    lo, hi, lo_end, hi_end = search.profile_interval(prof([3.0, 4.0, 5.0]), (2.5, 10.0), dof)
    assert (lo, lo_end, hi_end) == (2.5, True, False) and hi == pytest.approx(s0 + np.hypot(0.5 / sd, z) * sd)
    # widened to hold the strength reported; fewer than three strengths: the whole range
    assert search.profile_interval(prof([1.0, 2.0, 3.0]), rng_, dof, keep=5.0)[1] == 5.0
    assert search.profile_interval(prof([s0, 3.0]), rng_, dof) == (0.0, 10.0, True, True)
    # a point's X2 scatters by several units: read from the fit, a jagged profile keeps its width (the noise here
    # shifts the fitted ends by under 0.3 sd, where the tried neighbours alone would give any width)
    jag = prof(np.linspace(0.0, 5.0, 11), noise=[3.0, -2.0, 4.0, -3.0, 2.5, -2.5, 3.5, -1.5, 2.0, -3.5, 1.0])
    lo, hi, _, _ = search.profile_interval(jag, rng_, dof)
    assert abs(lo - (s0 - z * sd)) < 0.3 * sd and abs(hi - (s0 + z * sd)) < 0.3 * sd
    # the steps: both ends, where no strength near them was tried; none once they were; from two strengths,
    # PROFILE_STEP out from the best on either side
    assert search.profile_probes(prof([0.0, s0, 9.0]), rng_, dof) == pytest.approx([s0 - z * sd, s0 + z * sd])
    assert search.profile_probes(prof([0.0, s0, 9.0, s0 - z * sd + 0.1, s0 + z * sd - 0.1]), rng_, dof) == []
    assert search.profile_probes(prof([s0, 3.0]), rng_, dof) == pytest.approx([0.0, s0 + 2.5])  # cut by the range


# --------------------------------------------------------------------------- twins of the analytic double


def lab_tau(moisture: float, load: float, delta_deg: float, moments_unbonded: bool = False) -> float:
    c, eta = TRUE[moisture]
    taus = [fakes.analytic_tau_kpa(load, c, eta, moments_unbonded) + fakes.wall_friction_shift_kpa(load, delta_deg)
            + NOISE_KPA * fakes.sample_offset(7_000_000 + j, load) for j in range(LAB_SAMPLES)]
    return float(np.mean(taus))


def twin_doc(delta_deg: float, budget: int = 8, moments_unbonded: bool = False) -> dict:
    return {
        "name": "twin",
        "material": {"diameter_mm": 1.8, "diameter_std_mm": 0.1, "young_pa": 20e6, "stiffness_ratio": 0.2},
        "lab": {"moistures": [
            {"moisture_pct": m, "particle_density_kg_m3": rho, "particle_friction_angle_deg": phi, "timestep_us": dt,
             "points": [{"normal_stress_kpa": s, "tau_kpa": round(lab_tau(m, s, delta_deg, moments_unbonded), 6)}
                        for s in LOADS]}
            for m, (rho, phi, dt) in CASES.items()]},
        "parameters": {"cohesion_pa": {"low": 1e3, "high": 1e6, "scale": "log"}, "eta": {"low": 0.0, "high": 0.3}},
        "optimizer": {"initial_points": 4, "budget": budget, "seed": 3, "batch_size": 1},
        "backend": {"name": "analytic", "fidelity": "smoke", "options": {"seed_noise_kpa": NOISE_KPA}},
        "executor": {"kind": "local", "workers": 2},
        "storage": "sqlite:///twin.db",
    }


def calibrated_twin(tmp_path, delta_deg: float, moments_unbonded: bool = False):
    study = study_from_dict(twin_doc(delta_deg, moments_unbonded=moments_unbonded), base_dir=tmp_path, source="twin.yaml")
    run_study(study, executor=fakes.InlineExecutor(slots=2))
    return study


@pytest.mark.usefixtures("analytic_backend")
def test_a_twin_with_wall_friction_is_diagnosed_with_its_strength_and_the_gap_shrinks(tmp_path, monkeypatch):
    study = calibrated_twin(tmp_path, -15.0)
    res = diagnose_study(study, Options(replicates=4, lab_samples=LAB_SAMPLES), tmp_path / "d",
                         executor=fakes.InlineExecutor(slots=2), say=lambda m: None)
    assert res["answer"]["effect"] == "wall_friction"
    top = res["ranking"][0]
    assert top["effect"] == "wall_friction" and top["significant"]
    assert top["strength"] == pytest.approx(-15.0, rel=0.5)
    lo, hi = top["interval"]
    assert lo < top["strength"] < hi
    # bond re-formation only shifts tau by 1 kPa at every load: re-tuning absorbs it, it explains nothing
    rest = {r["effect"]: r for r in res["ranking"]}
    assert not rest["bond_reformation"]["significant"]
    fits = {f["model"]: f for f in res["refits"]}
    before, after = fits["base"]["in_sample"]["mean_error_pct"], fits["wall_friction"]["in_sample"]["mean_error_pct"]
    assert after < 0.4 * before  # the gap shrinks by more than 60 %
    assert fits["wall_friction"]["fresh"]["mean_error_pct"] < 0.4 * fits["base"]["fresh"]["mean_error_pct"]
    assert fits["wall_friction"]["leave_one_load_out"]["mean_abs_error_pct"] < fits["base"]["leave_one_load_out"]["mean_abs_error_pct"]
    assert res["answer"]["confirmed"] is True and fits["wall_friction"]["chi2_gain"] > 3.84
    saved = json.loads((tmp_path / "d" / "diagnosis.json").read_text())
    assert saved["answer"]["effect"] == "wall_friction"
    assert {p.split("/")[-1] for p in res["files"]} == {"diagnosis.json", "residuals.png", "envelopes.png", "signatures.png"}
    # the refit confirms: a screening winner whose refit does not pay for its strength is not named (the same
    # stored runs, the price raised beyond the refit's gain)
    import calib.diagnose.analysis as analysis

    monkeypatch.setattr(analysis, "CONFIRM_GAIN", fits["wall_friction"]["chi2_gain"] + 1.0)
    again = diagnose_study(study, Options(replicates=4, lab_samples=LAB_SAMPLES), tmp_path / "d2",
                           executor=fakes.InlineExecutor(slots=2), say=lambda m: None)
    assert again["answer"]["effect"] is None and again["answer"]["confirmed"] is False
    assert again["answer"]["screened"] == "wall_friction" and again["ranking"][0]["significant"]
    assert again["answer"]["why"].startswith("no effect confirmed: the screening's best, wall_friction")


@pytest.mark.usefixtures("analytic_backend")
def test_a_switch_is_refitted_with_its_own_sensitivities(tmp_path):
    """Moments on unbonded contacts double how the slope answers eta: the base model calibrates eta about
    twice too high, and a refit step with the base model's sensitivities takes it to 0 (the range's end).
    With the switch's own sensitivities, updated by each step's secant, three steps land at the twin's eta
    and close the gap (the first alone stops near 0.15 where the twin has 0.12: tan phi is convex).

    (The double's switch also bends the envelope as wall friction does, so that only this switch is
    screened here: with tau alone the two cannot be told apart.)"""
    study = calibrated_twin(tmp_path, 0.0, moments_unbonded=True)
    res = diagnose_study(study, Options(effects=("rolling_resistance_unbonded",), replicates=4, budget=3,
                                        lab_samples=LAB_SAMPLES), tmp_path / "d",
                         executor=fakes.InlineExecutor(slots=2), say=lambda m: None)
    assert res["ranking"][0]["effect"] == "rolling_resistance_unbonded" and res["ranking"][0]["significant"]
    fits = {f["model"]: f for f in res["refits"]}
    fit = fits["rolling_resistance_unbonded"]
    for m, (c, eta) in TRUE.items():
        assert fits["base"]["params"][str(m)]["eta"] > 1.4 * eta  # the base model's eta absorbs the switch
        assert fit["params"][str(m)]["eta"] == pytest.approx(eta, abs=0.008)
    assert fit["in_sample"]["mean_error_pct"] < 0.4 * fits["base"]["in_sample"]["mean_error_pct"]
    assert res["answer"]["effect"] == "rolling_resistance_unbonded" and res["answer"]["confirmed"] is True
    with TrialStore(study.storage_url, create=False) as store:
        labels = {r.label for r in store.diagnosis_runs(store.find_study("twin").id)}
    assert {"dc:rolling_resistance_unbonded:cohesion_pa", "dc:rolling_resistance_unbonded:eta"} <= labels


@pytest.mark.usefixtures("analytic_backend")
def test_the_search_recalibrates_a_switch_that_one_step_leaves_short(tmp_path):
    """One Gauss-Newton step with the switch's own sensitivities stops near eta 0.15 where the twin has 0.12
    (the test above); the search from the switch's runs so far lands at the twin's eta, and the base model is
    searched the same number of rounds from its own runs."""
    study = calibrated_twin(tmp_path, 0.0, moments_unbonded=True)
    res = diagnose_study(study, Options(effects=("rolling_resistance_unbonded",), replicates=4, budget=1, search=5,
                                        lab_samples=LAB_SAMPLES), tmp_path / "d",
                         executor=fakes.InlineExecutor(slots=2), say=lambda m: None)
    fits = {f["model"]: f for f in res["refits"]}
    fit = fits["rolling_resistance_unbonded"]
    assert fit["label"] == "refit:rolling_resistance_unbonded:best" and fits["base"]["label"] == "refit:base:best"
    for m, (c, eta) in TRUE.items():
        assert fit["params"][str(m)]["eta"] == pytest.approx(eta, abs=0.01)
    assert fit["in_sample"]["mean_error_pct"] < 0.4 * fits["base"]["in_sample"]["mean_error_pct"]
    assert fit["fresh"] is not None and fits["base"]["fresh"] is not None  # the best points ran on the fresh samples
    assert res["answer"]["effect"] == "rolling_resistance_unbonded" and res["answer"]["confirmed"] is True
    with TrialStore(study.storage_url, create=False) as store:
        labels = {r.label for r in store.diagnosis_runs(store.find_study("twin").id)}
    for model in ("base", "rolling_resistance_unbonded"):
        assert {f"search:{model}:{r}" for r in range(1, 6)} <= labels


@pytest.mark.usefixtures("analytic_backend")
def test_the_shifted_starts_take_a_switch_nearer_than_one_step_with_the_calibrations_own_trials(tmp_path):
    """One Gauss-Newton step with the switch's own sensitivities stops short of the twin's eta (the test above).
    The shifted starts move every moisture's eta by what the calibration's trials say the base model needs to
    make up the switch's shift of tau at that step's point, twice: each moisture keeps the best of the three points,
    and the kept ones lie nearer the twin's eta than the step's; the base model gets its own starts."""
    study = calibrated_twin(tmp_path, 0.0, moments_unbonded=True)
    opts = dict(effects=("rolling_resistance_unbonded",), replicates=4, budget=1, lab_samples=LAB_SAMPLES)
    step = diagnose_study(study, Options(**opts), tmp_path / "d", executor=fakes.InlineExecutor(slots=2),
                          say=lambda m: None)
    res = diagnose_study(study, Options(**opts, shift=True), tmp_path / "d2", executor=fakes.InlineExecutor(slots=2),
                         say=lambda m: None)
    one = {f["model"]: f for f in step["refits"]}["rolling_resistance_unbonded"]
    fits = {f["model"]: f for f in res["refits"]}
    fit = fits["rolling_resistance_unbonded"]
    assert fit["label"] == "refit:rolling_resistance_unbonded:shift" and set(fit["shifted"].values()) - {0}
    for m, (c, eta) in TRUE.items():
        assert abs(fit["params"][str(m)]["eta"] - eta) <= abs(one["params"][str(m)]["eta"] - eta)
    assert sum(abs(fit["params"][str(m)]["eta"] - eta) for m, (c, eta) in TRUE.items()) < 0.6 * sum(
        abs(one["params"][str(m)]["eta"] - eta) for m, (c, eta) in TRUE.items())
    assert fit["in_sample"]["mean_error_pct"] < one["in_sample"]["mean_error_pct"]
    assert fit["fresh"] is not None  # the kept points ran on the fresh samples
    assert "shifted" in fits["base"]
    with TrialStore(study.storage_url, create=False) as store:
        labels = {r.label for r in store.diagnosis_runs(store.find_study("twin").id)}
    assert {"shift:rolling_resistance_unbonded:1", "shift:rolling_resistance_unbonded:2", "shift:base:1"} <= labels


def test_a_separating_test_buys_the_x2_of_its_difference_against_the_scatter_it_would_have():
    from calib.diagnose import separate

    assert separate.candidate_loads([11.96, 19.61, 29.42]) == [5.98, 44.13, 58.84]
    rng = np.random.default_rng(5)
    common = rng.standard_normal(6)  # the samples' own offsets, the same for both models (common random numbers)
    a = 40.0 + 2.0 * common
    b = a - 3.0 + 0.1 * rng.standard_normal(6)
    s = separate.separation(a, b)
    d = float(np.mean(a - b))
    v1 = (np.var(a, ddof=1) + np.var(b, ddof=1)) / 2
    assert s["difference_kpa"] == pytest.approx(d) and s["difference_beyond_noise"]
    assert s["difference_se_kpa"] == pytest.approx(np.std(a - b, ddof=1) / np.sqrt(6))
    assert s["chi2_one_test"] == pytest.approx(d * d / (v1 + v1 / 6))  # one test scatters like one sample
    n = s["tests_needed"]  # the fewest tests whose X2 reaches 3.84, and one fewer falls short
    assert d * d / (v1 / n + v1 / 6) >= separate.TELL_APART and (n == 1 or d * d / (v1 / (n - 1) + v1 / 6) < 3.84)
    # the lab's own variance is not averaged away by repeats: beyond d^2 / 3.84 no number of tests will do
    assert separate.separation(a, b, lab_var_kpa2=d * d / 3.84)["tests_needed"] is None
    # a difference the samples cannot tell from noise is marked, and loses to one they can
    weak = separate.separation(a, a + 0.01 + 0.5 * np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0]))
    assert weak["difference_kpa"] == pytest.approx(-0.01) and not weak["difference_beyond_noise"]
    rows = [{"chi2_one_test": 50.0, "difference_beyond_noise": False}, {"chi2_one_test": 5.0, "difference_beyond_noise": True}]
    assert separate.best(rows) is rows[1]
    b[:5] = np.nan  # one sample where both ran: no separation
    assert separate.separation(a, b) is None


def test_a_refit_predicts_a_new_load_with_the_variance_of_a_fitted_line():
    """The parameters' share of a separating test's variance is least squares': a model tau = c + L t fitted to
    three loads with one standard error s predicts a fourth load L with the textbook variance
    s^2 (1/n + (L - mean L)^2 / Sxx); two models fitted to the same lab share its noise, so two with the same
    sensitivities differ by nothing from it, and a direction the lab's points do not pin adds nothing."""
    from calib.diagnose import separate

    loads, s = np.array([11.96, 19.61, 29.42]), 1.7
    A = np.column_stack([np.ones(3), loads]) / s  # whitened sensitivities to c and t
    sxx = float(np.sum((loads - loads.mean()) ** 2))
    for new in (5.98, 19.61, 58.84):
        g = np.array([1.0, new])
        want = s * s * (1 / 3 + (new - loads.mean()) ** 2 / sxx)
        assert float(np.sum(separate.parameter_deviation(A, g) ** 2)) == pytest.approx(want)
        assert separate.parameter_variance(A, g, A, np.zeros(2)) == pytest.approx(want)
        assert separate.parameter_variance(A, g, A, g) == pytest.approx(0.0, abs=1e-12)
    # a third parameter the loads cannot tell from c (its column is c's): the prediction's variance is c's alone
    A3 = np.column_stack([A, np.zeros(3)])
    assert separate.parameter_variance(A3, np.array([1.0, 40.0, 5.0]), A3, np.zeros(3)) == pytest.approx(
        s * s * (1 / 3 + (40.0 - loads.mean()) ** 2 / sxx))
    # and the variance lowers what one test buys and raises the tests needed
    rng = np.random.default_rng(3)
    a = 40.0 + 6.0 * rng.standard_normal(6)
    b = a - 8.0
    exact, shaky = separate.separation(a, b), separate.separation(a, b, parameter_var_kpa2=2.0)
    assert shaky["chi2_one_test"] == pytest.approx(64.0 / (exact["sample_sd_kpa"] ** 2 * (1 + 1 / 6) + 2.0))
    assert shaky["chi2_one_test_parameters_exact"] == pytest.approx(exact["chi2_one_test"])
    assert shaky["parameter_sd_kpa"] == pytest.approx(2.0 ** 0.5)
    assert exact["tests_needed"] < shaky["tests_needed"]
    assert separate.separation(a, b, parameter_var_kpa2=64.0 / 3.84)["tests_needed"] is None


def test_a_misplaced_refit_predicts_a_new_load_from_its_best_fit():
    """A refit short of its model's best fit extrapolates from the wrong place: for a model linear in its
    parameters, tau = c + L t at three loads, one more linear step from a misplaced start (st.linear_step on its
    residual) and the sensitivities at a new load predict there what the least-squares line through the lab's
    three points does, from any start; a step the searched range cuts short predicts from where the bound stops."""
    from calib.diagnose import separate

    loads = np.array([11.96, 19.61, 29.42])
    lab = np.array([14.2, 19.9, 25.1])
    lay = st.Layout(np.zeros(3, int), np.full(3, 11.2), loads, (st.TAU,) * 3, lab, np.zeros(3))
    J = np.column_stack([np.ones(3), loads])
    fit = np.polyfit(loads, lab, 1)
    for start in ((0.0, 0.0), (30.0, -0.4), (8.0, 0.6)):
        r = start[0] + loads * start[1] - lab
        step = st.linear_step(r, np.full(3, 1.3), J, lay)[0]
        for new in (5.98, 44.13, 58.84):
            tau = start[0] + new * start[1]
            assert tau + separate.best_fit_shift([1.0, new], step) == pytest.approx(np.polyval(fit, new))
    r = 30.0 - 0.4 * loads - lab
    step = st.linear_step(r, np.full(3, 1.3), J, lay, np.array([[-1.0, -1.0]]), np.array([[1.0, 1.0]]))[0]
    assert np.all(np.abs(step) <= 1.0 + 1e-9)
    assert 30.0 - 0.4 * 58.84 + separate.best_fit_shift([1.0, 58.84], step) == pytest.approx(
        30.0 + step[0] + 58.84 * (-0.4 + step[1]))
    # the separation of the two stepped predictions: the difference moves by the two shifts, on the same variance
    rng = np.random.default_rng(5)
    a = 40.0 + 6.0 * rng.standard_normal(6)
    s = separate.separation(a, a - 8.0, parameter_var_kpa2=2.0, best_shift_kpa=(-3.0, 1.0))
    assert s["difference_best_kpa"] == pytest.approx(8.0 - 4.0)
    assert s["tau_a_best_kpa"] == pytest.approx(s["tau_a_kpa"] - 3.0)
    assert s["chi2_one_test_best"] == pytest.approx(s["chi2_one_test"] * (4.0 / 8.0) ** 2)


@pytest.mark.usefixtures("analytic_backend")
def test_two_effects_not_told_apart_get_the_lab_test_that_would_tell_them_apart(tmp_path):
    """In the double, wall friction bends the envelope like moments on unbonded contacts do (the test above): with
    three refit steps each fits the lab's three loads alike, and the answer says "or". The separating tests run
    both at their refitted points at half the lowest load and 1.5 and 2 times the highest; their difference there
    is the closed form's (the samples' offsets are common and cancel), and the test proposed is the one where
    the two differ most against the scatter a lab test there would have."""
    from calib.diagnose.separate import TELL_APART

    study = calibrated_twin(tmp_path, 0.0, moments_unbonded=True)
    res = diagnose_study(study, Options(effects=("rolling_resistance_unbonded", "wall_friction"), replicates=4,
                                        budget=3, lab_samples=LAB_SAMPLES), tmp_path / "d",
                         executor=fakes.InlineExecutor(slots=2), say=lambda m: None)
    a = res["answer"]
    assert a["effect"] and a["not_told_apart_from"]
    (sep,) = res["separating_tests"]
    assert sep["models"] == [a["effect"], a["not_told_apart_from"][0]]
    fits = {f["model"]: f for f in res["refits"]}

    def closed_form(model: str, m: float, load: float) -> float:
        p, f = fits[model]["params"][str(m)], fits[model]
        if model == "wall_friction":
            return fakes.analytic_tau_kpa(load, p["cohesion_pa"], p["eta"]) + fakes.wall_friction_shift_kpa(load, f["strength"])
        return fakes.analytic_tau_kpa(load, p["cohesion_pa"], p["eta"], moments_unbonded=True)

    assert {(t["moisture_pct"], t["normal_stress_kpa"]) for t in sep["tests"]} == {
        (m, load) for m in TRUE for load in (5.98, 44.13, 58.84)}
    for t in sep["tests"]:
        want = closed_form(sep["models"][0], t["moisture_pct"], t["normal_stress_kpa"]) - closed_form(
            sep["models"][1], t["moisture_pct"], t["normal_stress_kpa"])
        assert t["difference_kpa"] == pytest.approx(want, abs=1e-6) and t["difference_se_kpa"] < 1e-6
    top = sep["best"]
    assert top["chi2_one_test"] == max(t["chi2_one_test"] for t in sep["tests"]) > TELL_APART
    # in the double both refits' parameters span the same intercept and slope per moisture (log sigma_coh,
    # tan phi(eta)), the shapes each adds being fixed: the lab's noise moves both predictions alike, and their
    # difference not at all
    for t in sep["tests"]:
        assert t["parameter_sd_kpa"] < 1e-6 * t["sample_sd_kpa"]
        assert t["chi2_one_test"] == pytest.approx(t["chi2_one_test_parameters_exact"])
        # each refit's prediction after one more step to its best fit is reported beside its own
        assert np.isfinite(t["difference_best_kpa"]) and t["difference_best_kpa"] == pytest.approx(
            t["tau_a_best_kpa"] - t["tau_b_best_kpa"])
    with TrialStore(study.storage_url, create=False) as store:
        labels = {r.label for r in store.diagnosis_runs(store.find_study("twin").id)}
    assert {f"separate-d:{m}:{n}" for m in sep["models"] for n in ("cohesion_pa", "eta")} <= labels
    assert top["normal_stress_kpa"] == 58.84  # the bends differ most far from 20 kPa
    with TrialStore(study.storage_url, create=False) as store:
        labels = {r.label for r in store.diagnosis_runs(store.find_study("twin").id)}
    assert {"separate:wall_friction", "separate:rolling_resistance_unbonded"} <= labels
    from calib.diagnose.output import table

    assert any(line.startswith(f"separating test for {sep['models'][0]} or {sep['models'][1]}: ")
               for line in table(res))


@pytest.mark.usefixtures("analytic_backend")
def test_a_named_effects_near_twin_is_refitted_too(tmp_path, monkeypatch):
    """With one refit asked for (Options.top = 1), the screening's top candidate alone would be refitted and named,
    and the answer would not say that wall friction bends the envelope as it does (their signatures beyond
    re-tuning have a cosine of -1 in the double). A significant candidate's near twin (|cosine| >= ALIKE_COSINE)
    is refitted beside it, and the answer says "or"; with the rule off, the same diagnosis names one alone."""
    import calib.diagnose.analysis as analysis

    opts = Options(effects=("rolling_resistance_unbonded", "wall_friction", "bond_reformation"), replicates=4,
                   budget=3, lab_samples=LAB_SAMPLES, top=1, separate=False)
    study = calibrated_twin(tmp_path, 0.0, moments_unbonded=True)
    res = diagnose_study(study, opts, tmp_path / "d", executor=fakes.InlineExecutor(slots=2), say=lambda m: None)
    cos = res["detectability"]["cosine"]
    names = [r["effect"] for r in res["ranking"]]
    i, j = names.index("rolling_resistance_unbonded"), names.index("wall_friction")
    assert abs(cos[i][j]) >= analysis.ALIKE_COSINE
    assert {f["model"] for f in res["refits"]} == {"base", "rolling_resistance_unbonded", "wall_friction"}
    a = res["answer"]
    assert {a["effect"], *a["not_told_apart_from"]} == {"rolling_resistance_unbonded", "wall_friction"}
    # bond re-formation's constant 1 kPa is absorbed by re-tuning: no signature, no twin, no refit
    assert not next(r for r in res["ranking"] if r["effect"] == "bond_reformation")["near_twin"]

    monkeypatch.setattr(analysis, "ALIKE_COSINE", 1.5)  # no cosine reaches it: the rule off
    alone = diagnose_study(study, opts, tmp_path / "d2", executor=fakes.InlineExecutor(slots=2), say=lambda m: None)
    assert {f["model"] for f in alone["refits"]} == {"base", names[0]}
    assert alone["answer"]["effect"] == names[0] and alone["answer"]["not_told_apart_from"] == []


@pytest.mark.usefixtures("analytic_backend")
def test_the_search_finds_a_strength_the_screening_missed(tmp_path, monkeypatch):
    """A strength effect's strength is searched, one for every moisture: the refit started at -5 deg where the
    twin has -25 (a screening estimate that is off, as it is for an effect that is not linear in its strength:
    the double's wall friction is, so the refit's start is set here), and the search lands within 2 deg of the
    truth, each moisture at the twin's eta.

    Its interval is the closed form: the double is linear in its strength and, on the search scale, spans the
    same tau as an intercept and a slope per moisture (log sigma_coh, tan phi(eta)), so the profile is
    X2min + ((s - s0) / sd)^2 with 1 / sd^2 the sum over the moistures of |P g|^2: g the whitened dtau/ds
    (0.002 (sigma - 20)^2 / se), P the projection off the whitened intercept and slope. With the noise
    correlation between loads off, the whitening is by the yardstick's standard errors alone, and the interval
    is s0 +- 1.96 sd."""
    import calib.diagnose.analysis as analysis

    monkeypatch.setattr(analysis, "refit_strength", lambda rank: -5.0)
    monkeypatch.setattr(analysis.st, "noise_correlation", lambda sets, lay: None)
    study = calibrated_twin(tmp_path, -25.0)
    res = diagnose_study(study, Options(effects=("wall_friction",), replicates=4, budget=1, search=4,
                                        lab_samples=LAB_SAMPLES), tmp_path / "d",
                         executor=fakes.InlineExecutor(slots=2), say=lambda m: None)
    fits = {f["model"]: f for f in res["refits"]}
    fit = fits["wall_friction"]
    assert fit["label"] == "refit:wall_friction:best"
    assert fit["strength"] == pytest.approx(-25.0, abs=2.0)
    lo, hi = fit["strength_interval"]
    assert lo <= fit["strength"] <= hi and fit["strength_interval_to_range_end"] == [False, False]
    info = 0.0
    for m in TRUE:
        pts = [q for q in res["gap"]["points"] if q["moisture_pct"] == m and q["feature"] == "tau_kpa"]
        load, se = np.array([q["normal_stress_kpa"] for q in pts]), np.array([q["se"] for q in pts])
        Q, _ = np.linalg.qr(np.column_stack([1.0 / se, load / se]))
        g = fakes.wall_friction_shift_kpa(load, 1.0) / se
        info += float(np.sum((g - Q @ (Q.T @ g)) ** 2))
    assert (hi - lo) / 2.0 == pytest.approx(1.96 / np.sqrt(info), rel=1e-3)
    assert lo <= -25.0 <= hi
    assert fits["base"]["strength_interval"] is None  # nothing to search in the base model
    for m, (c, eta) in TRUE.items():
        assert fit["params"][str(m)]["eta"] == pytest.approx(eta, abs=0.02)
    assert fit["in_sample"]["mean_error_pct"] < 0.2 * fits["base"]["in_sample"]["mean_error_pct"]
    assert fit["fresh"]["mean_error_pct"] < 0.2 * fits["base"]["fresh"]["mean_error_pct"]
    from calib.diagnose import output

    printed = next(ln for ln in output.table(res) if ln.startswith("refit wall_friction"))
    assert f"strength {fit['strength']:.3g}, searched; " in printed


@pytest.mark.usefixtures("analytic_backend")
def test_a_null_twin_names_no_effect(tmp_path):
    study = calibrated_twin(tmp_path, 0.0)
    res = diagnose_study(study, Options(replicates=4, lab_samples=LAB_SAMPLES), tmp_path / "d",
                         executor=fakes.InlineExecutor(slots=2), say=lambda m: None)
    assert res["answer"]["effect"] is None
    assert "no effect" in res["answer"]["why"] or "refit" in res["answer"]["why"]


@pytest.mark.usefixtures("analytic_backend")
def test_diagnosis_resumes_without_recomputing_and_reuses_validation_runs(tmp_path):
    study = calibrated_twin(tmp_path, -15.0)
    validate_study(study, samples=3, executor=fakes.InlineExecutor())
    validated = len(fakes.CALLS)

    class Stop(fakes.InlineExecutor):
        def submit(self, key, fn, /, *args, **kwargs):
            if len(self.submitted) == 40:
                raise KeyboardInterrupt
            return super().submit(key, fn, *args, **kwargs)

    with pytest.raises(KeyboardInterrupt):
        diagnose_study(study, Options(replicates=4), tmp_path / "d", executor=Stop(), say=lambda m: None)
    assert not (tmp_path / "d" / "diagnosis.json").exists()
    first = diagnose_study(study, Options(replicates=4), tmp_path / "d", executor=fakes.InlineExecutor(), say=lambda m: None)
    calls = fakes.CALLS[validated:]
    assert len(calls) == len(set(calls))  # no test ran twice, across the interruption
    assert set(calls).isdisjoint(fakes.CALLS[:validated])  # the validation runs (the base runs on 3 samples) reused
    again = diagnose_study(study, Options(replicates=4), tmp_path / "d", executor=fakes.InlineExecutor(), say=lambda m: None)
    assert len(fakes.CALLS) == validated + len(calls)  # a finished diagnosis runs nothing
    assert again["ranking"] == first["ranking"]


@pytest.mark.usefixtures("analytic_backend")
def test_failed_runs_are_recorded_the_diagnosis_goes_on_and_a_rerun_retries_them(tmp_path):
    study = calibrated_twin(tmp_path, -15.0)

    class Flaky(fakes.InlineExecutor):
        def submit(self, key, fn, /, *args, **kwargs):
            if "probe:bond_reformation" in key and key.endswith(":11.96"):
                return super().submit(key, _explode)
            return super().submit(key, fn, *args, **kwargs)

    first = diagnose_study(study, Options(replicates=3, fresh=1), tmp_path / "d", executor=Flaky(), say=lambda m: None)
    assert first["failed_runs"] == 3 * 3  # three moistures x three samples at the lowest load
    with TrialStore(study.storage_url, create=False) as store:
        failed = [r for r in store.diagnosis_runs(store.find_study("twin").id) if r.status == "FAILED"]
    assert len(failed) == 9 and all("the packing blew apart" in r.error for r in failed)
    assert first["answer"]["effect"] == "wall_friction"  # the other points still carry the diagnosis
    before = len(fakes.CALLS)
    second = diagnose_study(study, Options(replicates=3, fresh=1), tmp_path / "d", executor=fakes.InlineExecutor(),
                            say=lambda m: None)
    new = fakes.CALLS[before:]
    assert {r.test_key for r in failed} <= set(new) and second["failed_runs"] == 0  # the failed runs, retried
    assert not set(new) & set(fakes.CALLS[:before])  # and nothing that had finished


def _explode(*args, **kwargs):
    return {"ok": False, "error": "BackendError: the packing blew apart (test double)", "wall_s": 0.0}


def test_the_report_shows_the_diagnosis_ranked():
    from calib.report import diagnosis_view
    from calib.report_html import render_diagnosis

    result = {
        "answer": {"gap_beyond_noise": True, "effect": "wall_friction", "why": "it <fits>"},
        "gap": {"points": [{"moisture_pct": 11.2, "normal_stress_kpa": s, "feature": "tau_kpa", "residual": r, "se": 0.5}
                           for s, r in zip(LOADS, (-1.5, 0.2, 1.1))],
                "envelope": [{"moisture_pct": 11.2, "phi_sim_deg": 30.0, "c_sim_kpa": 4.0}]},
        "ranking": [{"effect": "wall_friction", "explained_share": 0.6, "p": 0.001, "strength": -14.0, "interval": [-20, -9]},
                    {"effect": "bond_reformation", "explained_share": 0.01, "p": 0.7, "strength": 0.1, "interval": [0, 1]}],
        "refits": [{"model": "wall_friction", "in_sample": {"tau_kpa": [10.0, 15.0, 21.0]}}],
    }
    html_ = render_diagnosis(diagnosis_view(result))
    assert html_.index("wall_friction") < html_.index("bond_reformation") and "it &lt;fits&gt;" in html_
    assert "<td>yes</td>" in html_ and "<td>no (noise)</td>" in html_  # |-1.5| > 0.98, |0.2| < 0.98
    assert ">60<" in html_ or ">60.0<" in html_


# --------------------------------------------------------------------------- refusals


@pytest.mark.usefixtures("analytic_backend")
def test_refusals_are_one_line_and_write_nothing(tmp_path):
    path = write_study(tmp_path, twin_doc(-15.0, budget=4), name="twin.yaml")
    out = tmp_path / "twin-diagnosis"
    never = calib("diagnose", str(path), cwd=tmp_path)
    assert never.returncode == 1 and never.stderr.count("\n") == 1 and "calib run" in never.stderr
    assert not (tmp_path / "twin.db").exists() and not out.exists()
    assert calib("run", str(path), "-q", cwd=tmp_path).returncode == 0
    db = tmp_path / "twin.db"
    before = db.read_bytes()
    for args, words in (
        (("--replicates", "1"), ["--replicates 1", "at least 2"]),
        (("--effects", "wall_frict"), ["unknown effect 'wall_frict'", "did you mean 'wall_friction'?"]),
        (("--effects", "wall_friction,wall_friction"), ["wall_friction named more than once"]),
        (("--effects", "consolidation_cohesion"), ["backend 'analytic' cannot model 'consolidation_cohesion'"]),
        (("--budget", "-1"), ["--budget -1"]),
        (("--search", "-2"), ["--search -2", ">= 0"]),
        (("--refit", "everything"), ["--refit everything", "significant, all"]),
        (("--lab-cv", "nan"), ["--lab-cv"]),
        (("-o", str(tmp_path / "no" / "such")), ["-o", "does not exist"]),
    ):
        proc = calib("diagnose", str(path), *args, cwd=tmp_path)
        assert proc.returncode == 1 and proc.stderr.count("\n") == 1, (args, proc.stderr)
        assert all(w in proc.stderr for w in words), (args, proc.stderr)
        assert "Traceback" not in proc.stderr
        assert not out.exists()
    assert db.read_bytes() == before
    ok = calib("diagnose", str(path), "--effects", "wall_friction,bond_reformation", "--replicates", "2", "--fresh", "1",
               cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    # printed before any run: 3 moistures x 2 samples x 3 loads x (base, 2 parameter steps); 2 effects x 18
    assert "runs: sensitivities 54 (0 stored" in ok.stdout and "screening 36" in ok.stdout
    assert (out / "diagnosis.json").exists()


@pytest.mark.usefixtures("analytic_backend")
def test_samples_without_scatter_are_refused_in_one_line_unless_the_lab_has_its_own(tmp_path):
    doc = twin_doc(-15.0, budget=4)
    doc["backend"]["options"] = {}  # the double without a sample's own offset: every sample gives the same tau
    study = study_from_dict(doc, base_dir=tmp_path, source="twin.yaml")
    run_study(study, executor=fakes.InlineExecutor(slots=2))
    with pytest.raises(CalibError, match=r"the 2 samples gave the same tau_max at every load .* --lab-cv PCT$"):
        diagnose_study(study, Options(replicates=2, fresh=1, effects=("wall_friction",)), tmp_path / "d",
                       executor=fakes.InlineExecutor(), say=lambda m: None)
    assert not (tmp_path / "d").exists()
    # with the lab's own scatter the gap has a yardstick: it runs to the end, and the stored runs are reused
    res = diagnose_study(study, Options(replicates=2, fresh=1, effects=("wall_friction",), lab_cv_pct=5.0), tmp_path / "d",
                         executor=fakes.InlineExecutor(), say=lambda m: None)
    assert res["gap"]["points"] and all(p["se"] > 0 for p in res["gap"]["points"] if p["feature"] == "tau_kpa")
    assert (tmp_path / "d" / "diagnosis.json").exists()


@pytest.mark.usefixtures("analytic_backend")
def test_a_study_whose_calibration_has_not_finished_is_refused(tmp_path):
    study = study_from_dict(twin_doc(-15.0, budget=6), base_dir=tmp_path, source="twin.yaml")
    run_study(study, executor=fakes.InlineExecutor(), budget=2)
    with pytest.raises(CalibError, match="no finished calibration"):
        diagnose_study(study, Options(), tmp_path / "d", executor=fakes.InlineExecutor(), say=lambda m: None)
    assert not (tmp_path / "d").exists()
    with pytest.raises(StudyError, match="--replicates"):
        diagnose_study(study, Options(replicates=1), tmp_path / "d", executor=fakes.InlineExecutor())


def test_twins_with_their_own_seed_share_no_sample(tmp_path):
    from calib.diagnose.twins import PAPER_MOISTURES, study_doc

    points = {"points": [{"normal_stress_kpa": s, "tau_kpa": 10.0} for s in (11.96, 19.61, 29.42)]}

    def seeds(seed: int | None) -> set[int]:
        kw = {} if seed is None else {"seed": seed}
        doc = study_doc("twin", PAPER_MOISTURES, points, f"sqlite:///{tmp_path / 't.db'}", replicates=2, **kw)
        b = study_from_dict(doc, base_dir=tmp_path, source="twin.yaml").backend
        return {b.sample_seed(j) for j in range(b.replicates)} | {b.validation_seed(j) for j in range(6)}

    assert seeds(None) == seeds(0) == {0, 1} | {1_000_000 + j for j in range(6)}  # the committed table's design
    assert not seeds(10_000) & seeds(20_000)
    assert not (seeds(10_000) | seeds(20_000)) & seeds(0)
