"""The SQL tables (SQLAlchemy 2 models): scenes, their owners, bakes and workers.

The schema is created and upgraded by Alembic (alembic/versions/), never by `create_all` on an
existing database; `service.migrations` runs it. Bake states are `BakeStatus` (a str Enum stored as
its value in a VARCHAR(16), so SQLite and PostgreSQL hold the same text as before the Enum column).
Times are float seconds since the epoch (UTC), so that heartbeats compare exactly on any backend.
"""

from __future__ import annotations

from typing import Any, cast

from sqlalchemy import JSON, Boolean, Enum, Float, ForeignKey, Index, Integer, String, Text
from sqlalchemy.engine import CursorResult, Result
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from service.models import BakeStatus

FINISHED = (BakeStatus.succeeded, BakeStatus.failed, BakeStatus.canceled)
ACTIVE = (BakeStatus.queued, BakeStatus.running)


class Base(DeclarativeBase):
    pass


def status_column() -> Enum:
    """BakeStatus stored as its value, checked by the ORM, with no native DB enum type."""
    return Enum(BakeStatus, native_enum=False, create_constraint=False, length=16,
                values_callable=lambda e: [m.value for m in e], validate_strings=True)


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
    __table_args__ = (
        Index("ix_bakes_queue_order", "status", "created_at", "id"),
        Index("ix_bakes_owner_status", "owner", "status"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    owner: Mapped[str] = mapped_column(String(64), index=True)
    scene_id: Mapped[str] = mapped_column(ForeignKey("scenes.id"), index=True)
    cache_key: Mapped[str] = mapped_column(String(64), index=True)
    request: Mapped[dict] = mapped_column(JSON)  # volumes, preset, settings, cameras (plain dicts)
    status: Mapped[BakeStatus] = mapped_column(status_column(), index=True)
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


def rows_changed(result: Result[Any]) -> int:
    """Rows an UPDATE / DELETE changed (`Session.execute` is typed as returning the plain `Result`;
    a DML statement's is a `CursorResult`)."""
    return cast(CursorResult, result).rowcount
