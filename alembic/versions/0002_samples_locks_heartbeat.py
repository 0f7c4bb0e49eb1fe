"""Deposited samples, coordinator locks, trial heartbeats.

Revision ID: 0002
Revises: 0001
Create Date: 2024-12-14

Frozen revision: the tables as they were at 0002 (never import calib.store.models).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True))
    op.create_table(
        "samples",
        sa.Column("key", sa.String(128), primary_key=True),
        sa.Column("study_id", sa.Integer, sa.ForeignKey("studies.id", name="fk_samples_study"), nullable=False),
        sa.Column("moisture_pct", sa.Float, nullable=False),
        sa.Column("digest", sa.String(64), nullable=False),
        sa.Column("count", sa.Integer, nullable=False),
        sa.Column("packing", sa.LargeBinary, nullable=False),
        sa.Column("meta_json", sa.JSON, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_samples_study_id", "samples", ["study_id"])
    op.create_table(
        "locks",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("study_id", sa.Integer, sa.ForeignKey("studies.id", name="fk_locks_study"), nullable=False),
        sa.Column("scope", sa.String(64), nullable=False),
        sa.Column("owner", sa.String(255), nullable=False),
        sa.Column("acquired_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("study_id", "scope", name="uq_locks_study_scope"),
    )


def downgrade() -> None:
    op.drop_table("locks")
    op.drop_index("ix_samples_study_id", table_name="samples")
    op.drop_table("samples")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("heartbeat_at")
