"""The trial store: studies, trials, runs, deposited samples and coordinator locks.

Contract:

* The coordinator is the only writer; workers never open the store. Readers
  (``calib status``, ``calib report``) may open it at the same time.
* Every write goes through :meth:`TrialStore._session` with ``write=True``:
  one transaction that commits or rolls back, with ``SQLAlchemyError`` mapped to
  :class:`~calib.errors.StoreError` (one line, the URL's password masked).
* Read-modify-write is atomic on every database: SQLite write transactions
  start with ``BEGIN IMMEDIATE`` (they hold the write lock from their first
  read); on PostgreSQL they first lock the study's row (``SELECT ... FOR
  UPDATE``), which serialises trial numbering and lock changes of one study
  across coordinators. The unique constraints back this up, and an insert that
  still collides is retried.
* Records handed out are frozen dataclasses, detached from any session.
* ``moisture_pct`` and ``normal_stress_kpa`` are written and filtered as their
  canonical keys (:mod:`calib.shear.keys`), the same keys the study, the
  coordinator and the export use: 12.3 and 12.300000000000001 are one moisture.
* Trial states are :class:`~calib.store.models.TrialState` members.
"""

from __future__ import annotations

import io
import logging
import math
import os
import socket
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import numpy as np
from sqlalchemy import delete, func, inspect, select, update
from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

import calib
from calib.errors import SchemaOutdated, StoreError, StudyConflict
from calib.shear import Packing, ShearResult, load_key, moisture_key
from calib.store import migrate
from calib.store.engine import make_engine, one_line, safe_url, sqlite_path
from calib.store.models import (
    RUN_STATES,
    TRIAL_STATES,
    DepositFailureRow,
    DiagnosisRunRow,
    LockRow,
    RunRow,
    SampleRow,
    StudyRow,
    TrialRow,
    TrialState,
    ValidationRunRow,
)

log = logging.getLogger(__name__)

#: The lock scope that covers every moisture of a study.
ALL_SCOPES = "*"
_INSERT_ATTEMPTS = 5


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class StudyRecord:
    id: int
    name: str
    spec: dict[str, Any]
    spec_hash: str
    created_at: datetime
    calib_version: str = ""


@dataclass(frozen=True)
class TrialRecord:
    id: int
    study_id: int
    moisture_pct: float
    number: int
    params: dict[str, Any]
    state: TrialState
    objective: float | None
    error: str | None
    details: dict[str, Any] | None
    created_at: datetime
    finished_at: datetime | None
    heartbeat_at: datetime | None
    objective_se: float | None = None  # standard error over replicate samples; None: unknown


@dataclass(frozen=True)
class RunRecord:
    id: int
    trial_id: int
    normal_stress_kpa: float
    backend: str
    test_key: str
    status: str
    tau_max_kpa: float | None
    displacement_at_peak_mm: float | None
    wall_s: float | None
    error: str | None
    created_at: datetime | None = None
    result_data: dict[str, Any] | None = field(default=None, repr=False, compare=False)
    replicate: int = 0  # which replicate sample of the moisture it ran on

    def result(self) -> ShearResult:
        """The stored ShearResult (whole curve; ``packing`` is None: samples are kept apart).

        Raises:
            StoreError: the run has no result (it FAILED).
        """
        if self.result_data is None:
            raise StoreError(f"run {self.id} (trial {self.trial_id}, {self.normal_stress_kpa} kPa) is {self.status} and has no result")
        return ShearResult.from_dict(self.result_data)


@dataclass(frozen=True)
class ValidationRunRecord:
    """A calibrated trial's parameters run at one load on the fresh sample of ``seed``."""

    id: int
    trial_id: int
    seed: int
    normal_stress_kpa: float
    backend: str
    test_key: str
    status: str
    tau_max_kpa: float | None
    wall_s: float | None
    error: str | None
    result_data: dict[str, Any] | None = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class DiagnosisRunRecord:
    """One run of `calib diagnose`: the set it belongs to (``label``), its sample and load."""

    id: int
    study_id: int
    test_key: str
    label: str
    moisture_pct: float
    seed: int
    normal_stress_kpa: float
    backend: str
    status: str
    tau_max_kpa: float | None
    wall_s: float | None
    error: str | None
    result_data: dict[str, Any] | None = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class LockRecord:
    study_id: int
    scope: str
    owner: str
    acquired_at: datetime
    heartbeat_at: datetime


# --------------------------------------------------------------------------- helpers


class _Collision(StoreError):
    """An insert hit a unique constraint (another writer got there first)."""


def make_lock_owner() -> str:
    """A lock owner id for this process: ``host:pid:uuid``."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:12]}"


def _now() -> datetime:
    return datetime.now(timezone.utc)


def _aware(dt: datetime | None) -> datetime | None:
    if dt is None:
        return None
    if dt.tzinfo is None:  # SQLite gives back what it was given, without the zone
        return dt.replace(tzinfo=timezone.utc)
    return dt.astimezone(timezone.utc)


def _state(state: TrialState | str, where: str) -> TrialState:
    try:
        return TrialState(state)
    except ValueError:
        raise StoreError(f"{where}: unknown trial state {state!r}; expected one of {', '.join(TRIAL_STATES)}") from None


def to_json(obj: Any, what: str = "value") -> Any:
    """Plain JSON data of ``obj``: numpy scalars and arrays become Python, tuples lists.

    Non-finite floats become the strings "NaN", "Infinity", "-Infinity" (PostgreSQL's
    json type refuses bare NaN; ``float()`` reads the strings back).

    Raises:
        StoreError: something in ``obj`` is not plain data (names where).
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)) and not isinstance(obj, bool):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        if math.isnan(x):
            return "NaN"
        if math.isinf(x):
            return "Infinity" if x > 0 else "-Infinity"
        return x
    if isinstance(obj, np.ndarray):
        return [to_json(v, f"{what}[{i}]") for i, v in enumerate(obj.tolist())]
    if isinstance(obj, dict):
        return {str(k): to_json(v, f"{what}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_json(v, f"{what}[{i}]") for i, v in enumerate(obj)]
    raise StoreError(f"{what}: a {type(obj).__name__} cannot be stored; use numbers, strings, lists and dicts")


def diff_paths(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted paths (``a.b[2].c``) where two JSON documents differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for k in list(old) + [k for k in new if k not in old]:
            p = f"{prefix}.{k}" if prefix else str(k)
            if k not in old or k not in new:
                out.append(p)
            else:
                out.extend(diff_paths(old[k], new[k], p))
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        out = []
        for i, (a, b) in enumerate(zip(old, new)):
            out.extend(diff_paths(a, b, f"{prefix}[{i}]"))
        return out
    return [] if old == new else [prefix or "(whole spec)"]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, belongs to someone else
        return True
    except OSError:
        return True
    return True


def _owner_dead(owner: str) -> bool:
    """True when ``owner`` (host:pid:uuid) names a process of this host that is gone."""
    parts = owner.split(":")
    if len(parts) < 3 or parts[0] != socket.gethostname():
        return False
    try:
        pid = int(parts[1])
    except ValueError:
        return False
    return pid > 0 and not _pid_alive(pid)


def _trial_record(r: TrialRow) -> TrialRecord:
    return TrialRecord(
        id=r.id,
        study_id=r.study_id,
        moisture_pct=r.moisture_pct,
        number=r.number,
        params=dict(r.params_json or {}),
        state=TrialState(r.state),
        objective=r.objective,
        error=r.error,
        details=None if r.details_json is None else dict(r.details_json),
        created_at=_aware(r.created_at),
        finished_at=_aware(r.finished_at),
        heartbeat_at=_aware(r.heartbeat_at),
        objective_se=r.objective_se,
    )


def _run_record(r: RunRow) -> RunRecord:
    return RunRecord(
        id=r.id,
        trial_id=r.trial_id,
        normal_stress_kpa=r.normal_stress_kpa,
        backend=r.backend,
        test_key=r.test_key,
        status=r.status,
        tau_max_kpa=r.tau_max_kpa,
        displacement_at_peak_mm=r.displacement_at_peak_mm,
        wall_s=r.wall_s,
        error=r.error,
        created_at=_aware(r.created_at),
        result_data=r.result_json,
        replicate=int(r.replicate or 0),
    )


def _result_columns(result: ShearResult | None, wall_s: float | None):
    """(result_json, tau_max, displacement at peak, wall_s) of a run row; the packing is kept apart.

    ``wall_s`` defaults to ``result.wall_s['total']``.
    """
    if result is None:
        return None, None, None, wall_s
    d = result.to_dict()
    d.pop("packing", None)
    if wall_s is None:
        wall_s = result.wall_s.get("total")
    return to_json(d, "result"), float(result.tau_max_kpa), float(result.displacement_at_peak_mm), wall_s


def _replace_failed(s: Session, row, values: dict[str, Any], new, complete_message: str) -> None:
    """Write a run: over a FAILED ``row`` (a retry), as ``new()`` where there is none; never over a COMPLETE one."""
    if row is None:
        s.add(new())
        return
    if row.status == "COMPLETE":
        raise StoreError(complete_message)
    for k, v in values.items():
        setattr(row, k, v)


def _study_record(r: StudyRow) -> StudyRecord:
    return StudyRecord(r.id, r.name, dict(r.spec_json), r.spec_hash, _aware(r.created_at), r.calib_version)


def _packing_bytes(p: Packing) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, positions_mm=p.positions_mm, radii_mm=p.radii_mm)
    return buf.getvalue()


def _packing_from(blob: bytes, meta: dict[str, Any]) -> Packing:
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        return Packing(z["positions_mm"], z["radii_mm"], dict(meta))


# --------------------------------------------------------------------------- the store


class TrialStore:
    """Studies, trials and runs of calibrations in one SQLAlchemy database.

    Args:
        url: any SQLAlchemy URL (``sqlite:///study.db``, ``postgresql+psycopg2://...``).
        create: create the schema in a new or empty database. With False, a
            SQLite file that does not exist is an error.
        readonly: open for reading only (status, export, report): nothing is
            written, and a SQLite file in a folder this process cannot write
            to is opened as immutable (a finished study can be read there).
    Raises:
        SchemaOutdated: the database was made by an older calib; the message
            names ``calib db upgrade --storage URL``.
        StoreError: the database cannot be opened, is not a calib store, or is
            newer than this calib.
    """

    def __init__(self, url: str, *, create: bool = True, readonly: bool = False) -> None:
        self.url = url
        self._safe = safe_url(url)
        create = create and not readonly
        path = sqlite_path(url)
        if path is not None and not path.exists():
            if not create:
                raise StoreError(f"storage file {path} does not exist; check --storage, or start the study with `calib run`")
            if not path.parent.is_dir():
                raise StoreError(f"cannot create storage file {path}: directory {path.parent} does not exist")
        self._engine = make_engine(url, readonly=readonly)
        self._is_pg = self._engine.dialect.name == "postgresql"
        try:
            self._prepare_schema(create)
        except BaseException:
            self._engine.dispose()
            raise
        self._read = sessionmaker(self._engine, expire_on_commit=False)
        self._write = sessionmaker(self._engine.execution_options(calib_sqlite_begin="IMMEDIATE"), expire_on_commit=False)

    # ------------------------------------------------------------------ lifecycle
    def _prepare_schema(self, create: bool) -> None:
        upgrade_cmd = f"`calib db upgrade --storage {self._safe}`"
        head = migrate.head_revision()
        try:
            with self._engine.connect() as conn:
                rev = migrate.revision_of(conn)
                tables = [t for t in inspect(conn).get_table_names() if t != "alembic_version"]
        except SQLAlchemyError as exc:
            raise StoreError(f"cannot open storage {self._safe}: {one_line(exc)}") from exc
        if rev == head:
            return
        if rev is None:
            if tables:
                raise migrate.not_a_store(self.url, tables)
            if not create:
                raise SchemaOutdated(f"storage {self._safe} has no calib schema yet; run {upgrade_cmd}")
            with self._engine.execution_options(calib_sqlite_begin="IMMEDIATE").connect() as conn:
                migrate.upgrade(self.url, "head", connection=conn)
            return
        if rev in migrate.known_revisions():
            raise SchemaOutdated(
                f"the trial store {self._safe} is at schema revision {rev}, this calib needs {head}; "
                f"back it up and run {upgrade_cmd}"
            )
        raise StoreError(
            f"the trial store {self._safe} is at schema revision {rev}, newer than this calib knows "
            f"(head {head}); upgrade calib (pip install -U calib)"
        )

    def close(self) -> None:
        """Release the connections. The store must not be used afterwards."""
        self._engine.dispose()

    def __enter__(self) -> "TrialStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"TrialStore({self._safe!r})"

    @contextmanager
    def _session(self, write: bool = False) -> Iterator[Session]:
        """One transaction: commit on success (``write``), roll back on any error.

        SQLAlchemy errors leave as StoreError; a unique-constraint hit as
        :class:`_Collision` (a StoreError) so that inserts can retry.
        """
        session = (self._write if write else self._read)()
        try:
            yield session
            if write:
                session.commit()
        except BaseException as exc:
            try:
                session.rollback()
            except SQLAlchemyError:
                log.warning("rollback failed on %s", self._safe, exc_info=True)
            if isinstance(exc, IntegrityError):
                raise _Collision(f"trial store {self._safe}: constraint violated: {one_line(exc)}") from exc
            if isinstance(exc, SQLAlchemyError):
                action = "write to" if write else "read from"
                raise StoreError(f"cannot {action} trial store {self._safe}: {one_line(exc)}") from exc
            raise
        finally:
            session.close()

    def _lock_study(self, s: Session, study_id: int) -> StudyRow:
        """The study's row, locked for this transaction on PostgreSQL (SQLite: BEGIN IMMEDIATE)."""
        row = s.scalar(select(StudyRow).where(StudyRow.id == study_id).with_for_update())
        if row is None:
            raise StoreError(f"no study with id {study_id} in {self._safe}")
        return row

    # ------------------------------------------------------------------ studies
    def get_or_create_study(self, name: str, spec: dict[str, Any], spec_hash: str) -> int:
        """The id of study ``name``, created with ``spec`` if new.

        Raises:
            StudyConflict: the study exists with another spec hash; the message
                names the changed fields.
        """
        spec_json = to_json(spec, "spec")
        for _ in range(_INSERT_ATTEMPTS):
            try:
                with self._session(write=True) as s:
                    row = s.scalar(select(StudyRow).where(StudyRow.name == name))
                    if row is not None:
                        if row.spec_hash != spec_hash:
                            raise StudyConflict(self._conflict_message(name, row.spec_json, spec_json))
                        return row.id
                    row = StudyRow(
                        name=name,
                        spec_json=spec_json,
                        spec_hash=spec_hash,
                        created_at=_now(),
                        calib_version=calib.__version__,
                    )
                    s.add(row)
                    s.flush()
                    return row.id
            except _Collision:
                continue  # another coordinator created it just now: read it
        raise StoreError(f"could not create study {name!r} in {self._safe}: it keeps colliding")

    def _conflict_message(self, name: str, old: dict[str, Any], new: dict[str, Any]) -> str:
        paths = diff_paths(old, new)
        if paths:
            shown = ", ".join(paths[:4]) + (f" and {len(paths) - 4} more" if len(paths) > 4 else "")
            what = f"changed: {shown}"
        else:
            what = "its spec hash changed (same fields: the hash recipe differs)"
        return (
            f"study {name!r} in {self._safe} was started with a different spec ({what}); "
            f"use a new study name or a new storage file, or revert the change"
        )

    def find_study(self, name: str, spec: dict[str, Any] | None = None, spec_hash: str | None = None) -> StudyRecord | None:
        """The study called ``name``, or None.

        With ``spec_hash`` (and ``spec``), a study stored with another spec is
        refused exactly as :meth:`get_or_create_study` refuses it, so that
        readers (status, export, report) never mix a stored study with an
        edited study file.

        Raises:
            StudyConflict: the stored spec hash differs; the message names the changed fields.
        """
        with self._session() as s:
            row = s.scalar(select(StudyRow).where(StudyRow.name == name))
            if row is None:
                return None
            if spec_hash is not None and row.spec_hash != spec_hash:
                raise StudyConflict(self._conflict_message(name, row.spec_json, to_json(spec or {}, "spec")))
            return _study_record(row)

    # ------------------------------------------------------------------ locks
    def acquire_lock(self, study_id: int, scope: str, owner: str, stale_after_s: float = 60) -> None:
        """Take the lease of ``scope`` ("*": the whole study) for ``owner``.

        Scope ``"*"`` conflicts with every other scope of the study; two
        different moisture scopes do not conflict. Acquiring a lease one
        already holds refreshes it.

        Raises:
            StudyConflict: another owner holds a fresh lease that overlaps;
                the message names it and since when.
        """
        for _ in range(_INSERT_ATTEMPTS):
            try:
                with self._session(write=True) as s:
                    study = self._lock_study(s, study_id)
                    now = _now()
                    mine = None
                    taken_over = False
                    for r in s.scalars(select(LockRow).where(LockRow.study_id == study_id)).all():
                        if r.owner == owner:
                            if r.scope == scope:
                                mine = r
                            continue
                        if not (r.scope == scope or r.scope == ALL_SCOPES or scope == ALL_SCOPES):
                            continue
                        hb = _aware(r.heartbeat_at)
                        age_s = (now - hb).total_seconds()
                        if age_s > stale_after_s or _owner_dead(r.owner):
                            log.warning(
                                "taking over stale lock of study %r scope %r from %s (last heartbeat %.0f s ago)",
                                study.name, r.scope, r.owner, age_s,
                            )
                            s.delete(r)
                            taken_over = True
                            continue
                        raise StudyConflict(
                            f"study {study.name!r} (scope {r.scope!r}) is being run by {r.owner} "
                            f"since {_aware(r.acquired_at):%Y-%m-%d %H:%M:%S} UTC (last heartbeat {age_s:.0f} s ago); "
                            f"wait for it to finish or stop it, or use another storage file"
                        )
                    if taken_over:
                        s.flush()  # the deletes first: the insert below may reuse their (study, scope)
                    if mine is not None:
                        mine.heartbeat_at = now
                    else:
                        s.add(LockRow(study_id=study_id, scope=scope, owner=owner, acquired_at=now, heartbeat_at=now))
                        s.flush()
                    return
            except _Collision:
                continue  # a concurrent insert won: look again
        raise StoreError(f"could not take lock {scope!r} of study {study_id}: it keeps colliding")

    def refresh_lock(self, study_id: int, scope: str, owner: str) -> None:
        """Renew ``owner``'s lease.

        Raises:
            StudyConflict: the lease is gone (released, or taken over as stale);
                this coordinator must stop writing.
        """
        with self._session(write=True) as s:
            res = s.execute(
                update(LockRow)
                .where(LockRow.study_id == study_id, LockRow.scope == scope, LockRow.owner == owner)
                .values(heartbeat_at=_now())
            )
            if res.rowcount == 0:
                holder = s.scalar(select(LockRow.owner).where(LockRow.study_id == study_id, LockRow.scope == scope))
                who = f"now held by {holder}" if holder else "released"
                raise StudyConflict(
                    f"lock {scope!r} of study {study_id} is no longer held by {owner} ({who}); "
                    f"another coordinator took over: stop this one"
                )

    def release_lock(self, study_id: int, scope: str, owner: str) -> None:
        """Drop ``owner``'s lease (a no-op if it does not hold it)."""
        with self._session(write=True) as s:
            s.execute(delete(LockRow).where(LockRow.study_id == study_id, LockRow.scope == scope, LockRow.owner == owner))

    def locks(self, study_id: int) -> list[LockRecord]:
        with self._session() as s:
            rows = s.scalars(select(LockRow).where(LockRow.study_id == study_id).order_by(LockRow.scope)).all()
            return [LockRecord(r.study_id, r.scope, r.owner, _aware(r.acquired_at), _aware(r.heartbeat_at)) for r in rows]

    # ------------------------------------------------------------------ trials
    def create_trial(
        self, study_id: int, moisture_pct: float, params: dict[str, Any], number: int | None = None
    ) -> TrialRecord:
        """A new RUNNING trial; ``number`` defaults to the next free one of (study, moisture).

        Raises:
            StoreError: the study does not exist, or ``number`` is taken.
        """
        m = moisture_key(moisture_pct)
        params_json = to_json(params, "params")
        for _ in range(_INSERT_ATTEMPTS):
            try:
                with self._session(write=True) as s:
                    self._lock_study(s, study_id)
                    n = number
                    if n is None:
                        top = s.scalar(
                            select(func.max(TrialRow.number)).where(TrialRow.study_id == study_id, TrialRow.moisture_pct == m)
                        )
                        n = 0 if top is None else top + 1
                    now = _now()
                    row = TrialRow(
                        study_id=study_id,
                        moisture_pct=m,
                        number=int(n),
                        params_json=params_json,
                        state=TrialState.RUNNING,
                        created_at=now,
                        heartbeat_at=now,
                    )
                    s.add(row)
                    s.flush()
                    return _trial_record(row)
            except _Collision:
                if number is not None:
                    raise StoreError(f"trial number {number} at moisture {m} % already exists in study {study_id}") from None
        raise StoreError(f"could not allocate a trial number at moisture {m} % of study {study_id}: it keeps colliding")

    def heartbeat(self, trial_ids: list[int]) -> None:
        """Mark RUNNING trials as alive now."""
        ids = [int(i) for i in trial_ids]
        if not ids:
            return
        with self._session(write=True) as s:
            s.execute(update(TrialRow).where(TrialRow.id.in_(ids), TrialRow.state == TrialState.RUNNING).values(heartbeat_at=_now()))

    def finish_trial(
        self,
        trial_id: int,
        state: TrialState | str,
        objective: float | None = None,
        error: str | None = None,
        details: dict[str, Any] | None = None,
        objective_se: float | None = None,
    ) -> None:
        """Close a RUNNING trial as COMPLETE, FAILED or PRUNED.

        A COMPLETE trial needs a finite objective (a NaN one is a FAILED trial
        with its reason); a non-finite objective of another state is stored as None.
        ``objective_se``: the objective's standard error over replicate samples
        (None, or non-finite: unknown).

        Raises:
            StoreError: unknown trial or state, trial not RUNNING, or COMPLETE without a finite objective.
        """
        requested = state
        state = _state(state, "finish_trial")
        if not state.is_finished():
            raise StoreError(f"finish_trial: state must be COMPLETE, FAILED or PRUNED, got {requested!r}")
        obj = None if objective is None else float(objective)
        if state is TrialState.COMPLETE and (obj is None or not math.isfinite(obj)):
            raise StoreError(f"trial {trial_id}: a COMPLETE trial needs a finite objective, got {objective!r}; mark it FAILED with the reason")
        if obj is not None and not math.isfinite(obj):
            obj = None
        details_json = None if details is None else to_json(details, "details")
        with self._session(write=True) as s:
            row = s.get(TrialRow, trial_id, with_for_update=True)
            if row is None:
                raise StoreError(f"no trial with id {trial_id} in {self._safe}")
            if row.state is not TrialState.RUNNING:
                raise StoreError(f"trial {trial_id} is already {row.state.value}; a finished trial is not finished again")
            now = _now()
            row.state = state
            row.objective = obj
            row.error = error
            row.details_json = details_json
            row.objective_se = (None if objective_se is None or not math.isfinite(float(objective_se))
                                else float(objective_se))
            row.finished_at = now
            row.heartbeat_at = now

    def trials(
        self, study_id: int, moisture_pct: float | None = None, states: tuple[TrialState | str, ...] | None = None
    ) -> list[TrialRecord]:
        """Trials of a study, ordered by moisture then number."""
        q = select(TrialRow).where(TrialRow.study_id == study_id)
        if moisture_pct is not None:
            q = q.where(TrialRow.moisture_pct == moisture_key(moisture_pct))
        if states is not None:
            q = q.where(TrialRow.state.in_(tuple(_state(x, "trials") for x in states)))
        with self._session() as s:
            return [_trial_record(r) for r in s.scalars(q.order_by(TrialRow.moisture_pct, TrialRow.number)).all()]

    def trial(self, trial_id: int) -> TrialRecord | None:
        with self._session() as s:
            row = s.get(TrialRow, trial_id)
            return None if row is None else _trial_record(row)

    # ------------------------------------------------------------------ runs
    def add_run(
        self,
        trial_id: int,
        normal_stress_kpa: float,
        backend: str,
        test_key: str,
        status: str,
        result: ShearResult | None = None,
        error: str | None = None,
        wall_s: float | None = None,
        replicate: int = 0,
    ) -> RunRecord:
        """Record one finished backend call of a trial at one normal load on one replicate sample.

        A FAILED run at that (trial, load, replicate) is replaced by this one (a retry);
        a COMPLETE one is never replaced. ``wall_s`` defaults to
        ``result.wall_s['total']``. The result's packing is not stored here
        (see :meth:`save_sample`).

        Raises:
            StoreError: unknown trial or status, COMPLETE without a result, or
                a COMPLETE run already stored at this (trial, load).
        """
        if status not in RUN_STATES:
            raise StoreError(f"add_run: status must be COMPLETE or FAILED, got {status!r}")
        if status == "COMPLETE" and result is None:
            raise StoreError(f"add_run: a COMPLETE run of trial {trial_id} at {normal_stress_kpa} kPa needs its result")
        load = load_key(normal_stress_kpa)
        result_json, tau, disp, wall_s = _result_columns(result, wall_s)
        values = dict(
            backend=backend,
            test_key=test_key,
            status=status,
            tau_max_kpa=tau,
            displacement_at_peak_mm=disp,
            result_json=result_json,
            wall_s=None if wall_s is None else float(wall_s),
            error=error,
        )
        with self._session(write=True) as s:
            if s.get(TrialRow, trial_id) is None:
                raise StoreError(f"add_run: no trial with id {trial_id} in {self._safe}")
            row = s.scalar(select(RunRow).where(RunRow.trial_id == trial_id, RunRow.normal_stress_kpa == load,
                                                RunRow.replicate == int(replicate)))
            if row is not None:
                if row.status == "COMPLETE":
                    raise StoreError(
                        f"trial {trial_id} already has a COMPLETE run at {load} kPa on replicate {replicate} (run {row.id}); "
                        f"a finished run is never recomputed or replaced"
                    )
                for k, v in values.items():
                    setattr(row, k, v)
                row.created_at = _now()
            else:
                row = RunRow(trial_id=trial_id, normal_stress_kpa=load, replicate=int(replicate), created_at=_now(), **values)
                s.add(row)
            s.flush()
            return _run_record(row)

    def runs(self, trial_id: int | None = None, study_id: int | None = None) -> list[RunRecord]:
        """Runs of one trial, or of every trial of a study (or all), by trial, load, then replicate."""
        q = select(RunRow)
        if trial_id is not None:
            q = q.where(RunRow.trial_id == trial_id)
        if study_id is not None:
            q = q.join(TrialRow, TrialRow.id == RunRow.trial_id).where(TrialRow.study_id == study_id)
        with self._session() as s:
            return [_run_record(r) for r in s.scalars(q.order_by(RunRow.trial_id, RunRow.normal_stress_kpa, RunRow.replicate)).all()]

    def find_run(self, test_key: str) -> RunRecord | None:
        """The first COMPLETE run of exactly this test (any trial), to reuse instead of recomputing."""
        q = select(RunRow).where(RunRow.test_key == test_key, RunRow.status == "COMPLETE").order_by(RunRow.id).limit(1)
        with self._session() as s:
            row = s.scalar(q)
            return None if row is None else _run_record(row)

    # ------------------------------------------------------------------ validation
    def add_validation_run(self, trial_id: int, seed: int, normal_stress_kpa: float, backend: str, test_key: str,
                           status: str, result: ShearResult | None = None, error: str | None = None,
                           wall_s: float | None = None) -> None:
        """Record one validation run; a FAILED one at that (trial, seed, load) is replaced, a COMPLETE one never.

        Raises:
            StoreError: unknown trial or status, COMPLETE without a result, or a COMPLETE run already stored.
        """
        if status not in RUN_STATES:
            raise StoreError(f"add_validation_run: status must be COMPLETE or FAILED, got {status!r}")
        if status == "COMPLETE" and result is None:
            raise StoreError(f"add_validation_run: a COMPLETE run of trial {trial_id} needs its result")
        load = load_key(normal_stress_kpa)
        result_json, tau, _, wall_s = _result_columns(result, wall_s)
        values = dict(backend=backend, test_key=test_key, status=status, tau_max_kpa=tau, result_json=result_json,
                      wall_s=None if wall_s is None else float(wall_s), error=error, created_at=_now())
        with self._session(write=True) as s:
            if s.get(TrialRow, trial_id) is None:
                raise StoreError(f"add_validation_run: no trial with id {trial_id} in {self._safe}")
            row = s.scalar(select(ValidationRunRow).where(ValidationRunRow.trial_id == trial_id,
                                                          ValidationRunRow.seed == int(seed),
                                                          ValidationRunRow.normal_stress_kpa == load))
            _replace_failed(s, row, values, lambda: ValidationRunRow(trial_id=trial_id, seed=int(seed),
                                                                     normal_stress_kpa=load, **values),
                            f"trial {trial_id} already has a COMPLETE validation run at {load} kPa on seed {seed}")

    def validation_runs(self, trial_id: int) -> list[ValidationRunRecord]:
        """The validation runs of one trial, by seed then load."""
        q = select(ValidationRunRow).where(ValidationRunRow.trial_id == trial_id)
        with self._session() as s:
            rows = s.scalars(q.order_by(ValidationRunRow.seed, ValidationRunRow.normal_stress_kpa)).all()
            return [ValidationRunRecord(r.id, r.trial_id, r.seed, r.normal_stress_kpa, r.backend, r.test_key, r.status,
                                        r.tau_max_kpa, r.wall_s, r.error, r.result_json) for r in rows]

    # ------------------------------------------------------------------ diagnosis
    def add_diagnosis_run(self, study_id: int, test_key: str, label: str, moisture_pct: float, seed: int,
                          normal_stress_kpa: float, backend: str, status: str, result: ShearResult | None = None,
                          error: str | None = None, wall_s: float | None = None) -> None:
        """Record one run of `calib diagnose`; a FAILED one of that test is replaced, a COMPLETE one never.

        Raises:
            StoreError: unknown status, COMPLETE without a result, or a COMPLETE run of that test already stored.
        """
        if status not in RUN_STATES:
            raise StoreError(f"add_diagnosis_run: status must be COMPLETE or FAILED, got {status!r}")
        if status == "COMPLETE" and result is None:
            raise StoreError(f"add_diagnosis_run: a COMPLETE run of test {test_key} needs its result")
        result_json, tau, _, wall_s = _result_columns(result, wall_s)
        values = dict(label=label, moisture_pct=moisture_key(moisture_pct), seed=int(seed),
                      normal_stress_kpa=load_key(normal_stress_kpa), backend=backend, status=status, tau_max_kpa=tau,
                      result_json=result_json, wall_s=None if wall_s is None else float(wall_s), error=error,
                      created_at=_now())
        with self._session(write=True) as s:
            row = s.scalar(select(DiagnosisRunRow).where(DiagnosisRunRow.study_id == study_id,
                                                         DiagnosisRunRow.test_key == test_key))
            _replace_failed(s, row, values, lambda: DiagnosisRunRow(study_id=study_id, test_key=test_key, **values),
                            f"study {study_id} already has a COMPLETE diagnosis run of test {test_key}")

    def diagnosis_runs(self, study_id: int) -> list[DiagnosisRunRecord]:
        """Every diagnosis run of a study, in the order they were recorded."""
        q = select(DiagnosisRunRow).where(DiagnosisRunRow.study_id == study_id).order_by(DiagnosisRunRow.id)
        with self._session() as s:
            return [DiagnosisRunRecord(r.id, r.study_id, r.test_key, r.label, r.moisture_pct, r.seed,
                                       r.normal_stress_kpa, r.backend, r.status, r.tau_max_kpa, r.wall_s, r.error,
                                       r.result_json) for r in s.scalars(q).all()]

    def completed_results(self, test_keys: list[str]) -> dict[str, dict[str, Any]]:
        """The stored result (result_json) of every COMPLETE run of these tests, in any table: search,
        validation or diagnosis runs, so that no test is computed twice."""
        out: dict[str, dict[str, Any]] = {}
        keys = list(dict.fromkeys(test_keys))
        with self._session() as s:
            for start in range(0, len(keys), 500):
                chunk = keys[start:start + 500]
                for row_type in (DiagnosisRunRow, ValidationRunRow, RunRow):
                    q = select(row_type.test_key, row_type.result_json).where(
                        row_type.test_key.in_(chunk), row_type.status == "COMPLETE", row_type.result_json.is_not(None))
                    for key, data in s.execute(q):
                        out.setdefault(key, data)
        return out

    # ------------------------------------------------------------------ samples
    def save_sample(self, key: str, study_id: int, moisture_pct: float, packing: Packing) -> None:
        """Keep a deposited sample under ``key`` (compressed npz bytes + meta).

        Saving the same packing again is a no-op.

        Raises:
            StoreError: ``key`` already holds a different packing.
        """
        blob = _packing_bytes(packing)
        meta = to_json(dict(packing.meta), "packing.meta")
        digest = packing.digest()
        last: StoreError | None = None
        for _ in range(2):
            try:
                with self._session(write=True) as s:
                    row = s.get(SampleRow, key)
                    s.execute(delete(DepositFailureRow).where(DepositFailureRow.key == key))
                    if row is not None:
                        if row.digest != digest:
                            raise StoreError(
                                f"sample {key!r} is already stored with another packing "
                                f"(digest {row.digest}, new {digest}); use a new key"
                            )
                        return
                    s.add(
                        SampleRow(
                            key=key,
                            study_id=study_id,
                            moisture_pct=moisture_key(moisture_pct),
                            digest=digest,
                            count=packing.count,
                            packing=blob,
                            meta_json=meta,
                            created_at=_now(),
                        )
                    )
                    s.flush()
                    return
            except _Collision as exc:  # a concurrent save of the same key, or no such study
                last = exc
        raise StoreError(f"could not save sample {key!r} of study {study_id}: {last}")

    def record_deposit_failure(self, key: str, study_id: int, moisture_pct: float, error: str) -> None:
        """Keep why sample ``key`` could not be deposited (replaces an earlier failure; a saved sample clears it)."""
        with self._session(write=True) as s:
            row = s.get(DepositFailureRow, key)
            if row is None:
                s.add(DepositFailureRow(key=key, study_id=study_id, moisture_pct=moisture_key(moisture_pct),
                                        error=str(error), created_at=_now()))
            else:
                row.error, row.created_at = str(error), _now()

    def deposit_failures(self, study_id: int) -> dict[float, str]:
        """Moisture key -> why its sample could not be deposited, for moistures that have no sample."""
        with self._session() as s:
            rows = s.scalars(select(DepositFailureRow).where(DepositFailureRow.study_id == study_id)
                             .order_by(DepositFailureRow.created_at)).all()
            return {moisture_key(r.moisture_pct): r.error for r in rows}

    def load_sample(self, key: str) -> Packing | None:
        with self._session() as s:
            row = s.get(SampleRow, key)
            if row is None:
                return None
            return _packing_from(row.packing, row.meta_json or {})


__all__ = [
    "ALL_SCOPES",
    "DiagnosisRunRecord",
    "LockRecord",
    "RunRecord",
    "StudyRecord",
    "TrialRecord",
    "TrialStore",
    "diff_paths",
    "make_lock_owner",
    "to_json",
]
