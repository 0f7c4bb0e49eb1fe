"""The trial store on a real PostgreSQL server: two coordinators on one database.

Needs ``CALIB_TEST_POSTGRES_URL`` (``eval "$(.ci/postgres.sh)"`` starts a
throwaway server and prints it). Without it these tests skip, unless
``CI_REQUIRE_POSTGRES=1``, where they fail. Each test gets a fresh database.
"""

from __future__ import annotations

import math
import os
import threading
import uuid

import numpy as np
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from calib.errors import StudyConflict
from calib.store import TrialStore, current_revision, head_revision, make_lock_owner

pytestmark = pytest.mark.postgres


@pytest.fixture
def pg_url():
    base = os.environ.get("CALIB_TEST_POSTGRES_URL")
    if not base:
        reason = "CALIB_TEST_POSTGRES_URL is not set (start a server with: eval \"$(.ci/postgres.sh)\")"
        if os.environ.get("CI_REQUIRE_POSTGRES") == "1":
            pytest.fail(f"CI_REQUIRE_POSTGRES=1 but {reason}")
        pytest.skip(reason)
    name = f"calib_t_{uuid.uuid4().hex[:12]}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(base).set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def _run_threads(targets) -> list[BaseException]:
    errors: list[BaseException] = []

    def wrap(fn):
        def inner():
            try:
                fn()
            except BaseException as exc:  # collected and re-raised by the test
                errors.append(exc)

        return inner

    threads = [threading.Thread(target=wrap(fn)) for fn in targets]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    return errors


def test_two_stores_open_an_empty_database_at_once(pg_url):
    stores: list[TrialStore] = []
    barrier = threading.Barrier(2)

    def open_one():
        barrier.wait()
        stores.append(TrialStore(pg_url))

    assert _run_threads([open_one, open_one]) == []
    assert current_revision(pg_url) == head_revision()
    for s in stores:
        s.close()


def test_two_coordinators_number_trials_uniquely(pg_url):
    setup = TrialStore(pg_url)
    sid = setup.get_or_create_study("millet", {"name": "millet"}, "h")
    stores = [TrialStore(pg_url) for _ in range(4)]
    barrier = threading.Barrier(len(stores))
    # two coordinators per moisture: the same (study, moisture) is contended too
    plan = [(stores[0], 12.3), (stores[1], 20.1), (stores[2], 12.3), (stores[3], 20.1)]

    def coordinator(s: TrialStore, m: float):
        def go():
            assert s.get_or_create_study("millet", {"name": "millet"}, "h") == sid
            barrier.wait()
            for _ in range(15):
                t = s.create_trial(sid, m, {"m": m})
                s.heartbeat([t.id])

        return go

    assert _run_threads([coordinator(s, m) for s, m in plan]) == []
    for m in (12.3, 20.1):
        assert [t.number for t in setup.trials(sid, moisture_pct=m)] == list(range(30))
    for s in stores + [setup]:
        s.close()


def test_locks_are_exclusive_across_coordinators(pg_url):
    setup = TrialStore(pg_url)
    sid = setup.get_or_create_study("millet", {}, "h")
    stores = [TrialStore(pg_url) for _ in range(6)]
    barrier = threading.Barrier(len(stores))
    won: list[str] = []

    def race(s: TrialStore):
        def go():
            me = make_lock_owner()
            barrier.wait()
            try:
                s.acquire_lock(sid, "*", me)
                won.append(me)
            except StudyConflict:
                pass

        return go

    assert _run_threads([race(s) for s in stores]) == []
    assert len(won) == 1 and [lk.owner for lk in setup.locks(sid)] == won
    setup.release_lock(sid, "*", won[0])

    # one coordinator per moisture range: both get theirs, a third is refused
    a, b = make_lock_owner(), make_lock_owner()
    stores[0].acquire_lock(sid, "12.3", a)
    stores[1].acquire_lock(sid, "20.1", b)
    with pytest.raises(StudyConflict, match=a):
        stores[2].acquire_lock(sid, "12.3", make_lock_owner())
    with pytest.raises(StudyConflict):
        stores[3].acquire_lock(sid, "*", make_lock_owner())
    for s in stores + [setup]:
        s.close()


def test_round_trip_on_postgres(pg_url, make_result):
    with TrialStore(pg_url) as s:
        sid = s.get_or_create_study("m", {"a": {"b": 1}}, "h1")
        with pytest.raises(StudyConflict, match="a.b"):
            s.get_or_create_study("m", {"a": {"b": 2}}, "h2")
        t = s.create_trial(sid, 12.3, {"eta": 0.3})
        res = make_result()
        s.add_run(t.id, 9.8, "dem", "k", "COMPLETE", result=res)
        got = s.find_run("k").result()
        np.testing.assert_array_equal(got.shear_stress_kpa, res.shear_stress_kpa)
        assert math.isnan(got.diagnostics["missing"])  # PostgreSQL's json refuses bare NaN: stored as "NaN"
        s.finish_trial(t.id, "COMPLETE", 0.1, details={"rel_errors": [0.1, float("inf")]})
        assert s.trials(sid)[0].details == {"rel_errors": [0.1, "Infinity"]}
        s.save_sample("k1", sid, 12.3, res.packing)
        np.testing.assert_array_equal(s.load_sample("k1").radii_mm, res.packing.radii_mm)


def test_head_schema_matches_the_models_on_postgres(pg_url):
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from calib.store.models import Base

    TrialStore(pg_url).close()
    engine = create_engine(pg_url)
    with engine.connect() as conn:
        diffs = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    engine.dispose()
    assert diffs == []
