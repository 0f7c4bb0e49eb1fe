"""The optimiser is a pure function of the history (resume = same proposals)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import calib.optimizer as optimizer_mod
from calib.optimizer import FAILED_PENALTY, REFIT_EVERY_BELOW, CandidateOptimizer, Observation, checkpoint
from calib.study import Dimension, OptimizerSpec, ParameterSpace

SPACE = ParameterSpace((Dimension("cohesion_pa", 1e3, 1e6, "log"), Dimension("eta", 0.0, 0.3, "linear")))


def bowl(v: dict[str, float]) -> float:
    """A smooth objective with its minimum at cohesion 3e4 Pa, eta 0.05."""
    return 100 * (math.log10(v["cohesion_pa"]) - math.log10(3e4)) ** 2 + 400 * (v["eta"] - 0.05) ** 2 + 1.0


def drive(opt: CandidateOptimizer, n: int, f=bowl) -> list[Observation]:
    history: list[Observation] = []
    for _ in range(n):
        v = opt.propose(history)
        history.append(Observation(v, f(v), True))
    return history


def test_same_history_same_proposal():
    spec = OptimizerSpec(initial_points=4, budget=10, seed=3)
    a = drive(CandidateOptimizer(SPACE, spec, 18.7), 7)
    b = drive(CandidateOptimizer(SPACE, spec, 18.7), 7)
    assert [h.values for h in a] == [h.values for h in b]
    # a "resumed" optimiser built later proposes what the first would have proposed next
    fresh = CandidateOptimizer(SPACE, spec, 18.7)
    assert fresh.propose(a) == CandidateOptimizer(SPACE, spec, 18.7).propose(a)


def test_seed_and_moisture_change_the_design():
    spec = OptimizerSpec(initial_points=4, budget=10, seed=3)
    base = CandidateOptimizer(SPACE, spec, 18.7).propose([])
    assert CandidateOptimizer(SPACE, spec, 11.2).propose([]) != base
    assert CandidateOptimizer(SPACE, OptimizerSpec(initial_points=4, seed=4), 18.7).propose([]) != base


def test_initial_design_is_a_latin_hypercube_in_the_search_scale():
    n = 6
    opt = CandidateOptimizer(SPACE, OptimizerSpec(initial_points=n, budget=n, seed=0), 11.2)
    pts = [h.values for h in drive(opt, n)]
    u_coh = [(math.log10(p["cohesion_pa"]) - 3) / 3 for p in pts]  # log scale mapped to [0, 1]
    u_eta = [p["eta"] / 0.3 for p in pts]
    for u in (u_coh, u_eta):
        strata = sorted(int(min(x, 1 - 1e-12) * n) for x in u)
        assert strata == list(range(n)), "one point per stratum in each dimension"


def test_gp_phase_approaches_the_minimum():
    opt = CandidateOptimizer(SPACE, OptimizerSpec(initial_points=5, budget=18, acquisition="EI", seed=1), 18.7)
    history = drive(opt, 18)
    best_initial = min(h.objective for h in history[:5])
    best = min(h.objective for h in history)
    assert best < best_initial
    assert best < 3.0  # the minimum is 1.0; random design alone rarely gets under 3


def test_failed_trial_is_told_the_worst_seen_never_nan():
    opt = CandidateOptimizer(SPACE, OptimizerSpec(initial_points=2, seed=0), 18.7)
    h = [
        Observation({"cohesion_pa": 1e4, "eta": 0.1}, 5.0, True),
        Observation({"cohesion_pa": 1e5, "eta": 0.2}, None, True),  # failed
        Observation({"cohesion_pa": 2e3, "eta": 0.0}, 9.0, True),
        Observation({"cohesion_pa": 5e5, "eta": 0.3}, math.nan, True),  # non-finite counts as failed
    ]
    assert opt.told(h) == [5.0, 5.0, 9.0, 9.0]
    assert opt.told([Observation({"cohesion_pa": 1e4, "eta": 0.1}, None, True)]) == [FAILED_PENALTY]
    v = opt.propose(h)  # the GP accepts it and proposes inside the box
    assert 1e3 <= v["cohesion_pa"] <= 1e6 and 0.0 <= v["eta"] <= 0.3


def test_batch_window_constant_liar():
    spec = OptimizerSpec(initial_points=2, seed=0, batch_size=2)
    opt = CandidateOptimizer(SPACE, spec, 18.7)
    done = Observation({"cohesion_pa": 1e4, "eta": 0.1}, 4.0, True)
    pending = Observation({"cohesion_pa": 1e5, "eta": 0.2}, None, False)
    assert opt.ready([done, pending])  # trial k-2 = 0 finished
    assert not opt.ready([pending, done])  # trial 0 still running
    assert opt.told([done, pending]) == [4.0, 4.0]  # the pending one is told the best seen (cl_min)
    with pytest.raises(ValueError):
        opt.propose([pending, done])
    seq = CandidateOptimizer(SPACE, OptimizerSpec(initial_points=2, seed=0, batch_size=1), 18.7)
    assert not seq.ready([pending])


def test_batch_proposals_are_distinct():
    spec = OptimizerSpec(initial_points=3, seed=5, batch_size=3)
    opt = CandidateOptimizer(SPACE, spec, 16.1)
    history: list[Observation] = []
    for _ in range(3):  # three in flight at once, none finished
        history.append(Observation(opt.propose(history), None, False))
    pts = np.array([[h.values["cohesion_pa"], h.values["eta"]] for h in history])
    assert len({tuple(p) for p in pts}) == 3


# --------------------------------------------------------------------------- kernel fits at checkpoints

LONG = OptimizerSpec(initial_points=5, budget=50, acquisition="gp_hedge", seed=2, batch_size=2)


@pytest.fixture(scope="module")
def long_run() -> list[Observation]:
    """50 trials proposed by one optimiser, its cache of checkpoint fits warm throughout."""
    return drive(CandidateOptimizer(SPACE, LONG, 14.3), 50)


def with_objective(history: list[Observation], i: int, objective: float | None) -> list[Observation]:
    out = list(history)
    out[i] = Observation(out[i].values, objective, True)
    return out


def test_checkpoints_are_every_length_then_powers_of_two_and_their_halves():
    assert [checkpoint(n) for n in range(REFIT_EVERY_BELOW)] == list(range(REFIT_EVERY_BELOW))
    assert REFIT_EVERY_BELOW == 24
    expected = {24: 24, 31: 24, 32: 32, 47: 32, 48: 48, 63: 48, 64: 64, 95: 64, 96: 96, 127: 96,
                128: 128, 191: 128, 192: 192, 200: 192, 255: 192, 256: 256, 384: 384, 1000: 768}
    assert {n: checkpoint(n) for n in expected} == expected
    for n in range(REFIT_EVERY_BELOW, 2000):
        c = checkpoint(n)
        assert c <= n < 1.5 * c and checkpoint(c) == c  # refitted once the history grows by half at most


def test_short_histories_fit_their_own_kernel(long_run):
    opt = CandidateOptimizer(SPACE, LONG, 14.3)
    assert all(opt.hyperparameters(long_run[:k]) is None for k in range(REFIT_EVERY_BELOW))
    assert opt.hyperparameters(long_run[:REFIT_EVERY_BELOW]) is not None


def test_kernel_between_checkpoints_is_the_checkpoint_fit(long_run):
    opt = CandidateOptimizer(SPACE, LONG, 14.3)
    at_24 = opt.hyperparameters(long_run[:24])
    assert all(opt.hyperparameters(long_run[:k]) == at_24 for k in range(25, 32))
    assert opt.hyperparameters(long_run[:32]) != at_24
    assert len(at_24.length_scales) == 2 and at_24.amplitude > 0 and at_24.noise > 0
    # a function of the trials before the checkpoint only: trial 27 moves the proposal, not the kernel. Which change
    # of trial 27 moves an exploring proposal depends on the run (the libraries' versions draw it): a new best, or a
    # much worse trial there; one of them must
    variants = [with_objective(long_run[:30], 27, v) for v in (0.0, 1000.0)]
    assert all(opt.hyperparameters(m) == at_24 for m in variants)
    assert any(opt.propose(m) != opt.propose(long_run[:30]) for m in variants)
    # ... while trial 3 is one of them
    assert opt.hyperparameters(with_objective(long_run[:30], 3, 80.0)) != at_24


def test_checkpoint_fit_tells_what_proposal_checkpoint_told(long_run):
    """With batch_size 2, trial 23 is a constant lie at proposal 24, so its real value never enters that fit."""
    opt = CandidateOptimizer(SPACE, LONG, 14.3)
    at_24 = opt.hyperparameters(long_run[:30])
    assert opt.hyperparameters(with_objective(long_run[:30], 23, 80.0)) == at_24
    assert opt.hyperparameters(with_objective(long_run[:30], 22, 80.0)) != at_24


def test_checkpoint_fit_is_no_worse_than_skopts_own_fit(long_run):
    """The default start is one of the two starts, so the likelihood is at least skopt's (one start)."""
    opt = CandidateOptimizer(SPACE, LONG, 14.3)
    hp = opt.hyperparameters(long_run[:48])
    dims = optimizer_mod._dimensions(SPACE)
    gp = optimizer_mod._gp(dims, opt.random_state)
    xs = [[h.values[n] for n in SPACE.names] for h in long_run[:48]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gp.fit(opt._optimizer(None).space.transform(xs), opt.told(long_run[:48]))
    assert hp.log_marginal_likelihood >= gp.log_marginal_likelihood_value_ - 1e-9


def test_resumed_optimiser_with_nothing_cached_proposes_the_same(long_run):
    """The run's proposals were made with a warm cache; a fresh optimiser per proposal makes them again."""
    for k in (5, 23, 24, 33, 47, 48, 49):
        assert CandidateOptimizer(SPACE, LONG, 14.3).propose(long_run[:k]) == long_run[k].values


def test_failed_trials_before_a_checkpoint_are_told_the_worst_seen(long_run):
    opt = CandidateOptimizer(SPACE, LONG, 14.3)
    h = with_objective(with_objective(long_run[:30], 10, None), 20, math.nan)
    ys = opt.told(h[:24])
    assert ys[10] == max(ys[:10]) and ys[20] == max(ys[:20]) and all(math.isfinite(y) for y in ys)
    hp = opt.hyperparameters(h)
    assert all(math.isfinite(v) for v in (hp.amplitude, hp.noise, hp.log_marginal_likelihood, *hp.length_scales))
    v = opt.propose(h)
    assert 1e3 <= v["cohesion_pa"] <= 1e6 and 0.0 <= v["eta"] <= 0.3


def test_singular_checkpoint_kernel_falls_back_to_a_fit_of_its_own(long_run, monkeypatch):
    refit = CandidateOptimizer(SPACE, LONG, 14.3)
    monkeypatch.setattr(optimizer_mod, "REFIT_EVERY_BELOW", 10**9)
    expected = refit.propose(long_run[:30])  # every proposal fits its own kernel
    monkeypatch.undo()

    class Singular(optimizer_mod._fixed_gp_class()):
        def fit(self, X, y):
            raise np.linalg.LinAlgError("not positive definite")

    monkeypatch.setattr(optimizer_mod, "_posterior_gp", lambda hp: Singular(kernel=hp.kernel(fixed=True)))
    assert CandidateOptimizer(SPACE, LONG, 14.3).propose(long_run[:30]) == expected


def test_fixed_kernel_gp_predicts_what_skopts_gp_predicts():
    from skopt.learning import GaussianProcessRegressor

    rng = np.random.default_rng(4)
    X, y = rng.uniform(size=(60, 2)), rng.normal(size=60) * 7 + 20
    hp = optimizer_mod.Hyperparameters(3.0, (0.4, 1.7), 0.05, 0.0)
    fast = optimizer_mod._posterior_gp(hp).fit(X, y)
    ref = GaussianProcessRegressor(kernel=hp.kernel(fixed=True), normalize_y=True, noise="gaussian",
                                   optimizer=None).fit(X, y)
    Xq = rng.uniform(size=(500, 2))
    m1, s1 = fast.predict(Xq, return_std=True)
    m2, s2 = ref.predict(Xq, return_std=True)
    assert fast.noise_ == pytest.approx(0.05) and ref.noise_ == pytest.approx(0.05)
    np.testing.assert_allclose(m1, m2, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(s1, s2, rtol=1e-7, atol=1e-9)
    assert s1.min() > 0 and np.all(fast.predict(Xq) == m1)
    # asked again (gp_hedge asks three times) it answers the same; refitted, it forgets
    m3, s3 = fast.predict(Xq.copy(), return_std=True)
    assert np.array_equal(m3, m1) and np.array_equal(s3, s1)
    fast.fit(X, -y)
    m4, s4 = fast.predict(Xq, return_std=True)
    np.testing.assert_allclose(m4, -m2, rtol=1e-9, atol=1e-9)  # the posterior mean is linear in y
    np.testing.assert_allclose(s4, s2, rtol=1e-7, atol=1e-9)
