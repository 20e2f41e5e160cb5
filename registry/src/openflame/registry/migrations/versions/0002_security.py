"""Security: domain rechecks (checked_at, lapses_at), each service's parsed coverage (WKB) for
discovery, and the node key a manifest was signed with.

Revision ID: 0002
Revises: 0001
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("domains") as b:
        b.add_column(sa.Column("checked_at", sa.Float, nullable=True))
        b.add_column(sa.Column("lapses_at", sa.Float, nullable=True))
    with op.batch_alter_table("services") as b:
        b.add_column(sa.Column("coverage_wkb", sa.LargeBinary, nullable=True))
    op.execute("UPDATE domains SET checked_at = verified_at WHERE status = 'verified'")


def downgrade() -> None:
    with op.batch_alter_table("services") as b:
        b.drop_column("coverage_wkb")
    with op.batch_alter_table("domains") as b:
        b.drop_column("lapses_at")
        b.drop_column("checked_at")
