"""Levels: each service's building id, so the registry finds an organization's other
services in the same building (the altitude-overlap check) with one indexed query.

Existing rows predate levels and keep NULL (no building); a re-registration fills it in.

Revision ID: 0004
Revises: 0003
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("services") as b:
        b.add_column(sa.Column("building_id", sa.String(64), nullable=True))
    op.create_index("ix_services_org_building", "services", ["org_id", "building_id"])


def downgrade() -> None:
    op.drop_index("ix_services_org_building", "services")
    with op.batch_alter_table("services") as b:
        b.drop_column("building_id")
