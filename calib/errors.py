"""The one exception tree of calib.

    CalibError
     ├── StudyError            a study file is malformed (names file and field)
     ├── BackendError          a simulation could not produce a valid result
     │    ├── BackendTimeout   it ran past its time limit
     │    ├── BackendCrashed   the child process died or wrote no result
     │    └── BackendUnavailable  the backend is not installed here
     ├── StoreError            the trial store failed or is in the wrong state
     │    ├── SchemaOutdated   the database needs `calib db upgrade`
     │    └── StudyConflict    the stored spec differs / another coordinator holds it
     └── ExecutorError         the executor could not run jobs

Third-party errors are mapped at the boundary with ``raise X(msg) from exc``.
The CLI catches CalibError, prints its one-line message and exits non-zero.
"""

from __future__ import annotations


class CalibError(Exception):
    """Root of every error calib raises on purpose."""


class StudyError(CalibError):
    """A study file (or option) is invalid; the message names file, field and fix."""


class BackendError(CalibError):
    """A backend could not produce a valid ShearResult."""


class BackendTimeout(BackendError):
    """The simulation ran past its time limit."""


class BackendCrashed(BackendError):
    """The simulation process crashed, exited non-zero or wrote no valid result."""


class BackendUnavailable(BackendError):
    """The backend's engine is not installed on this machine."""


class StoreError(CalibError):
    """The trial store failed."""


class SchemaOutdated(StoreError):
    """The database schema is older than this calib; run `calib db upgrade`."""


class StudyConflict(StoreError):
    """The stored study differs from the file, or another coordinator holds it."""


class ExecutorError(CalibError):
    """The executor could not run jobs."""
