"""The volume acceleration grid (DESIGN.md step 7) and its numpy twin.

A world grid of cells over the volumes' reach (box + blend_distance); each cell lists at most
MAX_CANDIDATES volumes, uploaded as one SSBO that shaders/preview_lighting.frag reads, so the
lighting pass costs the same with 1 or with hundreds of volumes over the same space.
`select_candidates_from_grid` is the shader's candidate choice in numpy."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..sampling import BakeData, VolumeData

MAX_CANDIDATES = 8        # volumes listed per grid cell (shaders/preview_lighting.frag)
MAX_GRID_CELLS = 1 << 18  # cap on acceleration-grid cells


@dataclass
class VolumeGrid:
    """origin (3,), cell_size (3,), dims (3,) int; cells : (nz, ny, nx, MAX_CANDIDATES) int32 volume
    indices, -1 padded, sorted by priority (highest first) then coverage. stats: counts."""

    origin: np.ndarray
    cell_size: np.ndarray
    dims: np.ndarray
    cells: np.ndarray
    stats: dict = field(default_factory=dict)

    def cell_of(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 3) int cell (x, y, z), clamped to the grid like the shader."""
        idx = np.floor((np.asarray(points, float) - self.origin) / self.cell_size).astype(np.int64)
        return np.clip(idx, 0, self.dims - 1)


def _volume_reach(v: VolumeData) -> np.ndarray:
    """(3,) half extents of the box within which a volume can light a point: its box grown by
    renderer/sampling.py volume_reach_distance (blend fade or reach, whichever is larger)."""
    from ..sampling import volume_reach_distance

    return np.asarray(v.half_extents, float) + volume_reach_distance(v)


def build_volume_grid(volumes: list[VolumeData], max_candidates: int = MAX_CANDIDATES,
                      max_cells: int = MAX_GRID_CELLS) -> VolumeGrid:
    """The per-bake acceleration structure: a world grid over the union of the volumes' reach
    (box grown by blend_distance), cells about half the median volume's smallest extent (at most
    `max_cells` cells). Each cell lists the volumes whose reach overlaps its interior
    (separating-axis test on the 3 world and 3 box axes: conservative; boxes that only touch the
    cell are left out; reach = renderer/sampling.py volume_reach_distance), the best
    `max_candidates`: first every volume whose blend region (box grown by blend_distance)
    overlaps the cell, by priority, then coverage (the fraction of 27 points spread over the
    cell that lie within the blend region); then volumes that only reach the cell, nearest box
    first; then index. `truncated_cells` counts cells where blend-region volumes alone overflow
    the list. Cells that no volume reaches copy the list of the nearest cell that has one (their
    reach weights are 0: black), and points outside the grid use the nearest border cell."""
    if not volumes:
        raise ValueError("a bake with no volumes has nothing to preview")
    from scipy.ndimage import distance_transform_edt

    reach = np.stack([_volume_reach(v) for v in volumes])
    blend_half = np.stack([np.asarray(v.half_extents, float) + v.blend_distance for v in volumes])
    rot = np.stack([v.rotation for v in volumes])
    centers = np.stack([v.center for v in volumes])
    world_half = np.einsum("vij,vj->vi", np.abs(rot), reach)
    lo = (centers - world_half).min(0)
    hi = (centers + world_half).max(0)
    extent = np.maximum(hi - lo, 1e-9 * float((hi - lo).max()))   # relative: any scale
    sizes = np.stack([2 * v.half_extents for v in volumes]).min(1)
    cell = max(float(np.median(sizes)) / 2, float(extent.max()) / 256)
    dims = np.maximum(np.ceil(extent / cell - 1e-9), 1).astype(np.int64)
    while int(np.prod(dims)) > max_cells:
        cell *= 1.25
        dims = np.maximum(np.ceil(extent / cell - 1e-9), 1).astype(np.int64)
    cell_size = extent / dims
    half_cell = cell_size / 2
    sub = (np.stack(np.meshgrid(*[np.array([-1 / 3, 0.0, 1 / 3])] * 3, indexing="ij"), -1).reshape(-1, 3)
           * cell_size)  # 27 points spread over the cell
    rows_cell, rows_vol, rows_prio, rows_cov, rows_blend = [], [], [], [], []
    for vi, v in enumerate(volumes):
        first = np.clip(np.floor((centers[vi] - world_half[vi] - lo) / cell_size).astype(np.int64), 0, dims - 1)
        last = np.clip(np.floor((centers[vi] + world_half[vi] - lo) / cell_size).astype(np.int64), 0, dims - 1)
        axes = [np.arange(first[k], last[k] + 1) for k in range(3)]
        iz, iy, ix = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        ijk = np.stack([ix.ravel(), iy.ravel(), iz.ravel()], 1)
        cc = lo + (ijk + 0.5) * cell_size
        d = cc - v.center
        touch = 1e-7 * float(extent.max())   # boxes that only touch a cell face do not overlap it
        cell_local = half_cell @ np.abs(v.rotation)

        def overlaps(half_box: np.ndarray, d=d, v=v, cell_local=cell_local, touch=touch) -> np.ndarray:
            world = np.abs(v.rotation) @ half_box
            return ((np.abs(d @ v.rotation) < half_box + cell_local - touch).all(1)
                    & (np.abs(d) < world + half_cell - touch).all(1))

        keep = overlaps(reach[vi])
        ijk, cc, d = ijk[keep], cc[keep], d[keep]
        if not len(ijk):
            continue
        in_blend = overlaps(blend_half[vi], d=d)
        local = ((cc[:, None, :] + sub[None]) - v.center) @ v.rotation
        coverage = (np.abs(local) <= blend_half[vi] * (1 + 1e-9)).all(2).mean(1)
        gap = np.linalg.norm(np.maximum(np.abs(d @ v.rotation) - v.half_extents, 0.0), axis=1)
        rows_cell.append((ijk[:, 2] * dims[1] + ijk[:, 1]) * dims[0] + ijk[:, 0])
        rows_vol.append(np.full(len(ijk), vi))
        rows_prio.append(np.where(in_blend, v.priority, -np.inf))
        rows_cov.append(np.where(in_blend, coverage, -gap))
        rows_blend.append(in_blend)
    n_cells = int(np.prod(dims))
    cells = np.full((n_cells, max_candidates), -1, np.int32)
    if rows_cell:
        c = np.concatenate(rows_cell)
        vol = np.concatenate(rows_vol)
        prio = np.concatenate(rows_prio)
        cov = np.concatenate(rows_cov)
        blend = np.concatenate(rows_blend)
        order = np.lexsort((vol, -cov, -prio, -blend.astype(np.int64), c))
        c, vol = c[order], vol[order]
        starts = np.searchsorted(c, c, side="left")
        rank = np.arange(len(c)) - starts
        per_cell = np.bincount(c[blend[order]], minlength=n_cells)
        keep = rank < max_candidates
        cells[c[keep], rank[keep]] = vol[keep]
    else:
        per_cell = np.zeros(n_cells, np.int64)
    empty = cells[:, 0] < 0
    filled_from_neighbours = int(empty.sum())
    if empty.any() and not empty.all():
        _, index = distance_transform_edt(empty.reshape(dims[::-1]), return_indices=True)
        nearest = np.ravel_multi_index(tuple(index.reshape(3, -1)), tuple(dims[::-1]))
        cells = cells[nearest]
    listed = (cells >= 0).sum(1)
    stats = {"dims": dims.tolist(), "cells": n_cells, "cell_size": cell_size.tolist(),
             "max_candidates": max_candidates, "mean_listed": round(float(listed.mean()), 3),
             "max_listed": int(listed.max()), "truncated_cells": int((per_cell > max_candidates).sum()),
             "cells_filled_from_nearest": filled_from_neighbours}
    return VolumeGrid(lo, cell_size, dims, cells.reshape(dims[2], dims[1], dims[0], max_candidates), stats)


def select_candidates_from_grid(grid: VolumeGrid, bake: BakeData, points: np.ndarray,
                                normals: np.ndarray) -> np.ndarray:
    """numpy twin of the lighting pass's `select_candidates`: (N, 3) int32 volume indices (-1 pads)
    chosen from each point's cell list only, in renderer/sampling.py select_candidates' order
    (volumes with weight first, then priority, weight, distance from the box, index)."""
    from ..sampling import volume_outside, volume_weight

    pos = np.asarray(points, np.float64).reshape(-1, 3)
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    cell = grid.cell_of(pos)
    lists = grid.cells[cell[:, 2], cell[:, 1], cell[:, 0]]                       # (N, K)
    count = len(bake.volumes)
    w = np.stack([volume_weight(bake, v, pos, n) for v in range(count)], axis=1)  # (N, V)
    e = np.stack([volume_outside(bake.volumes[v], pos)[0] for v in range(count)], axis=1)
    rows = np.arange(len(pos))[:, None]
    listed = lists >= 0
    safe = np.where(listed, lists, 0)
    lw, le = w[rows, safe], e[rows, safe]
    lp = np.array([v.priority for v in bake.volumes])[safe]
    big = 1e30
    keys = (np.where(listed, lists, count + 1),                  # index (last resort)
            np.where(listed, le, big), np.where(listed, -lw, big), np.where(listed, -lp, big),
            np.where(listed, -(lw > 0).astype(float), big))
    order = np.lexsort(keys, axis=1)[:, :3]
    out = np.take_along_axis(np.where(listed, lists, -1), order, axis=1).astype(np.int32)
    if out.shape[1] < 3:
        out = np.concatenate([out, np.full((len(pos), 3 - out.shape[1]), -1, np.int32)], axis=1)
    return out

