"""Barycentric lattices on triangles: where the surface cache stores radiance.

A triangle with level k >= 1 holds (k + 1)(k + 2) / 2 lattice vertices (i, j), i + j <= k, at
barycentrics (u, v) = (i / k, j / k) (u weighs vertex 1, v vertex 2); values in between are
interpolated linearly over the sub-triangle that holds the point. Level 0 is one value for
the whole triangle (at its centroid). `shaders/include/surface_cache.glsl` is the GLSL twin.

The surface cache places its points at the lattice barycentrics shrunk towards the centroid by
LATTICE_SHRINK (`shrunk_uv`: ray origins off the edges); a lookup at a surface point maps it back
with `lattice_uv` first, so that each value is read where it was computed (issue 12: reading the
shrunk points' values at the unshrunk barycentrics stretched every triangle's light towards its
edges, a bias of +0.35% in band 0 on two_rooms that did not shrink with the cache's spacing).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

LATTICE_SHRINK = 0.005   # cache points sit this fraction inside their triangle (away from edges)


def shrunk_uv(u, v):
    """Barycentrics (u, v) (any shape) moved towards the centroid by LATTICE_SHRINK: where the
    cache point of lattice vertex (u, v) lies."""
    return ((np.asarray(u) - 1.0 / 3.0) * (1.0 - LATTICE_SHRINK) + 1.0 / 3.0,
            (np.asarray(v) - 1.0 / 3.0) * (1.0 - LATTICE_SHRINK) + 1.0 / 3.0)


def lattice_uv(u, v):
    """The inverse of `shrunk_uv`: the lattice coordinates (u, v) of a surface point at barycentrics
    (u, v) (any shape), slightly outside the triangle within LATTICE_SHRINK of its edges (the
    lookups clamp there: the nearest points' values)."""
    return ((np.asarray(u) - 1.0 / 3.0) / (1.0 - LATTICE_SHRINK) + 1.0 / 3.0,
            (np.asarray(v) - 1.0 / 3.0) / (1.0 - LATTICE_SHRINK) + 1.0 / 3.0)


def lattice_size(level: np.ndarray) -> np.ndarray:
    """Vertices per triangle for each level (level 0: 1)."""
    level = np.asarray(level)
    return np.where(level == 0, 1, (level + 1) * (level + 2) // 2)


def lattice_index(level, i, j):
    """Local index of vertex (i, j) in a triangle of `level`: row j starts at j(k+1) - j(j-1)/2."""
    return j * (level + 1) - (j * (j - 1)) // 2 + i


@lru_cache(maxsize=256)
def lattice_barycentrics(level: int) -> np.ndarray:
    """(n, 2) float64 (u, v) of a level's vertices in local-index order (read-only: cached per level)."""
    if level == 0:
        out = np.array([[1.0 / 3.0, 1.0 / 3.0]])
    else:
        out = np.array([(i / level, j / level) for j in range(level + 1) for i in range(level + 1 - j)])
    out.setflags(write=False)
    return out


def _lattice_cell(level: np.ndarray, u: np.ndarray, v: np.ndarray):
    """(k, i, j, fs, ft, upper) of the lattice cell that (u, v) : (N,) falls in on triangles of
    `level` (N,): row j, column i, the fractions within it and whether it is the upper cell."""
    k = np.asarray(level, dtype=np.int64)
    kf = np.maximum(k, 1).astype(np.float64)
    s = np.clip(np.asarray(u, np.float64), 0.0, 1.0) * kf
    t = np.clip(np.asarray(v, np.float64), 0.0, 1.0) * kf
    j = np.clip(np.floor(t).astype(np.int64), 0, np.maximum(k - 1, 0))
    i = np.clip(np.floor(s).astype(np.int64), 0, np.maximum(k - 1 - j, 0))
    fs, ft = s - i, t - j
    return k, i, j, fs, ft, (fs + ft > 1.0) & (i + j <= k - 2)


def lattice_weights(level: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interpolation at barycentrics (u, v) : (N,) on triangles of `level` : (N,) ->
    local vertex indices (N, 3) int64 and weights (N, 3) float64 (sum 1, non-negative)."""
    k, i, j, fs, ft, upper = _lattice_cell(level, u, v)
    # lower sub-triangle (i,j) (i+1,j) (i,j+1); upper (i+1,j+1) (i,j+1) (i+1,j): vertices a and b
    # share row j + up, a and c column i + up
    up = upper.astype(np.int64)
    ja, jc = j + up, j + 1 - up
    row_a = ja * (k + 1) - (ja * (ja - 1)) // 2     # lattice_index(k, 0, row)
    row_c = jc * (k + 1) - (jc * (jc - 1)) // 2
    ia = i + up
    idx = np.empty((len(k), 3), np.int64)
    idx[:, 0] = row_a + ia
    idx[:, 1] = row_a + (i + 1 - up)
    idx[:, 2] = row_c + ia
    w = np.empty((len(k), 3))
    w[:, 0] = np.where(upper, fs + ft - 1.0, 1.0 - fs - ft)
    w[:, 1] = np.where(upper, 1.0 - fs, fs)
    w[:, 2] = np.where(upper, 1.0 - ft, ft)
    np.maximum(w, 0.0, out=w)
    total = w[:, 0] + w[:, 1] + w[:, 2]
    w /= np.maximum(total, 1e-300)[:, None]
    flat = k == 0
    if flat.any():
        idx[flat] = 0
        w[flat] = np.array([1.0, 0.0, 0.0])
    return idx, w


def lattice_cells(level: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The sub-triangle (cell) of the lattice that (u, v) : (N,) falls in, on triangles of `level`
    (N,): 2 * lattice_index(level - 1, i, j) + upper, the same (i, j, upper) as
    `lattice_weights`; 0 on level 0. (N,) int64 in [0, level (level + 1))."""
    k, i, j, _, _, upper = _lattice_cell(level, u, v)
    return np.where(k > 0, 2 * lattice_index(np.maximum(k - 1, 0), i, j) + upper, 0)


@lru_cache(maxsize=256)
def lattice_cell_vertices(level: int) -> np.ndarray:
    """(level (level + 1), 3) local vertex indices of every cell of a level >= 1 lattice, in
    `lattice_weights` order (lower (i,j) (i+1,j) (i,j+1); upper (i+1,j+1) (i,j+1) (i+1,j));
    -1 rows for the unused upper slots on the diagonal."""
    k = int(level)
    out = np.full((k * (k + 1), 3), -1, np.int64)
    for j in range(k):
        for i in range(k - j):
            c = 2 * lattice_index(k - 1, i, j)
            out[c] = [lattice_index(k, i, j), lattice_index(k, i + 1, j), lattice_index(k, i, j + 1)]
            if i + j <= k - 2:
                out[c + 1] = [lattice_index(k, i + 1, j + 1), lattice_index(k, i, j + 1), lattice_index(k, i + 1, j)]
    out.setflags(write=False)   # cached per level
    return out
