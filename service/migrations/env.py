"""Alembic environment: runs on the connection service.migrations.upgrade hands it, or on
`sqlalchemy.url` / PROBEBAKE_DATABASE_URL when the `alembic` command runs it."""

from __future__ import annotations

import os

from alembic import context
from sqlalchemy import create_engine

from service.tables import Base

config = context.config
target_metadata = Base.metadata


def _run(connection) -> None:
    context.configure(connection=connection, target_metadata=target_metadata,
                      render_as_batch=connection.dialect.name == "sqlite")
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    url = os.environ.get("PROBEBAKE_DATABASE_URL") or config.get_main_option("sqlalchemy.url")
    if not url:
        from service.settings import Settings

        url = Settings().job_database_url
    engine = create_engine(url)
    with engine.begin() as connection:
        _run(connection)
    engine.dispose()


if context.is_offline_mode():
    context.configure(url=config.get_main_option("sqlalchemy.url"), target_metadata=target_metadata,
                      literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    run_migrations_online()
