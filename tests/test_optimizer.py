"""The optimiser is a pure function of the history (resume = same proposals)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.optimizer import FAILED_PENALTY, CandidateOptimizer, Observation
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
