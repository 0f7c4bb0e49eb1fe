"""Multi-fidelity refine (optimizer.refine) against the closed-form backend with a known box bias.

The double's option ``box_bias`` makes tau depend on the box as the real
engine's does (a small box overstates it): tau at box_scale s is the
closed-form tau times ``fakes.box_factor(b, s)``. The search runs on the
smoke box (s = 0.25), the refine trials on the medium one (s = 0.5), so the
search's best misses the lab on the large box by the known ratio
box_factor(b, 0.5) / box_factor(b, 0.25); the refine must remove that.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from calib.calibrator import Interrupted, deposit_test, run_study
from calib.envelope import objective, relative_errors_pct
from calib.errors import StudyError
from calib.export import calibration
from calib.results import best_trial, observations, refine_index, search_best, split_trials, summarize
from calib.store import TrialState, TrialStore
from tests import fakes
from tests.test_calibrator import _Interrupting, make_study, trial_table

BIAS = 0.3
BUDGET = 12
REFINE = 3


pytestmark = pytest.mark.usefixtures("analytic_backend")  # tests/conftest.py


def refine_study(tmp_path: Path, *, trials: int = REFINE, fidelity: str = "medium", budget: int = BUDGET):
    """One moisture (18.7 %), searched on the smoke box with the double's box bias, refined at ``fidelity``."""
    study = make_study(tmp_path, budget=budget, moistures=(18.7,), options={"box_bias": BIAS})
    return _with_refine(study, fidelity, trials)


def _with_refine(study, fidelity, trials):
    from calib import fidelity as fidelity_mod
    from calib.study.specs import RefineSpec

    spec = RefineSpec(fidelity_mod.resolve(fidelity), trials)
    return dataclasses.replace(study, optimizer=dataclasses.replace(study.optimizer, refine=spec))


def large_box_error(study, params) -> float:
    """Eq. 25 objective of the closed-form tau on the medium box at ``params`` (the truth the refine aims at)."""
    case = study.moistures[0]
    m = study.parameters.material_overrides(params)
    tau = [fakes.analytic_tau_kpa(p.normal_stress_kpa, m["cohesion_normal_pa"], m["eta_roll"])
           * fakes.box_factor(BIAS, 0.5) for p in case.points]
    return objective(relative_errors_pct(np.array(tau), np.array([p.tau_kpa for p in case.points])), study.objective)


def stored(study):
    with TrialStore(study.storage_url, create=False) as store:
        sid = store.find_study(study.name).id
        return store.trials(sid, 18.7), store.runs(study_id=sid)


def test_refine_corrects_a_known_box_bias(tmp_path):
    study = refine_study(tmp_path)
    summaries = run_study(study, executor=fakes.InlineExecutor(slots=2))
    trials, runs = stored(study)
    search, refined = split_trials(trials)
    assert [t.number for t in search] == list(range(BUDGET))
    assert [t.number for t in refined] == list(range(BUDGET, BUDGET + REFINE))  # numbered after the budget
    assert [(t.details["fidelity"], t.details["refine"]) for t in refined] == [("medium", k) for k in range(REFINE)]
    assert all(t.state is TrialState.COMPLETE for t in trials)

    cheap = search_best(search)
    first = refined[0]
    assert first.params == cheap.params  # refine trial 0: the search's best on the large box
    # its error is the closed-form large-box error of those parameters: the bias is there, and large
    before = large_box_error(study, cheap.params)
    assert first.objective == pytest.approx(before, rel=1e-9)
    assert before > 10.0 and cheap.objective < 5.0

    best = best_trial(trials)
    assert refine_index(best) is not None  # a large-box answer replaces the cheap one
    after = large_box_error(study, best.params)
    assert best.objective == pytest.approx(after, rel=1e-9)
    assert after < 3.0 and after < before / 4
    s = summaries[0]
    assert (s.best_trial, s.best_fidelity, s.refined, s.complete) == (best.number, "medium", REFINE, BUDGET)

    # the search's optimiser history never sees a refine trial
    assert len(observations(trials)) == BUDGET
    # refine runs are at the large box: a sample per fidelity, each deposited once, keys differ
    keys = {deposit_test(study, study.moistures[0]).key(), deposit_test(study.refine_study(), study.moistures[0]).key()}
    assert len(keys) == 2
    with TrialStore(study.storage_url, create=False) as store:
        assert all(store.load_sample(k) is not None for k in keys)
    assert len(runs) == (BUDGET + REFINE) * 3

    # export: which fidelity the row's trial ran at, and the cheap best's errors beside the refined one
    with TrialStore(study.storage_url, create=False) as store:
        row = calibration(study, store, store.find_study(study.name).id).table.iloc[0]
    assert row["fidelity"] == "medium" and row["best_trial"] == best.number
    assert row["objective"] == pytest.approx(after)
    assert row["search_error_pct"] == pytest.approx(cheap.objective)
    assert row["refine_before_error_pct"] == pytest.approx(before)
    assert row["trials_used"] == BUDGET + REFINE


def test_refine_leaves_the_search_as_it_was(tmp_path):
    plain = make_study(tmp_path / "plain", budget=BUDGET, moistures=(18.7,), options={"box_bias": BIAS})
    run_study(plain, executor=fakes.InlineExecutor())
    study = refine_study(tmp_path / "refine")
    run_study(study, executor=fakes.InlineExecutor())
    got, _ = trial_table(study.storage_url)
    want, _ = trial_table(plain.storage_url)
    assert got[:BUDGET] == want
    # without refine trials the export says the row ran at the study's own fidelity
    with TrialStore(plain.storage_url, create=False) as store:
        row = calibration(plain, store, store.find_study(plain.name).id).table.iloc[0]
    assert row["fidelity"] == "smoke" and "refine_before_error_pct" not in row.index
    assert row["search_error_pct"] == pytest.approx(row["objective"])


@pytest.mark.parametrize("after", [40, 41, 43])
def test_interrupted_refine_resumes_exactly(tmp_path, after):
    ref = refine_study(tmp_path / "ref")
    run_study(ref, executor=fakes.InlineExecutor())
    expected, _ = trial_table(ref.storage_url)
    fakes.CALLS.clear()

    study = refine_study(tmp_path / "cut")
    with pytest.raises(Interrupted):
        run_study(study, executor=_Interrupting(after))  # 2 deposits + 12 x 3 search runs, then refine runs
    partial, _ = stored(study)
    running = [t for t in partial if t.state is TrialState.RUNNING]
    assert running and running[0].number >= BUDGET and running[0].details is None  # a refine trial cut mid-way
    run_study(study, executor=fakes.InlineExecutor(), require_existing=True)
    got, runs = trial_table(study.storage_url)
    assert got == expected
    assert len(fakes.CALLS) == len(set(fakes.CALLS)), "a finished run was recomputed"
    trials, _ = stored(study)
    assert [refine_index(t) for t in trials[BUDGET:]] == list(range(REFINE))


def test_more_refine_trials_continue_the_same_sequence_and_keep_the_spec(tmp_path):
    a = refine_study(tmp_path / "a", trials=3)
    run_study(a, executor=fakes.InlineExecutor())
    b = refine_study(tmp_path / "b", trials=1)
    run_study(b, executor=fakes.InlineExecutor())
    assert b.spec_hash() == a.spec_hash()
    run_study(refine_study(tmp_path / "b", trials=3), executor=fakes.InlineExecutor(), require_existing=True)
    assert trial_table(a.storage_url)[0] == trial_table(b.storage_url)[0]


def test_the_refine_section_enters_the_spec_only_when_present(tmp_path):
    plain = make_study(tmp_path, moistures=(18.7,))
    assert "refine" not in plain.spec()["optimizer"]
    with_refine = _with_refine(plain, "medium", 2)
    assert with_refine.spec()["optimizer"]["refine"]["fidelity"]["box_scale"] == 0.5
    assert with_refine.spec_hash() != plain.spec_hash()
    assert _with_refine(plain, "quick", 2).spec_hash() != with_refine.spec_hash()


def test_a_study_file_with_refine_loads_and_a_smaller_override_is_refused(tmp_path):
    from calib.study import load_study

    base = tmp_path / "s.yaml"
    import yaml

    study = make_study(tmp_path, moistures=(18.7,))
    data = {
        "name": "r", "material": {"diameter_mm": 1.8, "diameter_std_mm": 0.1, "young_pa": 20e6, "stiffness_ratio": 0.2},
        "lab": {"moistures": [{"moisture_pct": 18.7, "particle_density_kg_m3": 1393, "particle_friction_angle_deg": 41.6,
                               "timestep_us": 4.8, "points": [{"normal_stress_kpa": p.normal_stress_kpa,
                                                               "tau_kpa": p.tau_kpa} for p in study.moistures[0].points]}]},
        "parameters": {"cohesion_pa": {"low": 1e3, "high": 1e6, "scale": "log"}, "eta": {"low": 0.0, "high": 0.3}},
        "optimizer": {"budget": 4, "initial_points": 3, "refine": {"fidelity": {"preset": "quick", "box_scale": 0.4},
                                                                   "trials": 2}},
        "backend": {"name": "analytic", "fidelity": "smoke"},
    }
    base.write_text(yaml.safe_dump(data))
    loaded = load_study(base)
    assert (loaded.optimizer.refine.trials, loaded.optimizer.refine.fidelity.box_scale) == (2, 0.4)
    assert loaded.refine_study().fidelity.box_scale == 0.4 and loaded.fidelity.box_scale == 0.25
    assert loaded.with_overrides(budget=6).optimizer.refine == loaded.optimizer.refine
    with pytest.raises(StudyError, match="optimizer.refine.fidelity"):
        loaded.with_overrides(fidelity="medium")
    assert not list(tmp_path.glob("*.db"))


def test_status_line_names_the_refine_fidelity(tmp_path, capsys):
    from calib.cli import _print_summary

    study = refine_study(tmp_path)
    run_study(study, executor=fakes.InlineExecutor())
    trials, _ = stored(study)
    _print_summary([summarize(18.7, trials, BUDGET)])
    line = capsys.readouterr().out
    assert f"trials {BUDGET} done" in line and "at medium (refine, 3 trials)" in line


def test_validation_of_a_refined_moisture_runs_on_the_large_box(tmp_path):
    from calib.validate import validate_study

    study = refine_study(tmp_path)
    run_study(study, executor=fakes.InlineExecutor())
    trials, _ = stored(study)
    best = best_trial(trials)
    [v] = validate_study(study, samples=2, executor=fakes.InlineExecutor())
    # the double has no sample noise here: fresh samples give the large-box error of the refined parameters,
    # where the search's box would give it times the bias
    assert v.trial_number == best.number
    assert v.error_pct == pytest.approx(large_box_error(study, best.params), rel=1e-9)


def test_the_schema_takes_the_refine_section():
    import jsonschema

    from calib.study import json_schema

    schema = json_schema()
    refine = schema["properties"]["optimizer"]["properties"]["refine"]
    ok = {"fidelity": {"preset": "quick", "box_scale": 0.4}, "trials": 2}
    jsonschema.validate(ok, refine)
    for bad in ({"fidelity": "quick", "trials": 0}, {"fidelity": "quick"}, {"trials": 2}, {"fidelity": "huge", "trials": 1}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, refine)


def test_the_trust_region_replays_the_refine_trials():
    from datetime import datetime, timezone

    from calib.refine import RADIUS, trust_region
    from calib.store import TrialRecord

    def trial(number, objective, state=TrialState.COMPLETE):
        details = {"tau_sim_kpa": [1.0, 2.0, 3.0], "refine": number} if state is TrialState.COMPLETE else {"refine": number}
        return TrialRecord(number, 1, 18.7, number, {"cohesion_pa": 1e4, "eta": 0.05}, state, objective, None, details,
                           datetime.now(timezone.utc), None, None)

    assert trust_region([], 3) == (None, RADIUS)
    t0, t1, t2, t3 = trial(0, 30.0), trial(1, 20.0), trial(2, 25.0), trial(3, None, TrialState.FAILED)
    assert trust_region([t0], 3) == (t0, RADIUS)
    assert trust_region([t0, t1], 3) == (t1, 2 * RADIUS)  # improved: centred there, doubled
    assert trust_region([t0, t1, t2], 3) == (t1, RADIUS)  # worse: back to the best, halved
    assert trust_region([t0, t1, t2, t3], 3) == (t1, RADIUS / 2)  # a failed step halves too


def test_a_refined_row_gets_the_interval_of_the_corrected_surrogate(tmp_path):
    """The exported interval of a row calibrated on the large box is the corrected surrogate's, and holds the answer."""
    from calib.refine import corrected_intervals

    study = refine_study(tmp_path)
    run_study(study, executor=fakes.InlineExecutor(slots=2))
    trials, _ = stored(study)
    search, _ = split_trials(trials)
    best = best_trial(trials)
    assert refine_index(best) is not None
    case = study.moistures[0]
    with TrialStore(study.storage_url, create=False) as store:
        row = calibration(study, store, store.find_study(study.name).id).table.iloc[0]
    got = corrected_intervals(study, case, search, best)
    names = study.parameters.names
    for name in names:
        low, high = row[f"interval_low_{name}"], row[f"interval_high_{name}"]
        assert (low, high) == pytest.approx(got[name])
        assert low <= best.params[name] <= high
    # an uncertain large-box tau (its replicate se) makes the ratio uncertain and widens the region
    noisy = dataclasses.replace(best, details={**best.details, "tau_se_kpa": [0.2 * t for t in best.details["tau_sim_kpa"]]})
    wide = corrected_intervals(study, case, search, noisy)
    assert all(wide[n][0] <= got[n][0] and wide[n][1] >= got[n][1] for n in names)
    assert any(wide[n][1] - wide[n][0] > got[n][1] - got[n][0] for n in names)
