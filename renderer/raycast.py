"""GPU ray queries (compute shader over the BVH of renderer/bvh.py).

`RayCaster.trace` is the one place rays meet geometry: probe classification, the
surface cache's gather and its shadow rays all call it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bvh import build_bvh
from .gpu import GpuContext

_CHUNK = 1 << 20
_LOCAL_SIZE = 64


@dataclass
class RayHits:
    """triangle : (N,) int64, -1 for a miss. back : (N,) bool, hit the back face by winding.
    t : (N,) float32 distance along the (unit) direction; u, v : (N,) barycentrics of v1, v2."""

    triangle: np.ndarray
    back: np.ndarray
    t: np.ndarray
    u: np.ndarray
    v: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.triangle >= 0


class RayCaster:
    """Holds the scene's BVH on the GPU of a GpuContext."""

    def __init__(self, gpu: GpuContext, triangles: np.ndarray) -> None:
        self.gpu = gpu
        bvh = build_bvh(triangles)
        self.leaf_count = bvh.leaf_count
        self.nodes = gpu.buffer(np.ascontiguousarray(bvh.node_bounds))
        self.tris = gpu.buffer(np.ascontiguousarray(bvh.leaf_triangles))
        self.rays = gpu.buffer(reserve=_CHUNK * 32)
        self.hits = gpu.buffer(reserve=_CHUNK * 16)
        self.rays_traced = 0

    def trace(self, origins: np.ndarray, directions: np.ndarray, t_min: float | np.ndarray = 0.0,
              t_max: float | np.ndarray = 3e38, any_hit: bool = False) -> RayHits:
        """origins, directions : (N, 3); directions need not be unit (t is then in their units)."""
        origins = np.asarray(origins, np.float32).reshape(-1, 3)
        directions = np.asarray(directions, np.float32).reshape(-1, 3)
        n = len(origins)
        t_min = np.broadcast_to(np.asarray(t_min, np.float32), (n,))
        t_max = np.broadcast_to(np.asarray(t_max, np.float32), (n,))
        out = np.empty((n, 4), np.float32)
        program = self.gpu.compute("raycast.comp", ANY_HIT=int(any_hit))
        program["bvh_leaf_count"] = self.leaf_count
        self.nodes.bind_to_storage_buffer(0)
        self.tris.bind_to_storage_buffer(1)
        self.rays.bind_to_storage_buffer(2)
        self.hits.bind_to_storage_buffer(3)
        for start in range(0, n, _CHUNK):
            stop = min(n, start + _CHUNK)
            packed = np.empty((stop - start, 8), np.float32)
            packed[:, 0:3] = origins[start:stop]
            packed[:, 3] = t_min[start:stop]
            packed[:, 4:7] = directions[start:stop]
            packed[:, 7] = t_max[start:stop]
            self.rays.write(packed)
            program["ray_count"] = stop - start
            program.run(group_x=(stop - start + _LOCAL_SIZE - 1) // _LOCAL_SIZE)
            out[start:stop] = np.frombuffer(self.hits.read(size=(stop - start) * 16), np.float32).reshape(-1, 4)
        self.rays_traced += n
        code = out[:, 0].astype(np.int64)
        back = code <= -2
        triangle = np.where(back, -2 - code, code)
        return RayHits(triangle, back, out[:, 1], out[:, 2], out[:, 3])
