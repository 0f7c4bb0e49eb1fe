"""Schema migrations of the trial store, driven from Python.

The migrations live in one folder, ``alembic/`` at the top of the project
(Alembic's standard layout, no ``__init__.py``, beside ``alembic.ini``). The
wheel ships that same folder as ``calib/migrations/`` (``pyproject.toml`` maps
it), so :func:`script_location` looks there first and falls back to the
checkout's ``alembic/`` (a source tree or an editable install). The Alembic
configuration is built here, no ini file needed: ``calib db upgrade --storage
URL`` calls :func:`upgrade`.
"""

from __future__ import annotations

import threading
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util.exc import CommandError
from sqlalchemy import Connection, inspect
from sqlalchemy.exc import SQLAlchemyError

import calib
from calib.errors import StoreError
from calib.store.engine import make_engine, one_line, safe_url, sqlite_path


#: Alembic runs env.py through a module-global proxy (``alembic.context``), so two
#: threads of one process must not migrate at once. Between processes, env.py takes
#: an advisory lock on PostgreSQL and SQLite serialises writers itself.
_LOCK = threading.RLock()


def script_location() -> Path:
    """The migrations folder: ``calib/migrations`` in an installed wheel, else the checkout's ``alembic/``.

    Raises:
        StoreError: neither is there (a broken install).
    """
    package = Path(calib.__file__).resolve().parent
    for folder in (package / "migrations", package.parent / "alembic"):
        if (folder / "env.py").is_file() and (folder / "versions").is_dir():
            return folder
    raise StoreError(f"calib's migrations are missing (looked in {package / 'migrations'} and {package.parent / 'alembic'}); "
                     f"reinstall calib")


def alembic_config(url: str | None = None, connection: Connection | None = None) -> Config:
    """An Alembic Config for the packaged migrations (no ini file needed)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(script_location()))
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
    assert head is not None, "the migrations folder has no revisions"
    return head


def known_revisions() -> list[str]:
    """Every revision this calib knows, oldest first."""
    with _LOCK:
        script = ScriptDirectory.from_config(alembic_config())
        return [rev.revision for rev in reversed(list(script.walk_revisions()))]


def revision_of(connection: Connection) -> str | None:
    """The revision stamped in the database behind ``connection`` (None: none)."""
    return MigrationContext.configure(connection).get_current_revision()


def _inspect(url: str, readonly: bool = True) -> tuple[str | None, list[str]]:
    """(revision, tables other than alembic_version) of the database at ``url``; reads only.

    ``readonly`` opens a SQLite file read-only; a writer that just migrated
    passes False, so that its last connection checkpoints and removes the WAL files.
    """
    path = sqlite_path(url)
    if path is not None and not path.exists():
        raise StoreError(f"storage file {path} does not exist; check the URL (nothing was created)")
    engine = make_engine(url, readonly=readonly and path is not None)
    try:
        with engine.connect() as conn:
            return revision_of(conn), [t for t in inspect(conn).get_table_names() if t != "alembic_version"]
    except SQLAlchemyError as exc:
        raise StoreError(f"cannot read the schema revision of {safe_url(url)}: {one_line(exc)}") from exc
    finally:
        engine.dispose()


def current_revision(url: str) -> str | None:
    """The revision of the database at ``url``; None when it has no schema yet. Creates nothing.

    Raises:
        StoreError: the database cannot be reached (a SQLite file that does not exist).
    """
    return _inspect(url)[0]


def schema_state(url: str) -> tuple[str | None, str, bool]:
    """``(revision, what it means, usable as is)`` of the database at ``url``, for ``calib db current``.

    Raises:
        StoreError: the database cannot be reached.
    """
    rev, tables = _inspect(url)
    head = head_revision()
    if rev == head:
        return rev, "up to date", True
    if rev is None and tables:
        shown = ", ".join(sorted(tables)[:5])
        return rev, f"not a calib trial store (it holds tables {shown}); use another storage URL", False
    if rev is None:
        return rev, f"empty: `calib run` creates the schema, or run `calib db upgrade --storage {safe_url(url)}`", False
    if rev in known_revisions():
        return rev, f"outdated: back it up and run `calib db upgrade --storage {safe_url(url)}`", False
    return rev, f"newer than this calib (head {head}): upgrade calib to read it (pip install -U calib)", False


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
    if connection is None:
        _refuse_foreign(url)
    cfg = alembic_config(url, connection)
    try:
        with _LOCK:
            command.upgrade(cfg, revision)
    except CommandError as exc:
        raise StoreError(f"cannot upgrade {safe_url(url)} to {revision!r}: {exc}") from exc
    except SQLAlchemyError as exc:
        raise StoreError(f"upgrading {safe_url(url)} to {revision!r} failed: {one_line(exc)}") from exc
    if connection is not None:
        return revision_of(connection)
    return _inspect(url, readonly=False)[0]


def _refuse_foreign(url: str) -> None:
    """Refuse to write calib's tables into a database that holds other tables and no calib schema."""
    path = sqlite_path(url)
    if path is not None and not path.exists():
        if not path.parent.is_dir():
            raise StoreError(f"cannot create storage file {path}: directory {path.parent} does not exist")
        return  # a new file: nothing of anybody else's in it
    rev, tables = _inspect(url)
    if rev is None and tables:
        raise not_a_store(url, tables)


def not_a_store(url: str, tables: list[str]) -> StoreError:
    """The error for a database that holds other tables and no calib schema (nothing is written to it)."""
    return StoreError(
        f"storage {safe_url(url)} holds tables ({', '.join(sorted(tables)[:5])}) but no calib schema; "
        f"it is not a calib trial store: nothing was written, use another storage URL"
    )


