"""A finished bake's outputs: manifest.json, probes.bin, probes.npz, stats.json, preview images,
and irradiance sampled at points (numpy twin of the shader: requests never touch GL)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from renderer.preview.views import IMAGE_FORMATS, VIEWS, preview_file_name
from service import bakes
from service.context import FILE_RESPONSES, BakeId, Ctx, Owner, ServiceContext
from service.errors import ApiError
from service.limits import read_sample_request, sample_request_openapi
from service.models import BakeStatus, ErrorBody, SampleRequest, SampleResponse

router = APIRouter(prefix="/v1", tags=["outputs"])

_MEDIA_TYPES = {".json": "application/json", ".png": "image/png", ".exr": "image/x-exr"}


def _output_file(ctx: ServiceContext, bake_id: str, owner: str, name: str) -> FileResponse:
    """A finished bake's output file; binary ones download under a name that keeps the bake id."""
    path = bakes.finished_output(ctx, bake_id, owner, name)
    media = _MEDIA_TYPES.get(path.suffix)
    if media is not None:
        return FileResponse(path, media_type=media)
    return FileResponse(path, media_type="application/octet-stream", filename=f"{bake_id}-{name}")


def _output_route(name: str, summary: str) -> None:
    """GET /v1/bakes/{id}/NAME, one route (and one OpenAPI entry) per output file."""
    def get_output(bake_id: BakeId, ctx: Ctx, owner: Owner) -> FileResponse:
        return _output_file(ctx, bake_id, owner, name)

    get_output.__name__ = "get_" + name.replace(".", "_")
    router.get(f"/bakes/{{bake_id}}/{name}", summary=summary, response_class=FileResponse,
               responses=FILE_RESPONSES)(get_output)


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
    summary="Preview image k (one per camera), of one view, PNG or EXR",
    response_class=FileResponse,
    responses={200: {"content": {"image/png": {}, "image/x-exr": {}}}, 422: {"model": ErrorBody},
               **FILE_RESPONSES},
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
    summary="Irradiance at world points with normals, from the baked probes",
    responses={**FILE_RESPONSES, 400: {"model": ErrorBody}, 413: {"model": ErrorBody}, 501: {"model": ErrorBody}},
    openapi_extra=sample_request_openapi(),
)
async def sample_bake(bake_id: BakeId, request: Request, ctx: Ctx, owner: Owner) -> SampleResponse:
    # the body is counted while it arrives (too many points: 413 before it is parsed), then parsed
    # by pydantic's JSON parser straight into the model
    body = await read_sample_request(request, ctx.settings.max_sample_points, ctx.settings.max_json_bytes)
    return await run_in_threadpool(_sample, ctx, bake_id, owner, body)


def _sample(ctx: ServiceContext, bake_id: str, owner: str, body: SampleRequest) -> SampleResponse:
    rec = bakes.bake_for(ctx, bake_id, owner)
    if rec.status != BakeStatus.succeeded:
        raise ApiError(409, "not_ready", f"bake {bake_id} is {rec.status}; sampling needs a succeeded bake")
    if not body.points:
        return SampleResponse(irradiance=[])
    import numpy as np

    from renderer.sampling import sample_irradiance

    points = np.asarray(body.points, dtype=np.float64).reshape(-1, 3)
    normals = np.asarray(body.normals, dtype=np.float64).reshape(-1, 3)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    try:
        # the numpy twin of the sampling shader: requests never touch GL (the worker owns the context)
        irradiance = sample_irradiance(ctx.storage.bake_dir(rec.output_id), points, normals, use_gpu=False)
    except (ValueError, FileNotFoundError) as exc:
        raise ApiError(422, "sample_invalid", str(exc)) from None
    values = np.nan_to_num(np.asarray(irradiance, dtype=np.float64).reshape(-1, 3), nan=0.0, posinf=0.0, neginf=0.0)
    return SampleResponse(irradiance=values.tolist())
