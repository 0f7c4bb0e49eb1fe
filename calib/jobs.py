"""What a worker runs: plain, picklable functions with plain-data arguments.

Workers only compute: they never touch the store. A backend failure is turned
into a value (``{"ok": False, "error": ...}``) so that it travels back to the
coordinator, which records it; only a lost worker surfaces as an exception
(handled by the executor).

Time limits (see :mod:`calib.timeouts`): a job gets the study's
:class:`~calib.timeouts.Timeout` as ``timeout_s`` (its ``run_s``). A backend
whose constructor takes ``timeout_s`` (Yade: the limit of its child process)
is handed it, and the job wrapper keeps a limit behind it
(:attr:`~calib.timeouts.Timeout.backstop_s`); an in-process engine (DEM) is
stopped by the wrapper's limit at ``run_s``. In a process's main thread (local
workers) the limit is ``SIGALRM``; in another thread (Dask runs jobs in
threads) it is a timer that raises BackendTimeout in the job's thread, which
Python delivers once the engine is back in Python code (between two compiled
kernel calls). A worker that cannot be reached either way (stopped, stuck
inside one call) is the coordinator's: its deadline cancels the job and
replaces the worker.

Threads: a test with ``threads`` < 1 (a study's ``backend.threads: auto``)
runs on the cores its executor leaves each job (:func:`job_threads`).
"""

from __future__ import annotations

import ctypes
import inspect
import os
import signal
import threading
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterator

from calib.backends.base import Backend
from calib.backends.registry import backend_class
from calib.errors import BackendTimeout
from calib.executors import CORES_PER_JOB_ENV, available_cores
from calib.shear import ShearTest
from calib.timeouts import Timeout


def _expired_message(seconds: float) -> str:
    return f"the simulation ran past its limit of {seconds:g} s (backend.timeout_s)"


@contextmanager
def time_limit(seconds: float | None) -> Iterator[None]:
    """Raise BackendTimeout in this thread once ``seconds`` have passed (None or <= 0: no limit).

    The main thread of a process gets ``SIGALRM``; any other thread a timer
    that raises the exception asynchronously in it (see the module docstring).
    """
    if not seconds or seconds <= 0:
        yield
        return
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
        with _thread_time_limit(float(seconds)):
            yield
        return

    def _expired(signum, frame):  # noqa: ARG001
        raise BackendTimeout(_expired_message(seconds))

    previous = signal.signal(signal.SIGALRM, _expired)
    signal.setitimer(signal.ITIMER_REAL, float(seconds))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def _set_async_exc(thread_id: int, exc: type[BaseException] | None) -> None:
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(thread_id), None if exc is None else ctypes.py_object(exc))


@contextmanager
def _thread_time_limit(seconds: float) -> Iterator[None]:
    """The limit of a thread that is not a main thread: a timer raises BackendTimeout in it."""
    thread_id = threading.get_ident()
    lock = threading.Lock()
    state = {"inside": True, "fired": False}

    def fire() -> None:
        with lock:
            if state["inside"]:
                state["fired"] = True
                _set_async_exc(thread_id, BackendTimeout)

    timer = threading.Timer(seconds, fire)
    timer.daemon = True
    timer.start()
    try:
        yield
    except BackendTimeout as exc:
        if state["fired"] and not exc.args:  # the timer's (it carries no message): say what ran out
            raise BackendTimeout(_expired_message(seconds)) from None
        raise
    finally:
        with lock:
            state["inside"] = False
        timer.cancel()
        if state["fired"]:  # fired as the call returned: drop it if it is still pending
            _set_async_exc(thread_id, None)


def takes_timeout(cls: type[Backend]) -> bool:
    """Whether a backend enforces a time limit itself (its constructor takes ``timeout_s``)."""
    try:
        return "timeout_s" in inspect.signature(cls).parameters
    except (TypeError, ValueError):
        return False


def make_backend(name: str, options: dict[str, Any], timeout: Timeout) -> tuple[Backend, float | None]:
    """The backend ``name`` with the study's limit handed to it, and the limit the wrapper's alarm keeps.

    The study's limit replaces a ``timeout_s`` in ``options``: there is one limit.
    """
    cls = backend_class(name)
    if takes_timeout(cls):
        return cls(**{**options, "timeout_s": timeout.run_s}), timeout.backstop_s
    return cls(**options), timeout.run_s


def _guarded(field: str, call: Callable[[Backend], Any], backend_name: str, options: dict[str, Any],
             timeout_s: float | None) -> dict[str, Any]:
    """Run ``call(backend)`` under the time limit; its value (``.to_dict()``) under ``field``, or the error as a record.

    Every exception comes back as a value: a backend error, but also a bug or a
    numeric blow-up, so that the coordinator records it instead of losing it.
    """
    t0 = time.perf_counter()
    try:
        backend, alarm_s = make_backend(backend_name, options, Timeout(timeout_s))
        with time_limit(alarm_s):
            value = call(backend).to_dict()
    except Exception as exc:
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}", "wall_s": time.perf_counter() - t0, "pid": os.getpid()}
    return {"ok": True, field: value, "wall_s": time.perf_counter() - t0, "pid": os.getpid()}


def job_threads(requested: int) -> int:
    """The threads of one job: ``requested`` if >= 1; for "auto" (< 1) the cores its executor leaves it.

    A worker of this package's executors knows them (:data:`~calib.executors.CORES_PER_JOB_ENV`:
    the machine's cores over the workers, so a pool that fills the cores gets one thread per
    job and a single worker all of them); a worker of a Dask cluster started elsewhere, whose
    layout is unknown, runs one thread; a job run in the coordinator's own process (no
    executor) takes every core it may run on.
    """
    if requested >= 1:
        return int(requested)
    told = os.environ.get(CORES_PER_JOB_ENV, "")
    if told.isdigit() and int(told) >= 1:
        return int(told)
    try:
        from distributed import get_worker

        get_worker()
        return 1
    except (ImportError, ValueError):
        return available_cores()


def _test(test: dict[str, Any]) -> ShearTest:
    t = ShearTest.from_dict(test)
    return t if t.threads >= 1 else t.replace(threads=job_threads(t.threads))


def run_shear(backend_name: str, options: dict[str, Any], test: dict[str, Any], timeout_s: float | None) -> dict[str, Any]:
    """Run one shear test; return ``{"ok": True, "result": ShearResult dict}`` or the error."""
    return _guarded("result", lambda b: b.run(_test(test)), backend_name, options, timeout_s)


def deposit(backend_name: str, options: dict[str, Any], test: dict[str, Any], timeout_s: float | None) -> dict[str, Any]:
    """Deposit the shared sample of one moisture content; return ``{"ok": True, "packing": Packing dict}`` or the error."""
    return _guarded("packing", lambda b: b.deposit(_test(test)), backend_name, options, timeout_s)
