"""turns record whether the pair was familiar to the model that answered

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-17
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # NULL: not judged (an answer recorded before familiarity, or by a model without references).
    op.add_column("turns", sa.Column("familiar", sa.Boolean(), nullable=True))


def downgrade() -> None:
    # A plain DROP COLUMN (SQLite 3.35+ and PostgreSQL): a batch copy of the table would have to
    # drop "turns", which the corrections' foreign keys refuse.
    op.drop_column("turns", "familiar")
