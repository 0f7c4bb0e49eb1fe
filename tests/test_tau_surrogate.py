"""optimizer.surrogate: tau — a GP of tau per load, the objective's expected improvement through it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib import tau_surrogate as ts
from calib.optimizer import CandidateOptimizer, Observation
from calib.study import Dimension, OptimizerSpec, ParameterSpace

SPACE = ParameterSpace((Dimension("cohesion_pa", 2e3, 2e5, "log"), Dimension("eta", 0.0, 0.15, "linear")))
LOADS = (12.0, 20.0, 30.0)
TRUE = {"cohesion_pa": 1.2e4, "eta": 0.06}


def envelope_tau(v: dict[str, float], load: float, moisture: float = 18.7) -> float:
    """A smooth, nearly monotone response with the structure of the shear box's: the intercept grows with
    cohesion, the slope with eta (and a little with cohesion), both shift with moisture."""
    c = 1.5 * (v["cohesion_pa"] / 1e3) ** 0.5
    tan_phi = 0.45 + 2.5 * v["eta"] + 0.03 * math.log10(v["cohesion_pa"] / 2e3) - 0.004 * (moisture - 18.7)
    return c + load * tan_phi


LAB = tuple((s, envelope_tau(TRUE, s)) for s in LOADS)


def error(v: dict[str, float], moisture: float = 18.7, lab=LAB) -> tuple[float, tuple[float, ...]]:
    taus = tuple(envelope_tau(v, s, moisture) for s, _ in lab)
    return float(np.mean([abs(t - tl) / tl * 100 for t, (_, tl) in zip(taus, lab)])), taus


def observe(v: dict[str, float], moisture: float = 18.7, lab=LAB) -> Observation:
    obj, taus = error(v, moisture, lab)
    return Observation(v, obj, True, normal_stress_kpa=tuple(s for s, _ in lab), tau_kpa=taus)


def optimizer(spec: OptimizerSpec, moisture: float = 18.7, lab=LAB) -> CandidateOptimizer:
    return CandidateOptimizer(SPACE, spec, moisture, (11.2, 28.2), lab=lab, objective="mean", load_range_kpa=(12.0, 30.0))


def drive(opt: CandidateOptimizer, n: int) -> list[Observation]:
    history: list[Observation] = []
    for _ in range(n):
        history.append(observe(opt.propose(history), opt.moisture_pct, opt.lab))
    return history


TAU = OptimizerSpec(initial_points=4, budget=10, seed=3, surrogate="tau")


def test_finds_the_envelope_in_few_trials_where_the_objective_gp_does_not():
    tau = drive(optimizer(TAU), 10)
    objective = drive(optimizer(OptimizerSpec(initial_points=4, budget=10, seed=3)), 10)
    assert [h.values for h in tau[:4]] == [h.values for h in objective[:4]]  # the same initial design
    best_tau = min(h.objective for h in tau)
    assert best_tau < 1.0  # noise-free: the lab envelope is reachable exactly
    assert best_tau < min(h.objective for h in objective)
    assert best_tau < min(h.objective for h in tau[:4]) / 5


def test_same_history_same_proposal_and_a_resumed_optimiser_agrees():
    a = drive(optimizer(TAU), 7)
    b = drive(optimizer(TAU), 7)
    assert [h.values for h in a] == [h.values for h in b]
    assert optimizer(TAU).propose(a) == optimizer(TAU).propose(a)


def test_trials_without_taus_fall_back_to_the_objective_surrogate():
    spec_obj = OptimizerSpec(initial_points=4, budget=10, seed=3)
    history = [Observation(h.values, h.objective, True) for h in drive(optimizer(spec_obj), 5)]  # no taus stored
    assert optimizer(TAU).propose(history) == optimizer(spec_obj).propose(history)


def test_pending_trials_are_believed_so_a_batch_does_not_repeat_itself():
    spec = OptimizerSpec(initial_points=4, budget=10, seed=3, batch_size=2, surrogate="tau")
    opt = optimizer(spec)
    history = drive(optimizer(TAU), 5)
    first = opt.propose(history)
    second = opt.propose(history + [Observation(first, None, False)])
    assert first != second
    u = lambda v: np.array([math.log(v["cohesion_pa"] / 2e3) / math.log(100), v["eta"] / 0.15])  # noqa: E731
    assert np.linalg.norm(u(first) - u(second)) > 0.01
    # a finished trial inside the batch window is still not seen: proposal k sees trials 0 .. k - batch only
    finished = observe(first)
    assert opt.propose(history + [finished]) == second


def test_a_failed_trial_keeps_the_next_proposal_away():
    history = drive(optimizer(TAU), 5)
    nxt = optimizer(TAU).propose(history)
    failed = Observation(nxt, None, True)
    again = optimizer(TAU).propose(history + [failed])
    u = lambda v: np.array([math.log(v["cohesion_pa"] / 2e3) / math.log(100), v["eta"] / 0.15])  # noqa: E731
    assert np.linalg.norm(u(again) - u(nxt)) >= ts.FAILED_EXCLUSION


def test_other_moistures_inform_the_proposal():
    spec = OptimizerSpec(initial_points=2, budget=10, seed=1, surrogate="tau", share_moistures=True)
    lab_wet = tuple((s, envelope_tau(TRUE, s, 24.1)) for s in LOADS)
    own = drive(optimizer(spec, 24.1, lab_wet), 2)
    # twelve trials of a neighbouring moisture, around the answer (which barely moves with moisture here)
    rng = np.random.default_rng(0)
    others = [(23.6, observe({"cohesion_pa": float(TRUE["cohesion_pa"] * math.exp(rng.normal(0, 0.4))),
                              "eta": float(np.clip(TRUE["eta"] + rng.normal(0, 0.02), 0, 0.15))}, 23.6,
                             tuple((s, envelope_tau(TRUE, s, 23.6)) for s in LOADS))) for _ in range(12)]
    alone = optimizer(spec, 24.1, lab_wet).propose(own)
    shared = optimizer(spec, 24.1, lab_wet).propose(own, others)
    assert error(shared, 24.1, lab_wet)[0] < error(alone, 24.1, lab_wet)[0]
    assert error(shared, 24.1, lab_wet)[0] < 3.0


def test_the_joint_posterior_of_a_candidate_s_loads_is_a_covariance():
    rows = [r for h in drive(optimizer(TAU), 6)
            for r in ts.rows_of([math.log(h.values["cohesion_pa"] / 2e3) / math.log(100), h.values["eta"] / 0.15], 0.5,
                                h.normal_stress_kpa, h.tau_kpa, None, (12.0, 30.0))]
    model = ts.TauModel(rows, 0)
    mean, cov = model.joint(np.array([[0.3, 0.4], [0.9, 0.1]]), 0.5, np.array([0.0, 0.5, 1.0]))
    assert mean.shape == (2, 3) and cov.shape == (2, 3, 3)
    np.testing.assert_allclose(cov, np.transpose(cov, (0, 2, 1)), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov) > -1e-9)
    # at a trial's own point the latent mean reproduces its (noise-free) taus closely
    x0 = np.array([rows[0].x[:2]])
    m0, _ = model.joint(x0, 0.5, np.array([r.x[3] for r in rows[:3]]))
    np.testing.assert_allclose(m0[0], [r.log_tau for r in rows[:3]], atol=0.05)


def test_known_standard_errors_widen_the_posterior_where_the_data_are_noisy():
    base = drive(optimizer(TAU), 6)

    def rows(se_frac):
        return [r for h in base for r in ts.rows_of(
            [math.log(h.values["cohesion_pa"] / 2e3) / math.log(100), h.values["eta"] / 0.15], 0.5, h.normal_stress_kpa,
            h.tau_kpa, [t * se_frac for t in h.tau_kpa], (12.0, 30.0))]

    x = np.array([rows(0.0)[0].x[:2]])
    _, quiet = ts.TauModel(rows(1e-4), 0).joint(x, 0.5, np.array([0.0, 0.5, 1.0]))
    _, noisy = ts.TauModel(rows(0.2), 0).joint(x, 0.5, np.array([0.0, 0.5, 1.0]))
    assert np.trace(noisy[0]) > np.trace(quiet[0])


def test_scores_reduce_the_draws_as_a_trial_is_scored():
    from calib.envelope import objective, relative_errors_pct

    lab = np.array([10.0, 15.0, 22.0])
    draws = np.log(np.array([[[9.0, 16.0, 25.0], [10.0, 15.0, 22.0]]]))
    for kind in ("mean", "max", "rms"):
        got = ts.scores(draws, lab, kind)
        want = [objective(relative_errors_pct(np.exp(d), lab), kind) for d in draws[0]]
        np.testing.assert_allclose(got[0], want)


def test_needs_the_lab_points():
    with pytest.raises(ValueError, match="lab"):
        CandidateOptimizer(SPACE, TAU, 18.7)


def test_a_long_history_fits_its_kernel_on_a_subset_and_conditions_on_every_row():
    rng = np.random.default_rng(3)
    rows = []
    for _ in range(110):  # 330 rows, more than FIT_ROWS
        v = {"cohesion_pa": float(np.exp(rng.uniform(math.log(2e3), math.log(2e5)))), "eta": float(rng.uniform(0, 0.15))}
        u = [math.log(v["cohesion_pa"] / 2e3) / math.log(100), v["eta"] / 0.15]
        rows += ts.rows_of(u, 0.5, LOADS, [envelope_tau(v, s) for s in LOADS], None, (12.0, 30.0))
    assert len(rows) > ts.FIT_ROWS
    model = ts.TauModel(rows, 0)
    assert model.gp.X_train_.shape[0] == len(rows)  # the posterior sees every row
    probe = {"cohesion_pa": 3.3e4, "eta": 0.09}
    features = np.array([ts.load_feature(s, (12.0, 30.0)) for s in LOADS])
    mean, _ = model.joint(np.array([[math.log(3.3e4 / 2e3) / math.log(100), 0.6]]), 0.5, features)
    np.testing.assert_allclose(np.exp(mean[0]), [envelope_tau(probe, s) for s in LOADS], rtol=0.01)


def test_a_long_history_reuses_its_checkpoint_kernel_and_a_resumed_optimiser_agrees():
    rng = np.random.default_rng(5)
    history = [observe({"cohesion_pa": float(np.exp(rng.uniform(math.log(2e3), math.log(2e5)))), "eta": float(rng.uniform(0, 0.15))})
               for _ in range(100)]  # 300 rows, more than FIT_ROWS
    spec = OptimizerSpec(initial_points=4, budget=200, seed=3, surrogate="tau")
    warm = optimizer(spec)
    warm.propose(history[:99])
    fitted = list(warm._tau_kernels)
    carried = warm.propose(history)
    assert list(warm._tau_kernels) == fitted  # trials 99 and 100 share the kernel fitted at checkpoint 96
    assert optimizer(spec).propose(history) == carried  # a resumed study (nothing cached) proposes the same
    warm.propose(history + [observe(TRUE)] * 28)  # 128: the next checkpoint fits anew
    assert len(warm._tau_kernels) == len(fitted) + 1
