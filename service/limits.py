"""Checks of a planned bake against the service's budgets that need the renderer's models.

`check_bake_memory` estimates the bake's peak memory (renderer.memory) from the scene's summary
and the planned request before anything is queued: 413 `bake_memory` past
PROBEBAKE_MAX_BAKE_MEMORY, with the term that dominates named. The worker checks again once
the surface cache's real size is known.
"""

from __future__ import annotations

from typing import Any

from service.errors import ApiError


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
    """The estimated peak bytes of a planned bake (`plan_bake`'s normalised request); ApiError 413
    when it passes `limit`."""
    from renderer.memory import BakeTooLarge, estimate_bake_memory
    from renderer.memory import check_bake_memory as check
    from renderer.settings import BakeSettings

    s = BakeSettings.model_validate(plan["settings"])
    probes = planned_probe_count(plan, summary.get("bounds"))
    estimate = estimate_bake_memory(int(summary.get("triangles", 0)), probes, s, len(plan.get("cameras") or []))
    try:
        check(estimate, limit)
    except BakeTooLarge as exc:
        raise ApiError(413, "bake_memory", str(exc)) from None
    return estimate.bytes
