"""`calib diagnose` keeps its runs in their own table, keyed by the exact test within a study.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15

Frozen revision (never import calib.store.models).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "diagnosis_runs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("study_id", sa.Integer, sa.ForeignKey("studies.id", name="fk_diagnosis_runs_study"), nullable=False),
        sa.Column("test_key", sa.String(64), nullable=False),
        sa.Column("label", sa.String(128), nullable=False),
        sa.Column("moisture_pct", sa.Float, nullable=False),
        sa.Column("seed", sa.Integer, nullable=False),
        sa.Column("normal_stress_kpa", sa.Float, nullable=False),
        sa.Column("backend", sa.String(64), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("tau_max_kpa", sa.Float, nullable=True),
        sa.Column("result_json", sa.JSON, nullable=True),
        sa.Column("wall_s", sa.Float, nullable=True),
        sa.Column("error", sa.Text, nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("study_id", "test_key", name="uq_diagnosis_runs_study_key"),
    )
    op.create_index("ix_diagnosis_runs_study_id", "diagnosis_runs", ["study_id"])


def downgrade() -> None:
    op.drop_index("ix_diagnosis_runs_study_id", table_name="diagnosis_runs")
    op.drop_table("diagnosis_runs")
