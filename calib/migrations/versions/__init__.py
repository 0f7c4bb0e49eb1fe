"""Frozen Alembic revisions: each declares its tables as they were then."""
