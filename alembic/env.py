"""Alembic environment of the trial store.

The URL comes, in this order, from ``config.attributes["connection"]`` (an open
SQLAlchemy connection handed in by :mod:`calib.store.migrate`),
``config.attributes["url"]``, ``alembic -x url=...`` or ``sqlalchemy.url``.
Every revision runs with ``render_as_batch=True`` so that SQLite can alter
tables. On PostgreSQL a transaction-scoped advisory lock serialises two
coordinators that upgrade the same empty database at once.
"""

from __future__ import annotations

from logging.config import fileConfig

from alembic import context

from calib.store.engine import make_engine
from calib.store.models import Base

config = context.config
target_metadata = Base.metadata

#: Arbitrary constant key of the advisory lock taken while migrating (PostgreSQL).
_PG_MIGRATION_LOCK = 7_241_905_113

if config.config_file_name is not None and not config.attributes.get("skip_logging_config"):
    fileConfig(config.config_file_name, disable_existing_loggers=False)


def _url() -> str:
    url = config.attributes.get("url") or context.get_x_argument(as_dictionary=True).get("url")
    url = url or config.get_main_option("sqlalchemy.url")
    if not url:
        raise SystemExit("no database URL: pass `-x url=sqlite:///path/to/study.db` or use `calib db upgrade --storage URL`")
    return url


def _set_sqlite_foreign_keys(connection, on: bool) -> None:
    # PRAGMA foreign_keys is a no-op inside a transaction, so it goes to the raw
    # DB-API connection (autocommit, see calib.store.engine). Off while tables
    # are rebuilt in batch mode: dropping a referenced table must not cascade.
    if connection.in_transaction():
        connection.commit()
    connection.connection.dbapi_connection.execute(f"PRAGMA foreign_keys={'ON' if on else 'OFF'}")


def _run(connection) -> None:
    sqlite = connection.dialect.name == "sqlite"
    if sqlite:
        _set_sqlite_foreign_keys(connection, False)
    try:
        # Our SQLite connections issue a real BEGIN (calib.store.engine), so DDL is
        # transactional there too: a failed upgrade leaves the old schema intact.
        context.configure(
            connection=connection, target_metadata=target_metadata, render_as_batch=True, transactional_ddl=True
        )
        with context.begin_transaction():
            if connection.dialect.name == "postgresql":
                context.execute(f"SELECT pg_advisory_xact_lock({_PG_MIGRATION_LOCK})")
            context.run_migrations()
    finally:
        if sqlite:
            _set_sqlite_foreign_keys(connection, True)


def run_migrations_offline() -> None:
    context.configure(url=_url(), target_metadata=target_metadata, literal_binds=True, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    engine = make_engine(_url())
    try:
        # SQLite: take the write lock at BEGIN, so that a second process migrating
        # the same new file waits and then finds it at head.
        with engine.execution_options(calib_sqlite_begin="IMMEDIATE").connect() as conn:
            _run(conn)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
