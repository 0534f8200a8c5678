"""The v1 HTTP API (CONTRACT.md's table): one router gathering the per-resource routers in
service/routes/ (scenes, bakes, outputs). Routes only read and write job records; workers bake.
The bake logic itself (planning, cache, queue limit, cancel) is in service.bakes, with no HTTP in it.

Names that callers imported from here before the split stay importable.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter

from service.bakes import bake_for, bake_public, cache_key, finished_output, plan_bake, scene_for  # noqa: F401
from service.context import BakeId, Ctx, Owner, ServiceContext, get_ctx, get_owner  # noqa: F401
from service.models import ErrorBody
from service.routes import bakes, outputs, scenes


def _output_dir(ctx: ServiceContext, rec) -> Path:
    """A bake record's output folder on the shared storage (for routers added beside these)."""
    return ctx.storage.bake_dir(rec.output_id)


# the names service.routes_viewer imported before the split (they raise service.bakes errors, which
# the app answers with the same 404 / 409 bodies)
_bake_for = bake_for
_scene_for = scene_for
_finished_output = finished_output

router = APIRouter(responses={401: {"model": ErrorBody}, 422: {"model": ErrorBody}})
router.include_router(scenes.router)
router.include_router(bakes.router)
router.include_router(outputs.router)
