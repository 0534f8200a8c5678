"""A bounding-volume hierarchy for GPU ray queries, built in numpy.

Design note: triangles are sorted by the Morton code of their centroids and grouped
into leaves of LEAF_SIZE; the tree over the leaves is a complete binary tree in heap
layout (node i has children 2i+1 and 2i+2; padding nodes hold empty bounds that no ray
enters), so no pointers are stored and the build is a few vectorised reductions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LEAF_SIZE = 4


@dataclass
class Bvh:
    """node_bounds : (N, 2, 4) float32, min xyz / max xyz per heap node (w unused).
    leaf_triangles : (L * LEAF_SIZE, 3, 4) float32: v0, e1 = v1 - v0, e2 = v2 - v0 per slot,
        w of v0 holds the original triangle index as a float value (exact below 2^24), -1 for padding.
    leaf_count : L, a power of two."""

    node_bounds: np.ndarray
    leaf_triangles: np.ndarray
    leaf_count: int

    @property
    def depth(self) -> int:
        return int(np.log2(self.leaf_count)) + 1


def _morton_codes(points: np.ndarray) -> np.ndarray:
    """(N, 3) points in [0, 1] -> (N,) uint64 30-bit Morton codes."""
    q = np.clip((points * 1023.0).astype(np.int64), 0, 1023).astype(np.uint64)

    def spread(v: np.ndarray) -> np.ndarray:
        v = (v | (v << np.uint64(16))) & np.uint64(0x030000FF)
        v = (v | (v << np.uint64(8))) & np.uint64(0x0300F00F)
        v = (v | (v << np.uint64(4))) & np.uint64(0x030C30C3)
        v = (v | (v << np.uint64(2))) & np.uint64(0x09249249)
        return v

    return (spread(q[:, 0]) << np.uint64(2)) | (spread(q[:, 1]) << np.uint64(1)) | spread(q[:, 2])


def build_bvh(triangles: np.ndarray) -> Bvh:
    """triangles : (T, 3, 3) float -> Bvh. Degenerate triangles are kept (rays miss them)."""
    tris = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    t_count = len(tris)
    leaf_count = 1
    while leaf_count * LEAF_SIZE < max(t_count, 1):
        leaf_count *= 2
    slots = leaf_count * LEAF_SIZE

    if t_count:
        lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
        extent = np.where(hi - lo > 0, hi - lo, 1.0)
        order = np.argsort(_morton_codes((tris.mean(axis=1) - lo) / extent), kind="stable")
    else:
        order = np.zeros(0, dtype=np.int64)

    # Spread triangles over the leaves evenly so that padding is spread too.
    slot_of = (np.arange(t_count) * slots) // max(t_count, 1)
    leaf_tris = np.zeros((slots, 3, 4), dtype=np.float32)
    leaf_tris[:, 0, 3] = -1.0
    sorted_tris = tris[order]
    leaf_tris[slot_of, 0, :3] = sorted_tris[:, 0]
    leaf_tris[slot_of, 1, :3] = sorted_tris[:, 1] - sorted_tris[:, 0]
    leaf_tris[slot_of, 2, :3] = sorted_tris[:, 2] - sorted_tris[:, 0]
    leaf_tris[slot_of, 0, 3] = order.astype(np.float32)
    if t_count >= 2**24:
        raise ValueError("too many triangles for float-encoded indices")

    # Leaf bounds from the original (float64) positions, padded outward by one ulp-ish.
    slot_min = np.full((slots, 3), np.inf)
    slot_max = np.full((slots, 3), -np.inf)
    slot_min[slot_of] = sorted_tris.min(axis=1)
    slot_max[slot_of] = sorted_tris.max(axis=1)
    level_min = slot_min.reshape(leaf_count, LEAF_SIZE, 3).min(axis=1)
    level_max = slot_max.reshape(leaf_count, LEAF_SIZE, 3).max(axis=1)

    node_count = 2 * leaf_count - 1
    bounds = np.zeros((node_count, 2, 4), dtype=np.float64)
    start = leaf_count - 1
    while True:
        pad = 1e-6 * np.maximum(np.abs(level_min), np.abs(level_max)).max(axis=1, keepdims=True)
        pad = np.where(np.isfinite(pad), pad + 1e-30, 0.0)
        bounds[start:start + len(level_min), 0, :3] = level_min - pad
        bounds[start:start + len(level_min), 1, :3] = level_max + pad
        if len(level_min) == 1:
            break
        level_min = np.minimum(level_min[0::2], level_min[1::2])
        level_max = np.maximum(level_max[0::2], level_max[1::2])
        start = (start - 1) // 2
    # Empty nodes: min = +big, max = -big (float32-safe), so slab tests always fail.
    empty = ~np.isfinite(bounds[:, 0, :3]).all(axis=1)
    bounds[empty, 0, :3] = 3e38
    bounds[empty, 1, :3] = -3e38
    return Bvh(bounds.astype(np.float32), leaf_tris, leaf_count)
