"""Probe classification before any capture (DESIGN.md step 2).

For every lattice point, `classify_rays` rays in a rotated Fibonacci set:
- back-face ratio (by winding, whatever doubleSided says) above the threshold -> inside
  geometry: relocate the capture point through the nearest back face (virtual offset, at
  most `relocation_max_fraction` of the smallest cell size) and test again; if that fails,
  through the next nearest back face of another orientation (up to RELOCATION_TRIES faces);
  none passes -> invalid (state 3);
- a probe (almost) on a surface (a triangle crosses one of three short axis segments around
  it: rays from it miss the surface it sits on, and its capture would see both sides; one
  on a block's face even looks "inside") is pushed off the surface by a small margin, to
  the front side if that passes the inside test, else to the back; neither -> invalid. Such a
  probe that looks inside is not relocated through a back face first when one side of its
  surface is free: its rays miss the plane it sits on, so the nearest back face they report
  is another one (a lattice point on a block's top went out through the block's side, below
  the top whose receivers it serves; bench.receivers: Cornell 8x6x8 5.9% -> 11.0% when the
  relocation limit rose from half a cell to a whole one, 5.7% with this rule). This
  test also runs on probes that look inactive: one exactly on the line where two walls meet
  starts its rays on both planes, which they then miss;
- a push-off (or a relocation) that goes in through another surface's front within the margin
  (the point would sit behind a sheet, which the inside test misses where the sheet is narrow
  or ends) is refused (`_crosses_another`); going out through a back face is allowed;
- a push-off side that fails only the neighbour test is tried again against the neighbours'
  capture points as the pass left them: a lattice face lying just behind a wall (auto's box
  around the Cornell box, whose walls lean 0.6 degrees: up to 4.7 mm behind at the floor) has
  every in-plane neighbour behind the wall until it is pushed in itself, and the inward one may
  be inside a block; such a probe went out through the wall's bottom edge (captured black) or
  was invalid;
- a buried probe's exits are ordered by distance in cells, an up-facing one (a block's top)
  counted UP_EXIT_PREFERENCE x nearer: the top's receivers have only the layer above them
  otherwise, a side's have the free probes beside the block;
- a probe in a slot narrower than NARROW_GAP cells along one of the volume's axes (the 2 cm
  behind a shelf; surfaces on both sides, the two distances summed) -> invalid (reason
  in_narrow_gap): its dark capture was seen through the slot's mouth by receivers on the wall
  above. 0.09 cell: under two push-off margins, so no probe there keeps its margin from both
  sides (bench.receivers: house auto 5.7% -> 5.4%, its 0.5 m room volume 6.8% unchanged; a
  rule of 0.1 cell to each side took the 5 cm gap behind the sofa at 0.5 m cells, whose
  receivers need those probes: 7.9%);
- a captured probe closer than EMITTER_CLEARANCE cells to an emitter's front (height above the
  emitter's plane and its foot's distance from the triangle both under it) is moved out along the
  emitter's normal to that height (`clear_emitters`; relocated), where nothing lies on the way
  and the move stays within the relocation limit: pushed 1 cm off a ceiling beside or under a
  panel, a probe has the emitter fill half its sphere, so its L2 irradiance away from the panel
  is a small difference of large terms (the deringing window lifted it 4x) and sideways it
  sees the panel edge-on
  (furnished_box 12x9x12 11.6% -> 7.1%, now under its 8x6x8's 8.4%; Cornell 12x9x12 4.3 ->
  4.0%; bench.receivers, issue 9);
- no hit within reach (`reach_cells` cells) -> inactive (state 2), not captured;
- else valid (0) or relocated (1). `ProbePlan.reasons` counts each cause.
A volume whose box (grown by the reach) holds no geometry is skipped whole.

Tolerances (numerical stability, issue 15): every length here is relative, so a scene gives
the same states at any scale and any distance from the world origin. Rays run in the bake's
local frame (world - the scene's centre), so float32 positions (Embree, the GL BVH) keep
~6e-8 of the scene's size wherever it sits. Lengths: `eps` (the caller's ray offset, 2e-5 x
the scene diagonal), the reach (`reach_cells` x the cell diagonal), the relocation limit
(`relocation_fraction` x the smallest cell side), the push-off margin and the
`_surface_within` segments (SURFACE_CLEARANCE x the smallest cell side, and half of it), the
neighbour test's box tolerance (BOX_TOLERANCE x the half extents). Ratios (back-face
thresholds) are fractions of the rays. Random ray rotations come from the caller's generator
in call order, never from coordinates.

Coincident surfaces (a block standing on a floor: the block's bottom and the floor are one
plane, facing apart) are a tie that float rounding breaks: a ray from inside the block going
down reports the block's bottom (a back face) at one scale and the floor (a front face) at
another. Escaping through that bottom lands under the floor and fails the neighbour test, so
a single "nearest back face" made the probe relocated at one scale and invalid at another.
Trying the next nearest faces of other orientations (RELOCATION_TRIES) makes the state depend
on whether an escape exists, not on which of two coincident faces a ray reports. The inside
test's rays also break such ties one way at every scale: the back face wins (ties="back",
renderer/raycast.py), so a probe inside a cabinet standing against a wall is inside the cabinet.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from .cancel import checkpoint
from .raycast import RayCaster
from .sh import fibonacci_sphere
from .volumes import ProbeVolume

if TYPE_CHECKING:
    from .settings import BakeSettings

VALID, RELOCATED, INACTIVE, INVALID = 0, 1, 2, 3
STATE_NAMES = {VALID: "valid", RELOCATED: "relocated", INACTIVE: "inactive", INVALID: "invalid"}
SURFACE_CLEARANCE = 0.05  # x smallest cell: how far a probe on a surface is pushed off it (bench.receivers)
RELOCATION_TRIES = 4     # back faces of distinct orientation tried, nearest first, to relocate a probe
BOX_TOLERANCE = 1e-6     # x half extents: a neighbour this close outside the box still counts as inside
CLASSIFY_CHUNK_RAYS = 1 << 20  # rays traced at once by the inside / reach test (bounds its memory)
UP_EXIT_PREFERENCE = 2.0  # a buried probe's up-facing exit counts this many times nearer (in cells)
NARROW_GAP = 0.09        # x smallest cell: a slot narrower than this along an axis (under 2 push-off margins)
EMITTER_CLEARANCE = 0.25  # x smallest cell: a captured probe nearer an emitter's front is moved out to this
EMITTER_TIE = 1e-3       # x the clearance: distances this close to it count as at it (`clear_emitters`)
SEGMENT_TIE = 1e-3       # x segment half-length: surfaces this much nearer than another tie (`_surface_within`)


@dataclass
class ProbePlan:
    """grid_positions, positions : (N, 3) world; state : (N,) uint8; backface_ratio : (N,);
    reasons : probe counts per cause (inside_relocated, on_surface_relocated,
    inside_not_relocatable, on_surface_not_relocatable, no_geometry_within_reach, and where they
    apply in_narrow_gap, near_emitter_moved)."""

    volume: ProbeVolume
    grid_positions: np.ndarray
    positions: np.ndarray
    state: np.ndarray
    backface_ratio: np.ndarray
    skipped_reason: str | None = None
    reasons: dict[str, int] = field(default_factory=dict)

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
                    caster: RayCaster, settings: BakeSettings, eps: float, rng: np.random.Generator,
                    check: Callable[[], None] | None = None, emitters: np.ndarray | None = None) -> ProbePlan:
    """Classify one volume's lattice points (world) using the caster (local frame = world - origin),
    with the settings' classify_rays, backface_threshold, relocation_max_fraction, reach_cells and
    capture_empty_probes. Back-face hits count by winding, whatever doubleSided says.

    Rays are traced in chunks of CLASSIFY_CHUNK_RAYS (memory does not grow with
    classify_rays x probes; the random rotations are drawn in the same order, so the states do
    not depend on the chunking) and `check` (cancellation) is called between chunks."""
    check = check or checkpoint
    rays, backface_threshold = settings.classify_rays, settings.backface_threshold
    relocation_fraction, reach_cells = settings.relocation_max_fraction, settings.reach_cells
    capture_empty = settings.capture_empty_probes
    grid = volume.grid_positions()
    n = len(grid)
    cell = volume.cell_size
    reach = reach_cells * float(np.linalg.norm(cell))
    state = np.full(n, INACTIVE, np.uint8)
    ratio = np.zeros(n)
    positions = grid.copy()
    reasons = {"inside_relocated": 0, "on_surface_relocated": 0, "inside_not_relocatable": 0,
               "on_surface_not_relocatable": 0, "no_geometry_within_reach": 0}
    if not volume_has_geometry(volume, triangles_world, reach):
        if capture_empty and len(triangles_world):
            state[:] = VALID
            return ProbePlan(volume, grid, positions, state, ratio, None, reasons)
        reasons["no_geometry_within_reach"] = n
        return ProbePlan(volume, grid, positions, state, ratio, "no geometry within reach of the volume", reasons)
    tris_local = np.asarray(triangles_world, np.float64) - origin

    def test_chunk(points_local: np.ndarray, generator: np.random.Generator, keep: bool):
        o, d = probe_rays(points_local, rays, generator)
        # an inside test: a back face wins a tie with a coincident front face (renderer/raycast.py)
        hits = caster.trace(o, d, t_min=eps, ties="back")
        hit_tri = np.where(hits.hit, hits.triangle, 0)
        back = (hits.hit & hits.back).reshape(-1, rays)
        near = (hits.hit & (hits.t <= reach)).reshape(-1, rays)
        r_all = back.mean(axis=1)
        inside = r_all > backface_threshold
        if not keep:
            return inside, r_all, near.any(axis=1), None
        t_back = np.where(back, hits.t.reshape(-1, rays), np.inf)[inside]
        return inside, r_all, near.any(axis=1), (t_back, d.reshape(-1, rays, 3)[inside],
                                                 hit_tri.reshape(-1, rays)[inside])

    def test(points_local: np.ndarray, generator: np.random.Generator = rng, keep: bool = False):
        """-> inside (P,), back-face ratio (P,), anything within reach (P,), and with `keep`, for
        the inside points only (R = inside.sum()): t of back-face hits (R, rays) (inf elsewhere),
        ray directions (R, rays, 3), hit triangles (R, rays)."""
        step = max(1, CLASSIFY_CHUNK_RAYS // rays)
        parts = []
        for start in range(0, len(points_local), step):
            check()
            parts.append(test_chunk(points_local[start:start + step], generator, keep))
        if not parts:
            parts.append(test_chunk(points_local, generator, keep))
        inside, r_all, near = (np.concatenate([p[i] for p in parts]) for i in range(3))
        if not keep:
            return inside, r_all, near, None
        return inside, r_all, near, tuple(np.concatenate([p[3][i] for p in parts]) for i in range(3))

    local = grid - origin
    inside, ratio, near, (t_back, dirs, tri_hit) = test(local, keep=True)   # per-ray arrays: inside rows
    state[~inside & near] = VALID
    if capture_empty:
        state[~inside & ~near] = VALID
    state[inside] = INVALID
    reasons["no_geometry_within_reach"] = int((~inside & ~near).sum()) if not capture_empty else 0
    max_offset = relocation_fraction * float(cell.min())
    margin = min(SURFACE_CLEARANCE * float(cell.min()), 0.5 * max_offset)
    # relocation: step through the nearest back face, if close enough; failing that, through the
    # next nearest face of another orientation (see the module note on coincident surfaces)
    rows = np.nonzero(inside)[0]
    if len(rows):
        # faces ordered by distance in the lattice's metric (cells, not metres; the limit stays in
        # metres): in a lattice of tall cells a probe just under a block's top leaves through the
        # top, whose receivers its cells serve, not through a side a little nearer in metres
        # (bench.receivers: Cornell 16x12x16 4.7% -> 4.5%, 8x6x8 5.7% -> 5.5%)
        in_cells = t_back * np.linalg.norm(np.einsum("rnk,kj->rnj", dirs, volume.rotation) / cell, axis=2)
        # an up-facing exit (a block's top) counts UP_EXIT_PREFERENCE x nearer: the top's receivers
        # have only the layer above them otherwise, the side's have free probes beside the block
        # (bench.receivers: Cornell auto 6.1% -> 5.8%, 16x12x16 4.0% -> 3.7%, 8x6x8 unchanged)
        v = tris_local[tri_hit]
        face = np.cross(v[..., 1, :] - v[..., 0, :], v[..., 2, :] - v[..., 0, :])
        up = face[..., 1] > 0.7 * np.linalg.norm(face, axis=-1)   # world +Y (the local frame is a shift)
        in_cells = np.where(up, in_cells / UP_EXIT_PREFERENCE, in_cells)
        tries = _escape_candidates(in_cells, tri_hit, tris_local, RELOCATION_TRIES, check)   # (R, tries)
        retry_rng_free = rng.spawn(1)[0]
        # a point (almost) on a surface is left to the push-off below, which moves it to that
        # surface's free side: its rays miss the plane it sits on, so the nearest back face they
        # report is another one (a block's side instead of the top the point lies on)
        pending = np.ones(len(rows), bool)
        if margin > 0 and len(tris_local):
            on_tri, _ = _surface_within(caster, local[rows], 0.5 * margin, len(tris_local))
            on = np.nonzero(on_tri >= 0)[0]
            if len(on):   # ... where that free side exists (one side of it passes the inside test)
                v = tris_local[on_tri[on]]
                nrm = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
                nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
                signed = np.einsum("ij,ij->i", local[rows[on]] - v[:, 0], nrm)
                free = np.zeros(len(on), bool)
                for side in (1.0, -1.0):
                    q = local[rows[on]] + nrm * (side * margin - signed)[:, None]
                    free |= ~test(q, retry_rng_free)[0]
                pending[on[free]] = False
        retry_rng = rng.spawn(1)[0]   # later tries draw apart: the first try's draws stay as they were
        for attempt in range(tries.shape[1]):
            k = tries[:, attempt]
            t_near = np.where(k >= 0, t_back[np.arange(len(rows)), np.maximum(k, 0)], np.inf)
            step = t_near + margin
            movable = pending & np.isfinite(t_near) & (step <= max_offset)
            if not movable.any():
                continue
            cand = rows[movable]
            moved = local[cand] + dirs[np.nonzero(movable)[0], k[movable]] * step[movable, None]
            inside2, ratio2, near2, _ = test(moved, rng if attempt == 0 else retry_rng)
            # and it must share free space with the lattice around it: a probe pushed out of a
            # block through its bottom, which lies on the floor, lands under the floor, outside
            ok = ~inside2 & (near2 | capture_empty) & _sees_a_neighbour(caster, moved, local[cand], volume,
                                                                        origin, eps)
            ok &= ~_crosses_another(caster, moved, -dirs[np.nonzero(movable)[0], k[movable]], margin, eps)
            positions[cand[ok]] = moved[ok] + origin
            state[cand[ok]] = RELOCATED
            ratio[cand[ok]] = ratio2[ok]
            pending[np.nonzero(movable)[0][ok]] = False
        reasons["inside_relocated"] = int((state[rows] == RELOCATED).sum())
        reasons["inside_not_relocatable"] = int((state[rows] == INVALID).sum())
    # probes (almost) on a surface: rays from them miss the surface they sit on, and a capture
    # from there sees both of its sides (a zero-thickness wall). Push them off it by `margin`,
    # to the side that passes the inside test (the front side when both do).
    def place(rows: np.ndarray, best: np.ndarray, best_ratio: np.ndarray, cands: list[np.ndarray]) -> None:
        """Move rows (R,) to their chosen candidate (best (R,), -1: none; cands: (R, 3) local each)
        and mark them relocated, or invalid where none was chosen."""
        for c, q in enumerate(cands):
            sel = best == c
            positions[rows[sel]] = q[sel] + origin
            ratio[rows[sel]] = best_ratio[sel]
        state[rows[best >= 0]] = RELOCATED
        state[rows[best < 0]] = INVALID

    if margin > 0 and len(tris_local):
        for attempt in range(3):   # a probe in a room's corner sits on three walls
            check()
            # also "inside" ones (a probe on a face looks inside) and, on the first pass, inactive
            # ones: a probe exactly on the edge where two walls meet starts its rays on both
            # planes, so they miss them and it looks as if no geometry were within reach
            rows = np.arange(n) if attempt == 0 else np.nonzero(state != INACTIVE)[0]
            if not len(rows):
                break
            p = positions[rows] - origin
            tri, dist = _surface_within(caster, p, 0.5 * margin, len(tris_local))
            hit = np.nonzero(tri >= 0)[0]
            if not len(hit):
                break
            rows, p, tri = rows[hit], p[hit], tri[hit]
            v = tris_local[tri]
            normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
            signed = np.einsum("ij,ij->i", p - v[:, 0], normal)
            best = np.full(len(rows), -1)
            best_ratio = np.zeros(len(rows))
            cands: list[np.ndarray] = []
            free_side: list[np.ndarray] = []   # per side: passes all but the neighbour test
            ratios: list[np.ndarray] = []
            for side in (1.0, -1.0):  # the front side first
                q = p + normal * (side * margin - signed)[:, None]
                inside2, ratio2, near2, _ = test(q)
                # still on another surface (a corner): the inside test is not yet meaningful, take
                # the front side and let the next pass push it off that surface too
                on_next = (_surface_within(caster, q, 0.5 * margin, len(tris_local))[0] >= 0) \
                    if side > 0 and attempt < 2 else np.zeros(len(q), bool)
                free_here = (~inside2 | on_next) & (near2 | capture_empty)
                free_here &= ~_crosses_another(caster, q, -side * normal, margin, eps)
                ok = free_here & (best < 0) & _sees_a_neighbour(caster, q, grid[rows] - origin, volume, origin, eps)
                best = np.where(ok, len(cands), best)
                best_ratio = np.where(ok, ratio2, best_ratio)
                cands.append(q)
                free_side.append(free_here)
                ratios.append(ratio2)
            was = state[rows].copy()
            place(rows, best, best_ratio, cands)
            # a side that failed only the neighbour test is tried again against the neighbours'
            # capture points as this pass left them: on a lattice face lying just behind a wall
            # (auto's box around a Cornell box whose walls lean 0.6 degrees), every in-plane
            # neighbour is behind the wall too until it is pushed off it, and the one inward may
            # be inside a block; the probe went out through the floor's edge instead (captured
            # black) or was invalid, leaving the receivers in its corner without it
            for c, q in enumerate(cands):
                retry = np.nonzero(free_side[c] & ((best < 0) | (best > c)))[0]
                if not len(retry):
                    continue
                sees = _sees_a_neighbour(caster, q[retry], grid[rows[retry]] - origin, volume, origin, eps,
                                         current=(positions - origin, state <= RELOCATED, rows[retry]))
                retry = retry[sees]
                best[retry] = c
                best_ratio[retry] = ratios[c][retry]
                place(rows[retry], best[retry], best_ratio[retry], [cq[retry] for cq in cands])
            moved = best >= 0
            reasons["no_geometry_within_reach"] -= int((was == INACTIVE).sum())
            reasons["on_surface_relocated"] += int((moved & (was != RELOCATED)).sum())
            reasons["inside_not_relocatable"] -= int((moved & (was == INVALID)).sum())
            reasons["on_surface_not_relocatable"] += int((~moved & (was != INVALID)).sum())
    if emitters is not None and len(emitters):
        reasons["near_emitter_moved"] = clear_emitters(volume, grid, positions, state, emitters, origin, caster,
                                                       EMITTER_CLEARANCE * float(cell.min()), max_offset, eps)
    if NARROW_GAP > 0 and len(tris_local):
        live = np.nonzero(state <= RELOCATED)[0]
        gap = _in_narrow_gap(caster, positions[live] - origin, volume.rotation, NARROW_GAP * float(cell.min()), eps)
        state[live[gap]] = INVALID
        reasons["in_narrow_gap"] = int(gap.sum())
    return ProbePlan(volume, grid, positions, state, ratio, None, reasons)


def clear_emitters(volume: ProbeVolume, grid: np.ndarray, positions: np.ndarray, state: np.ndarray,
                   emitters: np.ndarray, origin: np.ndarray, caster: RayCaster, clearance: float,
                   max_offset: float, eps: float) -> int:
    """Move captured probes that lie in front of an emitter triangle closer than `clearance` (height
    above its plane under `clearance`, and its foot on the plane within `clearance` of the triangle)
    out along the triangle's normal to that height; in place on positions (N, 3) world and state (N,)
    (-> RELOCATED). A move is made only where nothing lies on the way (one ray) and the point stays
    within max_offset of its lattice point. Returns how many probes moved. grid : (N, 3) world;
    emitters : (E, 3, 3) world, facing the way they emit.

    Why: a probe 1 cm under a ceiling panel (pushed off the ceiling by SURFACE_CLEARANCE) has the
    emitter fill half its sphere: its L2 irradiance away from the panel is a small difference of
    large terms (the deringing window then lifts it 4x), and to the side it sees the panel
    edge-on, darker than any receiver a few cm lower. Its cell's receivers read that
    (bench.receivers, issue 9)."""
    res = np.asarray(volume.resolution, np.int64)
    cell = volume.cell_size
    moved = np.zeros(len(positions), bool)
    for tri in np.asarray(emitters, np.float64):
        n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
        length = float(np.linalg.norm(n))
        if length <= 0.0:
            continue
        n = n / length
        # the lattice points whose cells can hold a probe within reach of this triangle
        local = (tri - volume.center) @ volume.rotation
        lo = np.floor((local.min(axis=0) - clearance - max_offset + volume.half_extents) / cell).astype(np.int64)
        hi = np.ceil((local.max(axis=0) + clearance + max_offset + volume.half_extents) / cell).astype(np.int64)
        lo, hi = np.clip(lo, 0, res - 1), np.clip(hi, 0, res - 1)
        if (hi < lo).any():
            continue
        ix, iy, iz = np.meshgrid(*(np.arange(a, b + 1) for a, b in zip(lo, hi, strict=True)), indexing="ij")
        idx = (ix + res[0] * (iy + res[1] * iz)).ravel()
        idx = idx[state[idx] <= RELOCATED]
        if not len(idx):
            continue
        p = positions[idx]
        h = (p - tri[0]) @ n
        foot = p - h[:, None] * n
        # within a tie band of the clearance is out (a probe moved for the emitter's other face sits
        # at exactly the clearance from this one's edge: rounding would decide, by the scene's scale)
        tie = EMITTER_TIE * clearance
        near = (h > -tie) & (h < clearance - tie)
        near[near] = _distance_in_plane(foot[near], tri, n) < clearance - tie
        idx, p, step = idx[near], p[near], clearance - h[near]
        if not len(idx):
            continue
        target = p + step[:, None] * n
        ok = np.linalg.norm(target - grid[idx], axis=1) <= max_offset
        hits = caster.trace(p[ok] - origin, np.broadcast_to(n, (int(ok.sum()), 3)).copy(), t_min=eps,
                            t_max=float(step[ok].max()) + eps if ok.any() else eps)
        free = np.ones(int(ok.sum()), bool)
        if ok.any():
            free = ~(np.asarray(hits.hit, bool) & (np.asarray(hits.t) <= step[ok] + eps))
        go = np.nonzero(ok)[0][free]
        positions[idx[go]] = target[go]
        state[idx[go]] = RELOCATED
        moved[idx[go]] = True
    return int(moved.sum())


def _distance_in_plane(points: np.ndarray, tri: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(P,) distance from points (P, 3) lying in the plane of triangle tri (3, 3) (unit normal n)
    to the triangle: 0 inside, else to its nearest edge."""
    inside = np.ones(len(points), bool)
    best = np.full(len(points), np.inf)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        e = tri[b] - tri[a]
        inside &= (np.cross(e, points - tri[a]) @ n) >= 0.0
        t = np.clip(((points - tri[a]) @ e) / float(e @ e), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points - (tri[a] + t[:, None] * e), axis=1))
    return np.where(inside, 0.0, best)


def _in_narrow_gap(caster: RayCaster, points_local: np.ndarray, rotation: np.ndarray, limit: float,
                   eps: float) -> np.ndarray:
    """(P,) True where a point (P, 3) lies in a slot narrower than `limit` along one of the
    volume's axes (columns of rotation): the nearest surfaces either way, summed (the 2 cm
    behind a shelf), whose dark capture receivers on the wall above see through its mouth."""
    out = np.zeros(len(points_local), bool)
    if not len(points_local):
        return out
    for axis in range(3):
        width = np.zeros(len(points_local))
        for sign in (1.0, -1.0):
            d = np.broadcast_to(sign * rotation[:, axis], points_local.shape)
            hits = caster.trace(points_local, d, t_min=eps, t_max=limit)
            width += np.where(hits.hit, hits.t, np.inf)
        out |= width < limit
    return out


def _sees_a_neighbour(caster: RayCaster, moved: np.ndarray, grid_points: np.ndarray, volume: ProbeVolume,
                      origin: np.ndarray, eps: float,
                      current: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(P,) True where a relocated point (P, 3) sees, unobstructed, at least one of the lattice
    points one cell from its own grid point (P, 3) along the volume's axes (local frame = world
    - origin), or where its grid point has no neighbour inside the volume (a 2-probe axis).
    With `current` = (positions (N, 3) local, live (N,) bool, lattice index (P,)), the targets
    are those neighbours' present capture points instead, live (captured) ones only."""
    offsets = np.concatenate([volume.rotation * volume.cell_size, -(volume.rotation * volume.cell_size)], axis=1).T
    targets = grid_points[:, None, :] + offsets[None]                       # (P, 6, 3)
    inside = np.abs(volume.to_local(targets.reshape(-1, 3) + origin)) <= volume.half_extents * (1 + BOX_TOLERANCE)
    inside = inside.all(axis=1).reshape(-1, 6)
    if current is not None:
        now, live, index = current
        neighbour = _neighbour_indices(index, volume.resolution)          # (P, 6), -1 outside
        ok = neighbour >= 0
        ok[ok] = live[neighbour[ok]]
        targets = np.where(ok[..., None], now[np.maximum(neighbour, 0)], targets)
        start = np.repeat(moved, 6, axis=0)
        step = targets.reshape(-1, 3) - start
        length = np.linalg.norm(step, axis=1)
        hits = caster.trace(start, step / np.maximum(length, 1e-300)[:, None], t_min=eps,
                            t_max=np.maximum(length - eps, eps), any_hit=True)
        return ((~hits.hit).reshape(-1, 6) & ok & (length.reshape(-1, 6) > eps)).any(axis=1)
    start = np.repeat(moved, 6, axis=0)
    step = targets.reshape(-1, 3) - start
    length = np.linalg.norm(step, axis=1)
    hits = caster.trace(start, step / np.maximum(length, 1e-300)[:, None], t_min=eps,
                        t_max=np.maximum(length - eps, eps), any_hit=True)
    free = (~hits.hit).reshape(-1, 6) & inside
    return free.any(axis=1) | ~inside.any(axis=1)


def _crosses_another(caster: RayCaster, moved: np.ndarray, back: np.ndarray, margin: float, eps: float) -> np.ndarray:
    """(P,) True where a point moved `margin` past the surface it left ((P, 3) points, (P, 3) unit
    directions back towards that surface) went in through another surface's front on the way: the
    nearest hit looking back is a back face short of the surface left, so the point now sits
    behind a sheet (or a second wall) within the margin, seeing its unlit back, which the inside
    test misses where the sheet is narrow or ends. Going out through a back face (from under a
    rug to its top) is allowed; a surface coincident with the one left (a block's bottom on a
    floor) is not counted here, the neighbour test catches that."""
    if not len(moved):
        return np.zeros(0, bool)
    hits = caster.trace(moved, back, t_min=eps, t_max=max(margin * (1.0 - 1e-3) - eps, eps))
    return np.asarray(hits.hit & hits.back, bool)


def _neighbour_indices(index: np.ndarray, resolution: np.ndarray) -> np.ndarray:
    """(P,) flat lattice indices (x fastest) -> (P, 6) indices one step along +x, +y, +z, -x,
    -y, -z (the order of `_sees_a_neighbour`'s offsets); -1 where that step leaves the lattice."""
    nx, ny, nz = (int(v) for v in resolution)
    ijk = np.stack([index % nx, (index // nx) % ny, index // (nx * ny)], axis=1)
    steps = np.concatenate([np.eye(3, dtype=np.int64), -np.eye(3, dtype=np.int64)])
    at = ijk[:, None, :] + steps[None]                                           # (P, 6, 3)
    ok = ((at >= 0) & (at < np.array([nx, ny, nz]))).all(axis=2)
    flat = (at[..., 2] * ny + at[..., 1]) * nx + at[..., 0]
    return np.where(ok, flat, -1)


def _escape_candidates(t_back: np.ndarray, tri_hit: np.ndarray, triangles_local: np.ndarray,
                       tries: int, check: Callable[[], None] | None = None) -> np.ndarray:
    """(R, rays) back-face hit distances (inf: none) and hit triangles -> (R, tries) ray indices,
    nearest first, one per orientation of the face hit (normals within ~2.6 degrees count as one,
    so the rays that all see one face's plane make one try); -1 pads."""
    r, n = t_back.shape
    out = np.full((r, tries), -1, np.int64)
    if not r or not len(triangles_local):
        return out
    v = triangles_local
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    order = np.argsort(t_back, axis=1, kind="stable")
    t_sorted = np.take_along_axis(t_back, order, axis=1)
    n_sorted = normal[np.take_along_axis(tri_hit, order, axis=1)]          # (R, rays, 3)
    taken = np.zeros((r, tries, 3))
    count = np.zeros(r, np.int64)
    rows = np.arange(r)
    for j in range(n):   # greedy, nearest first, over all rows at once
        (check or checkpoint)()
        ok = np.isfinite(t_sorted[:, j]) & (count < tries)
        if not ok.any():
            break
        dup = ((np.einsum("rtk,rk->rt", taken, n_sorted[:, j]) > 0.999)
               & (np.arange(tries)[None, :] < count[:, None])).any(axis=1)
        new = rows[ok & ~dup]
        out[new, count[new]] = order[new, j]
        taken[new, count[new]] = n_sorted[new, j]
        count[new] += 1
    return out


def _surface_within(caster: RayCaster, points_local: np.ndarray, radius: float,
                    triangle_count: int) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) points -> the index of a triangle crossing one of six axis-aligned segments of
    half-length `radius` near each point (-1: none) and the hit's distance from the point along
    that segment (inf: none). The segments pass 1% of `radius` to either side of the point
    (off its axis), so that a point exactly on an edge where two walls meet, which an on-axis
    segment would cross only at a triangle's border, is still found."""
    axes = np.eye(3)
    skew = np.array([0.31, 0.57, 0.76]) / np.linalg.norm([0.31, 0.57, 0.76]) * (1e-2 * radius)
    side = np.concatenate([skew - axes * (axes @ skew)[:, None], -(skew - axes * (axes @ skew)[:, None])])  # (6, 3)
    seg = np.concatenate([axes, axes])                                                                     # (6, 3)
    o = (points_local[:, None, :] - radius * seg[None] + side[None]).reshape(-1, 3)
    d = np.broadcast_to(seg[None], (len(points_local), 6, 3)).reshape(-1, 3)
    hits = caster.trace(o, d, t_min=0.0, t_max=2.0 * radius)
    dist = np.where(hits.hit & (hits.triangle < triangle_count), np.abs(hits.t - radius), np.inf).reshape(-1, 6)
    # a point on an edge is as near to both walls: the first axis within SEGMENT_TIE x radius of
    # the nearest wins, not whichever float rounding (which changes with scale and offset) puts first
    nearest = dist.min(axis=1, keepdims=True)
    k = np.argmax(dist <= nearest + SEGMENT_TIE * radius, axis=1)
    best = dist[np.arange(len(dist)), k]
    tri = np.where(np.isfinite(best), hits.triangle.reshape(-1, 6)[np.arange(len(dist)), k], -1)
    return tri, best


def dilate_from_captured(values: np.ndarray, captured: np.ndarray, resolution: np.ndarray,
                         check: Callable[[], None] | None = None) -> np.ndarray:
    """values : (N, ...) on an x-fastest lattice; fill non-captured entries with the mean of
    captured (or already filled) 26-neighbours, repeating until everything is filled.
    A lattice with nothing captured stays zero.

    Vectorised by waves: each wave's neighbour lists come from the masks alone, and one sparse
    product (neighbours summed in the same order, then divided by their count, as a
    loop over the 26 offsets would) fills the wave for every channel at once. `check` is
    called between waves (cancellation)."""
    n = len(values)
    flat = values.reshape(n, -1).astype(np.float64 if values.dtype.kind != "f" else values.dtype, copy=True)
    known = np.asarray(captured, bool).reshape(-1).copy()
    flat[~known] = 0.0
    if not known.any():
        return flat.reshape(values.shape)
    for rows, matrix, count in dilation_waves(known, resolution):
        (check or checkpoint)()
        flat[rows] = (matrix @ flat) / count[:, None]
    return flat.reshape(values.shape)


def dilation_waves(captured: np.ndarray, resolution: np.ndarray):
    """captured : (N,) bool on an x-fastest lattice -> yields, wave by wave, the lattice
    indices filled (F,), a CSR (F, N) of ones selecting each one's known 26-neighbours (columns
    descending: the order in which summing shifted grids adds them, so results are the same
    bits) and their count (F,)."""
    nx, ny, nz = (int(v) for v in resolution)
    known = captured.reshape(nz, ny, nx).copy()
    offsets = [(dz, dy, dx) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dz, dy, dx) != (0, 0, 0)]
    while not known.all():
        fill = np.zeros_like(known)
        for dz, dy, dx in offsets:   # a cell is filled when any neighbour is known
            src = tuple(slice(max(0, -d), s - max(0, d)) for d, s in zip((dz, dy, dx), known.shape, strict=True))
            dst = tuple(slice(max(0, d), s - max(0, -d)) for d, s in zip((dz, dy, dx), known.shape, strict=True))
            fill[dst] |= known[src]
        fill &= ~known
        if not fill.any():
            return
        fz, fy, fx = np.nonzero(fill)
        cols, rows = [], []
        for dz, dy, dx in offsets:   # ascending flat offset: dz, then dy, then dx
            z, y, x = fz + dz, fy + dy, fx + dx
            ok = (z >= 0) & (z < nz) & (y >= 0) & (y < ny) & (x >= 0) & (x < nx)
            ok[ok] = known[z[ok], y[ok], x[ok]]
            rows.append(np.nonzero(ok)[0])
            cols.append((z[ok] * ny + y[ok]) * nx + x[ok])
        r, c = np.concatenate(rows), np.concatenate(cols)
        order = np.lexsort((-c, r))   # per row, the order a loop over offsets adds them in
        indptr = np.concatenate([[0], np.cumsum(np.bincount(r, minlength=len(fz)))])
        matrix = sp.csr_matrix((np.ones(len(r)), c[order], indptr), shape=(len(fz), nz * ny * nx))
        count = np.diff(indptr).astype(np.float64)
        yield (fz * ny + fy) * nx + fx, matrix, count
        known |= fill
