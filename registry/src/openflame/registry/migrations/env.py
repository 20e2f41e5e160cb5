"""Alembic environment: runs on the connection the registry hands over (see db.migrate)."""

from alembic import context

from openflame.registry.models import Base

connection = context.config.attributes["connection"]
context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True)
with context.begin_transaction():
    context.run_migrations()
