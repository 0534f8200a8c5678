"""Routes the viewer page needs, beside the v1 table (CONTRACT.md): lists, scene files, exports,
and the API docs served from local assets.

- `GET /v1/scenes`, `GET /v1/bakes`: the caller's own scenes / bakes, newest first, paginated
  (`limit`, `offset`; the answer says `total` and the `next` page's URL or null).
- `GET /v1/scenes/{id}/files/{path}`: the stored scene itself (the .glb, or the .gltf and the files
  it refers to), so that a browser's GLTFLoader loads what was baked.
- `GET /v1/bakes/{id}/exports/{format}.zip` and `/exports/{format}/{file}`: the engine exports of
  renderer/exports (threejs, bevy, gltf), written on first request into the bake's folder.
- `/docs` (Swagger UI) and `/redoc` (ReDoc) from the pinned npm packages `swagger-ui-dist` and
  `redoc` vendored into service/static/vendor by `make setup` (service/webassets.py): nothing is
  fetched from a CDN.

`install(app)` includes the router and the docs routes (the app is made with docs_url=None).
The list queries live here rather than in store.py so that this module adds without touching the
store (they read the same tables through `JobStore.session`).
"""

from __future__ import annotations

import io
import os
import shutil
import threading
import uuid
import zipfile
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, FastAPI, Query, Request
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, Response
from pydantic import BaseModel, Field
from sqlalchemy import func, select

from service.api import BakeId, Ctx, Owner, _bake_for, _finished_output, _output_dir, _scene_for, bake_public
from service.errors import ApiError
from service.models import BakePublic, BakeStatus, ErrorBody, SceneSummary
from service.store import BakeRecord, SceneOwner, SceneRecord
from service.webassets import VENDOR_URL, vendored

EXPORT_FORMATS = ("threejs", "bevy", "gltf")
EXPORT_MEDIA = {".json": "application/json", ".js": "text/javascript", ".bin": "application/octet-stream",
                ".ktx2": "image/ktx2", ".gltf": "model/gltf+json", ".rs": "text/plain"}
SCENE_MEDIA = {".glb": "model/gltf-binary", ".gltf": "model/gltf+json", ".bin": "application/octet-stream",
               ".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".ktx2": "image/ktx2",
               ".webp": "image/webp"}

router = APIRouter(prefix="/v1", responses={401: {"model": ErrorBody}, 422: {"model": ErrorBody}})
_export_lock = threading.Lock()

Limit = Annotated[int, Query(ge=1, le=100, description="items per page")]
Offset = Annotated[int, Query(ge=0, le=1_000_000, description="items to skip (newest first)")]


class SceneListItem(SceneSummary):
    created_at: float = Field(description="when the caller first uploaded it, Unix seconds")
    entry: str = Field(description="the scene file to load: GET /v1/scenes/{id}/files/{entry}")


class ScenePage(BaseModel):
    items: list[SceneListItem]
    total: int
    limit: int
    offset: int
    next: str | None = Field(None, description="the next page's URL, null on the last page")


class BakePage(BaseModel):
    items: list[BakePublic]
    total: int
    limit: int
    offset: int
    next: str | None = Field(None, description="the next page's URL, null on the last page")


def _next(request: Request, total: int, limit: int, offset: int) -> str | None:
    if offset + limit >= total:
        return None
    url = request.url.include_query_params(limit=limit, offset=offset + limit)
    return f"{url.path}?{url.query}"


# ---- lists ---------------------------------------------------------------------------------------


@router.get("/scenes", response_model=ScenePage, tags=["scenes"], summary="The caller's scenes, newest first")
def list_scenes(request: Request, ctx: Ctx, owner: Owner, limit: Limit = 20, offset: Offset = 0) -> ScenePage:
    with ctx.store.session() as s:
        total = s.scalar(select(func.count()).select_from(SceneOwner).where(SceneOwner.owner == owner)) or 0
        rows = s.execute(
            select(SceneRecord, SceneOwner.created_at)
            .join(SceneOwner, SceneOwner.scene_id == SceneRecord.id)
            .where(SceneOwner.owner == owner)
            .order_by(SceneOwner.created_at.desc(), SceneRecord.id)
            .limit(limit).offset(offset)
        ).all()
        items = [SceneListItem(**rec.summary, created_at=created, entry=rec.entry) for rec, created in rows]
    return ScenePage(items=items, total=total, limit=limit, offset=offset, next=_next(request, total, limit, offset))


@router.get("/bakes", response_model=BakePage, tags=["bakes"], summary="The caller's bakes, newest first")
def list_bakes(request: Request, ctx: Ctx, owner: Owner, limit: Limit = 20, offset: Offset = 0,
               scene_id: Annotated[str | None, Query(max_length=64, description="only this scene's")] = None,
               status: Annotated[BakeStatus | None, Query(description="only bakes in this state")] = None,
               ) -> BakePage:
    where = [BakeRecord.owner == owner]
    if scene_id is not None:
        where.append(BakeRecord.scene_id == scene_id)
    if status is not None:
        where.append(BakeRecord.status == status.value)
    with ctx.store.session() as s:
        total = s.scalar(select(func.count()).select_from(BakeRecord).where(*where)) or 0
        rows = s.scalars(select(BakeRecord).where(*where).order_by(BakeRecord.created_at.desc(), BakeRecord.id)
                         .limit(limit).offset(offset)).all()
    return BakePage(items=[bake_public(r) for r in rows], total=total, limit=limit, offset=offset,
                    next=_next(request, total, limit, offset))


# ---- scene files ---------------------------------------------------------------------------------


@router.get("/scenes/{scene_id}/files/{path:path}", tags=["scenes"], response_class=FileResponse,
            summary="A stored scene file (the .glb, or the .gltf and the files it refers to)",
            responses={404: {"model": ErrorBody}})
def get_scene_file(scene_id: Annotated[str, PathParam(max_length=64)], path: str, ctx: Ctx,
                   owner: Owner) -> FileResponse:
    rec = _scene_for(ctx, scene_id, owner)
    folder = ctx.storage.scene_dir(rec.id).resolve()  # the shared storage (the data dir by default)
    target = (folder / path).resolve()
    if not target.is_relative_to(folder) or target.name == "upload.bin" or not target.is_file():
        raise ApiError(404, "file_not_found", f"scene {scene_id} has no file {path!r}")
    return FileResponse(target, media_type=SCENE_MEDIA.get(target.suffix.lower(), "application/octet-stream"))


# ---- exports -------------------------------------------------------------------------------------


def _export_dir(ctx, rec: BakeRecord, fmt: str) -> Path:
    """The bake's export folder for fmt, written once (into a temporary folder, then renamed)."""
    if fmt not in EXPORT_FORMATS:
        raise ApiError(404, "unknown_format", f"export format {fmt!r} is not one of {', '.join(EXPORT_FORMATS)}")
    _finished_output(ctx, rec.id, rec.owner, "manifest.json")  # 409 unless succeeded
    out = _output_dir(ctx, rec) / "exports" / fmt
    if out.is_dir():
        return out
    from renderer.exports import export_bake

    with _export_lock:
        if out.is_dir():
            return out
        tmp = out.parent / f".{fmt}-{uuid.uuid4().hex}"
        try:
            export_bake(_output_dir(ctx, rec), fmt, tmp)
            try:
                os.replace(tmp, out)
            except OSError:   # another process wrote the same export first: keep that one
                if not out.is_dir():
                    raise
        except ValueError as exc:
            raise ApiError(422, "export_failed", str(exc)) from None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return out


def _zip_folder(folder: Path, prefix: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for f in sorted(folder.iterdir()):
            if f.is_file():
                z.write(f, f"{prefix}/{f.name}")
    return buf.getvalue()


FormatParam = Annotated[str, PathParam(description="threejs | bevy | gltf",
                                       json_schema_extra={"enum": list(EXPORT_FORMATS)})]


@router.get("/bakes/{bake_id}/exports/{fmt}.zip", tags=["outputs"], response_class=Response,
            summary="An engine export of the bake, zipped (threejs, bevy, gltf)",
            responses={200: {"content": {"application/zip": {}}}, 404: {"model": ErrorBody},
                       409: {"model": ErrorBody}})
async def get_export_zip(bake_id: BakeId, fmt: FormatParam, ctx: Ctx, owner: Owner) -> Response:
    rec = await run_in_threadpool(_bake_for, ctx, bake_id, owner)
    folder = await run_in_threadpool(_export_dir, ctx, rec, fmt)
    body = await run_in_threadpool(_zip_folder, folder, f"{bake_id}-{fmt}")
    return Response(body, media_type="application/zip",
                    headers={"Content-Disposition": f'attachment; filename="{bake_id}-{fmt}.zip"'})


@router.get("/bakes/{bake_id}/exports/{fmt}/{name}", tags=["outputs"], response_class=FileResponse,
            summary="One file of an engine export (e.g. threejs/lightprobegrid.json)",
            responses={404: {"model": ErrorBody}, 409: {"model": ErrorBody}})
async def get_export_file(bake_id: BakeId, fmt: FormatParam,
                          name: Annotated[str, PathParam(max_length=128, pattern=r"^[0-9A-Za-z_.-]+$")],
                          ctx: Ctx, owner: Owner) -> FileResponse:
    rec = await run_in_threadpool(_bake_for, ctx, bake_id, owner)
    folder = await run_in_threadpool(_export_dir, ctx, rec, fmt)
    path = folder / name
    if name.startswith(".") or not path.is_file():
        raise ApiError(404, "output_missing", f"the {fmt} export of bake {bake_id} has no {name}")
    return FileResponse(path, media_type=EXPORT_MEDIA.get(path.suffix, "application/octet-stream"))


# ---- docs ----------------------------------------------------------------------------------------


def _missing_assets(what: str) -> HTMLResponse:
    return HTMLResponse(f"<!doctype html><title>probebake {what}</title><p>The {what} assets are not installed: "
                        "run <code>make setup</code> (it vendors the pinned npm packages into service/static/vendor). "
                        'The schema itself is at <a href="/openapi.json">/openapi.json</a>.', status_code=503)


def install(app: FastAPI) -> None:
    """Include the viewer routes and serve /docs and /redoc from the vendored assets."""
    app.include_router(router)
    title = app.title

    @app.get("/docs", include_in_schema=False)
    def swagger_ui() -> Any:
        if not vendored("swagger-ui/swagger-ui-bundle.js"):
            return _missing_assets("Swagger UI")
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json", title=f"{title} - API",
            swagger_js_url=f"{VENDOR_URL}/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url=f"{VENDOR_URL}/swagger-ui/swagger-ui.css",
            swagger_favicon_url=f"{VENDOR_URL}/swagger-ui/favicon-32x32.png",
            swagger_ui_parameters={"validatorUrl": None})  # no badge from validator.swagger.io

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> Any:
        if not vendored("redoc/redoc.standalone.js"):
            return _missing_assets("ReDoc")
        return get_redoc_html(openapi_url=app.openapi_url or "/openapi.json", title=f"{title} - ReDoc",
                              redoc_js_url=f"{VENDOR_URL}/redoc/redoc.standalone.js",
                              redoc_favicon_url=f"{VENDOR_URL}/swagger-ui/favicon-32x32.png",
                              with_google_fonts=False)
