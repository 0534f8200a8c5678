"""Probe classification before any capture (DESIGN.md step 2).

For every lattice point, `classify_rays` rays in a rotated Fibonacci set:
- back-face ratio (by winding, whatever doubleSided says) above the threshold -> inside
  geometry: relocate the capture point through the nearest back face (virtual offset, at
  most `relocation_max_fraction` of the smallest cell size) and test again; still inside
  -> invalid (state 3);
- no hit within reach (`reach_cells` cells) -> inactive (state 2), not captured;
- else valid (0) or relocated (1).
A volume whose box (grown by the reach) holds no geometry is skipped whole.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .raycast import RayCaster
from .sh import fibonacci_sphere
from .volumes import ProbeVolume

VALID, RELOCATED, INACTIVE, INVALID = 0, 1, 2, 3
STATE_NAMES = {VALID: "valid", RELOCATED: "relocated", INACTIVE: "inactive", INVALID: "invalid"}


@dataclass
class ProbePlan:
    """grid_positions, positions : (N, 3) world; state : (N,) uint8; backface_ratio : (N,)."""

    volume: ProbeVolume
    grid_positions: np.ndarray
    positions: np.ndarray
    state: np.ndarray
    backface_ratio: np.ndarray
    skipped_reason: str | None = None

    def counts(self) -> dict[str, int]:
        return {name: int((self.state == s).sum()) for s, name in STATE_NAMES.items()}

    @property
    def captured(self) -> np.ndarray:
        return (self.state == VALID) | (self.state == RELOCATED)


def _random_rotations(count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3, 3) uniformly random rotations (QR of Gaussian matrices)."""
    q, r = np.linalg.qr(rng.normal(size=(count, 3, 3)))
    q *= np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    det = np.linalg.det(q)
    q[:, :, 0] *= det[:, None]
    return q


def probe_rays(positions: np.ndarray, rays: int, rng: np.random.Generator):
    """(N, 3) points -> origins, directions (N * rays, 3): a rotated Fibonacci set per point."""
    base = fibonacci_sphere(rays)
    rot = _random_rotations(len(positions), rng)
    dirs = np.einsum("nij,kj->nki", rot, base).reshape(-1, 3)
    return np.repeat(positions, rays, axis=0), dirs


def volume_has_geometry(volume: ProbeVolume, triangles_world: np.ndarray, reach: float) -> bool:
    """Any triangle whose bounding box overlaps the volume's box grown by `reach`
    (tested in the box's own frame)."""
    if not len(triangles_world):
        return False
    local = volume.to_local(triangles_world.reshape(-1, 3)).reshape(-1, 3, 3)
    lo, hi = local.min(axis=1), local.max(axis=1)
    h = volume.half_extents + reach
    return bool(((lo <= h) & (hi >= -h)).all(axis=1).any())


def classify_probes(volume: ProbeVolume, triangles_world: np.ndarray, origin: np.ndarray,
                    caster: RayCaster, rays: int, backface_threshold: float, relocation_fraction: float,
                    reach_cells: float, capture_empty: bool, eps: float,
                    rng: np.random.Generator) -> ProbePlan:
    """Classify one volume's lattice points (world) using the caster (local frame = world - origin)."""
    grid = volume.grid_positions()
    n = len(grid)
    cell = volume.cell_size
    reach = reach_cells * float(np.linalg.norm(cell))
    state = np.full(n, INACTIVE, np.uint8)
    ratio = np.zeros(n)
    positions = grid.copy()
    if not volume_has_geometry(volume, triangles_world, reach):
        if capture_empty and len(triangles_world):
            state[:] = VALID
            return ProbePlan(volume, grid, positions, state, ratio, None)
        return ProbePlan(volume, grid, positions, state, ratio, "no geometry within reach of the volume")

    def test(points_local: np.ndarray):
        o, d = probe_rays(points_local, rays, rng)
        hits = caster.trace(o, d, t_min=eps)
        back = (hits.hit & hits.back).reshape(-1, rays)
        near = (hits.hit & (hits.t <= reach)).reshape(-1, rays)
        t_back = np.where(back, hits.t.reshape(-1, rays), np.inf)
        return back.mean(axis=1), near.any(axis=1), t_back, d.reshape(-1, rays, 3)

    local = grid - origin
    ratio, near, t_back, dirs = test(local)
    inside = ratio > backface_threshold
    state[~inside & near] = VALID
    if capture_empty:
        state[~inside & ~near] = VALID
    state[inside] = INVALID
    # relocation: step through the nearest back face, if close enough
    rows = np.nonzero(inside)[0]
    if len(rows):
        max_offset = relocation_fraction * float(cell.min())
        k = np.argmin(t_back[rows], axis=1)
        t_near = t_back[rows, k]
        step = t_near + np.minimum(0.05 * float(cell.min()), 0.5 * max_offset)
        movable = np.isfinite(t_near) & (step <= max_offset)
        cand = rows[movable]
        if len(cand):
            moved = local[cand] + dirs[cand, k[movable]] * step[movable, None]
            ratio2, near2, _, _ = test(moved)
            ok = (ratio2 <= backface_threshold) & (near2 | capture_empty)
            positions[cand[ok]] = moved[ok] + origin
            state[cand[ok]] = RELOCATED
            ratio[cand[ok]] = ratio2[ok]
    return ProbePlan(volume, grid, positions, state, ratio, None)


def dilate_from_captured(values: np.ndarray, captured: np.ndarray, resolution: np.ndarray) -> np.ndarray:
    """values : (N, ...) on an x-fastest lattice; fill non-captured entries with the mean of
    captured (or already filled) 26-neighbours, repeating until everything is filled.
    A lattice with nothing captured stays zero."""
    nx, ny, nz = (int(v) for v in resolution)
    grid = values.reshape((nz, ny, nx) + values.shape[1:]).copy()
    known = captured.reshape(nz, ny, nx).copy()
    grid[~known] = 0.0
    if not known.any():
        return grid.reshape(values.shape)
    while not known.all():
        acc = np.zeros_like(grid)
        cnt = np.zeros(known.shape)
        for dz in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    if dx == dy == dz == 0:
                        continue
                    src = [slice(max(0, -d), s - max(0, d)) for d, s in zip((dz, dy, dx), known.shape, strict=True)]
                    dst = [slice(max(0, d), s - max(0, -d)) for d, s in zip((dz, dy, dx), known.shape, strict=True)]
                    k = known[tuple(src)]
                    acc[tuple(dst)] += np.where(k.reshape(k.shape + (1,) * (grid.ndim - 3)), grid[tuple(src)], 0)
                    cnt[tuple(dst)] += k
        fill = ~known & (cnt > 0)
        grid[fill] = acc[fill] / cnt[fill].reshape((-1,) + (1,) * (grid.ndim - 3))
        known |= fill
    return grid.reshape(values.shape)
