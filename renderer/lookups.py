"""Kept cache lookups: what a texel's (or sub-texel sample's) radiance is made of (issue 12).

A capture texel shows the surface cache's radiance at its hit, interpolated from three cache
points (include/surface_cache.glsl `surface_weights`, the numpy twin `SurfaceCache.lookup`):
radiance = sum_j w_j X[p_j], the albedo with the same weights. The capture writes these lookups
beside the hit records a bake keeps for a relight (capture.frag's two extra targets, capture_rays.comp
with LOOKUP_OUT), so that the relight's numpy reshade (renderer/reshade.py) is one sparse product
(`lookup_matrix` @ [X, albedo]) instead of a lookup per texel. One record is LOOKUP_WIDTH float32:
[p_0, p_1, p_2 (int32 bits), w_0, w_1, w_2]; a miss or a black side is all zeros.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

# a texel's (or sub-texel sample's) kept cache lookup: float32 [point 0, 1, 2 (int32 bits), weight 0, 1, 2]
LOOKUP_WIDTH = 6
LOOKUP_BYTES = 4 * LOOKUP_WIDTH
MAX_LOOKUP_POINTS = 1 << 24   # the rasterised capture writes the points as floats: exact below this


def pack_lookups(index: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """index (N, 3) cache points, weight (N, 3) -> (N, LOOKUP_WIDTH) float32 lookup records."""
    out = np.empty((len(index), LOOKUP_WIDTH), np.float32)
    out.view(np.int32)[:, :3] = index
    out[:, 3:] = weight
    return out


def gpu_lookups(raw: bytes, count: int) -> np.ndarray:
    """capture_rays.comp's LOOKUP_OUT buffer (count x {ivec4 points, vec4 weights}) -> (count,
    LOOKUP_WIDTH) lookup records."""
    data = np.frombuffer(raw, np.int32, count=8 * count).reshape(count, 8)
    out = np.empty((count, LOOKUP_WIDTH), np.float32)
    out.view(np.int32)[:, :3] = data[:, :3]
    out[:, 3:] = data[:, 4:7].view(np.float32)
    return out


def lookup_matrix(lookups: np.ndarray, points: int) -> sp.csr_matrix:
    """(N, LOOKUP_WIDTH) lookup records -> (N, points) CSR of their weights (3 entries a row)."""
    n = len(lookups)
    index = np.ascontiguousarray(lookups[:, :3]).view(np.int32).reshape(-1)
    if n and (int(index.min()) < 0 or int(index.max()) >= points):
        raise ValueError(f"lookup records name cache points outside [0, {points})")
    return sp.csr_matrix((lookups[:, 3:].reshape(-1), index, np.arange(0, 3 * n + 1, 3)), shape=(n, points))
