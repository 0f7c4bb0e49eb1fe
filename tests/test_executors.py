"""Executors: the same contract tests on the local pool and on a real Dask LocalCluster.

Job functions are top-level functions of this module: worker processes are
started with ``spawn`` (both executors) and import them by name, which works
because the workers inherit the coordinator's ``sys.path``.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import psutil
import pytest

from calib.errors import CalibError, ExecutorError
from calib.executors import EXECUTORS, DaskExecutor, Executor, LocalExecutor, make_executor

# --------------------------------------------------------------------------- job functions (run in workers)


def sum_of_squares(n: int) -> tuple[int, int]:
    """sum_{i<n} i^2, computed the slow way, and the pid that computed it."""
    return sum(i * i for i in range(n)), os.getpid()


def sleep_and_return(seconds: float, value: str) -> str:
    time.sleep(seconds)
    return value


def raise_value_error(what: str) -> None:
    raise ValueError(f"bad input {what}")


def kill_worker_first_time(marker: str, value: int) -> int:
    """Die by SIGKILL on the first attempt only (the marker file remembers it)."""
    path = Path(marker)
    if not path.exists():
        path.write_text("died once")
        os.kill(os.getpid(), signal.SIGKILL)
    return value * 10


def always_kill_worker(log: str) -> None:
    """Record the attempt, then die by SIGKILL, every time."""
    with open(log, "a") as fh:
        fh.write(f"{os.getpid()}\n")
    os.kill(os.getpid(), signal.SIGKILL)


def write_pid_then_sleep(pid_dir: str, seconds: float) -> int:
    """Leave this attempt's pid in ``pid_dir`` (one file per attempt), then work for a while."""
    attempt = len(os.listdir(pid_dir)) + 1
    Path(pid_dir, f"attempt-{attempt}").write_text(str(os.getpid()))
    time.sleep(seconds)
    return attempt


def chatty(value: int) -> int:
    print("CHATTY-JOB-OUTPUT", flush=True)
    return value + 1


# --------------------------------------------------------------------------- fixtures


def _children() -> set[int]:
    """Child processes of this test process, minus multiprocessing's resource tracker.

    The resource tracker is one per interpreter, started by the first ``spawn``
    and shared by everything in the process; it belongs to no executor.
    """
    pids = set()
    for child in psutil.Process().children(recursive=True):
        try:
            if "multiprocessing.resource_tracker" in " ".join(child.cmdline()):
                continue
        except psutil.Error:
            continue
        pids.add(child.pid)
    return pids


def _build(kind: str, **kw) -> Executor:
    if kind == "local":
        return LocalExecutor(workers=2, **kw)
    return DaskExecutor(workers=2, **kw)


@pytest.fixture(params=["local", "dask"])
def executor(request):
    ex = _build(request.param)
    yield ex
    ex.close()


# --------------------------------------------------------------------------- contract


def test_results_come_back_and_match(executor):
    ns = list(range(50, 2000, 150))
    jobs = [executor.submit(f"sq-{n}", sum_of_squares, n) for n in ns]
    assert executor.slots == 2
    pids = set()
    for n, job in zip(ns, jobs):
        value, pid = executor.result(job)
        assert value == (n - 1) * n * (2 * n - 1) // 6  # closed form of sum_{i<n} i^2
        assert job.key == f"sq-{n}" and job.attempts == 1
        pids.add(pid)
    assert os.getpid() not in pids  # computed in workers, not in the coordinator
    assert len(pids) <= 2


def test_kwargs_and_positional_only_names(executor):
    # 'key' and 'fn' as the job's own keyword names must reach the job
    job = executor.submit("kw", dict, key="k", fn="f")
    assert executor.result(job) == {"key": "k", "fn": "f"}


def test_wait_returns_first_completed(executor):
    # warm up so that both workers are up before the race starts
    executor.result(executor.submit("warm", sleep_and_return, 0.0, "w"))
    slow = executor.submit("slow", sleep_and_return, 2.0, "slow")
    fast = executor.submit("fast", sleep_and_return, 0.05, "fast")
    t0 = time.monotonic()
    done, pending = executor.wait([slow, fast], timeout=30)
    assert done == [fast] and pending == [slow]
    assert time.monotonic() - t0 < 1.5
    assert executor.result(fast) == "fast"
    done, pending = executor.wait([slow], timeout=0.05)
    assert done == [] and pending == [slow]
    assert executor.wait([], timeout=0.0) == ([], [])
    assert executor.result(slow) == "slow"
    done, pending = executor.wait([slow, fast])
    assert done == [slow, fast] and pending == []


def test_worker_killed_once_is_resubmitted_and_nothing_is_lost(executor, tmp_path):
    before = [executor.submit(f"before-{i}", sum_of_squares, 100 + i) for i in range(4)]
    before_values = [executor.result(job) for job in before]
    victim = executor.submit("victim", kill_worker_first_time, str(tmp_path / "marker"), 7)
    others = [executor.submit(f"other-{i}", sleep_and_return, 0.2, f"o{i}") for i in range(3)]
    assert executor.result(victim) == 70
    assert victim.attempts == 2
    assert (tmp_path / "marker").read_text() == "died once"
    assert [executor.result(job) for job in others] == ["o0", "o1", "o2"]
    # same values *and* same worker pids: finished results were not recomputed
    # (Dask keeps results on workers; the executor must have fetched them home)
    assert [executor.result(job) for job in before] == before_values


def test_worker_killed_from_outside_is_resubmitted(executor, tmp_path):
    pid_dir = tmp_path / "pids"
    pid_dir.mkdir()
    job = executor.submit("long", write_pid_then_sleep, str(pid_dir), 1.0)
    first = pid_dir / "attempt-1"
    deadline = time.monotonic() + 60
    while not first.exists() or not first.read_text():
        assert time.monotonic() < deadline, "the job never started"
        time.sleep(0.02)
    os.kill(int(first.read_text()), signal.SIGKILL)
    assert executor.result(job) == 2  # the second attempt finished it
    assert job.attempts == 2
    assert int((pid_dir / "attempt-2").read_text()) != int(first.read_text())


def test_job_that_always_kills_its_worker_fails_after_max_retries(executor, tmp_path):
    log = tmp_path / "attempts.log"
    bad = executor.submit("trial-3/load-2", always_kill_worker, str(log))
    good = executor.submit("good", sum_of_squares, 10)
    with pytest.raises(ExecutorError, match=r"trial-3/load-2.*killed") as info:
        executor.result(bad)
    assert isinstance(info.value, CalibError)
    assert f"{executor.max_retries}" in str(info.value)
    assert len(log.read_text().split()) == executor.max_retries + 1  # first run + max_retries resubmissions
    assert bad.attempts == executor.max_retries + 1
    assert executor.result(good) == (285, executor.result(good)[1])
    # the executor still works after giving up on one job
    assert executor.result(executor.submit("after", sum_of_squares, 4))[0] == 14


def test_max_retries_zero_gives_up_at_the_first_loss(tmp_path):
    with LocalExecutor(workers=1, max_retries=0) as ex:
        log = tmp_path / "attempts.log"
        with pytest.raises(ExecutorError, match="'once'.*SIGKILL"):
            ex.result(ex.submit("once", always_kill_worker, str(log)))
        assert len(log.read_text().split()) == 1


def test_function_exception_is_reraised(executor):
    job = executor.submit("bad", raise_value_error, "x=3")
    with pytest.raises(ValueError, match="bad input x=3"):
        executor.result(job)
    done, pending = executor.wait([job])
    assert done == [job]
    ok = executor.submit("ok", sum_of_squares, 3)
    assert executor.result(ok)[0] == 5


def test_local_exception_carries_worker_traceback():
    with LocalExecutor(workers=1) as ex:
        with pytest.raises(ValueError) as info:
            ex.result(ex.submit("bad", raise_value_error, "y"))
    assert "raise_value_error" in str(info.value.__cause__)


@pytest.mark.parametrize("kind", ["local", "dask"])
def test_close_leaves_no_child_processes(kind):
    baseline = _children()
    ex = _build(kind)
    assert ex.result(ex.submit("one", sum_of_squares, 5))[0] == 30
    assert _children() - baseline  # it did start workers
    running = ex.submit("still-running", sleep_and_return, 30.0, "never")
    time.sleep(0.3)
    ex.close()
    ex.close()  # idempotent
    deadline = time.monotonic() + 10
    while _children() - baseline and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _children() - baseline == set()
    with pytest.raises(ExecutorError, match="closed"):
        ex.submit("late", sum_of_squares, 1)
    with pytest.raises(ExecutorError, match="'still-running' did not finish"):
        ex.result(running)


def test_local_workers_keep_coordinator_stdout_clean(capfd):
    with LocalExecutor(workers=1) as ex:
        assert ex.result(ex.submit("chatty", chatty, 1)) == 2
    out, err = capfd.readouterr()
    assert "CHATTY-JOB-OUTPUT" not in out
    assert "CHATTY-JOB-OUTPUT" in err


def test_unpicklable_job_is_refused_at_submit():
    with LocalExecutor(workers=1) as ex:
        with pytest.raises(ExecutorError, match="'lambda-job'.*top-level"):
            ex.submit("lambda-job", lambda: 1)


def test_wait_refuses_foreign_jobs():
    with LocalExecutor(workers=1) as a, LocalExecutor(workers=1) as b:
        job = a.submit("a", sum_of_squares, 2)
        with pytest.raises(ExecutorError, match="not submitted to this executor"):
            b.wait([job])
        assert a.result(job)[0] == 1


def test_dask_executor_uses_an_existing_cluster_and_leaves_it_running():
    import distributed

    with distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
        scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
    ) as cluster:
        with make_executor("dask", address=cluster.scheduler_address) as ex:
            assert ex.slots == 1
            assert ex.result(ex.submit("remote", sum_of_squares, 4))[0] == 14
        with distributed.Client(cluster, set_as_default=False) as client:  # still up after close()
            assert sum(client.nthreads().values()) == 1


# --------------------------------------------------------------------------- registry and options


def test_registry_and_make_executor():
    assert EXECUTORS == {"local": LocalExecutor, "dask": DaskExecutor}
    with make_executor("local", workers=1, max_retries=1) as ex:
        assert isinstance(ex, LocalExecutor) and ex.slots == 1 and ex.max_retries == 1


def test_unknown_kind_names_the_choices():
    with pytest.raises(ExecutorError, match=r"'daks'.*dask, local.*did you mean 'dask'"):
        make_executor("daks")


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: make_executor("local", address="tcp://h:8786"), "address applies to kind 'dask' only"),
        (lambda: make_executor("local", retries=3), "unknown option.*retries"),
        (lambda: LocalExecutor(workers=0), "workers must be an integer >= 1"),
        (lambda: LocalExecutor(workers=1, max_retries=-1), "max_retries must be an integer >= 0"),
        (lambda: DaskExecutor(address="tcp://127.0.0.1:8786", workers=2), "workers applies to a LocalCluster only"),
    ],
)
def test_bad_options_are_refused(call, match):
    with pytest.raises(ExecutorError, match=match):
        call()


# --------------------------------------------------------------------------- cancel and started


def _wait_started(executor, job, timeout: float = 60.0) -> float:
    deadline = time.monotonic() + timeout
    while (started := executor.started(job)) is None:
        assert time.monotonic() < deadline, f"{job.key} never started"
        time.sleep(0.05)
    return started


def test_a_running_job_is_cancelled_its_worker_replaced_and_never_run_again(executor, tmp_path):
    executor.result(executor.submit("warm", sum_of_squares, 3))
    pid_dir = tmp_path / "pids"
    pid_dir.mkdir()
    t0 = time.monotonic()
    stuck = executor.submit("stuck", write_pid_then_sleep, str(pid_dir), 600.0)
    assert t0 <= _wait_started(executor, stuck) <= time.monotonic()
    first = pid_dir / "attempt-1"
    deadline = time.monotonic() + 60
    while not first.exists() or not first.read_text():
        assert time.monotonic() < deadline
        time.sleep(0.02)
    pid = int(first.read_text())
    os.kill(pid, signal.SIGSTOP)  # a hung worker: alive, but it will never answer
    assert executor.cancel(stuck, "past its deadline") is True
    with pytest.raises(ExecutorError, match="'stuck' cancelled: past its deadline"):
        executor.result(stuck)
    assert executor.started(stuck) is None
    gone = time.monotonic() + 60
    while psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
        assert time.monotonic() < gone, "the stuck worker was not stopped"
        time.sleep(0.1)
    # the pool has its workers again and runs new jobs; the cancelled job never ran a second time
    values = [executor.result(executor.submit(f"after-{i}", sum_of_squares, 10 + i))[0] for i in range(3)]
    assert values == [sum(i * i for i in range(10 + k)) for k in range(3)]
    assert executor.slots == 2
    assert sorted(os.listdir(pid_dir)) == ["attempt-1"]
    assert executor.cancel(executor.submit("done", sum_of_squares, 2), "late") in (True, False)


def test_a_queued_job_is_cancelled_without_running(tmp_path):
    with LocalExecutor(workers=1) as ex:
        pid_dir = tmp_path / "pids"
        pid_dir.mkdir()
        busy = ex.submit("busy", sleep_and_return, 1.0, "b")
        queued = ex.submit("queued", write_pid_then_sleep, str(pid_dir), 0.0)
        _wait_started(ex, busy)
        assert ex.started(queued) is None  # waiting behind "busy": its deadline has not begun
        assert ex.cancel(queued, "not wanted") is True
        with pytest.raises(ExecutorError, match="cancelled: not wanted"):
            ex.result(queued)
        assert ex.result(busy) == "b"  # the running job was left alone
        assert os.listdir(pid_dir) == []
        assert ex.cancel(busy, "too late") is False  # finished: nothing to cancel
