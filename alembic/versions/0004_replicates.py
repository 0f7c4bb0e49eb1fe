"""Replicate samples: a run belongs to (trial, load, replicate); a trial keeps its objective's standard error.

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


def downgrade() -> None:
    with op.batch_alter_table("trials") as batch:
        batch.drop_column("objective_se")
    with op.batch_alter_table("runs") as batch:
        batch.drop_constraint("uq_runs_trial_load_replicate", type_="unique")
        batch.execute("DELETE FROM runs WHERE replicate <> 0")
        batch.create_unique_constraint("uq_runs_trial_load", ["trial_id", "normal_stress_kpa"])
        batch.drop_column("replicate")
