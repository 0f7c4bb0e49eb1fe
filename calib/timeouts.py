"""The one time limit of a backend call, and every deadline derived from it.

Like httpx's ``Timeout``, one small value object carries the limit from where
it is set to everywhere it is enforced, so that no layer invents its own:

* the study's ``backend.timeout_s`` builds it (:meth:`Timeout.from_study`);
* the job wrapper (:mod:`calib.jobs`) hands :attr:`Timeout.run_s` to a backend
  that runs its work in a child process of its own (Yade: the child is killed
  at the limit), and enforces it itself with ``SIGALRM`` where it runs in a
  worker's main thread (local worker processes);
* the coordinator gives each job :attr:`Timeout.deadline_s` from the moment a
  worker started it, for what a worker cannot stop itself (a worker stopped
  or stuck in compiled code, a Dask thread): past it the job is cancelled and
  its worker replaced;
* a backend used on its own (``YadeBackend()``) defaults to
  :data:`DEFAULT_RUN_S` from here.

This module imports nothing of calib (every layer may use it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

#: The limit of one backend call when nobody sets one (a backend used on its own).
DEFAULT_RUN_S = 6 * 3600.0
#: The coordinator's deadline is ``run_s * DEADLINE_FACTOR + DEADLINE_GRACE_S`` ...
DEADLINE_FACTOR = 1.5
#: ... (the grace covers a worker importing its engine and sending the result back).
DEADLINE_GRACE_S = 10.0


@dataclass(frozen=True)
class Timeout:
    """The wall-clock limit of one backend call (``run_s`` seconds; None: none).

    Raises:
        ValueError: ``run_s`` is not a positive finite number or None.
    """

    run_s: float | None = DEFAULT_RUN_S

    def __post_init__(self) -> None:
        if self.run_s is not None:
            value = float(self.run_s)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"a time limit must be a positive number of seconds or None, got {self.run_s!r}")
            object.__setattr__(self, "run_s", value)

    @classmethod
    def from_study(cls, study: Any) -> "Timeout":
        """The limit a study sets (``backend.timeout_s``)."""
        return cls(study.backend.timeout_s)

    @property
    def deadline_s(self) -> float | None:
        """How long the coordinator lets a started job run before it cancels it (None: forever)."""
        if self.run_s is None:
            return None
        return self.run_s * DEADLINE_FACTOR + DEADLINE_GRACE_S

    @property
    def backstop_s(self) -> float | None:
        """The worker's own alarm behind a backend that enforces ``run_s`` itself (it fires first)."""
        if self.run_s is None:
            return None
        return self.run_s + DEADLINE_GRACE_S

    def expired(self, started: float | None, now: float) -> bool:
        """Whether a job started at ``started`` (monotonic seconds; None: not started) is past its deadline."""
        return started is not None and self.deadline_s is not None and now - started > self.deadline_s

    def describe(self) -> str:
        return "no limit" if self.run_s is None else f"{self.run_s:g} s"
