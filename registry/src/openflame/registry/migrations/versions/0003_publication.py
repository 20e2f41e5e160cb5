"""Publication by change sets: each service's change sequence number, and the counter.

Revision ID: 0003
Revises: 0002
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("services") as b:
        b.add_column(sa.Column("change_seq", sa.Integer, nullable=False, server_default="0"))
    op.create_index("ix_services_change_seq", "services", ["change_seq"])
    op.execute("INSERT INTO registry_state (key, value) VALUES ('change_seq', '0')")


def downgrade() -> None:
    op.execute("DELETE FROM registry_state WHERE key = 'change_seq'")
    op.drop_index("ix_services_change_seq", "services")
    with op.batch_alter_table("services") as b:
        b.drop_column("change_seq")
