"""What a worker runs: plain, picklable functions with plain-data arguments.

Workers only compute: they never touch the store. A backend failure is turned
into a value (``{"ok": False, "error": ...}``) so that it travels back to the
coordinator, which records it; only a lost worker surfaces as an exception
(handled by the executor).
"""

from __future__ import annotations

import os
import signal
import threading
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterator

from calib.backends.registry import get_backend
from calib.shear import ShearTest
from calib.errors import BackendTimeout


@contextmanager
def _time_limit(seconds: float | None) -> Iterator[None]:
    """Raise BackendTimeout after ``seconds`` (main thread of a process only).

    Dask runs tasks in threads, where no alarm can be set; there the
    coordinator enforces the limit instead.
    """
    usable = seconds and seconds > 0 and threading.current_thread() is threading.main_thread() and hasattr(signal, "setitimer")
    if not usable:
        yield
        return

    def _expired(signum, frame):  # noqa: ARG001
        raise BackendTimeout(f"the simulation ran past its limit of {seconds:.0f} s (backend.timeout_s)")

    previous = signal.signal(signal.SIGALRM, _expired)
    signal.setitimer(signal.ITIMER_REAL, float(seconds))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def _guarded(field: str, call: Callable[[], Any], timeout_s: float | None) -> dict[str, Any]:
    """Run ``call`` under the time limit; its value (``.to_dict()``) under ``field``, or the error as a record.

    Every exception comes back as a value: a backend error, but also a bug or a
    numeric blow-up, so that the coordinator records it instead of losing it.
    """
    t0 = time.perf_counter()
    try:
        with _time_limit(timeout_s):
            value = call().to_dict()
    except Exception as exc:
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}", "wall_s": time.perf_counter() - t0, "pid": os.getpid()}
    return {"ok": True, field: value, "wall_s": time.perf_counter() - t0, "pid": os.getpid()}


def run_shear(backend_name: str, options: dict[str, Any], test: dict[str, Any], timeout_s: float | None) -> dict[str, Any]:
    """Run one shear test; return ``{"ok": True, "result": ShearResult dict}`` or the error."""
    return _guarded("result", lambda: get_backend(backend_name, **options).run(ShearTest.from_dict(test)), timeout_s)


def deposit(backend_name: str, options: dict[str, Any], test: dict[str, Any], timeout_s: float | None) -> dict[str, Any]:
    """Deposit the shared sample of one moisture content; return ``{"ok": True, "packing": Packing dict}`` or the error."""
    return _guarded("packing", lambda: get_backend(backend_name, **options).deposit(ShearTest.from_dict(test)), timeout_s)
