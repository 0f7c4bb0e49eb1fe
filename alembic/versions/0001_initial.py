"""Initial schema: studies, trials, runs.

Revision ID: 0001
Revises:
Create Date: 2024-12-14

Frozen revision: the tables as they were at 0001 (never import calib.store.models).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "studies",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("name", sa.String(255), nullable=False),
        sa.Column("spec_json", sa.JSON, nullable=False),
        sa.Column("spec_hash", sa.String(64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("calib_version", sa.String(32), nullable=False),
        sa.UniqueConstraint("name", name="uq_studies_name"),
    )
    op.create_table(
        "trials",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("study_id", sa.Integer, sa.ForeignKey("studies.id", name="fk_trials_study"), nullable=False),
        sa.Column("moisture_pct", sa.Float, nullable=False),
        sa.Column("number", sa.Integer, nullable=False),
        sa.Column("params_json", sa.JSON, nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("objective", sa.Float, nullable=True),
        sa.Column("error", sa.Text, nullable=True),
        sa.Column("details_json", sa.JSON, nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.UniqueConstraint("study_id", "moisture_pct", "number", name="uq_trials_study_moisture_number"),
    )
    op.create_index("ix_trials_study_id", "trials", ["study_id"])
    op.create_table(
        "runs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("trial_id", sa.Integer, sa.ForeignKey("trials.id", name="fk_runs_trial"), nullable=False),
        sa.Column("normal_stress_kpa", sa.Float, nullable=False),
        sa.Column("backend", sa.String(64), nullable=False),
        sa.Column("test_key", sa.String(64), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("tau_max_kpa", sa.Float, nullable=True),
        sa.Column("displacement_at_peak_mm", sa.Float, nullable=True),
        sa.Column("result_json", sa.JSON, nullable=True),
        sa.Column("wall_s", sa.Float, nullable=True),
        sa.Column("error", sa.Text, nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("trial_id", "normal_stress_kpa", name="uq_runs_trial_load"),
    )
    op.create_index("ix_runs_trial_id", "runs", ["trial_id"])
    op.create_index("ix_runs_test_key", "runs", ["test_key"])


def downgrade() -> None:
    op.drop_index("ix_runs_test_key", table_name="runs")
    op.drop_index("ix_runs_trial_id", table_name="runs")
    op.drop_table("runs")
    op.drop_index("ix_trials_study_id", table_name="trials")
    op.drop_table("trials")
    op.drop_table("studies")
