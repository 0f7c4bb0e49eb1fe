"""Executors: where the coordinator's jobs run (local processes or Dask).

Contract of every :class:`Executor`:

* **Workers only compute.** A job is a plain picklable callable plus its
  arguments (a top-level function of an importable module, picklable
  arguments). Its return value comes back to the coordinator, which is the
  only writer of the trial store; a worker never opens the store.
* **Results are values.** Return values and exceptions travel pickled over the
  executor's own channel; a job printing to stdout or stderr cannot corrupt
  them. Local workers send their stdout to stderr, so that the coordinator's
  stdout carries only what the coordinator writes.
* **Faults.** A worker process that dies while running a job (killed by a
  signal, by the out-of-memory killer, by ``os._exit`` or by a segfault inside
  the job) loses only that job: it is resubmitted transparently and results
  that already came back stay available. A job that is lost more than
  ``max_retries`` times (so it was started ``max_retries + 1`` times) ends in
  :class:`~calib.errors.ExecutorError` whose message names the job's key and
  the reason. An exception raised by the job function itself is not a fault:
  :meth:`Executor.result` re-raises it unchanged (with the worker's traceback
  as its ``__cause__`` locally).
* **Threads.** ``submit``, ``wait`` and ``result`` may be called from any one
  coordinator thread; they do not block each other's progress (jobs run and
  results are collected in the background).
* **Cancel.** :meth:`Executor.cancel` ends a job that must not run on (its
  deadline passed): a queued job is dropped, a running one is stopped by
  replacing its worker (local: the worker process is killed and a new one
  started; an owned Dask LocalCluster: the worker is restarted). A cancelled
  job ends in ExecutorError and is never resubmitted, whatever happens to its
  worker afterwards. :meth:`Executor.started` says when a job's current
  attempt started on a worker (None while it waits), which is where a
  deadline counts from.
* **Orphans.** A local worker whose coordinator died (``kill -9``) notices
  within a second (its parent pid changes) and exits, even mid-job.
* **Cores.** A worker learns how many cores each of its jobs may use (the
  machine's cores over the executor's workers, at least 1) from the
  environment variable :data:`CORES_PER_JOB_ENV`; a job with ``threads:
  auto`` takes that many threads (:func:`calib.jobs.job_threads`).
* **Order.** Jobs start in submission order (a resubmitted job goes first);
  they finish in whatever order they finish. Which candidate runs on which
  worker is not recorded in results, so results do not depend on the number of
  workers.

Names resolve through :data:`EXECUTORS`; :func:`make_executor` builds one
from a study's ``executor:`` mapping.
"""

from __future__ import annotations

import abc
import collections
import concurrent.futures as cf
import difflib
import functools
import logging
import multiprocessing
import multiprocessing.connection as mpc
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from typing import Any, Callable, Iterable

from calib.errors import ExecutorError

__all__ = ["Job", "Executor", "LocalExecutor", "DaskExecutor", "EXECUTORS", "make_executor", "CORES_PER_JOB_ENV"]

log = logging.getLogger(__name__)

#: set in each worker: the cores one job may use (this machine's cores over the executor's workers)
CORES_PER_JOB_ENV = "CALIB_CORES_PER_JOB"


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def cores_per_job(workers: int) -> int:
    """The cores each of ``workers`` jobs running at once may use: one per process when they fill the machine."""
    return max(1, available_cores() // max(1, workers))


# --------------------------------------------------------------------------- job handle


class Job:
    """Handle of one submitted job (opaque apart from ``key`` and ``attempts``).

    Attributes:
        key: the caller's label (e.g. ``"trial-12/load-2"``); it appears in
            every error about this job.
        attempts: how many times the job has been started on a worker so far
            (1 for a job that ran once; more after its worker was lost).
    """

    __slots__ = ("key", "attempts", "started", "cancelled", "_owner", "_payload", "_future", "_reasons", "_task")

    def __init__(self, key: str, owner: "Executor", payload: bytes) -> None:
        self.key = key
        self.attempts = 0
        self.started: float | None = None  # time.monotonic() when the current attempt started on a worker
        self.cancelled: str | None = None  # the reason, once cancel() was called
        self._owner = owner
        self._payload = payload
        self._future: Any = None
        self._reasons: list[str] = []
        self._task: Any = None

    def done(self) -> bool:
        """Whether the job has finished (with a value or an error)."""
        return self._future is not None and self._future.done()

    def __repr__(self) -> str:
        state = "done" if self.done() else "pending"
        return f"<Job {self.key!r} {state} attempts={self.attempts}>"


def _run_payload(payload: bytes) -> Any:
    """Worker side: unpickle ``(fn, args, kwargs)`` and call it."""
    fn, args, kwargs = pickle.loads(payload)
    return fn(*args, **kwargs)


class _RemoteTraceback(Exception):
    """Carries a worker's formatted traceback as the ``__cause__`` of its exception."""

    def __init__(self, tb: str) -> None:
        super().__init__(tb)
        self.tb = tb

    def __str__(self) -> str:
        return self.tb


# --------------------------------------------------------------------------- base


class Executor(abc.ABC):
    """Runs jobs on workers and hands their results back to the coordinator.

    See the module docstring for the contract (workers only compute, results
    are values, fault semantics). Use as a context manager or call
    :meth:`close`.
    """

    name: str = "base"

    def __init__(self, max_retries: int = 2) -> None:
        if not isinstance(max_retries, int) or isinstance(max_retries, bool) or max_retries < 0:
            raise ExecutorError(f"max_retries must be an integer >= 0, got {max_retries!r}")
        self.max_retries = max_retries
        self._closed = False

    # ------------------------------------------------------------------ interface
    @property
    @abc.abstractmethod
    def slots(self) -> int:
        """How many jobs run at once (one per worker process)."""

    def submit(self, key: str, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Job:
        """Queue ``fn(*args, **kwargs)`` to run on a worker.

        Args:
            key: a label for the job, used in error messages (need not be unique).
            fn: a picklable callable (a top-level function of an importable module).
            *args, **kwargs: picklable arguments.
        Returns:
            The job's handle.
        Raises:
            ExecutorError: the executor is closed, or ``fn``/arguments cannot be pickled.
        """
        if self._closed:
            raise ExecutorError(f"cannot submit job {key!r}: the {self.name} executor is closed")
        if not isinstance(key, str):
            raise ExecutorError(f"job key must be a str, got {type(key).__name__}")
        try:
            payload = pickle.dumps((fn, args, kwargs), protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:
            raise ExecutorError(
                f"job {key!r} cannot be sent to a worker ({type(exc).__name__}: {exc}); job functions must be "
                f"top-level functions of an importable module and their arguments picklable"
            ) from exc
        job = Job(key, self, payload)
        self._submit(job)
        return job

    def wait(self, jobs: Iterable[Job], timeout: float | None = None) -> tuple[list[Job], list[Job]]:
        """Block until at least one of ``jobs`` is done, or ``timeout`` seconds pass.

        Args:
            jobs: handles from this executor's :meth:`submit`.
            timeout: seconds; ``None`` waits as long as it takes.
        Returns:
            ``(done, pending)``, each in the order given. ``done`` is empty only
            after a timeout (or when ``jobs`` is empty). A job that failed is done.
        Raises:
            ExecutorError: a handle belongs to another executor.
        """
        jobs = list(jobs)
        for job in jobs:
            if not isinstance(job, Job) or job._owner is not self:
                raise ExecutorError(f"wait() got {job!r}, which was not submitted to this executor")
        if jobs and not any(job.done() for job in jobs):
            self._wait_any(jobs, timeout)
        done = [job for job in jobs if job.done()]
        pending = [job for job in jobs if not job.done()]
        return done, pending

    def result(self, job: Job) -> Any:
        """The job's return value, waiting for it if need be.

        Returns:
            What the job function returned.
        Raises:
            ExecutorError: the job's worker was lost more than ``max_retries``
                times (the message names the key and the reason), or the
                executor was closed before the job finished.
            Exception: whatever the job function itself raised, re-raised.
        """
        if not isinstance(job, Job) or job._owner is not self:
            raise ExecutorError(f"result() got {job!r}, which was not submitted to this executor")
        return self._result(job)

    def started(self, job: Job) -> float | None:
        """``time.monotonic()`` when the job's current attempt started on a worker; None while it waits or once done."""
        self._check_own(job, "started")
        return None if job.done() else self._started(job)

    def cancel(self, job: Job, reason: str) -> bool:
        """End ``job`` now: drop it if queued, stop its worker if running (the worker is replaced).

        The job then fails with ExecutorError naming ``reason`` and is never run
        again. Returns False if it had already finished (nothing to cancel).
        """
        self._check_own(job, "cancel")
        if job.done():
            return False
        job.cancelled = reason
        self._cancel(job, reason)
        return True

    def _check_own(self, job: Job, what: str) -> None:
        if not isinstance(job, Job) or job._owner is not self:
            raise ExecutorError(f"{what}() got {job!r}, which was not submitted to this executor")

    def close(self) -> None:
        """Stop the workers and release everything; idempotent.

        Jobs still queued or running end with ExecutorError; results already
        finished stay readable through :meth:`result`.
        """
        if self._closed:
            return
        self._closed = True
        self._close()

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ to implement
    @abc.abstractmethod
    def _submit(self, job: Job) -> None:
        """Start ``job`` (its pickled ``(fn, args, kwargs)`` is ``job._payload``)."""

    @abc.abstractmethod
    def _wait_any(self, jobs: list[Job], timeout: float | None) -> None:
        """Return when one of ``jobs`` is done or ``timeout`` passed."""

    @abc.abstractmethod
    def _result(self, job: Job) -> Any:
        """Return the value of ``job`` or raise as :meth:`result` documents."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Release the workers (called once)."""

    def _started(self, job: Job) -> float | None:
        return job.started

    @abc.abstractmethod
    def _cancel(self, job: Job, reason: str) -> None:
        """Stop ``job`` (flagged ``job.cancelled``) and fail its future with ExecutorError."""


def _describe_exit(exitcode: int | None) -> str:
    """'killed by SIGKILL' / 'exited with code 3' for a worker's exit code."""
    if exitcode is None:
        return "worker stopped answering"
    if exitcode < 0:
        try:
            return f"worker killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"worker killed by signal {-exitcode}"
    return f"worker exited with code {exitcode}"


# --------------------------------------------------------------------------- local processes

# messages from a worker: (status, data)
_OK, _RAISED, _UNPICKLABLE_EXC, _UNPICKLABLE_RESULT, _ABORTED, _READY = range(6)


#: How often a local worker checks that its coordinator is still alive.
ORPHAN_POLL_S = 0.5


def _exit_when_orphaned(parent_pid: int) -> None:
    """Worker thread: exit the process once the coordinator is gone (it was reparented)."""
    while True:
        time.sleep(ORPHAN_POLL_S)
        if os.getppid() != parent_pid:
            os._exit(70)


def _worker_main(conn: mpc.Connection, cores: int = 1) -> None:
    """Entry point of a local worker process: run payloads until told to stop.

    An empty message, or the coordinator's end of the pipe closing, stops it.
    ``cores``: what each job may use (:data:`CORES_PER_JOB_ENV`).
    """
    os.environ[CORES_PER_JOB_ENV] = str(cores)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the coordinator's to handle
    threading.Thread(target=_exit_when_orphaned, args=(os.getppid(),), name="calib-orphan-watch", daemon=True).start()
    try:
        sys.stdout.flush()
        os.dup2(2, 1)  # keep the coordinator's stdout for the coordinator
    except OSError:
        pass
    try:
        conn.send((_READY, os.getpid()))
    except (OSError, ValueError):
        return
    while True:
        try:
            payload = conn.recv_bytes()
        except (EOFError, OSError):
            return
        if not payload:
            return
        try:
            value = _run_payload(payload)
        except Exception as exc:
            tb = "".join(traceback.format_exception(exc))
            try:
                blob = pickle.dumps(exc, protocol=pickle.HIGHEST_PROTOCOL)
                pickle.loads(blob)  # some exceptions pickle but cannot be rebuilt
                msg = (_RAISED, (blob, tb))
            except Exception:
                msg = (_UNPICKLABLE_EXC, (f"{type(exc).__name__}: {exc}", tb))
        except BaseException as exc:  # SystemExit, KeyboardInterrupt raised inside the job
            msg = (_ABORTED, f"{type(exc).__name__}: {exc}")
        else:
            try:
                msg = (_OK, pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))
            except Exception as exc:
                msg = (_UNPICKLABLE_RESULT, f"{type(exc).__name__}: {exc}")
        try:
            conn.send(msg)
        except (OSError, ValueError):
            return


class _Slot:
    """One worker process, its pipe and the job it runs (manager thread only)."""

    __slots__ = ("process", "conn", "job", "ready")

    def __init__(self, ctx: Any, cores: int = 1) -> None:
        parent, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(target=_worker_main, args=(child, cores), name="calib-worker", daemon=True)
        self.process.start()
        child.close()
        self.conn = parent
        self.job: Job | None = None
        self.ready = False  # the worker said it is up; only then does it get jobs


class LocalExecutor(Executor):
    """A pool of worker processes on this machine, one job per process at a time.

    Workers are started with the ``spawn`` method: the coordinator holds
    threads (this executor's manager, Numba's and BLAS's thread pools, a Dask
    client, the store's connection pool), and ``fork`` copies a process whose
    other threads may hold locks, which can deadlock the child. ``forkserver``
    avoids that too but leaves a server process behind for the life of the
    coordinator. ``spawn`` costs one interpreter start and the imports per
    worker (about a second), paid once per worker: workers live until
    :meth:`close` (or until they die, when one replacement is started). It is
    also what Dask's nanny uses, so job functions behave the same on both
    executors.

    Fault handling: each worker runs one job at a time, so the executor knows
    which job a dead worker was running. That job, and only that one, is
    charged an attempt and put back at the head of the queue; the worker is
    replaced. Jobs waiting in the queue and jobs on other workers are not
    touched. A job started ``max_retries + 1`` times that lost its worker each
    time fails with ExecutorError.

    Args:
        workers: number of worker processes; default ``os.cpu_count()``.
        max_retries: resubmissions allowed for a job whose worker died.
    """

    name = "local"

    #: workers dying before they ever ran a job, in a row, before the executor gives up
    STARTUP_DEATHS_LIMIT = 5

    def __init__(self, workers: int | None = None, max_retries: int = 2) -> None:
        super().__init__(max_retries)
        if workers is None:
            workers = os.cpu_count() or 1
        if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
            raise ExecutorError(f"workers must be an integer >= 1, got {workers!r}")
        self._workers = workers
        self._cores = cores_per_job(workers)
        self._ctx = multiprocessing.get_context("spawn")
        self._lock = threading.Lock()
        self._queue: collections.deque[Job] = collections.deque()
        self._stopping = False
        self._fatal: str | None = None
        self._cancels: list[Job] = []
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)  # a full pipe already means "wake up"
        self._slots = [_Slot(self._ctx, self._cores) for _ in range(workers)]
        self._manager = threading.Thread(target=self._manage, name="calib-local-executor", daemon=True)
        self._manager.start()

    @property
    def slots(self) -> int:
        return self._workers

    def worker_pids(self) -> list[int]:
        """Process ids of the current workers (for diagnostics)."""
        if self._closed:
            return []
        return [s.process.pid for s in list(self._slots) if s.process.pid is not None]

    # ------------------------------------------------------------------ caller side
    def _submit(self, job: Job) -> None:
        job._future = cf.Future()
        with self._lock:
            if self._fatal is not None:
                job._future.set_exception(ExecutorError(f"job {job.key!r} not run: {self._fatal}"))
                return
            self._queue.append(job)
        self._wake()

    def _wait_any(self, jobs: list[Job], timeout: float | None) -> None:
        cf.wait([job._future for job in jobs], timeout=timeout, return_when=cf.FIRST_COMPLETED)

    def _cancel(self, job: Job, reason: str) -> None:
        with self._lock:
            self._cancels.append(job)
        self._wake()
        cf.wait([job._future], timeout=30)  # the manager kills and replaces the worker, then fails the job

    def _result(self, job: Job) -> Any:
        status, data = job._future.result()
        if status == _OK:
            return pickle.loads(data)
        if status == _RAISED:
            blob, tb = data
            exc = pickle.loads(blob)  # a fresh object each call, so tracebacks do not pile up
            exc.__cause__ = _RemoteTraceback(tb)
            raise exc
        if status == _UNPICKLABLE_EXC:
            text, tb = data
            raise ExecutorError(f"job {job.key!r} raised {text} (the exception could not be pickled)") from (
                _RemoteTraceback(tb)
            )
        if status == _UNPICKLABLE_RESULT:
            raise ExecutorError(f"job {job.key!r} returned a value that cannot be pickled ({data}); return plain data")
        raise ExecutorError(f"job {job.key!r} tried to stop its worker ({data}); raise an exception instead")

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:  # closed, or the pipe is full (then the manager wakes anyway)
            pass

    def _close(self) -> None:
        with self._lock:
            self._stopping = True
        self._wake()
        self._manager.join()
        os.close(self._wake_r)
        os.close(self._wake_w)

    # ------------------------------------------------------------------ manager thread
    def _manage(self) -> None:
        startup_deaths = 0
        try:
            while True:
                with self._lock:
                    if self._stopping:
                        break
                self._apply_cancels()
                self._dispatch()
                listening = [s.conn for s in self._slots if s.job is not None or not s.ready]
                ready = mpc.wait([self._wake_r] + listening + [s.process.sentinel for s in self._slots])
                if self._wake_r in ready:
                    try:
                        while os.read(self._wake_r, 4096):
                            pass
                    except BlockingIOError:
                        pass
                for i, slot in enumerate(self._slots):
                    if slot.conn in ready or slot.process.sentinel in ready:
                        was_ready = slot.ready
                        alive = self._service(i)
                        if not alive and not was_ready:
                            startup_deaths += 1
                        elif alive and not was_ready and self._slots[i].ready:
                            startup_deaths = 0
                if startup_deaths >= self.STARTUP_DEATHS_LIMIT:
                    raise ExecutorError(
                        f"local worker processes keep dying at start-up ({startup_deaths} in a row); "
                        f"see their messages on stderr"
                    )
        except BaseException as exc:  # never leave callers waiting on a dead manager
            reason = str(exc) if isinstance(exc, ExecutorError) else f"the local executor failed: {exc!r}"
            log.error("%s", reason)
            with self._lock:
                self._fatal = reason
        finally:
            self._stop_workers()

    def _apply_cancels(self) -> None:
        """Drop cancelled jobs from the queue; kill and replace the workers running them."""
        with self._lock:
            cancels, self._cancels = self._cancels, []
            for job in cancels:
                if job in self._queue:
                    self._queue.remove(job)
        for job in cancels:
            for i, slot in enumerate(self._slots):
                if slot.job is job:
                    slot.job = None
                    slot.process.kill()  # SIGKILL also ends a stopped (SIGSTOP) process
                    slot.process.join(timeout=5)
                    slot.conn.close()
                    self._slots[i] = _Slot(self._ctx, self._cores)
                    log.warning("job %r cancelled (%s); its worker was killed and replaced", job.key, job.cancelled)
            job.started = None
            if not job._future.done():
                job._future.set_exception(ExecutorError(f"job {job.key!r} cancelled: {job.cancelled}"))

    def _dispatch(self) -> None:
        """Hand queued jobs to idle, live workers."""
        for slot in self._slots:
            if slot.job is not None or not slot.ready:
                continue
            with self._lock:
                if not self._queue:
                    return
                job = self._queue.popleft()
            job.attempts += 1
            slot.job = job
            job.started = time.monotonic()
            try:
                slot.conn.send_bytes(job._payload)
            except OSError:  # the worker died before taking it: not the job's fault
                job.attempts -= 1
                job.started = None
                slot.job = None
                with self._lock:
                    self._queue.appendleft(job)

    def _service(self, i: int) -> bool:
        """Collect a result from worker ``i`` or handle its death; False if it died."""
        slot = self._slots[i]
        if (slot.job is not None or not slot.ready) and slot.conn.poll():
            try:
                msg = slot.conn.recv()
            except (EOFError, OSError):
                msg = None
            except Exception as exc:  # a result that cannot be rebuilt here
                msg = (_UNPICKLABLE_RESULT, f"{type(exc).__name__}: {exc}")
            if msg is not None and msg[0] == _READY:
                slot.ready = True
                return True
            if msg is not None and slot.job is not None:
                job, slot.job = slot.job, None
                job._future.set_result(msg)
                return True
        elif slot.process.is_alive():
            return True
        # the worker is gone (or going): reap it, charge its job, start another
        slot.process.join(timeout=5)
        if slot.process.is_alive():
            slot.process.kill()
            slot.process.join()
        reason = _describe_exit(slot.process.exitcode)
        slot.conn.close()
        job = slot.job
        slot.job = None
        self._slots[i] = _Slot(self._ctx, self._cores)
        if job is not None:
            job.started = None
            job._reasons.append(reason)
            if job.cancelled is not None or job._future.done():
                pass  # cancelled: never run again
            elif job.attempts > self.max_retries:
                job._future.set_exception(
                    ExecutorError(
                        f"job {job.key!r} failed: {reason} each of the {job.attempts} times it ran "
                        f"({'; '.join(job._reasons)}); gave up after max_retries={self.max_retries} resubmissions"
                    )
                )
            else:
                log.warning("job %r lost (%s); resubmitting (attempt %d)", job.key, reason, job.attempts + 1)
                with self._lock:
                    self._queue.appendleft(job)
        return False

    def _stop_workers(self) -> None:
        """Stop every worker and fail what is still queued or running."""
        for slot in self._slots:
            try:
                if slot.job is None:
                    slot.conn.send_bytes(b"")  # polite stop
                else:
                    slot.process.terminate()
            except OSError:
                pass
        for slot in self._slots:
            slot.process.join(timeout=5)
            if slot.process.is_alive():
                slot.process.kill()
                slot.process.join()
            slot.conn.close()
            slot.process.close()
        with self._lock:
            reason = self._fatal or "the executor was closed before it finished"
            stranded = list(self._queue) + [s.job for s in self._slots if s.job is not None]
            self._queue.clear()
        for job in stranded:
            if not job._future.done():
                job._future.set_exception(ExecutorError(f"job {job.key!r} did not finish: {reason}"))
        for slot in self._slots:
            slot.job = None


# --------------------------------------------------------------------------- dask


class DaskExecutor(Executor):
    """Jobs on a Dask ``distributed`` cluster.

    With ``address`` it connects to a running scheduler (``tcp://host:8786``);
    that cluster's own ``distributed.scheduler.allowed-failures`` then decides
    how often a job may lose its worker, and ``max_retries`` is not applied;
    its own threads per worker and ``worker-saturation`` decide how many jobs
    a dying worker takes with it (each of them is charged an attempt).
    Without it, it starts and owns a :class:`distributed.LocalCluster` of
    ``workers`` single-threaded worker processes (each under a nanny that
    restarts it if it dies) whose scheduler has ``allowed-failures =
    max_retries`` and ``worker-saturation = 1.0``, so that a worker holds only
    the job it runs and a dying worker costs no other job an attempt. A job
    that kept killing workers arrives as Dask's ``KilledWorker``, mapped to
    ExecutorError.

    Results are fetched into the coordinator as soon as a job finishes and the
    task is then released on the cluster: Dask keeps results in worker memory,
    and a worker that dies would otherwise take finished results with it
    (the scheduler would silently run those jobs again).

    Dask runs each job in a thread of its worker, not in the main thread, so
    a job cannot use signal-based time limits there (``SIGALRM``); the
    coordinator has to enforce them.

    Args:
        address: scheduler address of an existing cluster, or None.
        workers: worker processes of the LocalCluster; default ``os.cpu_count()``.
        max_retries: resubmissions allowed for a job whose worker died.
    """

    name = "dask"

    def __init__(self, address: str | None = None, workers: int | None = None, max_retries: int = 2) -> None:
        super().__init__(max_retries)
        try:
            import dask
            import distributed
        except ImportError as exc:  # pragma: no cover - dask is a dependency
            raise ExecutorError(f"the dask executor needs dask[distributed] ({exc}); pip install 'dask[distributed]'") from exc
        self._cluster: Any = None
        self._client: Any = None
        self._lock = threading.Lock()
        self._pending: dict[str, Job] = {}
        self._last_poll = 0.0  # when the scheduler was last asked which tasks have started
        if address is not None and workers is not None:
            raise ExecutorError(
                f"executor.workers applies to a LocalCluster only; the cluster at {address} has its own workers "
                f"(drop workers or drop address)"
            )
        if workers is None:
            workers = os.cpu_count() or 1
        if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
            raise ExecutorError(f"workers must be an integer >= 1, got {workers!r}")
        # distributed logs every connection and worker start at INFO into the
        # coordinator's logging; keep only its errors while this executor lives
        self._dask_logger = logging.getLogger("distributed")
        self._dask_log_level = self._dask_logger.level
        self._dask_logger.setLevel(max(self._dask_logger.getEffectiveLevel(), logging.ERROR))
        if address is not None:
            try:
                self._client = distributed.Client(address, timeout="10s", set_as_default=False)
            except (OSError, TimeoutError) as exc:
                self._close()
                raise ExecutorError(f"cannot reach the Dask scheduler at {address}: {exc}; is it running?") from exc
            return
        self._workers = workers
        config = {
            "distributed.scheduler.allowed-failures": max_retries,
            "distributed.scheduler.worker-saturation": 1.0,
        }
        try:
            with dask.config.set(config):
                self._cluster = distributed.LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address=None,
                    # no dashboard, and the scheduler's HTTP endpoints on a free
                    # loopback port instead of 8787 (which another cluster may hold)
                    scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                    silence_logs=logging.ERROR,
                    env={CORES_PER_JOB_ENV: str(cores_per_job(workers))},  # passed to each worker's nanny
                )
            self._client = distributed.Client(self._cluster, set_as_default=False)
            self._client.wait_for_workers(workers, timeout=120)
        except Exception as exc:
            self._close()
            raise ExecutorError(f"could not start a Dask LocalCluster of {workers} workers: {exc}") from exc

    @property
    def slots(self) -> int:
        """Threads of the cluster: fixed for an owned LocalCluster, asked of the scheduler otherwise."""
        if self._closed:
            return 0
        if self._cluster is not None:
            return self._workers  # nannies restart dead workers, so the count stays
        return max(1, sum(self._client.nthreads().values()))

    @property
    def client(self) -> Any:
        """The ``distributed.Client`` (for diagnostics)."""
        return self._client

    #: seconds between two questions to the scheduler about which tasks have started
    STARTED_POLL_S = 1.0

    def _submit(self, job: Job) -> None:
        job._future = cf.Future()
        job.attempts = 1
        task = self._client.submit(_run_payload, job._payload, key=f"{job.key}-{os.urandom(6).hex()}", pure=False)
        job._task = task
        with self._lock:
            self._pending[task.key] = job
        task.add_done_callback(functools.partial(self._collect, job))

    def _started(self, job: Job) -> float | None:
        """The first time the scheduler was seen running the task (asked at most once a second)."""
        if job.started is None and time.monotonic() - self._last_poll >= self.STARTED_POLL_S:
            self._last_poll = time.monotonic()
            with self._lock:
                waiting = {k: j for k, j in self._pending.items() if j.started is None}

            def processing(dask_scheduler: Any, keys: list[str]) -> list[str]:  # runs on the scheduler
                out = []
                for k in keys:
                    ts = dask_scheduler.tasks.get(k)
                    if ts is not None and ts.state == "processing":
                        out.append(k)
                return out

            try:
                running = self._client.run_on_scheduler(processing, keys=list(waiting))
            except Exception:  # diagnostics: ask again next time
                running = []
            now = time.monotonic()
            for k in running:
                waiting[k].started = now
        return job.started

    def _cancel(self, job: Job, reason: str) -> None:
        """Cancel the task; on an owned LocalCluster restart the worker that runs it (a thread cannot be stopped)."""
        task = job._task
        workers: list[str] = []
        if self._cluster is not None:
            def worker_of(dask_scheduler: Any, key: str) -> list[str]:  # runs on the scheduler
                ts = dask_scheduler.tasks.get(key)
                return [ts.processing_on.address] if ts is not None and ts.processing_on is not None else []

            try:
                workers = self._client.run_on_scheduler(worker_of, key=task.key)
            except Exception as exc:
                log.warning("could not find the worker of cancelled job %r: %s", job.key, exc)
        try:
            self._client.cancel(task)
            if workers:
                self._client.restart_workers(workers, timeout=60)
        except Exception as exc:
            log.warning("cancelling job %r on the Dask cluster failed: %s", job.key, exc)
        if workers:
            log.warning("job %r cancelled (%s); its Dask worker was restarted", job.key, reason)
        self._finish(job, task.key, None, ExecutorError(f"job {job.key!r} cancelled: {reason}"))

    def _collect(self, job: Job, task: Any) -> None:
        """Dask callback thread: bring the outcome home, then release the task."""
        from distributed.scheduler import KilledWorker

        value: Any = None
        error: BaseException | None = None
        try:
            value = task.result()
        except KilledWorker as exc:
            job.attempts = exc.allowed_failures + 1
            error = ExecutorError(
                f"job {job.key!r} failed: worker killed each of the {job.attempts} times it ran (KilledWorker); "
                f"gave up after allowed-failures={exc.allowed_failures} resubmissions"
            )
            error.__cause__ = exc
        except cf.CancelledError as exc:
            if job.cancelled is not None:
                error = ExecutorError(f"job {job.key!r} cancelled: {job.cancelled}")
            else:
                error = ExecutorError(f"job {job.key!r} did not finish: it was cancelled (executor closed?)")
            error.__cause__ = exc
        except BaseException as exc:  # the job function's own exception
            error = exc
        if error is None or not isinstance(error, ExecutorError):
            self._refresh_attempts(job, task.key)
        try:
            task.release()
        except Exception:  # the client may be closing
            pass
        self._finish(job, task.key, value, error)

    def _finish(self, job: Job, task_key: str, value: Any, error: BaseException | None) -> None:
        with self._lock:
            self._pending.pop(task_key, None)
            if job._future.done():
                return
            if error is None:
                job._future.set_result(value)
            else:
                job._future.set_exception(error)

    def _refresh_attempts(self, job: Job, task_key: str) -> None:
        """Ask the scheduler how many workers died running the task (best effort)."""

        def suspicious(dask_scheduler: Any) -> int:  # runs on the scheduler; nested so it pickles by value
            ts = dask_scheduler.tasks.get(task_key)
            return 0 if ts is None else int(ts.suspicious)

        try:
            job.attempts = 1 + int(self._client.run_on_scheduler(suspicious))
        except Exception:  # diagnostics only
            pass

    def _wait_any(self, jobs: list[Job], timeout: float | None) -> None:
        cf.wait([job._future for job in jobs], timeout=timeout, return_when=cf.FIRST_COMPLETED)

    def _result(self, job: Job) -> Any:
        return job._future.result()

    def _close(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            except Exception as exc:  # pragma: no cover - best effort on shutdown
                log.warning("closing the Dask client failed: %s", exc)
        if self._cluster is not None:
            try:
                self._cluster.close()
            except Exception as exc:  # pragma: no cover
                log.warning("closing the Dask LocalCluster failed: %s", exc)
        self._dask_logger.setLevel(self._dask_log_level)
        with self._lock:
            stranded = list(self._pending.items())
        for task_key, job in stranded:
            self._finish(job, task_key, None, ExecutorError(f"job {job.key!r} did not finish: the executor was closed"))


# --------------------------------------------------------------------------- registry

#: Executor names resolve through this table (the study's ``executor.kind``).
EXECUTORS: dict[str, type[Executor]] = {"local": LocalExecutor, "dask": DaskExecutor}


def make_executor(kind: str, workers: int | None = None, address: str | None = None, **kw: Any) -> Executor:
    """Build the executor named ``kind`` ("local" or "dask").

    Args:
        kind: a key of :data:`EXECUTORS`.
        workers: worker processes (local pool or LocalCluster).
        address: scheduler address, Dask only.
        **kw: further constructor arguments (``max_retries``).
    Raises:
        ExecutorError: unknown kind, or an option the kind does not take.
    """
    try:
        cls = EXECUTORS[kind]
    except (KeyError, TypeError):
        close = difflib.get_close_matches(str(kind), sorted(EXECUTORS), n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ExecutorError(f"executor.kind: unknown executor {kind!r}; expected one of {', '.join(sorted(EXECUTORS))}{hint}") from None
    unknown = sorted(set(kw) - {"max_retries"})
    if unknown:
        raise ExecutorError(f"executor: unknown option(s) {', '.join(unknown)}; expected workers, address, max_retries")
    from calib.addresses import executor_address_problem  # the one address check, shared with the study validator

    problem = executor_address_problem(kind, address, workers)
    if problem is not None:
        raise ExecutorError(problem)
    if cls is DaskExecutor:
        return DaskExecutor(address=address, workers=workers, **kw)
    return cls(workers=workers, **kw)
