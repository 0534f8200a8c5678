"""The v1 HTTP API (CONTRACT.md's table): one router gathering the per-resource routers in
service/routes/ (scenes, bakes, outputs). Routes only read and write job records; workers bake.
The bake logic itself (planning, cache, queue limit, cancel) is in service.bakes, with no HTTP in it.

Names that callers imported from here before the split stay importable.
"""

from __future__ import annotations

from fastapi import APIRouter

from service.bakes import bake_public, cache_key, plan_bake  # noqa: F401  (re-exported)
from service.context import BakeId, Ctx, Owner, ServiceContext, get_ctx, get_owner  # noqa: F401
from service.models import ErrorBody
from service.routes import bakes, outputs, scenes

router = APIRouter(responses={401: {"model": ErrorBody}, 422: {"model": ErrorBody}})
router.include_router(scenes.router)
router.include_router(bakes.router)
router.include_router(outputs.router)
