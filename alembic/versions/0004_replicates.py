"""Replicates and validation: a run belongs to (trial, load, replicate); a trial keeps its objective's
standard error; `calib validate` keeps its runs on fresh samples in their own table.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15

Frozen revision (never import calib.store.models). Runs stored before
replicates existed are replicate 0 of a one-sample study; their trials'
standard error is unknown (NULL). Batch mode rebuilds the runs table on
SQLite, which cannot drop a constraint in place.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("replicate", sa.Integer, nullable=False, server_default="0"))
        batch.drop_constraint("uq_runs_trial_load", type_="unique")
        batch.create_unique_constraint("uq_runs_trial_load_replicate", ["trial_id", "normal_stress_kpa", "replicate"])
    with op.batch_alter_table("trials") as batch:
        batch.add_column(sa.Column("objective_se", sa.Float, nullable=True))
    op.create_table(
        "validation_runs",
        sa.Column("id", sa.Integer, primary_key=True),
        sa.Column("trial_id", sa.Integer, sa.ForeignKey("trials.id", name="fk_validation_runs_trial"), nullable=False),
        sa.Column("seed", sa.Integer, nullable=False),
        sa.Column("normal_stress_kpa", sa.Float, nullable=False),
        sa.Column("backend", sa.String(64), nullable=False),
        sa.Column("test_key", sa.String(64), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("tau_max_kpa", sa.Float, nullable=True),
        sa.Column("result_json", sa.JSON, nullable=True),
        sa.Column("wall_s", sa.Float, nullable=True),
        sa.Column("error", sa.Text, nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.UniqueConstraint("trial_id", "seed", "normal_stress_kpa", name="uq_validation_runs_trial_seed_load"),
    )
    op.create_index("ix_validation_runs_trial_id", "validation_runs", ["trial_id"])


def downgrade() -> None:
    op.drop_index("ix_validation_runs_trial_id", table_name="validation_runs")
    op.drop_table("validation_runs")
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("objective_se")
    with op.batch_alter_table("runs") as batch:
        batch.drop_constraint("uq_runs_trial_load_replicate", type_="unique")
        batch.execute("DELETE FROM runs WHERE replicate <> 0")
        batch.create_unique_constraint("uq_runs_trial_load", ["trial_id", "normal_stress_kpa"])
        batch.drop_column("replicate")
