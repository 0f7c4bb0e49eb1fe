"""SQLAlchemy 2 ORM models of the trial store (the live schema, at head).

The tables are created and changed only by the Alembic revisions in
``alembic/versions/``; those revisions declare the tables as they
were and never import this module. ``tests/store`` checks that a database
upgraded to head matches this metadata.

Conventions:

* Timestamps are UTC (``DateTime(timezone=True)``); SQLite gives them back
  naive and the store re-attaches UTC.
* ``moisture_pct`` and ``normal_stress_kpa`` are written and compared as their
  canonical keys (:func:`calib.shear.keys.moisture_key`, :func:`~calib.shear.keys.load_key`),
  so that equal loads compare equal on every database and in every module.
* ``trials.state`` holds a :class:`TrialState` as its string value (a
  non-native SQLAlchemy Enum over the VARCHAR(16) of revision 0001: no data migration).
* JSON columns hold plain JSON: non-finite floats are written as the strings
  ``"NaN"``, ``"Infinity"`` and ``"-Infinity"`` (``float()`` reads them back).
"""

from __future__ import annotations

import enum
from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship


class TrialState(enum.StrEnum):
    """The state of a trial (as optuna's TrialState): RUNNING until the coordinator finishes it.

    A StrEnum, so that its value is the string stored in the database.
    """

    RUNNING = "RUNNING"
    COMPLETE = "COMPLETE"
    FAILED = "FAILED"
    PRUNED = "PRUNED"

    def is_finished(self) -> bool:
        """True for COMPLETE, FAILED and PRUNED: the trial will not change again."""
        return self is not TrialState.RUNNING


#: Trial states, as stored.
TRIAL_STATES = tuple(s.value for s in TrialState)
#: Run states: a run row is written only once the backend call has ended.
RUN_STATES = ("COMPLETE", "FAILED")


class Base(DeclarativeBase):
    pass


class StudyRow(Base):
    __tablename__ = "studies"
    __table_args__ = (UniqueConstraint("name", name="uq_studies_name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(255), nullable=False)
    spec_json: Mapped[dict[str, Any]] = mapped_column(JSON, nullable=False)
    spec_hash: Mapped[str] = mapped_column(String(64), nullable=False)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)
    calib_version: Mapped[str] = mapped_column(String(32), nullable=False)

    trials: Mapped[list["TrialRow"]] = relationship(back_populates="study")


class TrialRow(Base):
    __tablename__ = "trials"
    __table_args__ = (UniqueConstraint("study_id", "moisture_pct", "number", name="uq_trials_study_moisture_number"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", name="fk_trials_study"), nullable=False, index=True)
    moisture_pct: Mapped[float] = mapped_column(Float, nullable=False)
    number: Mapped[int] = mapped_column(Integer, nullable=False)
    params_json: Mapped[dict[str, Any]] = mapped_column(JSON, nullable=False)
    state: Mapped[TrialState] = mapped_column(
        Enum(TrialState, native_enum=False, length=16, create_constraint=False, validate_strings=True,
             values_callable=lambda states: [x.value for x in states]),
        nullable=False,
    )
    objective: Mapped[float | None] = mapped_column(Float, nullable=True)
    objective_se: Mapped[float | None] = mapped_column(Float, nullable=True)  # None: unknown (one replicate)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    details_json: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)

    study: Mapped[StudyRow] = relationship(back_populates="trials")
    runs: Mapped[list["RunRow"]] = relationship(back_populates="trial")


class RunRow(Base):
    __tablename__ = "runs"
    __table_args__ = (
        UniqueConstraint("trial_id", "normal_stress_kpa", "replicate", name="uq_runs_trial_load_replicate"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", name="fk_runs_trial"), nullable=False, index=True)
    normal_stress_kpa: Mapped[float] = mapped_column(Float, nullable=False)
    replicate: Mapped[int] = mapped_column(Integer, nullable=False, server_default="0")  # which sample of the moisture
    backend: Mapped[str] = mapped_column(String(64), nullable=False)
    test_key: Mapped[str] = mapped_column(String(64), nullable=False, index=True)
    status: Mapped[str] = mapped_column(String(16), nullable=False)
    tau_max_kpa: Mapped[float | None] = mapped_column(Float, nullable=True)
    displacement_at_peak_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    result_json: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    wall_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)

    trial: Mapped[TrialRow] = relationship(back_populates="runs")


class ValidationRunRow(Base):
    """A run of a calibrated trial's parameters on a fresh sample (`calib validate`), kept apart from the search."""

    __tablename__ = "validation_runs"
    __table_args__ = (
        UniqueConstraint("trial_id", "seed", "normal_stress_kpa", name="uq_validation_runs_trial_seed_load"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trials.id", name="fk_validation_runs_trial"), nullable=False,
                                          index=True)
    seed: Mapped[int] = mapped_column(Integer, nullable=False)  # the fresh sample's seed
    normal_stress_kpa: Mapped[float] = mapped_column(Float, nullable=False)
    backend: Mapped[str] = mapped_column(String(64), nullable=False)
    test_key: Mapped[str] = mapped_column(String(64), nullable=False)
    status: Mapped[str] = mapped_column(String(16), nullable=False)
    tau_max_kpa: Mapped[float | None] = mapped_column(Float, nullable=True)
    result_json: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    wall_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)


class DiagnosisRunRow(Base):
    """A run of `calib diagnose` (calibrated, perturbed, effect or refit parameters on a diagnosis sample).

    Keyed by the exact test (``test_key``, :meth:`calib.shear.ShearTest.key`) within its study: the
    same test is never run twice. ``label`` says which set of runs it belongs to.
    """

    __tablename__ = "diagnosis_runs"
    __table_args__ = (UniqueConstraint("study_id", "test_key", name="uq_diagnosis_runs_study_key"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", name="fk_diagnosis_runs_study"), nullable=False,
                                          index=True)
    test_key: Mapped[str] = mapped_column(String(64), nullable=False)
    label: Mapped[str] = mapped_column(String(128), nullable=False)
    moisture_pct: Mapped[float] = mapped_column(Float, nullable=False)
    seed: Mapped[int] = mapped_column(Integer, nullable=False)
    normal_stress_kpa: Mapped[float] = mapped_column(Float, nullable=False)
    backend: Mapped[str] = mapped_column(String(64), nullable=False)
    status: Mapped[str] = mapped_column(String(16), nullable=False)
    tau_max_kpa: Mapped[float | None] = mapped_column(Float, nullable=True)
    result_json: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    wall_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)


class SampleRow(Base):
    """A deposited sample (Packing), shared by every candidate of one moisture."""

    __tablename__ = "samples"

    key: Mapped[str] = mapped_column(String(128), primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", name="fk_samples_study"), nullable=False, index=True)
    moisture_pct: Mapped[float] = mapped_column(Float, nullable=False)
    digest: Mapped[str] = mapped_column(String(64), nullable=False)
    count: Mapped[int] = mapped_column(Integer, nullable=False)
    packing: Mapped[bytes] = mapped_column(LargeBinary, nullable=False)  # np.savez_compressed bytes
    meta_json: Mapped[dict[str, Any]] = mapped_column(JSON, nullable=False)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)


class DepositFailureRow(Base):
    """Why the sample of one moisture could not be deposited (the last failure; cleared by a success)."""

    __tablename__ = "deposit_failures"

    key: Mapped[str] = mapped_column(String(128), primary_key=True)  # the sample key that failed
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", name="fk_deposit_failures_study"), nullable=False,
                                          index=True)
    moisture_pct: Mapped[float] = mapped_column(Float, nullable=False)
    error: Mapped[str] = mapped_column(Text, nullable=False)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)


class LockRow(Base):
    """A coordinator's lease on a study scope (a moisture, or "*" for all)."""

    __tablename__ = "locks"
    __table_args__ = (UniqueConstraint("study_id", "scope", name="uq_locks_study_scope"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("studies.id", name="fk_locks_study"), nullable=False)
    scope: Mapped[str] = mapped_column(String(64), nullable=False)
    owner: Mapped[str] = mapped_column(String(255), nullable=False)
    acquired_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)
    heartbeat_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), nullable=False)
