"""Trials, runs, studies and samples: what goes in comes out, and bad writes are refused."""

from __future__ import annotations

import math
import sqlite3
import threading

import numpy as np
import pytest
from sqlalchemy.exc import SQLAlchemyError

from calib.shear import Packing, ShearResult
from calib.errors import StoreError, StudyConflict
from calib.store import TrialStore


def test_trial_and_run_round_trip_keeps_the_whole_curve(store, study_id, make_result):
    trial = store.create_trial(study_id, 12.3, {"cohesion_pa": 2500.0, "eta": np.float64(0.35)})
    assert (trial.state, trial.number, trial.moisture_pct) == ("RUNNING", 0, 12.3)
    assert trial.heartbeat_at is not None and trial.finished_at is None

    res = make_result(peak_kpa=14.5, peak_at_mm=2.0)
    run = store.add_run(trial.id, 9.8, "dem", "key-a", "COMPLETE", result=res)
    assert run.tau_max_kpa == pytest.approx(14.5, rel=1e-12)  # the closed-form peak of the curve
    assert run.displacement_at_peak_mm == pytest.approx(2.0)
    assert run.wall_s == 1.75  # defaults to result.wall_s['total']

    [back] = store.runs(trial_id=trial.id)
    got = back.result()
    for name in ShearResult.ARRAYS:
        np.testing.assert_array_equal(getattr(got, name), getattr(res, name))
    assert got.counts == res.counts and got.steps == res.steps and got.wall_s == res.wall_s
    assert got.diagnostics["unbalanced"] == 1e-4 and math.isnan(got.diagnostics["missing"])
    assert got.packing is None  # samples are kept apart (save_sample)
    got.check()

    store.finish_trial(trial.id, "COMPLETE", 0.042, details={"rel_errors": [0.01, 0.05, 0.066], "phi_deg": 33.0})
    [done] = store.trials(study_id)
    assert (done.state, done.objective) == ("COMPLETE", 0.042)
    assert done.details == {"rel_errors": [0.01, 0.05, 0.066], "phi_deg": 33.0}
    assert done.params == {"cohesion_pa": 2500.0, "eta": 0.35}
    assert done.finished_at >= done.created_at
    assert [r.id for r in store.runs(study_id=study_id)] == [run.id]


def test_numbers_are_consecutive_per_study_and_moisture(store, study_id):
    other = store.get_or_create_study("other", {"name": "other"}, "hash-x")
    nums = [store.create_trial(study_id, 12.3, {}).number for _ in range(3)]
    nums.append(store.create_trial(study_id, 12.300000000001, {}).number)  # same moisture to 3 decimals
    assert nums == [0, 1, 2, 3]
    assert store.create_trial(study_id, 20.1, {}).number == 0
    assert store.create_trial(other, 12.3, {}).number == 0
    with pytest.raises(StoreError, match="trial number 2 at moisture 12.3"):
        store.create_trial(study_id, 12.3, {}, number=2)
    assert store.create_trial(study_id, 12.3, {}, number=10).number == 10
    assert store.create_trial(study_id, 12.3, {}).number == 11

    listed = store.trials(study_id)
    assert [(t.moisture_pct, t.number) for t in listed] == [(12.3, n) for n in (0, 1, 2, 3, 10, 11)] + [(20.1, 0)]
    assert len(store.trials(study_id, moisture_pct=12.3)) == 6
    store.finish_trial(listed[0].id, "FAILED", error="boom")
    assert [t.number for t in store.trials(study_id, 12.3, states=("FAILED",))] == [0]
    with pytest.raises(StoreError, match="unknown trial state"):
        store.trials(study_id, states=("DONE",))


def test_concurrent_creates_on_sqlite_get_unique_numbers(sqlite_url, study_id):
    stores = [TrialStore(sqlite_url) for _ in range(4)]
    got: list[int] = []
    barrier = threading.Barrier(len(stores))

    def work(s: TrialStore) -> None:
        barrier.wait()
        for _ in range(10):
            got.append(s.create_trial(study_id, 15.0, {}).number)

    threads = [threading.Thread(target=work, args=(s,)) for s in stores]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for s in stores:
        s.close()
    assert sorted(got) == list(range(40))


def test_find_run_reuses_only_complete_runs_and_a_failed_one_is_replaced(store, study_id, make_result):
    t1 = store.create_trial(study_id, 12.3, {})
    failed = store.add_run(t1.id, 9.8, "dem", "key-b", "FAILED", error="BackendTimeout: ran past 60 s", wall_s=60.0)
    assert failed.result_data is None and store.find_run("key-b") is None
    with pytest.raises(StoreError, match="has no result"):
        failed.result()

    retry = store.add_run(t1.id, 9.8, "dem", "key-b", "COMPLETE", result=make_result())
    assert retry.id == failed.id and retry.error is None
    assert [r.status for r in store.runs(t1.id)] == ["COMPLETE"]  # each (trial, load) once

    with pytest.raises(StoreError, match="already has a COMPLETE run at 9.8 kPa"):
        store.add_run(t1.id, 9.8, "dem", "key-b", "COMPLETE", result=make_result())

    t2 = store.create_trial(study_id, 12.3, {})
    found = store.find_run("key-b")  # the same exact test asked by another trial
    assert found is not None and found.trial_id == t1.id and found.tau_max_kpa == pytest.approx(12.0)
    assert store.find_run("key-unknown") is None
    assert store.runs(t2.id) == []


def test_add_run_checks_its_input(store, study_id):
    t = store.create_trial(study_id, 12.3, {})
    with pytest.raises(StoreError, match="needs its result"):
        store.add_run(t.id, 9.8, "dem", "k", "COMPLETE")
    with pytest.raises(StoreError, match="status must be COMPLETE or FAILED"):
        store.add_run(t.id, 9.8, "dem", "k", "RUNNING")
    with pytest.raises(StoreError, match="no trial with id 999"):
        store.add_run(999, 9.8, "dem", "k", "FAILED", error="x")


def test_finish_trial_rules(store, study_id):
    a, b, c = (store.create_trial(study_id, 12.3, {}) for _ in range(3))
    with pytest.raises(StoreError, match="needs a finite objective"):
        store.finish_trial(a.id, "COMPLETE", float("nan"))
    store.finish_trial(a.id, "FAILED", float("nan"), error="objective is NaN")
    store.finish_trial(b.id, "PRUNED")
    with pytest.raises(StoreError, match="already FAILED"):
        store.finish_trial(a.id, "COMPLETE", 0.1)
    with pytest.raises(StoreError, match="state must be"):
        store.finish_trial(c.id, "RUNNING")
    by_id = {t.id: t for t in store.trials(study_id)}
    assert (by_id[a.id].state, by_id[a.id].objective, by_id[a.id].error) == ("FAILED", None, "objective is NaN")
    assert by_id[b.id].state == "PRUNED" and by_id[c.id].state == "RUNNING"


def test_heartbeat_moves_only_running_trials(store, study_id):
    a, b = store.create_trial(study_id, 12.3, {}), store.create_trial(study_id, 12.3, {})
    store.finish_trial(b.id, "FAILED", error="x")
    b_done = store.trial(b.id)
    store.heartbeat([a.id, b.id])
    assert store.trial(a.id).heartbeat_at > a.heartbeat_at
    assert store.trial(b.id).heartbeat_at == b_done.heartbeat_at
    store.heartbeat([])


def test_changed_spec_is_refused_naming_the_changed_key(store):
    spec = {"name": "m", "optimizer": {"budget": 20, "seed": 1}, "lab": {"points": [1.0, 2.0, 3.0]}}
    sid = store.get_or_create_study("m", spec, "h-1")
    assert store.get_or_create_study("m", spec, "h-1") == sid
    rec = store.find_study("m")
    assert rec.spec == spec and rec.spec_hash == "h-1" and rec.id == sid
    assert store.find_study("nope") is None

    changed = {"name": "m", "optimizer": {"budget": 40, "seed": 1}, "lab": {"points": [1.0, 2.0, 3.5]}}
    with pytest.raises(StudyConflict) as err:
        store.get_or_create_study("m", changed, "h-2")
    msg = str(err.value)
    assert "optimizer.budget" in msg and "lab.points[2]" in msg and "optimizer.seed" not in msg
    assert "new study name" in msg and "\n" not in msg


def test_samples_round_trip_bit_exact(store, study_id):
    rng = np.random.default_rng(7)
    p = Packing(rng.uniform(0, 60, (300, 3)), rng.uniform(0.85, 0.95, 300), {"unbalanced_force": 8e-4, "coordination": 4.2})
    store.save_sample("m12.3-seed0", study_id, 12.3, p)
    store.save_sample("m12.3-seed0", study_id, 12.3, p)  # same packing again: a no-op
    back = store.load_sample("m12.3-seed0")
    np.testing.assert_array_equal(back.positions_mm, p.positions_mm)
    np.testing.assert_array_equal(back.radii_mm, p.radii_mm)
    assert back.meta == p.meta and back.digest() == p.digest()
    assert store.load_sample("none") is None
    other = Packing(p.positions_mm + 1e-9, p.radii_mm)
    with pytest.raises(StoreError, match="already stored with another packing"):
        store.save_sample("m12.3-seed0", study_id, 12.3, other)


def test_sqlite_is_in_wal_mode_and_readers_are_not_blocked_by_a_writer(sqlite_url, store, study_id):
    path = sqlite_url.removeprefix("sqlite:///")
    raw = sqlite3.connect(path, isolation_level=None)
    assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    store.create_trial(study_id, 12.3, {})
    raw.execute("BEGIN IMMEDIATE")  # another process holds the write lock
    raw.execute("UPDATE trials SET error = 'x'")
    try:
        reader = TrialStore(sqlite_url, create=False)
        assert [t.error for t in reader.trials(study_id)] == [None]  # sees the last commit, does not wait
        reader.close()
    finally:
        raw.execute("ROLLBACK")
        raw.close()


def test_a_broken_write_is_a_store_error_not_a_sqlalchemy_error(sqlite_url, store, study_id, make_result):
    t = store.create_trial(study_id, 12.3, {})
    raw = sqlite3.connect(sqlite_url.removeprefix("sqlite:///"))
    raw.execute("DROP TABLE runs")
    raw.commit()
    raw.close()
    with pytest.raises(StoreError) as err:
        store.add_run(t.id, 9.8, "dem", "k", "COMPLETE", result=make_result())
    assert not isinstance(err.value, SQLAlchemyError) and isinstance(err.value.__cause__, SQLAlchemyError)
    assert "no such table: runs" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(StoreError, match=r"params\.obj: a object cannot be stored"):
        store.create_trial(study_id, 12.3, {"obj": object()})
    assert [x.number for x in store.trials(study_id)] == [0]  # nothing half-written


def test_missing_file_without_create_names_the_path(tmp_path):
    path = tmp_path / "absent.db"
    with pytest.raises(StoreError, match="absent.db does not exist"):
        TrialStore(f"sqlite:///{path}", create=False)
    assert not path.exists()
    with pytest.raises(StoreError, match="directory .* does not exist"):
        TrialStore(f"sqlite:///{tmp_path / 'no' / 'dir.db'}")


def test_a_foreign_database_is_not_taken_over(tmp_path):
    path = tmp_path / "foreign.db"
    raw = sqlite3.connect(path)
    raw.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY)")
    raw.commit()
    raw.close()
    with pytest.raises(StoreError, match=r"holds tables \(customers\) but no calib schema"):
        TrialStore(f"sqlite:///{path}")


def test_in_memory_store_works(make_result):
    with TrialStore("sqlite://") as s:
        sid = s.get_or_create_study("mem", {}, "h")
        t = s.create_trial(sid, 5.0, {})
        s.add_run(t.id, 4.9, "dem", "k", "COMPLETE", result=make_result())
        assert s.find_run("k").trial_id == t.id


def test_two_processes_create_the_same_new_file_at_once(tmp_path):
    import subprocess
    import sys

    url = f"sqlite:///{tmp_path / 'race.db'}"
    code = (
        "import sys, time; from calib.store import TrialStore\n"
        "t = float(sys.argv[2]); time.sleep(max(0.0, t - time.time()))\n"
        "s = TrialStore(sys.argv[1]); sid = s.get_or_create_study('race', {}, 'h')\n"
        "print(s.create_trial(sid, 1.0, {}).number)\n"
    )
    import time

    start = f"{time.time() + 1.5}"
    procs = [
        subprocess.Popen([sys.executable, "-c", code, url, start], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(3)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [e for _, e in outs]
    assert sorted(int(o) for o, _ in outs) == [0, 1, 2]


def test_diagnosis_runs_keep_complete_runs_replace_failed_ones_and_are_found_from_every_table(store, study_id, make_result):
    store.add_diagnosis_run(study_id, "k1", "base", 11.2, 1_000_000, 11.96, "dem", "FAILED", error="blew apart")
    store.add_diagnosis_run(study_id, "k1", "base", 11.2, 1_000_000, 11.96, "dem", "COMPLETE", result=make_result(9.0))
    with pytest.raises(StoreError, match="already has a COMPLETE diagnosis run"):
        store.add_diagnosis_run(study_id, "k1", "base", 11.2, 1_000_000, 11.96, "dem", "COMPLETE", result=make_result())
    with pytest.raises(StoreError, match="needs its result"):
        store.add_diagnosis_run(study_id, "k2", "base", 11.2, 1_000_000, 11.96, "dem", "COMPLETE")
    runs = store.diagnosis_runs(study_id)
    assert [(r.test_key, r.status, r.label) for r in runs] == [("k1", "COMPLETE", "base")]
    assert runs[0].tau_max_kpa == pytest.approx(9.0)
    trial = store.create_trial(study_id, 11.2, {"cohesion_pa": 1e4, "eta": 0.05})
    store.add_run(trial.id, 11.96, "dem", "search-key", "COMPLETE", result=make_result(7.0))
    store.add_validation_run(trial.id, 1_000_001, 11.96, "dem", "valid-key", "COMPLETE", result=make_result(8.0))
    store.add_validation_run(trial.id, 1_000_002, 11.96, "dem", "failed-key", "FAILED", error="x")
    found = store.completed_results(["k1", "search-key", "valid-key", "failed-key", "none"])
    assert set(found) == {"k1", "search-key", "valid-key"}
    assert [found[k]["tau_max_kpa"] for k in ("k1", "search-key", "valid-key")] == pytest.approx([9.0, 7.0, 8.0])
