"""Alembic migrations of the trial store, shipped inside the package.

Run them with ``calib db upgrade --storage URL`` or
:func:`calib.store.migrate.upgrade`; from a checkout, ``alembic -x url=URL
upgrade head`` works too (``alembic.ini`` points here). This folder is a
subpackage (not a top-level ``alembic/``) so that it can never shadow the
alembic library on ``sys.path``.
"""
