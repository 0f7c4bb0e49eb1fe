"""Engine construction shared by the store and its migrations.

SQLite gets, on every new connection: WAL journal (readers such as ``calib
status`` never block the coordinator), ``synchronous=NORMAL`` (a committed
transaction survives a killed process), a busy timeout, and foreign keys on.
The DB-API connection runs in autocommit mode and SQLAlchemy's ``begin`` event
issues ``BEGIN`` itself, so that transactions are real and a writer can ask for
``BEGIN IMMEDIATE`` (execution option ``calib_sqlite_begin``): it then holds
the write lock from its first read, and read-modify-write is atomic.
"""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError
from sqlalchemy.pool import StaticPool

from calib.errors import StoreError

#: Milliseconds a SQLite connection waits for a lock before it gives up.
SQLITE_BUSY_TIMEOUT_MS = 30_000


def safe_url(url: str) -> str:
    """The URL with any password masked, for messages."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return "<invalid URL>"


def one_line(exc: BaseException) -> str:
    """``Type: first line`` of a database error (the driver's own error when SQLAlchemy wraps one)."""
    orig = getattr(exc, "orig", None)
    lines = str(orig if orig is not None else exc).strip().splitlines()
    return f"{type(orig or exc).__name__}: {lines[0] if lines else ''}"


def sqlite_path(url: str) -> Path | None:
    """The file of a file-backed SQLite URL, else None (in-memory or not SQLite)."""
    u = make_url(url)
    if u.get_backend_name() != "sqlite":
        return None
    db = u.database or ""
    if db in ("", ":memory:") or db.startswith("file:"):
        return None
    return Path(db)


def make_engine(url: str, *, readonly: bool = False) -> Engine:
    """An Engine for ``url`` with calib's per-dialect settings.

    With ``readonly`` (the caller only reads), the journal mode is left as the
    file has it, and a SQLite file in a folder this process cannot write to is
    opened ``mode=ro&immutable=1``: a WAL reader must otherwise create the
    ``-shm`` file, which a read-only folder refuses, and nobody can be writing
    a file there anyway. In a writable folder the connection is an ordinary
    one, so that closing it removes the ``-wal``/``-shm`` files it opened.

    Raises:
        StoreError: the URL cannot be parsed or its driver is not installed.
    """
    try:
        u = make_url(url)
    except ArgumentError as exc:
        raise StoreError(f"storage URL {url!r} is not a SQLAlchemy URL ({exc}); e.g. sqlite:///study.db") from exc
    kwargs: dict = {}
    is_sqlite = u.get_backend_name() == "sqlite"
    if is_sqlite:
        kwargs["connect_args"] = {"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000, "check_same_thread": False}
        path = sqlite_path(url)
        if path is None:  # in-memory: one shared connection
            kwargs["poolclass"] = StaticPool
        elif readonly and not os.access(path.parent, os.W_OK):
            uri = path.resolve().as_uri() + "?mode=ro&immutable=1"
            kwargs["creator"] = lambda: sqlite3.connect(uri, uri=True, timeout=SQLITE_BUSY_TIMEOUT_MS / 1000,
                                                        check_same_thread=False)
            del kwargs["connect_args"]
    else:
        kwargs["pool_pre_ping"] = True
    try:
        engine = create_engine(u, **kwargs)
    except (ArgumentError, ImportError) as exc:
        raise StoreError(f"cannot open storage {safe_url(url)}: {type(exc).__name__}: {exc}; "
                         f"use sqlite:///FILE.db or postgresql://USER@HOST/DB (with its driver installed)") from exc
    if is_sqlite:
        _configure_sqlite(engine, readonly)
    return engine


def _configure_sqlite(engine: Engine, readonly: bool = False) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn, _record) -> None:  # pragma: no branch
        dbapi_conn.isolation_level = None  # autocommit; BEGIN comes from _on_begin
        cur = dbapi_conn.cursor()
        try:
            cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
            if not readonly:  # the journal mode is a write (the file keeps it)
                cur.execute("PRAGMA journal_mode=WAL")
                cur.execute("PRAGMA synchronous=NORMAL")
            cur.execute("PRAGMA foreign_keys=ON")
        finally:
            cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn) -> None:
        mode = conn.get_execution_options().get("calib_sqlite_begin", "DEFERRED")
        assert mode in ("DEFERRED", "IMMEDIATE", "EXCLUSIVE"), mode
        conn.exec_driver_sql(f"BEGIN {mode}")
