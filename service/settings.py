"""The service's one configuration object, read from PROBEBAKE_* environment variables.

Every limit the API enforces is here with its default; README documents them.
List settings (`PROBEBAKE_API_KEYS`) accept a JSON list or a comma-separated string.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="PROBEBAKE_", extra="ignore")

    data: Path = Field(Path("data"), description="scenes, the job database and bake outputs live here")
    host: str = Field("127.0.0.1", description="bind address of `probebake serve`")
    port: int = Field(8000, ge=0, le=65535)

    # keys: empty = no authentication (bind to loopback then)
    api_keys: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="bearer keys; each key sees only its own scenes and bakes"
    )

    # distributed mode (docs/FARM.md): a shared database, a broker, a storage every machine sees
    database_url: str | None = Field(
        None,
        description="SQLAlchemy URL of the job database (default: SQLite in the data dir), e.g. "
        "postgresql+psycopg://user@host/db",
    )
    broker_url: str | None = Field(
        None, description="Celery broker (redis://... or amqp://...): bakes become Celery tasks, "
        "run by `probebake worker` processes; unset: the embedded worker pool"
    )
    storage_dir: Path | None = Field(
        None, description="scenes and bake outputs, shared by the API and every worker (default: the data dir)"
    )
    redis_prefix: str = Field("probebake", description="prefix of the broker's queue name and keys")
    visibility_timeout_s: float = Field(
        6 * 3600.0, gt=0, description="broker visibility timeout: longer than the longest bake"
    )

    # workers
    workers: int = Field(
        1, ge=0, le=64, description="worker processes started by the service (0: external workers only)"
    )
    bake_callable: str = Field(
        "renderer.bake:bake_scene", description="module:function the worker runs (tests point it at a fake)"
    )
    scene_loader: str = Field("renderer.scene:load_scene", description="module:function that reads a scene")
    heartbeat_interval_s: float = Field(1.0, gt=0)
    heartbeat_timeout_s: float = Field(20.0, gt=0, description="a running job whose heartbeat is older is requeued")
    max_attempts: int = Field(3, ge=1, description="claims of one bake before it fails for good")
    poll_interval_s: float = Field(0.2, gt=0, description="how often an idle worker looks for work")
    progress_interval_s: float = Field(0.2, ge=0, description="at most one progress write per interval")

    # limits
    max_upload_bytes: int = Field(256 * 1024 * 1024, gt=0)
    max_zip_entries: int = Field(2000, gt=0)
    max_zip_total_bytes: int = Field(1024 * 1024 * 1024, gt=0, description="sum of uncompressed sizes")
    max_zip_ratio: float = Field(200.0, gt=1, description="largest uncompressed/compressed ratio of an entry")
    max_triangles: int = Field(5_000_000, gt=0)
    max_probes_per_bake: int = Field(200_000, gt=0)
    max_volumes_per_bake: int = Field(64, gt=0)
    max_cameras: int = Field(8, ge=0)
    max_image_size: int = Field(2048, gt=0, description="largest preview width or height, pixels")
    max_queued_bakes: int = Field(32, gt=0, description="queued bakes before POST /v1/bakes answers 429")
    max_queued_per_owner: int | None = Field(
        None, gt=0, description="queued bakes of one API key before 429 (default: no limit below max_queued_bakes)"
    )
    max_json_bytes: int = Field(32 * 1024 * 1024, gt=0, description="largest JSON request body")
    max_sample_points: int = Field(100_000, gt=0)
    max_gltf_json_bytes: int = Field(
        32 * 1024 * 1024, gt=0, description="largest glTF JSON (a .gltf, or a GLB's JSON chunk) of an upload"
    )
    max_bake_memory: int = Field(
        8 * 1024**3, gt=0, description="largest estimated peak memory of one bake, bytes (413 bake_memory)"
    )
    scene_load_timeout_s: float = Field(120.0, gt=0)

    @field_validator("data")
    @classmethod
    def _absolute_data(cls, value: Path) -> Path:
        # worker processes and later chdirs must see the same folder
        return Path(value).expanduser().resolve()

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, value):
        if isinstance(value, str):
            text = value.strip()
            if text.startswith("["):
                import json

                return json.loads(text)
            return [k.strip() for k in text.split(",") if k.strip()]
        return value

    @property
    def data_dir(self) -> Path:
        return Path(self.data).resolve()

    @model_validator(mode="after")
    def _defaults_from_data(self) -> Settings:
        if not self.database_url:
            self.database_url = f"sqlite:///{self.data_dir / 'probebake.db'}"
        self.storage_dir = Path(self.storage_dir or self.data_dir).expanduser().resolve()
        return self

    @property
    def job_database_url(self) -> str:
        """`database_url` after the data folder's default (the validator sets it: never None)."""
        assert self.database_url is not None
        return self.database_url

    @property
    def storage_path(self) -> Path:
        """`storage_dir` after the data folder's default (the validator sets it: never None)."""
        assert self.storage_dir is not None
        return self.storage_dir

    @property
    def distributed(self) -> bool:
        """Bakes go to Celery workers through the broker (else the embedded pool runs them)."""
        return bool(self.broker_url)

    @property
    def queue_name(self) -> str:
        return f"{self.redis_prefix}.bakes"
