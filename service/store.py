"""Durable job records: scenes and bakes in SQL (SQLite by default; PostgreSQL through
`PROBEBAKE_DATABASE_URL`), through SQLAlchemy. Tables in service.tables, the worker side (claims,
heartbeats, requeue) in service.queue, the schema's migrations in alembic/ (service.migrations).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import create_engine, event, func, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from service.models import BakeStatus
from service.procinfo import process_alive, process_start_time  # noqa: F401  (re-exported)
from service.queue import ALIVE_GRACE, Claim, QueueMixin  # noqa: F401  (re-exported)
from service.tables import (  # noqa: F401
    FINISHED,
    BakeRecord,
    Base,
    SceneOwner,
    SceneRecord,
    WorkerRecord,
    rows_changed,
)


class DataDirError(Exception):
    """The data folder or the job database is unusable; the message is one line naming it and why."""


class JobStore(QueueMixin):
    """All SQL the service and the workers run. Safe to use from several threads and processes."""

    def __init__(self, url: str):
        self.url = url
        connect_args: dict[str, Any] = {}
        if url.startswith("sqlite"):
            connect_args = {"timeout": 30, "check_same_thread": False}
        self.engine: Engine = create_engine(url, connect_args=connect_args, pool_pre_ping=not url.startswith("sqlite"))
        if url.startswith("sqlite"):
            event.listen(self.engine, "connect", _sqlite_pragmas)
        self._session = sessionmaker(self.engine, expire_on_commit=False)

    def migrate(self) -> None:
        """Create or upgrade the schema to the newest Alembic revision."""
        from service.migrations import upgrade

        upgrade(self.engine)

    def describe(self) -> str:
        """The database, for messages: its file for SQLite, the URL without password otherwise."""
        if self.engine.dialect.name == "sqlite":
            return f"job database {self.engine.url.database}"
        return f"job database {self.engine.url.render_as_string(hide_password=True)}"

    def open_checked(self) -> None:
        """Migrate, then check the database (DataDirError with one line when it is unusable)."""
        try:
            self.migrate()
        except Exception as exc:
            raise DataDirError(f"{self.describe()} cannot be opened or upgraded: {_one_line(exc)}") from None
        problem = self.health_problem(full=True)
        if problem is not None:
            raise DataDirError(problem)

    def health_problem(self, full: bool = False) -> str | None:
        """None when the database answers (and, with `full`, SQLite's PRAGMA quick_check passes);
        else one line saying what is wrong."""
        try:
            with self.engine.connect() as conn:
                if full and self.engine.dialect.name == "sqlite":
                    rows = [r[0] for r in conn.exec_driver_sql("PRAGMA quick_check").fetchall()]
                    if rows != ["ok"]:
                        return f"{self.describe()} is damaged (quick_check: {'; '.join(map(str, rows[:3]))})"
                conn.execute(select(func.count()).select_from(BakeRecord)).scalar()
                conn.execute(select(func.count()).select_from(SceneRecord)).scalar()
        except Exception as exc:
            return f"{self.describe()} does not answer: {_one_line(exc)}"
        return None

    def queued_ids(self) -> list[str]:
        """Ids of queued bakes, oldest first."""
        with self.session() as s:
            return list(s.scalars(select(BakeRecord.id).where(BakeRecord.status == BakeStatus.queued)
                                  .order_by(BakeRecord.created_at, BakeRecord.id)).all())

    def create_tables(self) -> None:
        """Kept for callers of the old name: the schema now comes from Alembic (see migrate)."""
        self.migrate()

    def dispose(self) -> None:
        self.engine.dispose()

    @contextmanager
    def session(self) -> Iterator[Session]:
        with self._session() as s, s.begin():
            yield s

    # ---- scenes ---------------------------------------------------------------------------

    def get_scene(self, scene_id: str) -> SceneRecord | None:
        with self.session() as s:
            return s.get(SceneRecord, scene_id)

    def scene_owned(self, scene_id: str, owner: str) -> bool:
        with self.session() as s:
            return s.get(SceneOwner, (scene_id, owner)) is not None

    def add_scene(self, record: SceneRecord) -> None:
        """Store a scene record once; a concurrent upload of the same content that inserted
        it first wins (the content address makes the two records identical)."""
        try:
            with self.session() as s:
                if s.get(SceneRecord, record.id) is None:
                    s.add(record)
        except IntegrityError:
            if self.get_scene(record.id) is None:
                raise

    def add_scene_owner(self, scene_id: str, owner: str) -> bool:
        """Give `owner` access to a stored scene; False when it already had it."""
        try:
            return self._add_scene_owner(scene_id, owner)
        except IntegrityError:   # a concurrent request gave the same access first
            return False

    def _add_scene_owner(self, scene_id: str, owner: str) -> bool:
        with self.session() as s:
            if s.get(SceneOwner, (scene_id, owner)) is not None:
                return False
            s.add(SceneOwner(scene_id=scene_id, owner=owner, created_at=time.time()))
            return True

    # ---- bakes: the API side ---------------------------------------------------------------

    def add_bake(self, record: BakeRecord) -> BakeRecord:
        with self.session() as s:
            s.add(record)
        return record

    def get_bake(self, bake_id: str) -> BakeRecord | None:
        with self.session() as s:
            return s.get(BakeRecord, bake_id)

    def find_succeeded(self, cache_key: str, owner: str | None = None) -> list[BakeRecord]:
        """Succeeded bakes with this cache key (of this owner, when given), original bakes (not cache
        copies) first."""
        with self.session() as s:
            query = select(BakeRecord).where(
                BakeRecord.cache_key == cache_key,
                BakeRecord.status == BakeStatus.succeeded,
            )
            if owner is not None:
                query = query.where(BakeRecord.owner == owner)
            rows = s.scalars(
                query
                .order_by(BakeRecord.cached, BakeRecord.finished_at.desc())
            ).all()
            return list(rows)

    def find_active(self, cache_key: str, owner: str) -> BakeRecord | None:
        """A queued or running bake of this owner with this cache key (the same request in flight)."""
        with self.session() as s:
            return s.scalars(
                select(BakeRecord)
                .where(
                    BakeRecord.cache_key == cache_key,
                    BakeRecord.owner == owner,
                    BakeRecord.status.in_((BakeStatus.queued, BakeStatus.running)),
                    BakeRecord.cancel_requested.is_(False),
                )
                .order_by(BakeRecord.created_at)
                .limit(1)
            ).first()

    def count_queued(self, owner: str) -> int:
        with self.session() as s:
            return int(s.execute(select(func.count()).select_from(BakeRecord).where(
                BakeRecord.owner == owner, BakeRecord.status == BakeStatus.queued)).scalar() or 0)

    def count_by_status(self) -> dict[str, int]:
        with self.session() as s:
            rows = s.execute(select(BakeRecord.status, func.count()).group_by(BakeRecord.status)).all()
            return {status: int(n) for status, n in rows}

    def recent_durations(self, limit: int = 20) -> list[float]:
        with self.session() as s:
            rows = s.execute(
                select(BakeRecord.started_at, BakeRecord.finished_at)
                .where(
                    BakeRecord.status == BakeStatus.succeeded,
                    BakeRecord.cached.is_(False),
                    BakeRecord.started_at.is_not(None),
                    BakeRecord.finished_at.is_not(None),
                )
                .order_by(BakeRecord.finished_at.desc())
                .limit(limit)
            ).all()
            return [float(f - s_) for s_, f in rows if s_ is not None and f is not None]  # none are (WHERE)

    def request_cancel(self, bake_id: str) -> str:
        """Cancel a bake: a queued one at once, a running one at its worker's next batch.
        Returns the status after the call ('canceled', 'running' or a finished status)."""
        now = time.time()
        with self.session() as s:
            res = s.execute(
                update(BakeRecord)
                .where(
                    BakeRecord.id == bake_id,
                    BakeRecord.status == BakeStatus.queued,
                )
                .values(
                    status=BakeStatus.canceled,
                    cancel_requested=True,
                    finished_at=now,
                    updated_at=now,
                    stage="canceled",
                    error_code="canceled",
                    error_message="canceled before it started",
                )
            )
            if rows_changed(res):
                return BakeStatus.canceled
            s.execute(
                update(BakeRecord)
                .where(
                    BakeRecord.id == bake_id,
                    BakeRecord.status == BakeStatus.running,
                )
                .values(cancel_requested=True, updated_at=now)
            )
            row = s.get(BakeRecord, bake_id)
            return row.status if row is not None else "missing"



def _one_line(exc: BaseException) -> str:
    text = " ".join(str(getattr(exc, "orig", None) or exc).split())
    return f"{type(getattr(exc, 'orig', None) or exc).__name__}: {text[:300]}"


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()
