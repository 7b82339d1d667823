"""Alembic environment: run inside the connection and transaction that `KnowledgeBaseStore`
opens (`config.attributes["connection"]`), so migrating and seeding are one transaction."""

from __future__ import annotations

from alembic import context

from kb.store import metadata

connection = context.config.attributes.get("connection")
if connection is None:
    raise RuntimeError("run migrations through kb.store.KnowledgeBaseStore.migrate()")

context.configure(connection=connection, target_metadata=metadata, render_as_batch=True)
with context.begin_transaction():
    context.run_migrations()
