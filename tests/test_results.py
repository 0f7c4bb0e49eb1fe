"""The read side (calib.results), trial states, and the one time limit (calib.timeouts)."""

from __future__ import annotations

import threading
import time
from datetime import datetime, timezone

import pytest

from calib.errors import BackendTimeout, StoreError, StudyConflict
from calib.results import best_trial, observations, open_results, summarize
from calib.store import TrialRecord, TrialState, TrialStore
from calib.timeouts import DEFAULT_RUN_S, Timeout
from tests import fakes
from tests.test_calibrator import make_study

NOW = datetime(2026, 1, 1, tzinfo=timezone.utc)


def trial(number: int, state: TrialState, objective: float | None = None, cohesion: float = 1e4) -> TrialRecord:
    return TrialRecord(id=100 + number, study_id=1, moisture_pct=11.2, number=number, params={"cohesion_pa": cohesion},
                       state=state, objective=objective, error=None, details=None, created_at=NOW, finished_at=None,
                       heartbeat_at=None)


HISTORY = [
    trial(0, TrialState.COMPLETE, 12.0),
    trial(1, TrialState.FAILED),
    trial(2, TrialState.COMPLETE, 3.5),
    trial(3, TrialState.RUNNING),
    trial(4, TrialState.COMPLETE, 3.5),  # ties trial 2: the earlier one is best
    trial(5, TrialState.PRUNED),
]


def test_only_running_is_unfinished():
    assert [s for s in TrialState if not s.is_finished()] == [TrialState.RUNNING]
    assert TrialState("COMPLETE") is TrialState.COMPLETE  # the stored strings are the values


def test_best_trial_is_the_lowest_complete_objective_earliest_on_a_tie():
    assert best_trial(HISTORY).number == 2
    assert best_trial([t for t in HISTORY if t.state is not TrialState.COMPLETE]) is None
    assert best_trial([]) is None


def test_observations_tell_the_optimiser_only_complete_objectives():
    obs = observations(HISTORY)
    assert [o.objective for o in obs] == [12.0, None, 3.5, None, 3.5, None]
    assert [o.finished for o in obs] == [True, True, True, False, True, True]
    assert obs[0].values == {"cohesion_pa": 1e4}


def test_summarize_counts_each_state_and_names_the_best():
    s = summarize(11.2, HISTORY, budget=8, sample_error=None)
    assert (s.complete, s.failed, s.running, s.budget) == (3, 1, 1, 8)
    assert (s.best_trial, s.best_objective, s.best_params) == (2, 3.5, {"cohesion_pa": 1e4})
    assert s.calibrated
    none = summarize(18.7, [], budget=8, sample_error="BackendError: would not settle")
    assert not none.calibrated and none.sample_error.endswith("would not settle")


def test_trial_states_round_trip_through_the_store_as_the_enum(tmp_path):
    with TrialStore(f"sqlite:///{tmp_path / 's.db'}") as store:
        sid = store.get_or_create_study("x", {"name": "x"}, "h")
        a = store.create_trial(sid, 11.2, {})
        assert a.state is TrialState.RUNNING
        store.finish_trial(a.id, TrialState.PRUNED)
        assert store.trial(a.id).state is TrialState.PRUNED
        assert [t.id for t in store.trials(sid, states=(TrialState.PRUNED,))] == [a.id]
        with pytest.raises(StoreError, match="unknown trial state 'DONE'"):
            store.trials(sid, states=("DONE",))


# --------------------------------------------------------------------------- open_results: read-only, spec-checked


@pytest.fixture(autouse=True)
def analytic_backend():
    undo = fakes.register_analytic()
    yield
    undo()


def test_open_results_creates_nothing_for_a_study_never_run(tmp_path):
    study = make_study(tmp_path, budget=1)
    with pytest.raises(StoreError, match="does not exist"):
        open_results(study)
    assert not (tmp_path / "unit.db").exists()


def test_open_results_refuses_a_changed_spec_and_writes_nothing(tmp_path):
    from calib.calibrator import run_study

    study = make_study(tmp_path, budget=1)
    run_study(study, executor=fakes.InlineExecutor())
    db = tmp_path / "unit.db"
    before = db.stat().st_mtime_ns, db.read_bytes()
    store, sid = open_results(study)
    try:
        assert len(store.trials(sid)) == 2
    finally:
        store.close()
    with pytest.raises(StudyConflict, match="objective"):
        open_results(make_study(tmp_path, budget=1, objective="max"))
    assert (db.stat().st_mtime_ns, db.read_bytes()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["unit.db"]


# --------------------------------------------------------------------------- the one time limit


def test_every_deadline_derives_from_the_one_limit():
    t = Timeout(5)
    assert t.run_s == 5.0
    assert t.deadline_s == pytest.approx(5 * 1.5 + 10) and t.backstop_s == pytest.approx(15.0)
    assert not t.expired(None, 1e9)  # a job that has not started is never past its deadline
    assert not t.expired(100.0, 100.0 + t.deadline_s) and t.expired(100.0, 100.0 + t.deadline_s + 0.01)
    assert Timeout(None).deadline_s is None and not Timeout(None).expired(0.0, 1e12)
    for bad in (0, -1, float("inf"), float("nan")):
        with pytest.raises(ValueError):
            Timeout(bad)


def test_the_yade_default_and_the_study_limit_come_from_the_same_object(tmp_path):
    from calib.backends.yade import DEFAULT_TIMEOUT_S, YadeBackend
    from calib.jobs import make_backend

    assert DEFAULT_TIMEOUT_S == DEFAULT_RUN_S == Timeout().run_s
    assert YadeBackend().timeout_s == DEFAULT_RUN_S
    study = make_study(tmp_path, timeout_s=42)
    yade, alarm = make_backend("yade", {"timeout_s": 7}, Timeout.from_study(study))
    assert yade.timeout_s == 42 and alarm == Timeout(42).backstop_s  # its own child limit first, the alarm behind it
    analytic, alarm = make_backend("analytic", {}, Timeout.from_study(study))
    assert alarm == 42 and "timeout_s" not in analytic.options  # in-process: the wrapper's alarm is the limit


def _in_a_thread(fn):
    box: dict = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            box["error"] = exc

    t = threading.Thread(target=target)
    t.start()
    t.join(30)
    assert not t.is_alive(), "the time limit did not stop the thread"
    return box


def test_the_job_wrapper_stops_an_in_process_engine_outside_the_main_thread():
    """Dask runs jobs in threads, where no alarm can be set: the wrapper's timer stops Python-level work there."""
    from calib.jobs import time_limit

    def spin():
        with time_limit(0.3):
            n = 0
            while True:  # a long computation in Python (like the engine between two kernel calls)
                n += 1

    box = _in_a_thread(spin)
    assert isinstance(box.get("error"), BackendTimeout) and "0.3 s (backend.timeout_s)" in str(box["error"])

    def quick():
        with time_limit(0.2):
            value = sum(range(1000))
        time.sleep(0.5)  # past the limit: nothing may arrive after the block ended
        return value

    assert _in_a_thread(quick) == {"value": 499500}
