"""What every request needs (`ServiceContext`, one per app on `app.state.ctx`) and the FastAPI
dependencies every router shares: the context, the caller's owner tag, the bake id path parameter."""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

from fastapi import Depends, Request
from fastapi import Path as PathParam

from service.errors import ApiError
from service.models import ErrorBody
from service.scenes import ParsePool
from service.settings import Settings
from service.storage import LocalStorage
from service.store import JobStore

if TYPE_CHECKING:
    from service.dispatch import Dispatcher
    from service.worker import WorkerPool


@dataclass
class ServiceContext:
    """The store, the artifact storage, the dispatcher (embedded pool or Celery) and the settings."""

    settings: Settings
    store: JobStore
    storage: LocalStorage = None  # type: ignore[assignment]
    dispatcher: Dispatcher | None = None
    pool: WorkerPool | None = None
    parse_pool: ParsePool = field(default_factory=ParsePool)   # uploads parsed in bounded lanes by size
    health_problem: str | None = None  # set at start when the database is unusable
    _renderer_version: str | None = None

    def __post_init__(self) -> None:
        if self.storage is None:
            self.storage = LocalStorage(self.settings.storage_path)

    @property
    def data_dir(self) -> Path:
        return self.settings.data_dir

    def renderer_version(self) -> str:
        from service.worker import renderer_version

        if self._renderer_version in (None, "unavailable"):
            self._renderer_version = renderer_version(self.settings)
        return self._renderer_version


async def get_ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx


Ctx = Annotated[ServiceContext, Depends(get_ctx)]


async def get_owner(request: Request, ctx: Ctx) -> str:
    """The caller's owner tag: '' without keys; a hash of the bearer key when keys are configured."""
    keys = ctx.settings.api_keys
    if not keys:
        return ""
    auth = request.headers.get("authorization", "")
    scheme, _, token = auth.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise ApiError(
            401,
            "unauthorized",
            "this service needs an API key: send 'Authorization: Bearer KEY'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not any(hmac.compare_digest(token.encode(), k.encode()) for k in keys):
        raise ApiError(401, "unauthorized", "unknown API key", headers={"WWW-Authenticate": "Bearer"})
    return hashlib.sha256(token.encode()).hexdigest()[:32]


Owner = Annotated[str, Depends(get_owner)]
BakeId = Annotated[str, PathParam(max_length=64, pattern=r"^[0-9A-Za-z_-]+$")]

ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody} for code in (400, 401, 404, 409, 413, 415, 422, 429)
}
FILE_RESPONSES: dict[int | str, dict[str, Any]] = {404: {"model": ErrorBody}, 409: {"model": ErrorBody}}
