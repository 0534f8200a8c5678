"""The v1 HTTP routes (CONTRACT.md's table). Routes only read and write job records; workers bake.

Server-Sent Events (`GET /v1/bakes/{id}/events`): `event: progress` with
`{"id", "status", "progress", "stage"}` whenever one of those changes, then one `event: end` whose data
is the finished bake (the same object as `GET /v1/bakes/{id}`), then the stream closes.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import logging
import math
import os
import shutil
import statistics
import time
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, StreamingResponse
from starlette.requests import ClientDisconnect

from renderer.preview.views import IMAGE_FORMATS, VIEWS, preview_file_name
from service.errors import ApiError, not_found
from service.events import watcher_for
from service.limits import check_bake_memory, read_sample_request, sample_request_openapi
from service.models import (
    BakeCreate,
    BakeLinks,
    BakePublic,
    BakeStatus,
    ErrorBody,
    ErrorInfo,
    RelightCreate,
    SampleRequest,
    SampleResponse,
    SceneSummary,
    VolumeSpec,
)
from service.scenes import ParsePool, UploadWriter, load_and_summarize, prepare_upload, too_large
from service.settings import Settings
from service.store import BakeRecord, JobStore, SceneRecord
from service.worker import WorkerPool, renderer_version

log = logging.getLogger("probebake.service")


@dataclass
class ServiceContext:
    """What every request needs; one per app, on `app.state.ctx`."""

    settings: Settings
    store: JobStore
    pool: WorkerPool | None = None
    parse_pool: ParsePool = field(default_factory=ParsePool)
    _renderer_version: str | None = None

    @property
    def data_dir(self) -> Path:
        return self.settings.data_dir

    def renderer_version(self) -> str:
        if self._renderer_version in (None, "unavailable"):
            self._renderer_version = renderer_version(self.settings)
        return self._renderer_version  # type: ignore[return-value]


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

_ERRORS = {code: {"model": ErrorBody} for code in (400, 401, 404, 409, 413, 415, 422, 429)}
router = APIRouter(prefix="/v1", responses={401: {"model": ErrorBody}, 422: {"model": ErrorBody}})


def _ts(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, UTC)


def bake_public(rec: BakeRecord, cached: bool | None = None) -> BakePublic:
    request = rec.request or {}
    base = f"/v1/bakes/{rec.id}"
    cameras = request.get("cameras") or []
    error = ErrorInfo(code=rec.error_code, message=rec.error_message or rec.error_code) if rec.error_code else None
    return BakePublic(
        id=rec.id,
        scene_id=rec.scene_id,
        status=BakeStatus(rec.status),
        progress=float(rec.progress or 0.0),
        stage=rec.stage,
        error=error,
        stats=rec.stats if rec.status == "succeeded" else None,
        created_at=_ts(rec.created_at),
        started_at=_ts(rec.started_at),
        finished_at=_ts(rec.finished_at),
        cached=rec.cached if cached is None else cached,
        cancel_requested=bool(rec.cancel_requested),
        attempts=int(rec.attempts or 0),
        preset=request.get("preset", "default"),
        volumes=request.get("volumes", "auto"),
        cameras=cameras,
        settings=request.get("settings") or {},
        links=BakeLinks(
            self=base,
            events=f"{base}/events",
            manifest=f"{base}/manifest.json",
            probes_bin=f"{base}/probes.bin",
            probes_npz=f"{base}/probes.npz",
            previews=[f"{base}/previews/{k}.png" for k in range(len(cameras))],
        ),
    )


def cache_key(scene_id: str, request: dict[str, Any], version: str) -> str:
    """SHA-256 over everything that changes a bake's outputs (canonical JSON)."""
    doc = {
        "scene": scene_id,
        "volumes": request["volumes"],
        "preset": request["preset"],
        "settings": request["settings"],
        "cameras": request["cameras"],
        "renderer": version,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _scene_for(ctx: ServiceContext, scene_id: str, owner: str) -> SceneRecord:
    rec = ctx.store.get_scene(scene_id)
    if rec is None or not ctx.store.scene_owned(scene_id, owner):
        raise ApiError(404, "scene_not_found", f"no scene with id {scene_id!r} (upload it with POST /v1/scenes)")
    return rec


def _bake_for(ctx: ServiceContext, bake_id: str, owner: str) -> BakeRecord:
    rec = ctx.store.get_bake(bake_id)
    if rec is None or rec.owner != owner:
        raise not_found("bake", bake_id)
    return rec


def _output_dir(ctx: ServiceContext, rec: BakeRecord) -> Path:
    return ctx.data_dir / "bakes" / rec.output_id


BakeId = Annotated[str, PathParam(max_length=64, pattern=r"^[0-9A-Za-z_-]+$")]


# ---- scenes ----------------------------------------------------------------------------------------


@router.post(
    "/scenes",
    status_code=201,
    response_model=SceneSummary,
    tags=["scenes"],
    summary="Upload a scene (GLB, or a zip holding one .gltf and its files)",
    responses={200: {"model": SceneSummary, "description": "that content was already stored"}, **_ERRORS},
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
        scene_dir = ctx.data_dir / "scenes" / scene_id
        existing = await run_in_threadpool(ctx.store.get_scene, scene_id)
        if existing is not None and (scene_dir / existing.entry).exists():
            added = await run_in_threadpool(ctx.store.add_scene_owner, scene_id, owner)
            response.status_code = 201 if added else 200
            return SceneSummary.model_validate(existing.summary)

        # staged and parsed in the parse pool's lane for this size (slow large files do not hold
        # back small ones)
        prepared = await ctx.parse_pool.run(upload.size, prepare_upload, upload, tmp_dir, settings)
        try:
            fut = ctx.parse_pool.run(upload.size, load_and_summarize, prepared, scene_id, upload.size, settings)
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
        response.status_code = 201 if added or existing is None else 200
        return SceneSummary.model_validate(summary)
    finally:
        upload.path.unlink(missing_ok=True)


def _store_scene(ctx: ServiceContext, prepared, scene_id: str, summary: dict, size: int) -> None:
    scene_dir = ctx.data_dir / "scenes" / scene_id
    scene_dir.parent.mkdir(parents=True, exist_ok=True)
    if not (scene_dir / prepared.entry).exists():  # else a concurrent identical upload stored it first: keep that
        if scene_dir.exists():  # a folder left incomplete (files removed by hand): replace it
            shutil.rmtree(scene_dir, ignore_errors=True)
        try:
            os.replace(prepared.staging, scene_dir)
        except OSError:
            if not (scene_dir / prepared.entry).exists():
                raise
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
    tags=["scenes"],
    summary="A scene's summary",
    responses={404: {"model": ErrorBody}},
)
def get_scene(scene_id: Annotated[str, PathParam(max_length=64)], ctx: Ctx, owner: Owner) -> SceneSummary:
    return SceneSummary.model_validate(_scene_for(ctx, scene_id, owner).summary)


# ---- bakes -----------------------------------------------------------------------------------------


@router.post(
    "/bakes",
    status_code=202,
    response_model=BakePublic,
    tags=["bakes"],
    summary="Queue a bake (or get the cached result of an identical one)",
    responses={
        200: {"model": BakePublic, "description": "cache hit: an identical bake succeeded before"},
        **_ERRORS,
    },
)
def create_bake(body: BakeCreate, response: Response, ctx: Ctx, owner: Owner) -> BakePublic:
    settings = ctx.settings
    scene = _scene_for(ctx, body.scene_id, owner)
    if body.volumes != "auto" and len(body.volumes) > settings.max_volumes_per_bake:
        raise ApiError(
            422,
            "too_many_volumes",
            f"{len(body.volumes)} volumes; the limit is {settings.max_volumes_per_bake}",
        )
    if len(body.cameras) > settings.max_cameras:
        raise ApiError(422, "too_many_cameras", f"{len(body.cameras)} cameras; the limit is {settings.max_cameras}")
    request = {
        "volumes": body.volume_specs(),
        "preset": body.preset,
        "settings": body.settings_dict(),
        "cameras": body.camera_specs(),
    }
    plan = plan_bake(request, scene.summary.get("bounds"), settings.max_probes_per_bake)
    if isinstance(plan.get("settings"), dict) and "cube_resolution" in plan["settings"]:  # the renderer resolved it
        check_bake_memory(plan, scene.summary, settings.max_bake_memory)
    _check_environment_image(plan, ctx.data_dir / "scenes" / scene.id / scene.entry)
    return _submit_bake(ctx, owner, scene, request, plan, response)


def _submit_bake(ctx: ServiceContext, owner: str, scene: SceneRecord, request: dict[str, Any],
                 plan: dict[str, Any], response: Response) -> BakePublic:
    """A cache hit (200), the same request already active, or a new queued bake (202)."""
    settings = ctx.settings
    key = cache_key(scene.id, plan, ctx.renderer_version())

    hits = [h for h in ctx.store.find_succeeded(key) if (_output_dir(ctx, h) / "manifest.json").is_file()]
    hits.sort(key=lambda h: h.owner != owner)  # the caller's own record first; another owner's is copied
    for hit in hits[:1]:
        if hit.owner == owner:
            response.status_code = 200
            return bake_public(hit, cached=True)
        now = time.time()
        copy = BakeRecord(
            id=uuid.uuid4().hex,
            owner=owner,
            scene_id=scene.id,
            cache_key=key,
            request=request,
            status="succeeded",
            progress=1.0,
            stage="done",
            stats=hit.stats,
            output_id=hit.output_id,
            cached=True,
            attempts=0,
            created_at=now,
            started_at=now,
            finished_at=now,
            updated_at=now,
        )
        ctx.store.add_bake(copy)
        response.status_code = 200
        return bake_public(copy, cached=True)

    active = ctx.store.find_active(key, owner)
    if active is not None:  # the same request is already queued or running: no second bake
        response.headers["Location"] = f"/v1/bakes/{active.id}"
        return bake_public(active)

    counts = ctx.store.count_by_status()
    queued = counts.get("queued", 0)
    if queued >= settings.max_queued_bakes:
        retry = _retry_after(ctx, queued)
        raise ApiError(
            429,
            "queue_full",
            f"{queued} bakes are queued (limit {settings.max_queued_bakes}); retry in about {retry} s",
            headers={"Retry-After": str(retry)},
        )
    now = time.time()
    bake_id = uuid.uuid4().hex
    rec = BakeRecord(
        id=bake_id,
        owner=owner,
        scene_id=scene.id,
        cache_key=key,
        request=request,
        status="queued",
        progress=0.0,
        stage="queued",
        output_id=bake_id,
        cached=False,
        attempts=0,
        created_at=now,
        updated_at=now,
    )
    ctx.store.add_bake(rec)
    response.headers["Location"] = f"/v1/bakes/{bake_id}"
    return bake_public(rec)


def _check_environment_image(plan: dict[str, Any], scene_file: Path) -> None:
    """settings.environment {"image": NAME}: NAME must be a readable equirect .hdr / .exr in the
    uploaded bundle, beside the scene's .gltf (422 environment_invalid naming it, before queueing)."""
    env = (plan.get("settings") or {}).get("environment")
    if not isinstance(env, dict) or "image" not in env:
        return
    try:
        from renderer.environment import EnvironmentImageError, read_environment_image
    except ImportError:
        return
    base = scene_file.parent.resolve()
    path = (base / env["image"]).resolve()
    try:
        path.relative_to(base)
        read_environment_image(path, env["image"])
    except ValueError as exc:
        if not isinstance(exc, EnvironmentImageError):
            exc = EnvironmentImageError(f"environment image {env['image']}: outside the scene's folder")
        raise ApiError(422, "environment_invalid",
                       f"{exc} (upload the scene as a zip holding the .gltf and the image)") from None
@router.post(
    "/bakes/{bake_id}/relight",
    status_code=202,
    response_model=BakePublic,
    tags=["bakes"],
    summary="Bake a relit scene (other lights, emission or sky) reusing an earlier bake's geometry",
    responses={200: {"model": BakePublic, "description": "cache hit"}, **_ERRORS},
)
def relight_bake(bake_id: BakeId, body: RelightCreate, response: Response, ctx: Ctx, owner: Owner) -> BakePublic:
    earlier = _bake_for(ctx, bake_id, owner)
    if earlier.status != "succeeded":
        raise ApiError(409, "bake_not_finished", f"bake {bake_id} is {earlier.status}; relight a succeeded bake")
    if not (_output_dir(ctx, earlier) / "transport_state.npz").is_file():
        raise ApiError(409, "no_transport_state", f"bake {bake_id} kept no transport state "
                       "(keep_transport_state false, or an older version): bake again instead")
    scene = _scene_for(ctx, body.scene_id, owner)
    if len(body.cameras) > ctx.settings.max_cameras:
        raise ApiError(422, "too_many_cameras", f"{len(body.cameras)} cameras; the limit is {ctx.settings.max_cameras}")
    from renderer.relight import LIGHT_ONLY_SETTINGS

    before = earlier.request or {}
    geometric = sorted(k for k, v in body.settings_dict().items()
                       if k not in LIGHT_ONLY_SETTINGS and (before.get("settings") or {}).get(k) != v)
    if geometric:
        raise ApiError(422, "relight_settings", f"settings {', '.join(geometric)} change geometry-derived state; a "
                       f"relight may change only {', '.join(LIGHT_ONLY_SETTINGS)}")
    # the relit bake equals a full bake of the same request with the new scene: it shares its cache key
    request = {"volumes": before.get("volumes", "auto"), "preset": before.get("preset", "default"),
               "settings": {**(before.get("settings") or {}), **body.settings_dict()}, "cameras": body.camera_specs()}
    plan = plan_bake(request, scene.summary.get("bounds"), ctx.settings.max_probes_per_bake)
    _check_environment_image(plan, ctx.data_dir / "scenes" / scene.id / scene.entry)
    if isinstance(plan.get("settings"), dict) and "cube_resolution" in plan["settings"]:
        check_bake_memory(plan, scene.summary, ctx.settings.max_bake_memory)
    return _submit_bake(ctx, owner, scene, {**request, "relight_of": earlier.output_id}, plan, response)


def plan_bake(request: dict[str, Any], bounds: Any, max_probes: int) -> dict[str, Any]:
    """Validate a bake request as the renderer will read it (422 on a bad setting or volume, or
    too many probes) and return its normalised form, which the cache key hashes: settings resolved
    against the preset, volumes as the renderer's oriented boxes ("auto" fitted to the bounds).
    Falls back to the request itself where the renderer is not importable."""
    volumes = request["volumes"]
    try:
        import numpy as np

        from renderer.settings import BakeSettings
        from renderer.volumes import VolumeError, parse_volumes
    except ImportError:
        if volumes != "auto":
            probes = sum(VolumeSpec.model_validate(v).probe_count() for v in volumes)
            if probes > max_probes:
                raise ApiError(
                    422, "too_many_probes", f"the volumes ask for {probes} probes; the limit is {max_probes}"
                ) from None
        return request
    try:
        resolved = BakeSettings.from_preset(request["preset"], request["settings"])
    except ValueError as exc:
        raise ApiError(422, "settings_invalid", f"settings: {exc}") from None
    try:
        parsed = parse_volumes(volumes, np.asarray(bounds, dtype=np.float64), resolved.auto_probes_per_axis, max_probes)
    except VolumeError as exc:
        message = str(exc)
        code = "too_many_probes" if ("limit" in message or "too many probes" in message) else "volume_invalid"
        raise ApiError(422, code, message) from None
    if volumes == "auto":
        # the worker fits "auto" to the geometry (renderer/auto_volumes.py): the bounds lattice
        # plus the enclosures' and their detail lattices' caps; the key stays "auto"
        from renderer.auto_volumes import auto_probe_bound

        most = auto_probe_bound(parsed[0].probe_count, resolved.auto_probes_per_axis, resolved.auto_detail)
        if most > max_probes:
            raise ApiError(422, "too_many_probes",
                           f"auto volumes may ask for up to {most} probes; the limit is {max_probes}")
        return {**request, "volumes": "auto", "settings": resolved.as_dict()}
    return {
        **request,
        "volumes": [v.spec() for v in parsed],
        "settings": resolved.as_dict(),
    }


def _retry_after(ctx: ServiceContext, queued: int) -> int:
    durations = ctx.store.recent_durations()
    typical = statistics.median(durations) if durations else 10.0
    workers = max(1, ctx.settings.workers)
    return int(min(600, max(1, math.ceil(typical / workers))))


@router.get(
    "/bakes/{bake_id}",
    response_model=BakePublic,
    tags=["bakes"],
    summary="A bake's status",
    responses={404: {"model": ErrorBody}},
)
def get_bake(bake_id: BakeId, ctx: Ctx, owner: Owner) -> BakePublic:
    return bake_public(_bake_for(ctx, bake_id, owner))


@router.delete(
    "/bakes/{bake_id}",
    response_model=BakePublic,
    tags=["bakes"],
    summary="Cancel a queued or running bake",
    responses={
        202: {
            "model": BakePublic,
            "description": "running: cancellation requested, it stops at its next batch",
        },
        404: {"model": ErrorBody},
        409: {"model": ErrorBody},
    },
)
def cancel_bake(bake_id: BakeId, response: Response, ctx: Ctx, owner: Owner) -> BakePublic:
    rec = _bake_for(ctx, bake_id, owner)
    if rec.status in ("succeeded", "failed"):
        raise ApiError(409, "already_finished", f"bake {bake_id} already {rec.status}; there is nothing to cancel")
    if rec.status == "canceled":
        return bake_public(rec)
    status = ctx.store.request_cancel(bake_id)
    rec = _bake_for(ctx, bake_id, owner)
    if status == "running":
        response.status_code = 202
    elif status in ("succeeded", "failed"):
        raise ApiError(409, "already_finished", f"bake {bake_id} already {status}; there is nothing to cancel")
    return bake_public(rec)


@router.get(
    "/bakes/{bake_id}/events",
    tags=["bakes"],
    summary="Progress as Server-Sent Events",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": "`event: progress` updates, then one `event: end` with the bake",
        },
        404: {"model": ErrorBody},
    },
)
async def bake_events(bake_id: BakeId, request: Request, ctx: Ctx, owner: Owner) -> StreamingResponse:
    await run_in_threadpool(_bake_for, ctx, bake_id, owner)
    return StreamingResponse(
        _event_stream(ctx, bake_id, request),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


async def _event_stream(ctx: ServiceContext, bake_id: str, request: Request) -> AsyncIterator[str]:
    yield "retry: 2000\n\n"
    watcher = watcher_for(ctx.store)   # one database poll for all listeners (service/events.py)
    watcher.subscribe(bake_id)
    try:
        async for chunk in _events_from(watcher, bake_id, request):
            yield chunk
    finally:
        watcher.unsubscribe(bake_id)


async def _events_from(watcher, bake_id: str, request: Request) -> AsyncIterator[str]:
    last: tuple | None = None
    last_sent = time.monotonic()
    n = 0
    while True:
        rec = await watcher.next(bake_id)
        if rec is None:
            yield f"event: end\ndata: {json.dumps({'id': bake_id, 'status': 'missing'})}\n\n"
            return
        snapshot = (rec.status, round(float(rec.progress or 0.0), 4), rec.stage)
        if snapshot != last:
            last = snapshot
            n += 1
            data = {"id": rec.id, "status": rec.status, "progress": snapshot[1], "stage": rec.stage}
            yield f"id: {n}\nevent: progress\ndata: {json.dumps(data)}\n\n"
            last_sent = time.monotonic()
        if rec.status in ("succeeded", "failed", "canceled"):
            n += 1
            yield f"id: {n}\nevent: end\ndata: {bake_public(rec).model_dump_json()}\n\n"
            return
        if time.monotonic() - last_sent > 10:
            yield ": keep-alive\n\n"
            last_sent = time.monotonic()
        if await request.is_disconnected():
            return


def _finished_output(ctx: ServiceContext, bake_id: str, owner: str, name: str) -> Path:
    rec = _bake_for(ctx, bake_id, owner)
    if rec.status != "succeeded":
        raise ApiError(409, "not_ready", f"bake {bake_id} is {rec.status}; its outputs exist once it succeeded")
    path = _output_dir(ctx, rec) / name
    if not path.is_file():
        raise ApiError(404, "output_missing", f"bake {bake_id} has no {name}")
    return path


_FILE_RESPONSES = {404: {"model": ErrorBody}, 409: {"model": ErrorBody}}
_MEDIA_TYPES = {".json": "application/json", ".png": "image/png", ".exr": "image/x-exr"}


def _output_file(ctx: ServiceContext, bake_id: str, owner: str, name: str) -> FileResponse:
    """A finished bake's output file; binary ones download under a name that keeps the bake id."""
    path = _finished_output(ctx, bake_id, owner, name)
    media = _MEDIA_TYPES.get(path.suffix)
    if media is not None:
        return FileResponse(path, media_type=media)
    return FileResponse(path, media_type="application/octet-stream", filename=f"{bake_id}-{name}")


def _output_route(name: str, summary: str) -> None:
    """GET /v1/bakes/{id}/NAME, one route (and one OpenAPI entry) per output file."""
    def get_output(bake_id: BakeId, ctx: Ctx, owner: Owner) -> FileResponse:
        return _output_file(ctx, bake_id, owner, name)

    get_output.__name__ = "get_" + name.replace(".", "_")
    router.get(f"/bakes/{{bake_id}}/{name}", tags=["outputs"], summary=summary, response_class=FileResponse,
               responses=_FILE_RESPONSES)(get_output)


_output_route("manifest.json", "The bake's manifest")
_output_route("probes.bin", "The probe data the manifest describes")
_output_route("probes.npz", "The probe data for numpy")
_output_route("stats.json", "The bake's stats.json")


PreviewView = Annotated[str, Query(description="what the image shows: lit (the final image), indirect (albedo x "
                                               "probe irradiance / pi), irradiance (the probes'), probes, state, "
                                               "weights (debug views)", json_schema_extra={"enum": list(VIEWS)})]
PreviewFormat = Annotated[str, Query(description="png: tonemapped 8-bit sRGB; exr: linear float32 RGB OpenEXR "
                                                 "(a bake writes it for the lit view)",
                                     json_schema_extra={"enum": list(IMAGE_FORMATS)})]


@router.get(
    "/bakes/{bake_id}/previews/{k}.png",
    tags=["outputs"],
    summary="Preview image k (one per camera), of one view, PNG or EXR",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}, "image/x-exr": {}}}, 422: {"model": ErrorBody},
               **_FILE_RESPONSES},
)
def get_preview(bake_id: BakeId, k: Annotated[int, PathParam(ge=0, le=10_000)], ctx: Ctx, owner: Owner,
                view: PreviewView = "lit", format: PreviewFormat = "png") -> FileResponse:
    if view not in VIEWS:
        raise ApiError(422, "bad_view", f"view {view!r} is not one of {', '.join(VIEWS)}")
    if format not in IMAGE_FORMATS:
        raise ApiError(422, "bad_format", f"format {format!r} is not one of {', '.join(IMAGE_FORMATS)}")
    return _output_file(ctx, bake_id, owner, preview_file_name(k, view, format))


@router.post(
    "/bakes/{bake_id}/sample",
    response_model=SampleResponse,
    tags=["outputs"],
    summary="Irradiance at world points with normals, from the baked probes",
    responses={**_FILE_RESPONSES, 400: {"model": ErrorBody}, 413: {"model": ErrorBody}, 501: {"model": ErrorBody}},
    openapi_extra=sample_request_openapi(),
)
async def sample_bake(bake_id: BakeId, request: Request, ctx: Ctx, owner: Owner) -> SampleResponse:
    # the body is counted while it arrives (too many points: 413 before it is parsed), then parsed
    # by pydantic's JSON parser straight into the model
    body = await read_sample_request(request, ctx.settings.max_sample_points, ctx.settings.max_json_bytes)
    return await run_in_threadpool(_sample, ctx, bake_id, owner, body)


def _sample(ctx: ServiceContext, bake_id: str, owner: str, body: SampleRequest) -> SampleResponse:
    rec = _bake_for(ctx, bake_id, owner)
    if rec.status != "succeeded":
        raise ApiError(409, "not_ready", f"bake {bake_id} is {rec.status}; sampling needs a succeeded bake")
    if not body.points:
        return SampleResponse(irradiance=[])
    try:
        from renderer.sampling import sample_irradiance
    except ImportError as exc:
        raise ApiError(501, "not_available", f"sampling is not available in this build ({exc})") from None
    import numpy as np

    points = np.asarray(body.points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(body.normals, dtype=np.float64).reshape(-1, 3)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    try:
        # the numpy twin of the sampling shader: requests never touch GL (the worker owns the context)
        irradiance = sample_irradiance(_output_dir(ctx, rec), points, normals, use_gpu=False)
    except (ValueError, FileNotFoundError) as exc:
        raise ApiError(422, "sample_invalid", str(exc)) from None
    values = np.nan_to_num(np.asarray(irradiance, dtype=np.float64).reshape(-1, 3), nan=0.0, posinf=0.0, neginf=0.0)
    return SampleResponse(irradiance=values.tolist())
