"""Probe volumes (oriented boxes) and their lattices.

A volume spec is CONTRACT.md's JSON object: an AABB (`min`, `max`) or an oriented box
(`center`, `half_extents`, optional `rotation` quaternion x y z w), with `resolution`
(probes per axis, >= 2) or `spacing` (metres). Probes lie on a lattice from one corner
of the box to the other, x fastest, then y, then z (CONTRACT.md's `v{i}_grid_positions`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


class VolumeError(ValueError):
    """A volume spec that cannot be baked; the message names the field. `code`: volume_invalid, or
    too_many_probes past a probe limit (the service reports it as such)."""

    def __init__(self, message: str, code: str = "volume_invalid") -> None:
        super().__init__(message)
        self.code = code


@dataclass
class ProbeVolume:
    """center, half_extents : (3,) float64; rotation : (3, 3) local -> world;
    resolution : (3,) int (probes per axis)."""

    name: str
    center: np.ndarray
    half_extents: np.ndarray
    rotation: np.ndarray
    resolution: np.ndarray
    priority: float = 0.0
    blend_distance: float = 0.0
    quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    @property
    def probe_count(self) -> int:
        return int(np.prod(self.resolution))

    @property
    def cell_size(self) -> np.ndarray:
        """(3,) spacing between neighbouring probes along the local axes."""
        return 2.0 * self.half_extents / np.maximum(self.resolution - 1, 1)

    def grid_positions(self) -> np.ndarray:
        """(N, 3) float64 world lattice points, x fastest, then y, then z."""
        axes = [np.linspace(-h, h, int(n)) for h, n in zip(self.half_extents, self.resolution, strict=True)]
        z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        local = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
        return local @ self.rotation.T + self.center

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world -> (N, 3) box-local coordinates (rotation undone, centred)."""
        return (np.asarray(points, float) - self.center) @ self.rotation

    def spec(self) -> dict:
        """The normalised JSON spec (oriented-box form)."""
        return {
            "name": self.name, "center": self.center.tolist(), "half_extents": self.half_extents.tolist(),
            "rotation": list(self.quaternion), "resolution": self.resolution.tolist(),
            "priority": self.priority, "blend_distance": self.blend_distance,
        }


def quaternion_matrix(q) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> (3, 3) rotation matrix."""
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _vector(spec: dict, key: str, name: str, length: int = 3) -> np.ndarray:
    value = spec[key]
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise VolumeError(f"volume {name!r}: {key} must be a list of {length} numbers") from None
    if arr.shape != (length,):
        raise VolumeError(f"volume {name!r}: {key} must be a list of {length} numbers, got {value!r}")
    if not np.isfinite(arr).all():
        raise VolumeError(f"volume {name!r}: {key} holds a non-finite number")
    return arr


def parse_volume(spec: dict, index: int = 0, max_probes: int = 1_000_000) -> ProbeVolume:
    """Validate one CONTRACT.md volume spec -> ProbeVolume (raises VolumeError)."""
    if not isinstance(spec, dict):
        raise VolumeError(f"volume {index}: must be a JSON object")
    name = str(spec.get("name", f"volume{index}"))
    if "min" in spec or "max" in spec:
        if "min" not in spec or "max" not in spec:
            raise VolumeError(f"volume {name!r}: an AABB needs both min and max")
        lo, hi = _vector(spec, "min", name), _vector(spec, "max", name)
        if not (hi > lo).all():
            raise VolumeError(f"volume {name!r}: min must be smaller than max on every axis")
        center, half = (lo + hi) / 2, (hi - lo) / 2
    elif "center" in spec and "half_extents" in spec:
        center, half = _vector(spec, "center", name), _vector(spec, "half_extents", name)
        if not (half > 0).all():
            raise VolumeError(f"volume {name!r}: half_extents must be positive")
    else:
        raise VolumeError(f"volume {name!r}: give either min and max, or center and half_extents")
    quat = (0.0, 0.0, 0.0, 1.0)
    if spec.get("rotation") is not None:
        q = _vector(spec, "rotation", name, 4)
        norm = np.linalg.norm(q)
        if norm < 1e-8:
            raise VolumeError(f"volume {name!r}: rotation quaternion has zero length")
        qx, qy, qz, qw = (float(v) for v in q / norm)
        quat = (qx, qy, qz, qw)
    if spec.get("resolution") is not None:
        res = spec["resolution"]
        if (not isinstance(res, list | tuple) or len(res) != 3
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in res)):
            raise VolumeError(f"volume {name!r}: resolution must be a list of 3 integers")
        resolution = np.array(res, dtype=np.int64)
        if (resolution < 2).any():
            raise VolumeError(f"volume {name!r}: resolution must be at least 2 on every axis")
    elif spec.get("spacing") is not None:
        spacing = spec["spacing"]
        if not isinstance(spacing, int | float) or isinstance(spacing, bool) or not math.isfinite(spacing) \
                or spacing <= 0:
            raise VolumeError(f"volume {name!r}: spacing must be a positive number of metres")
        with np.errstate(over="ignore"):
            count = np.floor(2 * half / spacing + 1e-9) + 1
        if not np.isfinite(count).all() or count.max() > max_probes:
            raise VolumeError(f"volume {name!r}: spacing {spacing} gives too many probes", "too_many_probes")
        resolution = np.maximum(count, 2).astype(np.int64)
    else:
        raise VolumeError(f"volume {name!r}: give either resolution or spacing")
    if int(np.prod(resolution.astype(float))) > max_probes:
        raise VolumeError(f"volume {name!r}: {int(np.prod(resolution))} probes exceed the limit of {max_probes}",
                          "too_many_probes")
    priority = float(spec.get("priority", 0.0) or 0.0)
    blend = float(spec.get("blend_distance", 0.0) or 0.0)
    if not math.isfinite(priority) or not math.isfinite(blend) or blend < 0:
        raise VolumeError(f"volume {name!r}: priority and blend_distance must be finite (blend >= 0)")
    return ProbeVolume(name, center, half, quaternion_matrix(quat), resolution, priority, blend, quat)


def parse_volumes(specs, bounds: np.ndarray, auto_probes_per_axis: int = 8,
                  max_probes: int = 1_000_000) -> list[ProbeVolume]:
    """A list of specs, or "auto" resolved from the bounds (2, 3) alone: one volume fitted
    inside them with `auto_probes_per_axis` probes along the longest axis, the lattice inset by
    half a cell (renderer/auto_volumes.py `bounds_volume`). The bake resolves "auto" from the
    geometry instead (`auto_volume_specs`: a lattice per enclosed space plus this one)."""
    from .auto_volumes import bounds_volume

    if isinstance(specs, str):
        if specs != "auto":
            raise VolumeError(f"volumes must be a list of volume specs or \"auto\", got {specs!r}")
        lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
        if not ((hi - lo).max() > 0):
            raise VolumeError("auto volume: the scene has no extent (no geometry)")
        return [parse_volume(bounds_volume(bounds, auto_probes_per_axis), 0, max_probes)]
    if not isinstance(specs, list | tuple) or not specs:
        raise VolumeError("volumes must be a non-empty list of volume specs, or \"auto\"")
    volumes = [parse_volume(s, i, max_probes) for i, s in enumerate(specs)]
    total = sum(v.probe_count for v in volumes)
    if total > max_probes:
        raise VolumeError(f"{total} probes in all exceed the limit of {max_probes} per bake", "too_many_probes")
    return volumes
