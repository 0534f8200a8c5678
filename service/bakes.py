"""Bakes as the service sees them, with no HTTP in it: planning a request (validated as the renderer
will read it), its cache key, the cache (per owner), the queue limits (the service's and each
owner's), cancel, and the public view of a record.

Errors are `BakeError`s with a code and a message a person can act on; `service.errors` maps each
kind to its HTTP status (the routers never decide it).
"""

from __future__ import annotations

import hashlib
import json
import math
import statistics
import time
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from service.context import ServiceContext
from service.errors import Conflict, Invalid, NotFound, QueueFull
from service.limits import check_bake_memory
from service.models import BakeCreate, BakeLinks, BakePublic, BakeStatus, ErrorInfo, RelightCreate
from service.tables import BakeRecord, SceneRecord


def _ts(t: float | None) -> datetime | None:
    return None if t is None else datetime.fromtimestamp(t, UTC)


def bake_public(rec: BakeRecord, cached: bool | None = None) -> BakePublic:
    """The public view of a bake record (GET /v1/bakes/{id})."""
    request = rec.request or {}
    base = f"/v1/bakes/{rec.id}"
    cameras = request.get("cameras") or []
    error = ErrorInfo(code=rec.error_code, message=rec.error_message or rec.error_code) if rec.error_code else None
    status = BakeStatus(rec.status)
    return BakePublic(
        id=rec.id,
        scene_id=rec.scene_id,
        status=status,
        progress=float(rec.progress or 0.0),
        stage=rec.stage,
        error=error,
        stats=rec.stats if status == BakeStatus.succeeded else None,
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


def scene_for(ctx: ServiceContext, scene_id: str, owner: str) -> SceneRecord:
    rec = ctx.store.get_scene(scene_id)
    if rec is None or not ctx.store.scene_owned(scene_id, owner):
        raise NotFound("scene_not_found", f"no scene with id {scene_id!r} (upload it with POST /v1/scenes)")
    return rec


def bake_for(ctx: ServiceContext, bake_id: str, owner: str) -> BakeRecord:
    rec = ctx.store.get_bake(bake_id)
    if rec is None or rec.owner != owner:
        raise NotFound("not_found", f"no bake with id {bake_id!r}")
    return rec


def check_environment_image(plan: dict[str, Any], scene_file: Path) -> None:
    """settings.environment {"image": NAME}: NAME must be a readable equirect .hdr / .exr in the
    uploaded bundle, beside the scene's .gltf (Invalid environment_invalid naming it, before queueing)."""
    env = (plan.get("settings") or {}).get("environment")
    if not isinstance(env, dict) or "image" not in env:
        return
    from renderer.environment import EnvironmentImageError, read_environment_image

    base = scene_file.parent.resolve()
    path = (base / env["image"]).resolve()
    try:
        path.relative_to(base)
        read_environment_image(path, env["image"])
    except ValueError as exc:
        if not isinstance(exc, EnvironmentImageError):
            exc = EnvironmentImageError(f"environment image {env['image']}: outside the scene's folder")
        raise Invalid("environment_invalid",
                      f"{exc} (upload the scene as a zip holding the .gltf and the image)") from None


def plan_bake(request: dict[str, Any], bounds: Any, max_probes: int) -> dict[str, Any]:
    """Validate a bake request as the renderer will read it (Invalid on a bad setting or volume, or
    too many probes) and return its normalised form, which the cache key hashes: settings resolved
    against the preset, volumes as the renderer's oriented boxes ("auto" fitted to the bounds)."""
    import numpy as np

    from renderer.settings import BakeSettings
    from renderer.volumes import VolumeError, parse_volumes

    volumes = request["volumes"]
    try:
        resolved = BakeSettings.from_preset(request["preset"], request["settings"])
    except ValueError as exc:
        raise Invalid("settings_invalid", f"settings: {exc}") from None
    try:
        parsed = parse_volumes(volumes, np.asarray(bounds, dtype=np.float64), resolved.auto_probes_per_axis, max_probes)
    except VolumeError as exc:
        raise Invalid(exc.code, str(exc)) from None
    if volumes == "auto":
        # the worker fits "auto" to the geometry (renderer/auto_volumes.py): the bounds lattice
        # plus the enclosures' and their detail lattices' caps; the key stays "auto"
        from renderer.auto_volumes import auto_probe_bound

        most = auto_probe_bound(parsed[0].probe_count, resolved.auto_probes_per_axis, resolved.auto_detail)
        if most > max_probes:
            raise Invalid("too_many_probes", f"auto volumes may ask for up to {most} probes; the limit is {max_probes}")
        return {**request, "volumes": "auto", "settings": resolved.as_dict()}
    return {
        **request,
        "volumes": [v.spec() for v in parsed],
        "settings": resolved.as_dict(),
    }


@dataclass
class Submitted:
    """The outcome of `submit_bake`: the record and how it came about."""

    record: BakeRecord
    outcome: str  # "cached" (a finished bake, no work), "active" (the same request in flight), "queued"


def submit_bake(ctx: ServiceContext, body: BakeCreate, owner: str) -> Submitted:
    """Plan a bake, answer it from the caller's cache when an identical one of theirs succeeded, join
    an identical one in flight, or queue a new one (QueueFull past the owner's or the service's limit)."""
    settings = ctx.settings
    scene = scene_for(ctx, body.scene_id, owner)
    if body.volumes != "auto" and len(body.volumes) > settings.max_volumes_per_bake:
        raise Invalid("too_many_volumes", f"{len(body.volumes)} volumes; the limit is {settings.max_volumes_per_bake}")
    if len(body.cameras) > settings.max_cameras:
        raise Invalid("too_many_cameras", f"{len(body.cameras)} cameras; the limit is {settings.max_cameras}")
    request = {
        "volumes": body.volume_specs(),
        "preset": body.preset,
        "settings": body.settings_dict(),
        "cameras": body.camera_specs(),
    }
    plan = plan_bake(request, scene.summary.get("bounds"), settings.max_probes_per_bake)
    return _queue_bake(ctx, owner, scene, request, plan)


def submit_relight(ctx: ServiceContext, bake_id: str, body: RelightCreate, owner: str) -> Submitted:
    """A bake of `body.scene_id` (the earlier bake's geometry with other lights, emission or sky)
    that reuses the earlier bake's geometry-only state (renderer/relight.py); it shares the cache
    key of the equivalent full bake. Conflict while the earlier bake is unfinished or kept no state,
    Invalid for a setting that changes geometry-derived state."""
    from renderer.relight import LIGHT_ONLY_SETTINGS

    earlier = bake_for(ctx, bake_id, owner)
    if earlier.status != BakeStatus.succeeded:
        raise Conflict("bake_not_finished", f"bake {bake_id} is {earlier.status}; relight a succeeded bake")
    if not (ctx.storage.bake_dir(earlier.output_id) / "transport_state.npz").is_file():
        raise Conflict("no_transport_state", f"bake {bake_id} kept no transport state "
                       "(keep_transport_state false, or an older version): bake again instead")
    scene = scene_for(ctx, body.scene_id, owner)
    if len(body.cameras) > ctx.settings.max_cameras:
        raise Invalid("too_many_cameras", f"{len(body.cameras)} cameras; the limit is {ctx.settings.max_cameras}")
    before = earlier.request or {}
    overrides = body.settings_dict()
    geometric = sorted(k for k, v in overrides.items()
                       if k not in LIGHT_ONLY_SETTINGS and (before.get("settings") or {}).get(k) != v)
    if geometric:
        raise Invalid("relight_settings", f"settings {', '.join(geometric)} change geometry-derived state; a "
                      f"relight may change only {', '.join(LIGHT_ONLY_SETTINGS)}")
    request = {"volumes": before.get("volumes", "auto"), "preset": before.get("preset", "default"),
               "settings": {**(before.get("settings") or {}), **overrides}, "cameras": body.camera_specs()}
    plan = plan_bake(request, scene.summary.get("bounds"), ctx.settings.max_probes_per_bake)
    return _queue_bake(ctx, owner, scene, {**request, "relight_of": earlier.output_id}, plan)


def _queue_bake(ctx: ServiceContext, owner: str, scene, request: dict[str, Any], plan: dict[str, Any]) -> Submitted:
    """The caller's cache hit, the same request in flight, or a new queued bake."""
    settings = ctx.settings
    check_environment_image(plan, ctx.storage.scene_file(scene.id, scene.entry))
    if isinstance(plan.get("settings"), dict) and "cube_resolution" in plan["settings"]:  # the renderer resolved it
        check_bake_memory(plan, scene.summary, settings.max_bake_memory)
    key = cache_key(scene.id, plan, ctx.renderer_version())

    # the cache is per owner: another key's identical bake is baked again for this one, so that
    # neither the answer nor its timing tells one owner what another baked (#13)
    hits = [h for h in ctx.store.find_succeeded(key, owner) if ctx.storage.bake_complete(h.output_id)]
    if hits:
        return Submitted(hits[0], "cached")

    active = ctx.store.find_active(key, owner)
    if active is not None:  # the same request is already queued or running: no second bake
        return Submitted(active, "active")

    queued = ctx.store.count_by_status().get(BakeStatus.queued, 0)
    if queued >= settings.max_queued_bakes:
        retry = retry_after_s(ctx)
        raise QueueFull(
            "queue_full",
            f"{queued} bakes are queued (limit {settings.max_queued_bakes}); retry in about {retry} s",
            retry,
        )
    per_owner = settings.max_queued_per_owner
    if per_owner is not None and (mine := ctx.store.count_queued(owner)) >= per_owner:
        retry = retry_after_s(ctx)
        raise QueueFull(
            "queue_full",
            f"{mine} of your bakes are queued (limit {per_owner} per API key); retry in about {retry} s",
            retry,
        )
    now = time.time()
    bake_id = uuid.uuid4().hex
    rec = BakeRecord(
        id=bake_id, owner=owner, scene_id=scene.id, cache_key=key, request=request, status=BakeStatus.queued,
        progress=0.0, stage="queued", output_id=bake_id, cached=False, attempts=0, created_at=now, updated_at=now,
    )
    ctx.store.add_bake(rec)
    if ctx.dispatcher is not None:
        ctx.dispatcher.submit(bake_id)
    return Submitted(rec, "queued")


def retry_after_s(ctx: ServiceContext) -> int:
    """The expected wait for a queue slot: the median recent bake time over the worker count."""
    durations = ctx.store.recent_durations()
    typical = statistics.median(durations) if durations else 10.0
    workers = max(1, ctx.settings.workers)
    return int(min(600, max(1, math.ceil(typical / workers))))


def cancel_bake(ctx: ServiceContext, bake_id: str, owner: str) -> tuple[BakeRecord, bool]:
    """Cancel a queued bake at once, a running one at its worker's next batch. Returns the record and
    whether the bake is still running (stopping). Conflict when it already finished."""
    rec = bake_for(ctx, bake_id, owner)
    if rec.status in (BakeStatus.succeeded, BakeStatus.failed):
        raise Conflict("already_finished", f"bake {bake_id} already {rec.status}; there is nothing to cancel")
    if rec.status == BakeStatus.canceled:
        return rec, False
    status = ctx.store.request_cancel(bake_id)
    if ctx.dispatcher is not None:
        ctx.dispatcher.cancel(bake_id)
    rec = bake_for(ctx, bake_id, owner)
    if status in (BakeStatus.succeeded, BakeStatus.failed):
        raise Conflict("already_finished", f"bake {bake_id} already {status}; there is nothing to cancel")
    return rec, status == BakeStatus.running


def finished_output(ctx: ServiceContext, bake_id: str, owner: str, name: str):
    """The path of a succeeded bake's output file (Conflict before it succeeded, NotFound when missing)."""
    rec = bake_for(ctx, bake_id, owner)
    if rec.status != BakeStatus.succeeded:
        raise Conflict("not_ready", f"bake {bake_id} is {rec.status}; its outputs exist once it succeeded")
    path = ctx.storage.bake_dir(rec.output_id) / name
    if not path.is_file():
        raise NotFound("output_missing", f"bake {bake_id} has no {name}")
    return path
