"""Runs record the schema of the config they store (``runs.config_schema``).

A run stored before this revision has NULL there: its config predates schema versions, and
loading it fills the fields it lacks with the values that reproduce the behaviour from before
those fields existed (``peecctl.core.foundation.config.ADDED_FIELDS``), never today's defaults.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-21
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("config_schema", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("config_schema")
