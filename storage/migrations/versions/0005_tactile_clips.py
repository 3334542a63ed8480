"""samples keep a tactile press clip: its blob, frame count and frame rate

Revision ID: 0005
Revises: 0004
Create Date: 2027-01-22
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # NULL: the sample has one tactile frame and no clip (every sample stored before clips).
    # The reference is written inline (ADD COLUMN ... REFERENCES): SQLite can add a constraint
    # no other way short of copying "samples", which the foreign keys on it refuse (see 0002).
    op.add_column("samples", sa.Column("tactile_clip_sha", sa.String(length=64),
                                       sa.ForeignKey("blobs.sha256"), nullable=True),
                  inline_references=True)
    op.add_column("samples", sa.Column("clip_frames", sa.Integer(), nullable=True))
    op.add_column("samples", sa.Column("clip_fps", sa.Float(), nullable=True))


def downgrade() -> None:
    # Plain DROP COLUMNs (SQLite 3.35+ and PostgreSQL, which drops the column's reference with it).
    op.drop_column("samples", "clip_fps")
    op.drop_column("samples", "clip_frames")
    op.drop_column("samples", "tactile_clip_sha")
