"""Durable job records: scenes, bakes and workers in SQL (SQLite by default, through SQLAlchemy).

Design note. The API process only writes records; worker processes claim them. A claim is one
conditional UPDATE (`status = 'queued'` -> `'running'`, a fresh `claim_token`, the worker's id and a
heartbeat), so two workers can never hold the same bake, and every later write by the worker is
conditioned on its token: a worker that lost its claim (declared dead and requeued) cannot clobber the
new attempt. A running bake whose worker is gone (heartbeat older than the timeout, or its process no
longer exists on this host) is queued again until `max_attempts`, then failed with a clear error.

Times are float seconds since the epoch (UTC), so that heartbeats compare exactly on any backend.
"""

from __future__ import annotations

import os
import socket
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    Float,
    ForeignKey,
    Integer,
    String,
    Text,
    case,
    create_engine,
    event,
    func,
    select,
    update,
)
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

FINISHED = ("succeeded", "failed", "canceled")
ALIVE_GRACE = 10  # a running bake of a live local worker process is requeued after this many heartbeat timeouts


class Base(DeclarativeBase):
    pass


class SceneRecord(Base):
    __tablename__ = "scenes"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)  # SHA-256 of the upload
    format: Mapped[str] = mapped_column(String(8))  # glb | gltf
    entry: Mapped[str] = mapped_column(Text)  # path of the .glb/.gltf, relative to the scene folder
    size_bytes: Mapped[int] = mapped_column(Integer)
    summary: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[float] = mapped_column(Float)


class SceneOwner(Base):
    __tablename__ = "scene_owners"

    scene_id: Mapped[str] = mapped_column(ForeignKey("scenes.id"), primary_key=True)
    owner: Mapped[str] = mapped_column(String(64), primary_key=True)
    created_at: Mapped[float] = mapped_column(Float)


class BakeRecord(Base):
    __tablename__ = "bakes"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    owner: Mapped[str] = mapped_column(String(64), index=True)
    scene_id: Mapped[str] = mapped_column(ForeignKey("scenes.id"), index=True)
    cache_key: Mapped[str] = mapped_column(String(64), index=True)
    request: Mapped[dict] = mapped_column(JSON)  # volumes, preset, settings, cameras (plain dicts)
    status: Mapped[str] = mapped_column(String(16), index=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    stage: Mapped[str | None] = mapped_column(Text, nullable=True)
    error_code: Mapped[str | None] = mapped_column(String(64), nullable=True)
    error_message: Mapped[str | None] = mapped_column(Text, nullable=True)
    stats: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    output_id: Mapped[str] = mapped_column(String(32))  # folder under bakes/ (another bake's for a cache hit)
    cached: Mapped[bool] = mapped_column(Boolean, default=False)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    worker_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    claim_token: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    heartbeat_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[float] = mapped_column(Float, index=True)
    started_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    finished_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    updated_at: Mapped[float] = mapped_column(Float)


class WorkerRecord(Base):
    __tablename__ = "workers"

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    hostname: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    proc_start: Mapped[str] = mapped_column(String(32))  # /proc/PID/stat start time: tells PID reuse apart
    started_at: Mapped[float] = mapped_column(Float)
    heartbeat_at: Mapped[float] = mapped_column(Float)
    job_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    stopped: Mapped[bool] = mapped_column(Boolean, default=False)


def process_start_time(pid: int) -> str:
    """Kernel start time of a process ('' where /proc is unavailable); '?' when it does not exist."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode(errors="replace")
    except FileNotFoundError:
        return "?"
    except OSError:
        return ""
    # the command name (field 2) may hold spaces and parentheses: split after the last ')'
    fields = stat[stat.rfind(")") + 2 :].split()
    return fields[19] if len(fields) > 19 else ""


def process_alive(pid: int, proc_start: str) -> bool:
    """Whether the process `pid` that started at `proc_start` still runs on this host."""
    now_start = process_start_time(pid)
    if now_start == "?":
        return False
    if now_start and proc_start:
        return now_start == proc_start
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass
class Claim:
    """A bake a worker now holds: everything it needs, as plain data."""

    bake_id: str
    token: str
    scene_id: str
    request: dict[str, Any]
    attempts: int


class JobStore:
    """All SQL the service and the workers run. Safe to use from several threads and processes."""

    def __init__(self, url: str):
        self.url = url
        connect_args: dict[str, Any] = {}
        if url.startswith("sqlite"):
            connect_args = {"timeout": 30, "check_same_thread": False}
        self.engine: Engine = create_engine(url, connect_args=connect_args, pool_pre_ping=False)
        if url.startswith("sqlite"):
            event.listen(self.engine, "connect", _sqlite_pragmas)
        self._session = sessionmaker(self.engine, expire_on_commit=False)

    @classmethod
    def for_data_dir(cls, data_dir: Path) -> JobStore:
        data_dir.mkdir(parents=True, exist_ok=True)
        return cls(f"sqlite:///{data_dir / 'probebake.db'}")

    def create_tables(self) -> None:
        Base.metadata.create_all(self.engine)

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

    def find_succeeded(self, cache_key: str) -> list[BakeRecord]:
        """Succeeded bakes with this cache key, original bakes (not cache copies) first."""
        with self.session() as s:
            rows = s.scalars(
                select(BakeRecord)
                .where(
                    BakeRecord.cache_key == cache_key,
                    BakeRecord.status == "succeeded",
                )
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
                    BakeRecord.status.in_(("queued", "running")),
                    BakeRecord.cancel_requested.is_(False),
                )
                .order_by(BakeRecord.created_at)
                .limit(1)
            ).first()

    def count_by_status(self) -> dict[str, int]:
        with self.session() as s:
            rows = s.execute(select(BakeRecord.status, func.count()).group_by(BakeRecord.status)).all()
            return {status: int(n) for status, n in rows}

    def recent_durations(self, limit: int = 20) -> list[float]:
        with self.session() as s:
            rows = s.execute(
                select(BakeRecord.started_at, BakeRecord.finished_at)
                .where(
                    BakeRecord.status == "succeeded",
                    BakeRecord.cached.is_(False),
                    BakeRecord.started_at.is_not(None),
                    BakeRecord.finished_at.is_not(None),
                )
                .order_by(BakeRecord.finished_at.desc())
                .limit(limit)
            ).all()
            return [float(f - s_) for s_, f in rows]

    def request_cancel(self, bake_id: str) -> str:
        """Cancel a bake: a queued one at once, a running one at its worker's next batch.
        Returns the status after the call ('canceled', 'running' or a finished status)."""
        now = time.time()
        with self.session() as s:
            res = s.execute(
                update(BakeRecord)
                .where(
                    BakeRecord.id == bake_id,
                    BakeRecord.status == "queued",
                )
                .values(
                    status="canceled",
                    cancel_requested=True,
                    finished_at=now,
                    updated_at=now,
                    stage="canceled",
                    error_code="canceled",
                    error_message="canceled before it started",
                )
            )
            if res.rowcount:
                return "canceled"
            s.execute(
                update(BakeRecord)
                .where(
                    BakeRecord.id == bake_id,
                    BakeRecord.status == "running",
                )
                .values(cancel_requested=True, updated_at=now)
            )
            row = s.get(BakeRecord, bake_id)
            return row.status if row is not None else "missing"

    # ---- bakes: the worker side --------------------------------------------------------------

    def claim_next(self, worker_id: str) -> Claim | None:
        """Atomically take the oldest queued bake, or None when the queue is empty."""
        token = uuid.uuid4().hex
        now = time.time()
        oldest = (
            select(BakeRecord.id)
            .where(BakeRecord.status == "queued")
            .order_by(BakeRecord.created_at, BakeRecord.id)
            .limit(1)
            .scalar_subquery()
        )
        with self.session() as s:
            res = s.execute(
                update(BakeRecord)
                .where(
                    BakeRecord.id == oldest,
                    BakeRecord.status == "queued",
                )
                .values(
                    status="running",
                    worker_id=worker_id,
                    claim_token=token,
                    heartbeat_at=now,
                    attempts=BakeRecord.attempts + 1,
                    started_at=func.coalesce(BakeRecord.started_at, now),
                    progress=0.0,
                    stage="starting",
                    updated_at=now,
                )
            )
            if not res.rowcount:
                return None
            row = s.scalars(select(BakeRecord).where(BakeRecord.claim_token == token)).one()
            s.execute(update(WorkerRecord).where(WorkerRecord.id == worker_id).values(job_id=row.id))
            return Claim(row.id, token, row.scene_id, dict(row.request), row.attempts)

    def report_progress(self, claim: Claim, progress: float, stage: str | None) -> bool:
        """Write progress and stage; False when the claim was lost (requeued or finished elsewhere)."""
        now = time.time()
        with self.session() as s:
            res = s.execute(
                update(BakeRecord)
                .where(
                    BakeRecord.id == claim.bake_id,
                    BakeRecord.claim_token == claim.token,
                    BakeRecord.status == "running",
                )
                .values(
                    progress=max(0.0, min(1.0, float(progress))),
                    stage=stage,
                    heartbeat_at=now,
                    updated_at=now,
                )
            )
            return bool(res.rowcount)

    def should_stop(self, claim: Claim) -> bool:
        """True when the bake was canceled or the claim is no longer ours."""
        with self.session() as s:
            row = s.execute(
                select(BakeRecord.cancel_requested, BakeRecord.claim_token, BakeRecord.status).where(
                    BakeRecord.id == claim.bake_id
                )
            ).first()
        if row is None:
            return True
        cancel, token, status = row
        return bool(cancel) or token != claim.token or status != "running"

    def still_claimed(self, claim: Claim) -> bool:
        with self.session() as s:
            row = s.execute(
                select(BakeRecord.claim_token, BakeRecord.status).where(BakeRecord.id == claim.bake_id)
            ).first()
        return row is not None and row[0] == claim.token and row[1] == "running"

    def finish(
        self,
        claim: Claim,
        status: str,
        *,
        stats: dict | None = None,
        error_code: str | None = None,
        error_message: str | None = None,
        stage: str | None = None,
    ) -> bool:
        now = time.time()
        values: dict[str, Any] = {
            "status": status,
            "finished_at": now,
            "updated_at": now,
            "heartbeat_at": now,
            "error_code": error_code,
            "error_message": error_message,
            "stage": stage or status,
        }
        if status == "succeeded":
            values.update(progress=1.0, stats=stats)
        with self.session() as s:
            res = s.execute(
                update(BakeRecord)
                .where(
                    BakeRecord.id == claim.bake_id,
                    BakeRecord.claim_token == claim.token,
                    BakeRecord.status == "running",
                )
                .values(**values)
            )
            return bool(res.rowcount)

    def release(self, claim: Claim) -> bool:
        """Give a claimed bake back to the queue without using up an attempt (graceful shutdown)."""
        now = time.time()
        with self.session() as s:
            res = s.execute(
                update(BakeRecord)
                .where(
                    BakeRecord.id == claim.bake_id,
                    BakeRecord.claim_token == claim.token,
                    BakeRecord.status == "running",
                )
                .values(
                    status="queued",
                    claim_token=None,
                    worker_id=None,
                    progress=0.0,
                    stage="requeued",
                    attempts=case((BakeRecord.attempts > 0, BakeRecord.attempts - 1), else_=0),
                    updated_at=now,
                )
            )
            return bool(res.rowcount)

    def heartbeat(self, worker_id: str, claim: Claim | None) -> None:
        now = time.time()
        with self.session() as s:
            s.execute(
                update(WorkerRecord)
                .where(WorkerRecord.id == worker_id)
                .values(heartbeat_at=now, job_id=claim.bake_id if claim else None)
            )
            if claim is not None:
                s.execute(
                    update(BakeRecord)
                    .where(
                        BakeRecord.id == claim.bake_id,
                        BakeRecord.claim_token == claim.token,
                        BakeRecord.status == "running",
                    )
                    .values(heartbeat_at=now)
                )

    # ---- workers ----------------------------------------------------------------------------

    def register_worker(self, worker_id: str) -> None:
        now = time.time()
        pid = os.getpid()
        with self.session() as s:
            s.merge(
                WorkerRecord(
                    id=worker_id,
                    hostname=socket.gethostname(),
                    pid=pid,
                    proc_start=process_start_time(pid),
                    started_at=now,
                    heartbeat_at=now,
                    job_id=None,
                    stopped=False,
                )
            )

    def stop_worker(self, worker_id: str) -> None:
        with self.session() as s:
            s.execute(update(WorkerRecord).where(WorkerRecord.id == worker_id).values(stopped=True, job_id=None))

    def list_workers(self, include_stopped: bool = False) -> list[WorkerRecord]:
        with self.session() as s:
            q = select(WorkerRecord).order_by(WorkerRecord.started_at)
            if not include_stopped:
                q = q.where(WorkerRecord.stopped.is_(False))
            return list(s.scalars(q).all())

    def prune_workers(self, older_than_s: float) -> None:
        """Forget stopped or long-silent workers (keeps the table small across restarts)."""
        cutoff = time.time() - older_than_s
        with self.session() as s:
            for w in s.scalars(select(WorkerRecord).where(WorkerRecord.heartbeat_at < cutoff)).all():
                if w.stopped or w.heartbeat_at < cutoff:
                    s.delete(w)

    def worker_alive(self, worker: WorkerRecord | None, timeout_s: float, now: float | None = None) -> bool:
        if worker is None or worker.stopped:
            return False
        now = time.time() if now is None else now
        if now - worker.heartbeat_at > timeout_s:
            return False
        if worker.hostname == socket.gethostname():
            return process_alive(worker.pid, worker.proc_start)
        return True

    def requeue_orphans(
        self, timeout_s: float, max_attempts: int, on_requeue: Callable[[str, str], None] | None = None
    ) -> int:
        """Queue again (or fail, after `max_attempts` claims) every running bake whose worker is gone."""
        now = time.time()
        changed = 0
        with self.session() as s:
            running = s.scalars(select(BakeRecord).where(BakeRecord.status == "running")).all()
            workers = {w.id: w for w in s.scalars(select(WorkerRecord)).all()}
            host = socket.gethostname()
            for bake in running:
                worker = workers.get(bake.worker_id or "")
                if worker is None or worker.stopped:
                    dead, limit = True, timeout_s
                elif worker.hostname == host:
                    # its process is visible: trust it over a late heartbeat (a long GL call may hold the
                    # GIL), up to ALIVE_GRACE timeouts; a process that is gone is dead at once
                    dead = not process_alive(worker.pid, worker.proc_start)
                    limit = timeout_s * ALIVE_GRACE
                else:
                    dead, limit = now - worker.heartbeat_at > timeout_s, timeout_s
                stale = bake.heartbeat_at is None or now - bake.heartbeat_at > limit
                if not (dead or stale):
                    continue
                values: dict[str, Any]
                if bake.cancel_requested:
                    values = {
                        "status": "canceled",
                        "finished_at": now,
                        "stage": "canceled",
                        "error_code": "canceled",
                        "error_message": "canceled while its worker was lost",
                    }
                elif bake.attempts >= max_attempts:
                    values = {
                        "status": "failed",
                        "finished_at": now,
                        "stage": "failed",
                        "error_code": "worker_lost",
                        "error_message": f"the worker running this bake died {bake.attempts} times "
                        f"(max_attempts {max_attempts}); giving up",
                    }
                else:
                    values = {"status": "queued", "stage": "requeued", "progress": 0.0}
                values.update(claim_token=None, worker_id=None, updated_at=now)
                res = s.execute(
                    update(BakeRecord)
                    .where(
                        BakeRecord.id == bake.id,
                        BakeRecord.status == "running",
                        BakeRecord.claim_token == bake.claim_token,
                    )
                    .values(**values)
                )
                if res.rowcount:
                    changed += 1
                    if on_requeue is not None:
                        on_requeue(bake.id, values["status"])
        return changed


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()
