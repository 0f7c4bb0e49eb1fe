"""Deposition failures: why a moisture content has no sample (``calib status`` says it).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15

Frozen revision: the table as it is at 0003 (never import calib.store.models).
The trial state column keeps its VARCHAR(16): the TrialState enum is stored
as its string values, so no data changes.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "deposit_failures",
        sa.Column("key", sa.String(128), primary_key=True),
        sa.Column("study_id", sa.Integer, sa.ForeignKey("studies.id", name="fk_deposit_failures_study"), nullable=False),
        sa.Column("moisture_pct", sa.Float, nullable=False),
        sa.Column("error", sa.Text, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_deposit_failures_study_id", "deposit_failures", ["study_id"])


def downgrade() -> None:
    op.drop_index("ix_deposit_failures_study_id", table_name="deposit_failures")
    op.drop_table("deposit_failures")
