"""POST /v1/scenes (upload, content-addressed) and GET /v1/scenes/{id}."""

from __future__ import annotations

import asyncio
import shutil
import time
from typing import Annotated

from fastapi import APIRouter, Request, Response
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from service.bakes import scene_for
from service.context import ERRORS, Ctx, Owner, ServiceContext
from service.errors import ApiError
from service.models import ErrorBody, SceneSummary
from service.scenes import UploadWriter, load_and_summarize, prepare_upload, too_large
from service.tables import SceneRecord

router = APIRouter(prefix="/v1", tags=["scenes"])


@router.post(
    "/scenes",
    status_code=201,
    response_model=SceneSummary,
    summary="Upload a scene (GLB, or a zip holding one .gltf and its files)",
    responses={200: {"model": SceneSummary, "description": "that content was already stored"}, **ERRORS},
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "model/gltf-binary": {"schema": {"type": "string", "format": "binary"}},
                "application/zip": {"schema": {"type": "string", "format": "binary"}},
            },
        }
    },
)
async def upload_scene(request: Request, response: Response, ctx: Ctx, owner: Owner) -> SceneSummary:
    settings = ctx.settings
    ctype = request.headers.get("content-type", "")
    if ctype.startswith("multipart/"):
        raise ApiError(
            415,
            "unsupported_media_type",
            "send the file itself as the request body (e.g. curl --data-binary @scene.glb "
            "-H 'Content-Type: model/gltf-binary'), not a multipart form",
        )
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > settings.max_upload_bytes:
        raise too_large(settings.max_upload_bytes)
    tmp_dir = ctx.data_dir / "tmp"
    writer = await run_in_threadpool(UploadWriter, tmp_dir, settings.max_upload_bytes)
    try:
        async for chunk in request.stream():
            writer.write(chunk)
    except ClientDisconnect:
        writer.discard()
        raise ApiError(400, "upload_incomplete", "the client disconnected before the upload was complete") from None
    except BaseException:
        writer.discard()
        raise
    upload = writer.finish()
    try:
        scene_id = upload.sha256
        existing = await run_in_threadpool(ctx.store.get_scene, scene_id)
        stored = existing is not None and ctx.storage.has_scene(scene_id, existing.entry)
        if existing is not None and stored and await run_in_threadpool(ctx.store.scene_owned, scene_id, owner):
            response.status_code = 200
            return SceneSummary.model_validate(existing.summary)
        # content stored for another owner is read again as if new (the time it takes tells no owner
        # what another uploaded); the stored files are kept

        # staged and parsed in the parse pool's lane for this size (slow large files do not hold
        # back small ones)
        prepared = await ctx.parse_pool.run(upload.size, prepare_upload, upload, tmp_dir, settings)
        try:
            # the lane by what the file expands to (parse_weight), not only by its bytes
            fut = ctx.parse_pool.run(prepared.weight, load_and_summarize, prepared, scene_id, upload.size, settings)
            try:
                summary = await asyncio.wait_for(fut, settings.scene_load_timeout_s)
            except TimeoutError:
                raise ApiError(
                    422,
                    "scene_timeout",
                    f"reading the scene took longer than {settings.scene_load_timeout_s:g} s",
                ) from None
            await run_in_threadpool(_store_scene, ctx, prepared, scene_id, summary, upload.size)
        finally:
            shutil.rmtree(prepared.staging, ignore_errors=True)
        added = await run_in_threadpool(ctx.store.add_scene_owner, scene_id, owner)
        response.status_code = 201 if added else 200
        return SceneSummary.model_validate(summary)
    finally:
        upload.path.unlink(missing_ok=True)


def _store_scene(ctx: ServiceContext, prepared, scene_id: str, summary: dict, size: int) -> None:
    """Files into the shared storage once, then the record (a worker never sees a record first)."""
    ctx.storage.put_scene(prepared.staging, scene_id, prepared.entry)
    ctx.store.add_scene(
        SceneRecord(
            id=scene_id,
            format=prepared.format,
            entry=prepared.entry,
            size_bytes=size,
            summary=summary,
            created_at=time.time(),
        )
    )


@router.get(
    "/scenes/{scene_id}",
    response_model=SceneSummary,
    summary="A scene's summary",
    responses={404: {"model": ErrorBody}},
)
def get_scene(scene_id: Annotated[str, PathParam(max_length=64)], ctx: Ctx, owner: Owner) -> SceneSummary:
    return SceneSummary.model_validate(scene_for(ctx, scene_id, owner).summary)
