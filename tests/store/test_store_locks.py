"""Coordinator leases: one owner per scope, "*" covers the study, stale leases are taken over."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
from datetime import datetime, timedelta, timezone

import pytest
from sqlalchemy import update

from calib.errors import StudyConflict
from calib.store import TrialStore, make_lock_owner
from calib.store.models import LockRow

HOST = socket.gethostname()


def dead_pid() -> int:
    """The pid of a process of this host that has exited (and been reaped)."""
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True, timeout=60)
    return int(proc.stdout)


def test_second_owner_of_the_whole_study_is_refused(store, study_id):
    a, b = make_lock_owner(), make_lock_owner()
    assert a.split(":")[:2] == [HOST, str(os.getpid())] and a != b
    store.acquire_lock(study_id, "*", a)
    store.acquire_lock(study_id, "*", a)  # again by the holder: a refresh
    with pytest.raises(StudyConflict) as err:
        store.acquire_lock(study_id, "*", b)
    msg = str(err.value)
    assert a in msg and "since" in msg and "'millet'" in msg
    with pytest.raises(StudyConflict):
        store.acquire_lock(study_id, "12.3", b)  # "*" covers every moisture
    store.release_lock(study_id, "*", a)
    store.acquire_lock(study_id, "*", b)
    assert [(lk.scope, lk.owner) for lk in store.locks(study_id)] == [("*", b)]


def test_moisture_scopes_coexist_but_block_the_whole_study(store, study_id):
    a, b, c = make_lock_owner(), make_lock_owner(), make_lock_owner()
    store.acquire_lock(study_id, "12.3", a)
    store.acquire_lock(study_id, "20.1", b)
    with pytest.raises(StudyConflict, match="scope '12.3'"):
        store.acquire_lock(study_id, "12.3", c)
    with pytest.raises(StudyConflict):
        store.acquire_lock(study_id, "*", c)
    assert {lk.scope: lk.owner for lk in store.locks(study_id)} == {"12.3": a, "20.1": b}


def test_lease_with_an_old_heartbeat_is_taken_over(store, study_id):
    old, new = f"elsewhere:4242:{'a' * 12}", make_lock_owner()
    store.acquire_lock(study_id, "*", old)
    with store._session(write=True) as s:  # its coordinator stopped beating ten minutes ago
        s.execute(update(LockRow).values(heartbeat_at=datetime.now(timezone.utc) - timedelta(minutes=10)))
    with pytest.raises(StudyConflict):
        store.acquire_lock(study_id, "*", new, stale_after_s=3600)  # not stale by that measure
    store.acquire_lock(study_id, "*", new, stale_after_s=60)
    assert [lk.owner for lk in store.locks(study_id)] == [new]
    with pytest.raises(StudyConflict, match=f"now held by {new}"):
        store.refresh_lock(study_id, "*", old)  # the old coordinator learns it lost the lease
    store.refresh_lock(study_id, "*", new)


def test_lease_of_a_dead_process_on_this_host_is_taken_over_at_once(store, study_id):
    ghost = f"{HOST}:{dead_pid()}:{'b' * 12}"
    store.acquire_lock(study_id, "*", ghost)
    heir = make_lock_owner()
    store.acquire_lock(study_id, "*", heir)  # the ghost's heartbeat is fresh, but its pid is gone
    assert [lk.owner for lk in store.locks(study_id)] == [heir]
    alive = f"{HOST}:{os.getpid()}:{'c' * 12}"  # another owner whose pid lives: the heir keeps its lease
    with pytest.raises(StudyConflict, match=heir):
        store.acquire_lock(study_id, "*", alive)


def test_racing_owners_on_sqlite_exactly_one_wins(sqlite_url, study_id):
    stores = [TrialStore(sqlite_url) for _ in range(6)]
    barrier = threading.Barrier(len(stores))
    won: list[str] = []
    refused: list[str] = []

    def race(s: TrialStore) -> None:
        me = make_lock_owner()
        barrier.wait()
        try:
            s.acquire_lock(study_id, "*", me)
            won.append(me)
        except StudyConflict:
            refused.append(me)

    threads = [threading.Thread(target=race, args=(s,)) for s in stores]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for s in stores:
        s.close()
    assert len(won) == 1 and len(refused) == 5
