"""robot requests: a robot cell's /inspect, its sample and its reply, by the client's key

Revision ID: 0004
Revises: 0003
Create Date: 2027-01-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "robot_requests",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("operator", sa.String(length=80), nullable=False),
        sa.Column("client_key", sa.String(length=200), nullable=True),
        sa.Column("sample_id", sa.Integer(), nullable=False),
        sa.Column("reply", sa.JSON(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["sample_id"], ["samples.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("operator", "client_key", name="uq_robot_requests_key"),
    )
    op.create_index("ix_robot_requests_sample_id", "robot_requests", ["sample_id"], unique=False)


def downgrade() -> None:
    op.drop_index("ix_robot_requests_sample_id", table_name="robot_requests")
    op.drop_table("robot_requests")
