"""The FastAPI app factory: `create_app(settings)` wires the store, the worker pool, the routes, the
error handlers and the web page. `probebake serve` runs it under uvicorn."""

from __future__ import annotations

import hmac
import logging
import os
import shutil
import time
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from service import api, routes_viewer
from service.context import Ctx, ServiceContext
from service.dispatch import make_dispatcher
from service.errors import ApiError, error_body, install_error_handlers
from service.models import BakeStatus, ErrorBody, HealthPublic, WorkerHealth
from service.settings import Settings
from service.store import DataDirError, JobStore
from service.worker import WorkerPool

log = logging.getLogger("probebake.service")
STATIC_DIR = Path(__file__).parent / "static"

DESCRIPTION = """Bakes light probes on demand: upload a glTF scene, ask for a bake of probe volumes,
follow its progress (Server-Sent Events), download the probes (manifest.json + probes.bin, or
probes.npz) and preview images. Errors are `{"detail": {"code", "message"}}`. When API keys are
configured every `/v1` route needs `Authorization: Bearer KEY`."""


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app, on a checked data folder and an up-to-date database (DataDirError, one line naming
    the folder or database and the problem, when either is unusable)."""
    settings = settings or Settings()
    data_dir = settings.data_dir
    store = open_store(settings)
    ctx = ServiceContext(settings=settings, store=store)
    ctx.dispatcher = make_dispatcher(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # uploads that were in flight when a previous run died
        for leftover in (data_dir / "tmp").iterdir():
            shutil.rmtree(leftover, ignore_errors=True) if leftover.is_dir() else leftover.unlink(missing_ok=True)
        store.prune_workers(older_than_s=24 * 3600)
        if ctx.dispatcher is not None:
            # a task lost between the record and the broker (the API died in between): send again;
            # a bake queued twice is claimed once
            for bake_id in await run_in_threadpool(store.queued_ids):
                ctx.dispatcher.submit(bake_id)
        elif settings.workers > 0:
            ctx.pool = WorkerPool(settings, store)
            await run_in_threadpool(ctx.pool.start)
        try:
            yield
        finally:
            if ctx.pool is not None:
                await run_in_threadpool(ctx.pool.stop)
                ctx.pool = None
            if ctx.dispatcher is not None:
                ctx.dispatcher.close()
            store.dispose()

    app = FastAPI(title="probebake", version="1", description=DESCRIPTION, lifespan=lifespan,
                  docs_url=None, redoc_url=None)  # /docs, /redoc: routes_viewer, from local assets
    app.state.ctx = ctx
    install_error_handlers(app)
    app.add_middleware(JsonBodyCap, limit=settings.max_json_bytes)
    app.include_router(api.router)
    routes_viewer.install(app)

    @app.get(
        "/healthz",
        response_model=HealthPublic,
        tags=["service"],
        summary="Service and worker health",
        responses={503: {"model": ErrorBody, "description": "no live worker"}},
    )
    def healthz(ctx: Ctx, request: Request) -> HealthPublic:
        return _health(ctx, private=_authorized(ctx, request))

    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    @app.get("/favicon.ico", include_in_schema=False, status_code=204)
    def favicon() -> Response:
        """No icon: 204 rather than a 404 in every browser console."""
        return Response(status_code=204)

    return app


def open_store(settings: Settings) -> JobStore:
    """Make the folders, open the job database, migrate it to the newest schema and check it."""
    data_dir = settings.data_dir
    try:
        for sub in ("scenes", "bakes", "tmp"):
            (data_dir / sub).mkdir(parents=True, exist_ok=True)
        settings.storage_path.mkdir(parents=True, exist_ok=True)
        for sub in ("scenes", "bakes"):
            (settings.storage_path / sub).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataDirError(f"data folder {data_dir}: {exc.strerror or exc}") from None
    for folder in {data_dir, settings.storage_path}:
        if not os.access(folder, os.W_OK):
            raise DataDirError(f"data folder {folder} is not writable")
    store = JobStore(settings.job_database_url)
    store.open_checked()
    return store


def _authorized(ctx: ServiceContext, request: Request) -> bool:
    """Whether /healthz may show bake ids and queue counts: always without keys, else with a valid key."""
    keys = ctx.settings.api_keys
    if not keys:
        return True
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    token = token.strip()
    return scheme.lower() == "bearer" and any(hmac.compare_digest(token.encode(), k.encode()) for k in keys)


def _health(ctx: ServiceContext, private: bool = True) -> HealthPublic:
    settings, store = ctx.settings, ctx.store
    problem = store.health_problem()
    if problem is not None:
        raise ApiError(503, "database_down", problem)
    rows = {w.id: w for w in store.list_workers()}
    workers: list[WorkerHealth] = []
    now = time.time()
    if ctx.pool is not None:
        for wid, proc_alive in ctx.pool.processes_alive().items():
            row = rows.get(wid)
            alive = proc_alive and store.worker_alive(row, settings.heartbeat_timeout_s, now)
            workers.append(
                WorkerHealth(
                    id=wid,
                    pid=row.pid if row else -1,
                    alive=alive,
                    heartbeat_age_s=None if row is None else round(now - row.heartbeat_at, 3),
                    job=row.job_id if row else None,
                )
            )
    else:  # external workers only: trust their heartbeats
        for row in rows.values():
            workers.append(
                WorkerHealth(
                    id=row.id,
                    pid=row.pid,
                    alive=store.worker_alive(row, settings.heartbeat_timeout_s, now),
                    heartbeat_age_s=round(now - row.heartbeat_at, 3),
                    job=row.job_id,
                )
            )
    counts = store.count_by_status()
    if not private:  # no bake ids or queue counts for a caller without a key
        workers = [w.model_copy(update={"job": None}) for w in workers]
    if not any(w.alive for w in workers):
        detail = ", ".join(f"{w.id}: heartbeat {w.heartbeat_age_s} s ago" for w in workers) or "none registered"
        raise ApiError(503, "worker_down", f"no live bake worker ({detail})")
    status = "ok" if all(w.alive for w in workers) else "degraded"
    return HealthPublic(
        status=status,
        workers=workers,
        queued=counts.get(BakeStatus.queued, 0) if private else None,
        running=counts.get(BakeStatus.running, 0) if private else None,
        renderer_version=ctx.renderer_version(),
    )


class JsonBodyCap:
    """Pure ASGI middleware: 413 for a declared body over the JSON cap (uploads have their own cap)."""

    def __init__(self, app, limit: int, exempt: tuple[str, ...] = ("/v1/scenes",)):
        self.app = app
        self.limit = limit
        self.exempt = exempt

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope.get("path") not in self.exempt:
            for name, value in scope.get("headers", ()):
                if name == b"content-length":
                    if value.isdigit() and int(value) > self.limit:
                        response = JSONResponse(
                            error_body("body_too_large", f"the request body is over the limit of {self.limit} bytes"),
                            status_code=413,
                        )
                        await response(scope, receive, send)
                        return
                    break
        await self.app(scope, receive, send)
