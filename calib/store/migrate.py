"""Schema migrations of the trial store, driven from Python.

The Alembic configuration is built here from the location of the
``calib.migrations`` package, so that upgrading works from an installed wheel
as well as from a checkout (where ``alembic.ini`` points at the same folder).
``calib db upgrade --storage URL`` calls :func:`upgrade`.
"""

from __future__ import annotations

import threading
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util.exc import CommandError
from sqlalchemy import Connection
from sqlalchemy.exc import SQLAlchemyError

import calib.migrations
from calib.errors import StoreError
from calib.store.engine import make_engine, safe_url


#: Alembic runs env.py through a module-global proxy (``alembic.context``), so two
#: threads of one process must not migrate at once. Between processes, env.py takes
#: an advisory lock on PostgreSQL and SQLite serialises writers itself.
_LOCK = threading.RLock()


def _script_location() -> str:
    return str(Path(calib.migrations.__file__).resolve().parent)


def alembic_config(url: str | None = None, connection: Connection | None = None) -> Config:
    """An Alembic Config for the packaged migrations (no ini file needed)."""
    cfg = Config()
    cfg.set_main_option("script_location", _script_location())
    cfg.attributes["skip_logging_config"] = True
    if url is not None:
        cfg.attributes["url"] = url  # not a main option: '%' in passwords would hit configparser
    if connection is not None:
        cfg.attributes["connection"] = connection
    return cfg


def head_revision() -> str:
    """The newest revision this calib knows."""
    with _LOCK:
        head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert head is not None, "calib.migrations has no revisions"
    return head


def known_revisions() -> list[str]:
    """Every revision this calib knows, oldest first."""
    with _LOCK:
        script = ScriptDirectory.from_config(alembic_config())
        return [rev.revision for rev in reversed(list(script.walk_revisions()))]


def revision_of(connection: Connection) -> str | None:
    """The revision stamped in the database behind ``connection`` (None: none)."""
    return MigrationContext.configure(connection).get_current_revision()


def current_revision(url: str) -> str | None:
    """The revision of the database at ``url``; None when it has no schema yet.

    Raises:
        StoreError: the database cannot be reached.
    """
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return revision_of(conn)
    except SQLAlchemyError as exc:
        raise StoreError(f"cannot read the schema revision of {safe_url(url)}: {_one_line(exc)}") from exc
    finally:
        engine.dispose()


def upgrade(url: str, revision: str = "head", *, connection: Connection | None = None) -> str | None:
    """Migrate the database at ``url`` to ``revision`` (default: the newest).

    Args:
        url: SQLAlchemy URL of the store.
        revision: target revision id, or "head".
        connection: an open connection to use instead of a new engine (in-memory SQLite).
    Returns:
        The revision the database is at afterwards.
    Raises:
        StoreError: the revision is unknown or the migration failed (it is rolled back).
    """
    cfg = alembic_config(url, connection)
    try:
        with _LOCK:
            command.upgrade(cfg, revision)
    except CommandError as exc:
        raise StoreError(f"cannot upgrade {safe_url(url)} to {revision!r}: {exc}") from exc
    except SQLAlchemyError as exc:
        raise StoreError(f"upgrading {safe_url(url)} to {revision!r} failed: {_one_line(exc)}") from exc
    if connection is not None:
        return revision_of(connection)
    return current_revision(url)


def _one_line(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None)
    text = str(orig if orig is not None else exc).strip().splitlines()
    return f"{type(orig or exc).__name__}: {text[0] if text else ''}"
