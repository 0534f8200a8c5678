"""Checks of a planned bake against the service's budgets that need the renderer's models.

`check_bake_memory` estimates the bake's peak memory (renderer.memory) from the scene's summary
and the planned request before anything is queued: 413 `bake_memory` past
PROBEBAKE_MAX_BAKE_MEMORY, with the term that dominates named. The worker checks again once
the surface cache's real size is known.
"""

from __future__ import annotations

from typing import Any

from service.errors import ApiError, TooLarge


def planned_probe_count(plan: dict[str, Any], bounds: Any) -> int:
    """Lattice points a planned bake may have (for "auto": the bounds lattice plus the most the
    enclosures may get)."""
    import numpy as np

    from renderer.auto_volumes import MAX_ENCLOSURE_PROBE_FACTOR
    from renderer.settings import BakeSettings
    from renderer.volumes import parse_volumes

    s = BakeSettings.model_validate(plan["settings"])
    volumes = parse_volumes(plan["volumes"], np.asarray(bounds, dtype=np.float64), s.auto_probes_per_axis,
                            max_probes=1 << 62)
    probes = sum(v.probe_count for v in volumes)
    if plan["volumes"] == "auto":
        probes += MAX_ENCLOSURE_PROBE_FACTOR * s.auto_probes_per_axis ** 3
    return int(probes)


def check_bake_memory(plan: dict[str, Any], summary: dict[str, Any], limit: int) -> int:
    """The estimated peak bytes of a planned bake (`plan_bake`'s normalised request); TooLarge
    `bake_memory` (413) when it passes `limit`."""
    from renderer.memory import BakeTooLarge, estimate_bake_memory
    from renderer.memory import check_bake_memory as check
    from renderer.settings import BakeSettings

    s = BakeSettings.model_validate(plan["settings"])
    probes = planned_probe_count(plan, summary.get("bounds"))
    estimate = estimate_bake_memory(int(summary.get("triangles", 0)), probes, s, len(plan.get("cameras") or []))
    try:
        check(estimate, limit)
    except BakeTooLarge as exc:
        raise TooLarge("bake_memory", str(exc)) from None
    return estimate.bytes


# ---- POST /v1/bakes/{id}/sample: bounded before it is materialised -------------------------------


async def read_sample_request(request: Any, max_points: int, max_bytes: int) -> Any:
    """The SampleRequest of a streamed body. While the body arrives its bytes are capped at
    `max_bytes` (also without a Content-Length) and its '[' counted: every point and normal
    is one, so a body that holds more than `max_points` of either is refused (413) before any
    JSON is parsed; then pydantic's JSON parser builds the model (422 on a bad body)."""
    from fastapi.exceptions import RequestValidationError
    from pydantic import ValidationError

    from service.models import SampleRequest

    parts, size, brackets = [], 0, 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > max_bytes:
            raise ApiError(413, "body_too_large", f"the request body is over the limit of {max_bytes} bytes")
        brackets += chunk.count(b"[")
        if brackets > 2 * max_points + 2:
            raise ApiError(413, "too_many_points", f"more than {max_points} points; the limit is {max_points}")
        parts.append(chunk)
    raw = b"".join(parts)
    try:
        body = SampleRequest.model_validate_json(raw)
    except ValidationError as exc:
        errors = [{**e, "loc": ("body", *e.get("loc", ()))} for e in exc.errors(include_url=False)]
        raise RequestValidationError(errors) from None
    if len(body.points) > max_points:
        raise ApiError(413, "too_many_points", f"{len(body.points)} points; the limit is {max_points}")
    return body


def sample_request_openapi() -> dict[str, Any]:
    """The OpenAPI request body of the sample route (the route reads the body itself)."""
    from service.models import SampleRequest

    schema = SampleRequest.model_json_schema()
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": schema}}}}
