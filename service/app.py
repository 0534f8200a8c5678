"""The FastAPI app factory: `create_app(settings)` wires the store, the worker pool, the routes, the
error handlers and the web page. `probebake serve` runs it under uvicorn."""

from __future__ import annotations

import logging
import shutil
import time
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from service import api, routes_viewer
from service.api import Ctx, ServiceContext
from service.errors import ApiError, error_body, install_error_handlers
from service.models import ErrorBody, HealthPublic, WorkerHealth
from service.settings import Settings
from service.store import JobStore
from service.worker import WorkerPool

log = logging.getLogger("probebake.service")
STATIC_DIR = Path(__file__).parent / "static"

DESCRIPTION = """Bakes light probes on demand: upload a glTF scene, ask for a bake of probe volumes,
follow its progress (Server-Sent Events), download the probes (manifest.json + probes.bin, or
probes.npz) and preview images. Errors are `{"detail": {"code", "message"}}`. When API keys are
configured every `/v1` route needs `Authorization: Bearer KEY`."""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    data_dir = settings.data_dir
    for sub in ("scenes", "bakes", "tmp"):
        (data_dir / sub).mkdir(parents=True, exist_ok=True)
    store = JobStore(settings.database_url)
    store.create_tables()
    ctx = ServiceContext(settings=settings, store=store)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # uploads that were in flight when a previous run died
        for leftover in (data_dir / "tmp").iterdir():
            shutil.rmtree(leftover, ignore_errors=True) if leftover.is_dir() else leftover.unlink(missing_ok=True)
        store.prune_workers(older_than_s=24 * 3600)
        if settings.workers > 0:
            ctx.pool = WorkerPool(settings, store)
            await run_in_threadpool(ctx.pool.start)
        try:
            yield
        finally:
            if ctx.pool is not None:
                await run_in_threadpool(ctx.pool.stop)
                ctx.pool = None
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
    def healthz(ctx: Ctx) -> HealthPublic:
        return _health(ctx)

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


def _health(ctx: ServiceContext) -> HealthPublic:
    settings, store = ctx.settings, ctx.store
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
    if not any(w.alive for w in workers):
        detail = ", ".join(f"{w.id}: heartbeat {w.heartbeat_age_s} s ago" for w in workers) or "none registered"
        raise ApiError(503, "worker_down", f"no live bake worker ({detail})")
    status = "ok" if all(w.alive for w in workers) else "degraded"
    return HealthPublic(
        status=status,
        workers=workers,
        queued=counts.get("queued", 0),
        running=counts.get("running", 0),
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
