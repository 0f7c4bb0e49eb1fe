"""The trial store: SQLAlchemy models, queries and migrations.

    from calib.store import TrialStore
    store = TrialStore("sqlite:///study.db")   # creates the schema if new

The coordinator is its only writer. See :mod:`calib.store.store` for the
contract and :mod:`calib.store.migrate` for ``calib db upgrade``.
"""

from calib.store.migrate import current_revision, head_revision, upgrade
from calib.store.models import TrialState
from calib.store.store import (
    ALL_SCOPES,
    DiagnosisRunRecord,
    LockRecord,
    RunRecord,
    StudyRecord,
    TrialRecord,
    TrialStore,
    ValidationRunRecord,
    make_lock_owner,
)

__all__ = [
    "ALL_SCOPES",
    "DiagnosisRunRecord",
    "LockRecord",
    "RunRecord",
    "StudyRecord",
    "TrialRecord",
    "TrialState",
    "TrialStore",
    "ValidationRunRecord",
    "current_revision",
    "head_revision",
    "make_lock_owner",
    "upgrade",
]
