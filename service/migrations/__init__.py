"""The job database's schema, by Alembic revisions (versions/), for SQLite and PostgreSQL alike.

`upgrade(engine)` brings any database to the newest revision: an empty one is created from revision
0001 up; one made before Alembic (by `create_all`: tables but no `alembic_version`) is stamped at
0001, which is exactly that schema, and then upgraded. Concurrent processes starting at once (the API
and its workers) migrate one at a time: a PostgreSQL advisory lock, or a file lock beside a SQLite
database. `alembic.ini` at the repository root points the `alembic` command here too.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
from collections.abc import Iterator
from pathlib import Path

from sqlalchemy import inspect, text
from sqlalchemy.engine import Connection, Engine

HERE = Path(__file__).resolve().parent
BASE_REVISION = "0001"
_PG_LOCK_KEY = 0x70B0BA4E  # pg_advisory_lock key of schema migrations


def alembic_config(connection: Connection | None = None):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(HERE))
    cfg.attributes["connection"] = connection
    return cfg


def head_revision() -> str:
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(alembic_config()).get_current_head() or BASE_REVISION


def current_revision(engine: Engine) -> str | None:
    from alembic.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


@contextlib.contextmanager
def _migration_lock(engine: Engine) -> Iterator[None]:
    if engine.dialect.name == "sqlite" and engine.url.database not in (None, "", ":memory:"):
        lock_path = Path(engine.url.database).with_suffix(".migrate.lock")
        with open(lock_path, "a+") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)
    elif engine.dialect.name == "postgresql":
        with engine.connect() as conn:
            conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": _PG_LOCK_KEY})
            conn.commit()
            try:
                yield
            finally:
                conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": _PG_LOCK_KEY})
                conn.commit()
    else:
        yield


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Create or upgrade the schema of `engine`'s database to `revision`."""
    logging.getLogger("alembic").setLevel(logging.WARNING)  # a line per plugin and revision at every start
    from alembic import command

    with _migration_lock(engine):
        with engine.begin() as conn:
            tables = set(inspect(conn).get_table_names())
            cfg = alembic_config(conn)
            if "bakes" in tables and "alembic_version" not in tables:
                command.stamp(cfg, BASE_REVISION)  # made by create_all before Alembic: that is 0001
            command.upgrade(cfg, revision)
