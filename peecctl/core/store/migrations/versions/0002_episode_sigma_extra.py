"""Episodes keep per-step sigma of both opponent models (float32 bytes) and a JSON ``extra``.

The uncertainty analysis ("sigma rises in the steps before a query") needs each step's sigma;
``extra`` holds whatever later analyses add, without a migration each time.

Revision ID: 0002
Revises: 0001
Create Date: 2024-06-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("episodes") as batch:
        batch.add_column(sa.Column("sigma_pursuer", sa.LargeBinary(), nullable=True))
        batch.add_column(sa.Column("sigma_evader", sa.LargeBinary(), nullable=True))
        batch.add_column(sa.Column("extra", sa.JSON(none_as_null=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("episodes") as batch:
        batch.drop_column("extra")
        batch.drop_column("sigma_evader")
        batch.drop_column("sigma_pursuer")
