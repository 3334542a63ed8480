"""login back-offs: failed logins that made a user name or an address wait

Revision ID: 0003
Revises: 0002
Create Date: 2027-01-08
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "login_backoffs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("username", sa.String(length=200), nullable=False),
        sa.Column("address", sa.String(length=64), nullable=False),
        sa.Column("backed_off", sa.String(length=16), nullable=False),
        sa.Column("failures", sa.Integer(), nullable=False),
        sa.Column("seconds", sa.Float(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_login_backoffs_created_at", "login_backoffs", ["created_at"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_login_backoffs_created_at", table_name="login_backoffs")
    op.drop_table("login_backoffs")
