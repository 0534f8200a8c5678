"""Light transport in a world-space surface radiance cache (DESIGN.md step 4).

Design note: every triangle side of at least one spacing carries a barycentric lattice of
cache points (renderer/lattice.py) spaced by `scene diagonal / cache_density`, so the
accuracy does not depend on the user's probe spacing; smaller triangles share cluster points
(one per world cell, normal bucket and layer: `_layout`), so the point count follows the
surface area, not the triangle count. Per cache point:

    X = Le_gathered + rho/pi (E_emitters + E_punctual) + rho * f_miss * L_env + rho/N sum_rays X(hit)

where E_emitters is the exact unoccluded irradiance of each analytic emitter triangle
(Lambert polygon formula, clipped to the horizon) times its visibility from shadow rays,
E_punctual the lights' cos/r^2 term with one shadow ray, and the last sum a gather over N
cosine-distributed rays whose hits are stored once as a sparse matrix; bounces are
Jacobi iterations of that matrix until the largest relative change is under tolerance,
then the geometric tail is added. X excludes the emission of analytic emitters, which
the probes add exactly (renderer/emitters.py); dimmer emitters beyond the budget are
"gathered": their emission is part of X and is found by rays and rasterisation.

Tolerances (issue 15): lengths are relative to the cache spacing (scene diagonal /
cache_density: _CLUSTER_EDGE, _LAYER_GAP, CUT_LIFT, CUT_SNAP, CUT_NEAR, cluster cells, which are counted
from the scene's centre, not the world origin) or to the scene (`eps`, the caller's ray offset:
2e-5 x the diagonal; the ray casters' tie distance, renderer/raycast.py); areas to the spacing
squared (_DEGENERATE_AREA); _SHRINK is barycentric; shadow rays stop 1e-4 (emitters) or 1e-6
(lights) of their length short of the target; positions are in the local frame (world - the
scene's centre). Random numbers come from the stage's generator or from hashes of indices,
never coordinates. Coincident faces facing apart: the gather sees the front face, the buried
test counts the back face (`ties` in renderer/raycast.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.sparse as sp

from .cancel import checkpoint
from .environment import _hash_unit
from .lattice import (
    LATTICE_SHRINK,
    lattice_barycentrics,
    lattice_cell_vertices,
    lattice_cells,
    lattice_index,
    lattice_size,
    lattice_uv,
    lattice_weights,
    shrunk_uv,
)
from .materials import surface_albedo, surface_emission
from .parallel import map_rows
from .raycast import RayCaster
from .scene_types import Scene
from .settings import BakeSettings
from .sh import (
    TRIANGLE_RULE_BARY,
    TRIANGLE_RULE_WEIGHTS,
    clip_triangle_to_hemisphere,
    lambert_polygon_irradiance,
    polygon_vector_moment,
)

_SHRINK = LATTICE_SHRINK   # cache points sit this fraction inside their triangle (renderer/lattice.py)
_CLUSTER_EDGE = 1.0   # triangles shorter than this many spacings share cluster points
_LAYER_GAP = 0.1      # a cluster splits where its members' offsets along its normal leave this gap (spacings)
_BUCKET_SUB = 2       # normal buckets: each cube face split sub x sub
_BUCKET_SNAP = 1e-6   # normal components this close to a bucket border count as on it (direction cosines)
_DEGENERATE_AREA = 1e-10  # x spacing^2: slivers this small hold no point (rounding decides whether their area is 0)
_LATTICE_DENSITY = 2.0 / np.sqrt(3.0)  # lattice points per spacing^2 on an equilateral triangle
_BURIED_RAYS = 8      # rays per small triangle side to find the buried ones
_AREA_LEVEL = 1.5     # a lattice's level is at most this x the level its area warrants
_OPEN_FLOOR = 0.0625  # a clustered side's weight: area x (this + the share of its rays that reach a spacing)^2


_FRAME_BRANCH = -0.3141592653589793   # orthonormal_frames switches branch below this n_z (see there)
# gather rays per chunk: its post-processing (lookups, records) is one uninterruptible numpy run of
# ~0.4 s per 1M rays on the 2-core CPU (bench/hardening.py), so a cancel is checked twice a second
GATHER_CHUNK_RAYS = 1 << 20


def orthonormal_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) unit normals -> tangents, bitangents (N, 3) (Duff et al. 2017). Duff's branch
    switch at n_z = 0 sat on every wall (n_z = +-1e-16 by rounding, which a scale or an offset
    changes): the frame, hence every gather ray of the point, flipped. The +1 branch is exact
    down to n_z > -1, so the switch moves to n_z = -pi/10, where no axis-aligned or 45-degree
    surface lies (issue 15)."""
    n = normals
    sign = np.where(n[:, 2] >= _FRAME_BRANCH, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    bt = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t, bt


def cosine_directions(count: int) -> np.ndarray:
    """(count, 3) stratified cosine-distributed directions about +Z (spiral points)."""
    i = np.arange(count) + 0.5
    r = np.sqrt(i / count)
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - r * r))], axis=1)


def triangle_samples(count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) stratified barycentric points (uniform in area)."""
    side = int(np.ceil(np.sqrt(count)))
    grid = (np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2) + 0.5) / side
    grid = grid[rng.permutation(len(grid))[:count]]
    grid = (grid + rng.uniform(-0.5, 0.5, grid.shape) / side) % 1.0
    su = np.sqrt(grid[:, 0])
    bary = np.stack([1.0 - su, su * (1.0 - grid[:, 1]), su * grid[:, 1]], axis=1)
    # keep shadow-ray targets off the edges, where a grazing ray's outcome depends on rounding
    return (bary - 1.0 / 3.0) * (1.0 - 2.0 * _SHRINK) + 1.0 / 3.0


@dataclass
class ClusterMembers:
    """Per clustered triangle side (K of them): its cache point, triangle, weight (`area`: its area x
    how open it is, `_assemble_cache`), a point on it
    (centroid, local frame) and its side's normal. Light that varies within a cluster (shadows,
    1/r^2) is averaged over these, not taken at the cluster's one point."""

    point: np.ndarray
    triangle: np.ndarray
    area: np.ndarray
    position: np.ndarray
    normal: np.ndarray


@dataclass
class SurfaceCache:
    """tri_base : (T, 2) int64 first cache point of the front / back side (-1: none, black).
    tri_level : (T,) int64 lattice level. Per cache point (M of them): position (M, 3) local
    frame, normal (M, 3) of its side, triangle (M,), albedo, emission (M, 3).
    radiance : (M, 3) X after the solve (see module docstring)."""

    tri_base: np.ndarray
    tri_level: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    triangle: np.ndarray
    albedo: np.ndarray
    emission: np.ndarray
    spacing: float
    radiance: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    valid: np.ndarray | None = None      # (M,) float 1/0, set by gather_matrix
    stats: dict = field(default_factory=dict)
    members: ClusterMembers | None = None  # the triangle sides that share cluster points
    cut_offset: np.ndarray | None = None   # (T, 2) first row of a side's cells in cut_plane (-1: no cut)
    cut_plane: np.ndarray | None = None    # (P, 6, 4) per cell edge and direction, the plane (n, d) of what cuts it
    # (P, 6) int: bit v set when cell vertex v lies on that plane's + side, bit 3 + v when within CUT_NEAR of it
    cut_mask: np.ndarray | None = None
    dilation: sp.csr_matrix | None = None  # (M, M) `buried_dilation`, set by gather_matrix
    cut_active: np.ndarray | None = None   # (P, 6) bool: the slot holds a cut (derived from cut_plane, on first use)

    def average_over_members(self, values: np.ndarray, member_values: np.ndarray) -> np.ndarray:
        """values (M, C) at the cache points with each cluster point's row replaced by the
        area-weighted mean of member_values (K, C) over its members."""
        mem = self.members
        if mem is None or not len(mem.point):
            return values
        out = values.copy()
        acc = np.zeros((self.size, values.shape[1]))
        wsum = np.zeros(self.size)
        np.add.at(acc, mem.point, member_values * mem.area[:, None])
        np.add.at(wsum, mem.point, mem.area)
        rows = wsum > 0
        out[rows] = acc[rows] / wsum[rows, None]
        return out


    @property
    def size(self) -> int:
        return int(len(self.position))

    def lookup(self, tri: np.ndarray, back: np.ndarray, u: np.ndarray, v: np.ndarray,
               position: np.ndarray | None = None):
        """Cache point indices (N, 3) and weights (N, 3) for hits; weights 0 on black sides.
        Points marked invalid (buried: most of their rays hit back faces) get weight 0 and the
        others are renormalised, as lightmappers dilate over invalid texels; when all three are
        invalid the plain weights stay."""
        idx, w = self.lookup_plain(tri, back, u, v, position)
        return idx, renormalise_valid(idx, w, self.valid)

    def lookup_plain(self, tri: np.ndarray, back: np.ndarray, u: np.ndarray, v: np.ndarray,
                     position: np.ndarray | None = None):
        """`lookup` without the buried-point renormalisation. With the hits' positions (N, 3)
        (local frame), a lattice cell that a wall cuts (`lattice_cuts`) interpolates only the
        vertices on the hit's side of it."""
        side = back.astype(np.int64)
        base = self.tri_base[tri, side]
        u, v = lattice_uv(u, v)   # the points sit at shrunk barycentrics (renderer/lattice.py)
        local, w = lattice_weights(self.tri_level[tri], u, v)
        idx = np.where(base[:, None] >= 0, base[:, None] + local, 0)
        w = np.where(base[:, None] >= 0, w, 0.0)
        if position is not None and self.cut_offset is not None and len(tri):
            w = self._apply_cuts(tri, side, u, v, np.asarray(position, np.float64), w)
        return idx, w

    def _apply_cuts(self, tri, side, u, v, position, w):
        assert self.cut_offset is not None and self.cut_plane is not None and self.cut_mask is not None
        off = self.cut_offset[tri, side]
        rows = np.nonzero(off >= 0)[0]
        if not len(rows):
            return w
        if self.cut_active is None or len(self.cut_active) != len(self.cut_plane):
            self.cut_active = np.abs(self.cut_plane[:, :, :3]).sum(axis=2) > 0     # (P, 6) the slot holds a cut
        cell = off[rows] + lattice_cells(self.tri_level[tri[rows]], u[rows], v[rows])
        plane = self.cut_plane[cell]                                  # (R, 6, 4) one per cut
        mask = self.cut_mask[cell]                                    # (R, 6)
        active = self.cut_active[cell]                                # (R, 6)
        p = position[rows]
        hit_side = (plane[:, :, 0] * p[:, 0, None] + plane[:, :, 1] * p[:, 1, None] + plane[:, :, 2] * p[:, 2, None]
                    + plane[:, :, 3]) > 0                             # (R, 6)
        # 3-bit sets over the cell's vertices, per cut: bit v set when vertex v is on the hit's side
        # (an empty slot: every vertex), then intersected over the cuts
        hit_bits = np.where(hit_side, 7, 0)
        agree = np.where(active, ~(mask ^ hit_bits) & 7, 7)
        vertex_bits = (1 << np.arange(3))[None, :]

        def keep_weights(bits_per_cut: np.ndarray, sel) -> np.ndarray:
            bits = np.bitwise_and.reduce(bits_per_cut, axis=1)        # (R,)
            return w[rows[sel]] * ((bits[:, None] & vertex_bits) != 0)

        kept = keep_weights(agree, slice(None))
        total = kept.sum(axis=1, keepdims=True)
        # no vertex on the hit's side of every cut (1.5% of the texels a probe sees in Sponza went
        # black): first only the cuts the hit lies in front of count (a visible hit behind a cutting
        # surface's plane is not inside that solid: the plane runs on past the surface, e.g. a
        # block's side across the floor beside it), then a vertex within CUT_NEAR spacings of a
        # plane counts on both of its sides (a curved or small cutting surface's plane passes next
        # to vertices on the hit's side of the real surface: Sponza's arches)
        near_bits = np.where(active, (mask >> 3) & 7, 0)
        for loose in (lambda s: agree[s] | np.where(hit_side[s], 0, 7), lambda s: agree[s] | near_bits[s]):
            none = np.nonzero(total[:, 0] <= 0)[0]
            if not len(none):
                break
            kept[none] = keep_weights(loose(none), none)
            total[none] = kept[none].sum(axis=1, keepdims=True)
        out = w.copy()
        # still none (a sliver of a cell in a room's corner): black
        out[rows] = np.where(total > 0, kept / np.maximum(total, 1e-300), 0.0)
        return out


def renormalise_valid(idx: np.ndarray, w: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """Weights (N, 3) with invalid points' weight moved onto the valid ones of the same lookup."""
    if valid is None or not len(idx) or bool(valid.all()):   # nothing buried: the weights as they are
        return w
    vi = valid[idx]
    rows = np.flatnonzero((vi < 1).any(axis=1))   # lookups with a buried point; the others stay as they are
    if not len(rows):
        return w
    w_r = w[rows]
    wv = w_r * vi[rows]
    total = wv.sum(axis=1, keepdims=True)
    out = w.copy()
    out[rows] = np.where(total > 0, wv / np.where(total > 0, total, 1.0) * w_r.sum(axis=1, keepdims=True), w_r)
    return out


def normal_buckets(normals: np.ndarray, sub: int = _BUCKET_SUB) -> np.ndarray:
    """(N,) int64 bucket of each unit normal: the cube face it points through (6) times a
    sub x sub split of that face. A normal and its opposite always land on different faces.

    Axis-aligned normals (most walls) lie exactly on the sub = 2 split and 45-degree ones on a
    face border, where rounding noise (components of 1e-16 that a scale or an offset changes)
    decided the bucket, hence the clusters and the cache itself (issue 15: 4% SH on godot_zdm2
    moved by 100 m). Components within _BUCKET_SNAP of a border are snapped onto it first, and
    ties between axes go to the lower axis."""
    n = np.asarray(normals, np.float64)
    if not len(n):
        return np.zeros(0, np.int64)
    a = np.abs(n)
    axis = np.argmax(a >= a.max(axis=1, keepdims=True) - _BUCKET_SNAP, axis=1)
    rows = np.arange(len(n))
    major = np.maximum(a[rows, axis], 1e-30)
    face = axis * 2 + (n[rows, axis] < 0)

    def snapped(x):
        x = np.where(np.abs(x) < _BUCKET_SNAP, 0.0, x)
        return np.where(np.abs(np.abs(x) - 1.0) < _BUCKET_SNAP, np.sign(x), x)
    o1 = snapped(n[rows, (axis + 1) % 3] / major)
    o2 = snapped(n[rows, (axis + 2) % 3] / major)
    q1 = np.clip(np.floor((o1 + 1.0) * 0.5 * sub), 0, sub - 1).astype(np.int64)
    q2 = np.clip(np.floor((o2 + 1.0) * 0.5 * sub), 0, sub - 1).astype(np.int64)
    return (face * sub + q1) * sub + q2


@dataclass
class _Layout:
    """Where the points go at one spacing: per-triangle lattice levels for the triangles that
    own a lattice, and cluster ids (C clusters) for the sides of the triangles that share."""

    spacing: float
    level: np.ndarray          # (T,) lattice level (0 for clustered and degenerate triangles)
    owns: np.ndarray           # (T,) bool: the triangle owns its lattice
    cluster_side: np.ndarray   # (K,) 0 front / 1 back of each clustered triangle side
    cluster_tri: np.ndarray    # (K,) its triangle
    cluster_id: np.ndarray     # (K,) its cluster, 0..C-1
    clusters: int
    capped_level: int          # triangles whose lattice level was clamped to cache_max_level
    lattice_total: int         # points on the triangles that own a lattice

    @property
    def total(self) -> int:
        return int(self.lattice_total + self.clusters)


def _layout(tris: np.ndarray, normals: np.ndarray, areas: np.ndarray, edge: np.ndarray, double: np.ndarray,
            emissive: np.ndarray, spacing: float, max_level: int, buried: np.ndarray | None = None,
            warn_spacing: float | None = None) -> _Layout:
    """Points spent by area: a triangle at least `_CLUSTER_EDGE` spacings long keeps its own
    lattice (about area / spacing^2 points); smaller ones, which would each own a point however
    little area they hold, share: their sides are grouped into world-space cells of one spacing,
    per normal bucket (so the two sides of a wall, or opposite-facing surfaces, never share),
    then split wherever the members' offsets along the cluster's normal leave a gap of over
    `_LAYER_GAP` spacings (two same-facing layers, e.g. a floor and the slab under it).
    Emissive triangles keep their own points (analytic emitters need theirs). Lattice levels
    follow the longest edge, capped by area (`_AREA_LEVEL`), so slivers do not spend k^2 / 2
    points on a strip that holds almost no area; isosceles right triangles (quads) keep the
    edge's level."""
    degenerate = areas <= _DEGENERATE_AREA * spacing * spacing
    small = (edge < _CLUSTER_EDGE * spacing) & ~emissive & ~degenerate
    # level: one lattice step per spacing along the longest edge, but no more points than
    # _AREA_LEVEL x the area warrants (a sliver 10 spacings long holds ~nothing: a few points)
    by_area = np.ceil(_AREA_LEVEL * np.sqrt(2.0 * _LATTICE_DENSITY * areas) / spacing)  # k^2 / 2 points
    raw = np.where(edge < 0.5 * spacing, 0, np.minimum(np.ceil(edge / spacing), np.maximum(by_area, 1)))
    raw = raw.astype(np.int64)
    # capped: the triangles whose capped lattice is coarser than warn_spacing (default: spacing)
    capped = int(((raw > max_level) & (np.ceil(edge / (warn_spacing or spacing)) > max_level)).sum())
    level = np.minimum(raw, max_level)
    level[degenerate | small] = 0
    owns = ~small & ~degenerate
    sides = 1 + double.astype(np.int64)
    lattice_total = int((lattice_size(level) * sides)[owns].sum())

    rows = np.nonzero(small)[0]
    two = rows[double[rows]]
    k_tri = np.concatenate([rows, two])
    k_side = np.concatenate([np.zeros(len(rows), np.int64), np.ones(len(two), np.int64)])
    if not len(k_tri):
        return _Layout(spacing, level, owns, k_side, k_tri, np.zeros(0, np.int64), 0, capped, lattice_total)
    n_side = normals[k_tri] * np.where(k_side == 0, 1.0, -1.0)[:, None]
    centre = tris[k_tri].mean(axis=1)
    cell = np.floor(centre / spacing).astype(np.int64)
    key = np.concatenate([normal_buckets(n_side)[:, None], cell], axis=1)
    if buried is not None:   # buried sides (inside other geometry) never darken a visible cluster
        key = np.concatenate([key, buried[k_tri, k_side][:, None].astype(np.int64)], axis=1)
    _, cluster = np.unique(key, axis=0, return_inverse=True)
    cluster = cluster.reshape(-1)
    # split each cell's cluster at gaps along its (area-weighted) mean normal
    a = areas[k_tri]
    mean_n = np.zeros((cluster.max() + 1, 3))
    np.add.at(mean_n, cluster, n_side * a[:, None])
    mean_n /= np.maximum(np.linalg.norm(mean_n, axis=1, keepdims=True), 1e-300)
    h = (centre * mean_n[cluster]).sum(axis=1)
    order = np.lexsort((h, cluster))
    new = np.ones(len(order), bool)
    new[1:] = (cluster[order][1:] != cluster[order][:-1]) | (np.diff(h[order]) > _LAYER_GAP * spacing)
    final = np.empty(len(order), np.int64)
    final[order] = np.cumsum(new) - 1
    return _Layout(spacing, level, owns, k_side, k_tri, final, int(new.sum()), capped, lattice_total)


def build_surface_cache(scene: Scene, triangles_local: np.ndarray, settings: BakeSettings,
                        diagonal: float, caster: RayCaster | None = None, eps: float = 0.0,
                        focus_diagonal: float | None = None) -> SurfaceCache:
    """Lay out the cache on every reflecting or emitting triangle side: lattices on triangles
    of at least `_CLUSTER_EDGE` spacings, shared cluster points on the smaller ones (see
    `_layout`). The spacing is min(diagonal, focus_diagonal) / cache_density: focus_diagonal
    is the size of the region the probes see up close (renderer.bake.probe_focus_diagonal).
    If the points needed exceed `cache_max_points` the spacing grows until they fit,
    and the cache's stats carry a warning that says so. Triangles longer than cache_max_level
    steps keep that many (a far ground); the warning names those whose lattice is coarser than
    the whole scene's diagonal / cache_density."""
    tris = triangles_local
    t_count = len(tris)
    areas = scene.triangle_areas
    normals = scene.face_normals
    double = scene.triangle_double_sided()
    emissive_mats = np.array([float(np.max(m.emissive)) > 0 for m in scene.materials], bool)
    emissive = emissive_mats[scene.material_index] if t_count else np.zeros(0, bool)
    edge = np.linalg.norm(tris - np.roll(tris, 1, axis=1), axis=2).max(axis=1) if t_count else np.zeros(0)
    scene_spacing = diagonal / settings.cache_density
    wanted = min(diagonal, focus_diagonal or diagonal) / settings.cache_density
    spacing = wanted
    buried, openness = _buried_sides(tris, normals, areas, double, emissive, caster, eps, settings.seed,
                                     min_area=_DEGENERATE_AREA * wanted * wanted, reach=wanted) \
        if caster is not None and t_count else (None, None)
    needed = None
    warnings: list[dict] = []
    while True:
        lay = _layout(tris, normals, areas, edge, double, emissive, spacing, settings.cache_max_level, buried,
                      max(spacing, scene_spacing))
        if needed is None:
            needed = lay.total
        if lay.total <= settings.cache_max_points or spacing > diagonal:
            break
        spacing *= 1.25
    if spacing > wanted:
        warnings.append({
            "setting": "cache_max_points", "value": settings.cache_max_points, "needed": int(needed),
            "message": f"surface cache: {needed} points needed at spacing {wanted:.3g} m (cache_density "
                       f"{settings.cache_density:g}) exceed cache_max_points={settings.cache_max_points}; "
                       f"spacing raised to {spacing:.3g} m ({lay.total} points), so indirect light is "
                       f"{spacing / wanted:.2g}x coarser than asked: raise cache_max_points to >= {needed}"})
    if lay.capped_level:
        warnings.append({
            "setting": "cache_max_level", "value": settings.cache_max_level,
            "message": f"surface cache: {lay.capped_level} triangles are longer than cache_max_level="
                       f"{settings.cache_max_level} lattice steps of {spacing:.3g} m; their lattice is "
                       f"coarser than the spacing: raise cache_max_level"})
    cache = _assemble_cache(scene, tris, lay, areas, normals, double, openness)
    cut_cells = lattice_cuts(cache, tris, caster) if caster is not None and t_count else 0
    refined = np.zeros(t_count, bool)
    orphan = np.zeros(t_count, bool)
    sides = 1 + double.astype(np.int64)
    rounds = settings.cache_refine_rounds
    for _ in range(rounds if cut_cells and caster is not None else 0):
        assert caster is not None   # cut_cells > 0 needs one
        # a cell that cuts split into pieces none of whose vertices lies on a piece's side of every
        # cut (a vault's strip between a wall and the ceiling it pierces, its vertices outside the
        # wall and inside the roof) has no value of its own there: the lookup's fallbacks read the
        # vertices across the wall (Sponza's sealed gallery: band 0 4.5x the truth). Such triangles
        # get a lattice twice as fine, cheapest first, within cache_max_points, in up to
        # `cache_refine_rounds` rounds (cornellbox_vinc3r's ceiling then put points 1.5 mm beside its
        # lamp's sides: `direct_emitter_irradiance` and `_FootprintSampler` keep them to their cells' mean).
        orphan = orphan_cut_triangles(cache) & lay.owns & (lay.level < settings.cache_max_level)
        finer = np.minimum(2 * lay.level, settings.cache_max_level)
        cost = (lattice_size(finer) - lattice_size(lay.level)) * sides
        rows = np.nonzero(orphan)[0]
        rows = rows[np.argsort(cost[rows], kind="stable")]
        rows = rows[np.cumsum(cost[rows]) <= settings.cache_max_points - lay.total]
        if not len(rows):
            break
        lay.level = lay.level.copy()
        lay.level[rows] = finer[rows]
        lay.lattice_total += int(cost[rows].sum())
        refined[rows] = True
        orphan[rows] = False
        cache = _assemble_cache(scene, tris, lay, areas, normals, double, openness)
        cut_cells = lattice_cuts(cache, tris, caster)
        if not cut_cells:
            orphan[:] = False
            break
    else:
        if cut_cells and rounds:
            orphan = orphan_cut_triangles(cache) & lay.owns & (lay.level < settings.cache_max_level)
    if orphan.any():
        warnings.append({
            "setting": "cache_max_points", "value": settings.cache_max_points,
            "message": f"surface cache: {int(orphan.sum())} triangles keep cut cells with pieces that hold no "
                       f"lattice point of their own (refined {rounds} times at most, within "
                       f"cache_max_points={settings.cache_max_points}); their lookups there read vertices "
                       f"across the cut: raise cache_max_points or cache_density"})
    n_lattice = int(lay.lattice_total)
    cache.stats = {"spacing_requested": wanted, "lattice_points": n_lattice, "cluster_points": lay.clusters,
                   "cut_cells": cut_cells, "refined_triangles": int(refined.sum()),
                   "orphan_triangles": int(orphan.sum()),
                   "clustered_sides": int(len(lay.cluster_tri)),
                   "degenerate_triangles": int((areas <= _DEGENERATE_AREA * spacing * spacing).sum()),
                   "warnings": warnings}
    return cache


def _assemble_cache(scene: Scene, tris: np.ndarray, lay: _Layout, areas: np.ndarray, normals: np.ndarray,
                    double: np.ndarray, openness: np.ndarray | None = None) -> SurfaceCache:
    """The cache's points for layout `lay`: each owning triangle side's lattice (barycentrics
    shrunk towards the centroid, prefiltered materials), then the cluster points, whose members
    count with their area x (`_OPEN_FLOOR` + openness)^2 (`_buried_sides`; area alone without it)."""
    t_count = len(tris)
    spacing = lay.spacing
    level = lay.level
    owns = lay.owns
    counts = np.where(owns, lattice_size(level), 0)
    side_counts = np.stack([counts, np.where(double & owns, counts, 0)], axis=1).ravel()
    starts = np.concatenate([[0], np.cumsum(side_counts)[:-1]]).reshape(t_count, 2) if t_count else \
        np.zeros((0, 2), np.int64)
    tri_base = np.full((t_count, 2), -1, dtype=np.int64)
    tri_base[owns, 0] = starts[owns, 0]
    tri_base[owns & double, 1] = starts[owns & double, 1]
    n_lattice = int(side_counts.sum())
    tri_base[lay.cluster_tri, lay.cluster_side] = n_lattice + lay.cluster_id

    # lattice points: per level, the lattice barycentrics shrunk towards the centroid
    id_parts: list[np.ndarray] = []
    u_parts: list[np.ndarray] = []
    v_parts: list[np.ndarray] = []
    for lv in np.unique(level[owns]):
        rows = np.nonzero(owns & (level == lv))[0]
        uv = lattice_barycentrics(int(lv))
        id_parts.append(np.repeat(rows, len(uv)))
        u_parts.append(np.tile(uv[:, 0], len(rows)))
        v_parts.append(np.tile(uv[:, 1], len(rows)))
    # reorder into the tri_base layout (front side of triangle t, then its back side)
    tri_ids = np.concatenate(id_parts) if id_parts else np.zeros(0, np.int64)
    bary_u = np.concatenate(u_parts) if u_parts else np.zeros(0)
    bary_v = np.concatenate(v_parts) if v_parts else np.zeros(0)
    order = np.argsort(tri_ids, kind="stable")
    tri_ids, bary_u, bary_v = tri_ids[order], bary_u[order], bary_v[order]
    owned_counts = counts[owns]
    firsts = np.concatenate([[0], np.cumsum(owned_counts)[:-1]]).astype(np.int64) if len(owned_counts) else \
        np.zeros(0, np.int64)
    front_local = np.arange(len(tri_ids)) - np.repeat(firsts, owned_counts)
    u_s = (bary_u - 1 / 3) * (1 - _SHRINK) + 1 / 3
    v_s = (bary_v - 1 / 3) * (1 - _SHRINK) + 1 / 3
    bary = np.stack([1 - u_s - v_s, u_s, v_s], axis=1)
    pos_front = np.einsum("nk,nkj->nj", bary, tris[tri_ids])
    albedo_front, emission_front = _prefiltered_materials(scene, tri_ids, bary, level[tri_ids])

    total = n_lattice + lay.clusters
    position = np.zeros((total, 3))
    normal = np.zeros((total, 3))
    triangle = np.zeros(total, np.int64)
    albedo = np.zeros((total, 3))
    emission = np.zeros((total, 3))
    for side in (0, 1):
        keep = tri_base[tri_ids, side] >= 0
        dst = tri_base[tri_ids[keep], side] + front_local[keep]
        position[dst] = pos_front[keep]
        normal[dst] = normals[tri_ids[keep]] * (1.0 if side == 0 else -1.0)
        triangle[dst] = tri_ids[keep]
        albedo[dst] = albedo_front[keep]
        emission[dst] = emission_front[keep]
    if lay.clusters:
        _fill_clusters(scene, tris, normals, areas, lay, n_lattice, position, normal, triangle, albedo,
                       emission)
    cache = SurfaceCache(tri_base, level, position, normal, triangle, np.clip(albedo, 0.0, 1.0),
                         np.maximum(emission, 0.0), spacing)
    if lay.clusters:
        sign = np.where(lay.cluster_side == 0, 1.0, -1.0)[:, None]
        # a cluster's value is what its members see, weighted as a viewer sees them: by area and by
        # how open each is (Sponza's clusters of mouldings and capitals averaged the crevices, which
        # no probe sees, at their area: 5% too dark where probes looked at them); squared: Sponza's
        # SH error 2.1% -> 1.8% on the bench's 16 probes, 2.4% -> 2.3% on 32 others
        weight = areas[lay.cluster_tri] if openness is None else \
            areas[lay.cluster_tri] * (_OPEN_FLOOR + openness[lay.cluster_tri, lay.cluster_side]) ** 2
        cache.members = ClusterMembers(n_lattice + lay.cluster_id, lay.cluster_tri, weight,
                                       tris[lay.cluster_tri].mean(axis=1), normals[lay.cluster_tri] * sign)
    return cache

def refresh_cache_emission(scene: Scene, triangles_local: np.ndarray, cache: SurfaceCache) -> None:
    """Recompute cache.emission (M, 3) from `scene`'s materials on the cache's own layout (a relight:
    same geometry, other emission strengths). Only emissive triangles' lattice points emit (they
    never cluster); their barycentrics and prefiltering are `build_surface_cache`'s."""
    emission = np.zeros_like(cache.emission)
    emissive_mats = np.array([float(np.max(m.emissive)) > 0 for m in scene.materials], bool)
    rows = np.nonzero(emissive_mats[scene.material_index] & (cache.tri_base[:, 0] >= 0))[0] \
        if len(scene.material_index) else np.zeros(0, np.int64)
    for lv in np.unique(cache.tri_level[rows]):
        tri = rows[cache.tri_level[rows] == lv]
        uv = lattice_barycentrics(int(lv))
        u_s = (uv[:, 0] - 1 / 3) * (1 - _SHRINK) + 1 / 3
        v_s = (uv[:, 1] - 1 / 3) * (1 - _SHRINK) + 1 / 3
        bary = np.tile(np.stack([1 - u_s - v_s, u_s, v_s], axis=1), (len(tri), 1))
        tri_ids = np.repeat(tri, len(uv))
        _, emi = _prefiltered_materials(scene, tri_ids, bary, np.full(len(tri_ids), lv))
        local = np.tile(np.arange(len(uv)), len(tri))
        for side in (0, 1):
            base = cache.tri_base[tri_ids, side]
            keep = base >= 0
            emission[base[keep] + local[keep]] = emi[keep]
    cache.emission = np.maximum(emission, 0.0)


CUT_LIFT = 0.02   # x cache spacing: the edge rays of `lattice_cuts` run this far above the surface
CUT_SNAP = 1e-3   # x cache spacing: the edge rays skip this much at either end, and a cut's plane is
                  # stored this much behind the surface, so that cell vertices and hits on the surface
                  # (a wall through a vertex, a texel ray along a wall's foot) are on its + side, not
                  # on whichever side rounding put them
CUT_SLOTS = 6     # cut planes per lattice cell: each of its 3 edges traced from both ends
CUT_NEAR = 0.05   # x spacing: where no cell vertex is on a hit's side of all cuts, one this near a plane is on both


def lattice_cuts(cache: SurfaceCache, triangles_local: np.ndarray, caster: RayCaster) -> int:
    """Find the lattice cells that a wall cuts (a ceiling slab running on past a wall's top, a
    floor under a block or a wall): a ray along each cell edge, CUT_LIFT spacings above the
    surface, that hits something marks the edge with the plane of the surface it hit. Lookups
    then interpolate only the cell's vertices on the hit's side of every such plane (two walls
    meeting in a corner cut one cell twice), so light on one
    side of a wall does not bleed along one large triangle to the other. Sets cache.cut_offset /
    cut_plane / cut_mask; returns the number of cut cells."""
    t_count = len(cache.tri_base)
    offsets = np.full((t_count, 2), -1, np.int64)
    planes, masks = [], []
    rows_total = 0
    cut_cells = 0
    lift = CUT_LIFT * cache.spacing
    snap = CUT_SNAP * cache.spacing
    face_n = np.cross(triangles_local[:, 1] - triangles_local[:, 0], triangles_local[:, 2] - triangles_local[:, 0])
    face_n /= np.maximum(np.linalg.norm(face_n, axis=1, keepdims=True), 1e-300)
    for level in np.unique(cache.tri_level):
        if level < 1:
            continue
        cells = lattice_cell_vertices(int(level))                 # (C, 3) local, -1 unused
        used = cells[:, 0] >= 0
        for side in (0, 1):
            sides = np.nonzero((cache.tri_level == level) & (cache.tri_base[:, side] >= 0))[0]
            if not len(sides):
                continue
            for start in range(0, len(sides), max(1, 200_000 // len(cells))):
                checkpoint()
                group = sides[start:start + max(1, 200_000 // len(cells))]
                base = cache.tri_base[group, side]
                vert = base[:, None, None] + np.where(used[None, :, None], cells[None], 0)   # (G, C, 3)
                p = cache.position[vert] + cache.normal[vert] * lift
                start_pts = np.concatenate([p, np.roll(p, -1, axis=2)], axis=2)    # (G, C, 6, 3)
                end_pts = np.concatenate([np.roll(p, -1, axis=2), p], axis=2)      # edges both ways
                step = (end_pts - start_pts).reshape(-1, 3)
                length = np.linalg.norm(step, axis=1)
                ok = np.repeat(np.broadcast_to(used[None], (len(group), len(cells))).ravel(), CUT_SLOTS) & (length > 0)
                hit_tri: np.ndarray = np.full(len(step), -1, np.int64)
                if ok.any():
                    d = step[ok] / length[ok, None]
                    origin_pts = start_pts.reshape(-1, 3)[ok]
                    # each edge is traced from both ends (a cell in a room's corner crosses two walls,
                    # one seen first from each end), twice, 1% of its length to either side within
                    # the surface: a ray along the edge itself can slip through the crack where two
                    # walls meet
                    side_normal = np.repeat(cache.normal[base], len(cells) * CUT_SLOTS, axis=0)[ok]
                    side_dir = np.cross(side_normal, d)
                    side_dir *= (0.01 * length[ok] / np.maximum(np.linalg.norm(side_dir, axis=1), 1e-300))[:, None]
                    for shift in (side_dir, -side_dir):
                        o = origin_pts + shift
                        hits = caster.trace(o, d, t_min=snap, t_max=length[ok] - snap)
                        new = hits.hit & (hit_tri[ok] < 0)
                        where = np.nonzero(ok)[0][new]
                        hit_tri[where] = hits.triangle[new]
                hit_tri = hit_tri.reshape(len(group), len(cells), CUT_SLOTS)
                is_cut = np.any(hit_tri >= 0, axis=2)
                sides_cut = is_cut.any(axis=1)
                if not sides_cut.any():
                    continue
                g_idx = np.nonzero(sides_cut)[0]
                gi, ci, ei = np.nonzero(hit_tri[g_idx] >= 0)             # every cut: its own plane
                cutter = hit_tri[g_idx[gi], ci, ei]
                n = face_n[cutter]
                plane = np.zeros((len(g_idx), len(cells), CUT_SLOTS, 4))
                plane[gi, ci, ei, :3] = n
                # the hit triangle's own plane (float64, not the float32 hit point's), CUT_SNAP behind it
                plane[gi, ci, ei, 3] = -np.einsum("ij,ij->i", n, triangles_local[cutter, 0]) + snap
                x = cache.position[vert[g_idx[gi], ci]]                # (K, 3, 3) the cell's vertices
                offset = np.einsum("kvj,kj->kv", x, n) + plane[gi, ci, ei, 3][:, None]
                above = offset > 0
                near = np.abs(offset) < CUT_NEAR * cache.spacing
                mask = np.zeros((len(g_idx), len(cells), CUT_SLOTS), np.int64)
                mask[gi, ci, ei] = (above * (1 << np.arange(3))).sum(axis=1) + (near * (8 << np.arange(3))).sum(axis=1)
                offsets[group[g_idx], side] = rows_total + np.arange(len(g_idx)) * len(cells)
                rows_total += len(g_idx) * len(cells)
                planes.append(plane.reshape(-1, CUT_SLOTS, 4))
                masks.append(mask.reshape(-1, CUT_SLOTS))
                cut_cells += int(is_cut[g_idx].sum())
    if planes:
        cache.cut_offset = offsets
        cache.cut_plane = np.concatenate(planes)
        cache.cut_mask = np.concatenate(masks)
    return cut_cells


# barycentric test points of a cut cell (its centroid and one between each pair of its vertices):
# each must have a vertex on its side of every cut the cell holds (`orphan_cut_triangles`)
_ORPHAN_TESTS = np.array([[1 / 3, 1 / 3, 1 / 3], [0.4, 0.4, 0.2], [0.2, 0.4, 0.4], [0.4, 0.2, 0.4]])


def orphan_cut_triangles(cache: SurfaceCache) -> np.ndarray:
    """(T,) bool: triangles with a cut cell (`lattice_cuts`) one of whose `_ORPHAN_TESTS` points
    has no cell vertex on its side of every cut plane, i.e. a piece of the cell that the lookup
    cannot interpolate from its own side (`SurfaceCache._apply_cuts` then falls back to vertices
    across a cut). A finer lattice puts vertices into such pieces. Pieces inside solids (between
    a thin wall's two faces) count too: the cut planes alone cannot tell them from a corridor
    between two walls, and leaving them out left Sponza's gallery probe 6x too bright."""
    flag = np.zeros(len(cache.tri_base), bool)
    if cache.cut_offset is None or cache.cut_plane is None or cache.cut_mask is None:
        return flag
    for level in np.unique(cache.tri_level):
        if level < 1:
            continue
        cells = lattice_cell_vertices(int(level))
        used = cells[:, 0] >= 0
        step = max(1, 200_000 // len(cells))
        for side in (0, 1):
            sides = np.nonzero((cache.tri_level == level) & (cache.cut_offset[:, side] >= 0))[0]
            for start in range(0, len(sides), step):
                checkpoint()
                group = sides[start:start + step]
                rows = cache.cut_offset[group, side][:, None] + np.arange(len(cells))[None]   # (G, C)
                plane, mask = cache.cut_plane[rows], cache.cut_mask[rows]                   # (G, C, 6, 4), (G, C, 6)
                active = np.abs(plane[..., :3]).sum(axis=-1) > 0
                vert = cache.tri_base[group, side][:, None, None] + np.where(used[None, :, None], cells[None], 0)
                x = np.einsum("tv,gcvj->gctj", _ORPHAN_TESTS, cache.position[vert])           # (G, C, 4, 3)
                test_side = np.einsum("gcsj,gctj->gcts", plane[..., :3], x) + plane[..., 3][:, :, None, :] > 0
                vertex_side = ((mask[..., None] >> np.arange(3)) & 1).astype(bool)             # (G, C, 6, 3)
                same = (vertex_side[:, :, None] == test_side[..., None]) | ~active[:, :, None, :, None]
                bad = ~same.all(axis=3).any(axis=3) & (used[None, :, None] & active.any(axis=2)[:, :, None])
                flag[group[bad.any(axis=(1, 2))]] = True
    return flag


def _buried_sides(tris, normals, areas, double, emissive, caster: RayCaster, eps: float, seed: int,
                  rays: int = _BURIED_RAYS, min_area: float = 0.0,
                  reach: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(T, 2) bool: the side's centroid sees mostly back faces (it lies inside other geometry:
    Sponza's overlapping solids hold half of its surface), by `rays` cosine rays; such sides
    cluster apart from visible ones, whose mean they would otherwise darken. Triangles of at
    most `min_area` (degenerate at the requested spacing: `_DEGENERATE_AREA`) are left out: their
    normal is rounding noise. Also (T, 2) float: the share of those rays that hit nothing within
    `reach` (how open the side is: 1 where it was not traced)."""
    t_count = len(tris)
    out = np.zeros((t_count, 2), bool)
    openness = np.ones((t_count, 2))
    rows = np.nonzero((areas > min_area) & ~emissive)[0]
    sides = [(rows, 0), (rows[double[rows]], 1)]
    local = cosine_directions(rays)
    # one angle per (triangle, side) drawn for every triangle, so that a side's rays do not depend
    # on how many triangles before it are degenerate (rounding decides some slivers' zero area)
    spin = np.random.default_rng([seed, 16]).uniform(0, 2 * np.pi, (t_count, 2))
    for r, side in sides:
        if not len(r):
            continue
        n = normals[r] * (1.0 if side == 0 else -1.0)
        t, b = orthonormal_frames(n)
        phi = spin[r, side]
        c, s_ = np.cos(phi)[:, None], np.sin(phi)[:, None]
        t, b = c * t + s_ * b, -s_ * t + c * b
        d = (local[None, :, 0:1] * t[:, None] + local[None, :, 1:2] * b[:, None] + local[None, :, 2:3] * n[:, None])
        o = tris[r].mean(axis=1) + n * eps
        step = max(1, (1 << 20) // rays)
        for start in range(0, len(r), step):   # chunked: memory and cancellation
            checkpoint()
            part = slice(start, start + step)
            # an inside test: a back face wins a tie with a coincident front face (renderer/raycast.py)
            hits = caster.trace(np.repeat(o[part], rays, axis=0), d[part].reshape(-1, 3), t_min=eps, ties="back")
            out[r[part], side] = (hits.hit & hits.back).reshape(-1, rays).mean(axis=1) > 0.5
            openness[r[part], side] = (~hits.hit | (hits.t > reach)).reshape(-1, rays).mean(axis=1)
    return out, openness


def _fill_clusters(scene: Scene, tris, normals, areas, lay: _Layout, offset: int, position, normal, triangle,
                   albedo, emission) -> None:
    """One point per cluster: on its member nearest the members' area-weighted centroid (so that
    rays start on a real surface, not inside a curved one), with the area-weighted mean normal,
    albedo and emission of its members (each member's prefiltered over its whole area)."""
    c = lay.clusters
    k_tri, cid = lay.cluster_tri, lay.cluster_id
    sign = np.where(lay.cluster_side == 0, 1.0, -1.0)[:, None]
    a = areas[k_tri]
    centre = tris[k_tri].mean(axis=1)
    bary = np.full((len(k_tri), 3), 1.0 / 3.0)
    alb, emi = _prefiltered_materials(scene, k_tri, bary, np.zeros(len(k_tri), np.int64))
    weight = np.zeros(c)
    np.add.at(weight, cid, a)
    weight = np.maximum(weight, 1e-300)[:, None]
    mean = np.zeros((c, 3))
    np.add.at(mean, cid, centre * a[:, None])
    mean /= weight
    n_mean = np.zeros((c, 3))
    np.add.at(n_mean, cid, normals[k_tri] * sign * a[:, None])
    n_mean /= np.maximum(np.linalg.norm(n_mean, axis=1, keepdims=True), 1e-300)
    for src, dst in ((alb, albedo), (emi, emission)):
        acc = np.zeros((c, 3))
        np.add.at(acc, cid, src * a[:, None])
        dst[offset:] = acc / weight
    # nearest member to the centroid; equal distances (a quad's two halves are symmetric about
    # its centre) tie to the lower triangle index, not to whichever rounding put nearer
    d2 = np.round(((centre - mean[cid]) ** 2).sum(axis=1) / lay.spacing ** 2, 9)
    order = np.lexsort((k_tri, d2, cid))
    first = order[np.concatenate([[True], cid[order][1:] != cid[order][:-1]])]
    rep = np.empty(c, np.int64)
    rep[cid[first]] = first
    position[offset:] = centre[rep]
    normal[offset:] = n_mean
    triangle[offset:] = k_tri[rep]


def _prefiltered_materials(scene: Scene, tri: np.ndarray, bary: np.ndarray, level: np.ndarray,
                           taps: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Albedo and emission (N, 3) at cache points, averaged over each point's lattice cell
    (a stratified set of `taps` barycentric offsets of up to half a lattice step, kept inside
    the triangle) so that texture detail finer than the cache spacing is averaged, not aliased."""
    has_texture = any(m.base_color_texture is not None or m.emissive_texture is not None for m in scene.materials)
    if not has_texture or not len(tri):
        return surface_albedo(scene, tri, bary), surface_emission(scene, tri, bary)
    side = int(np.ceil(np.sqrt(taps)))
    g = (np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2) + 0.5) / side - 0.5
    step = 1.0 / np.maximum(level, 1).astype(np.float64)          # one lattice step in barycentrics
    step = np.where(level == 0, 2.0 / 3.0, step)                   # one value per triangle: its whole area
    albedo = np.zeros((len(tri), 3))
    emission = np.zeros((len(tri), 3))
    for du, dv in g:
        b = bary.copy()
        b[:, 1] += du * step
        b[:, 2] += dv * step
        b = np.clip(b, 0.0, None)
        b[:, 0] = np.clip(1.0 - b[:, 1] - b[:, 2], 0.0, None)
        b /= b.sum(axis=1, keepdims=True)
        albedo += surface_albedo(scene, tri, b)
        emission += surface_emission(scene, tri, b)
    return albedo / len(g), emission / len(g)


# ---------------------------------------------------------------------------------------------
@dataclass
class EmitterSet:
    """Analytic emitters: triangles (J, 3, 3) local frame, their ids (J,), mean radiance (J, 3),
    double-sided flags (J,); `gathered` (T,) bool marks emissive triangles left to the gather."""

    ids: np.ndarray
    triangles: np.ndarray
    radiance: np.ndarray
    double_sided: np.ndarray
    gathered: np.ndarray
    gathered_power: float = 0.0   # fraction of the emitted power (radiance x area) left to the gather

    @property
    def count(self) -> int:
        return int(len(self.ids))


def select_emitters(scene: Scene, triangles_local: np.ndarray, max_analytic: int) -> EmitterSet:
    """Mean emitted radiance per triangle (degree-5 rule over the triangle); the brightest
    `max_analytic` by power are analytic, the rest gathered (their light reaches the cache
    through the gather rays, and the probes through the rasterised capture)."""
    t_count = len(triangles_local)
    emissive_mats = [i for i, m in enumerate(scene.materials) if np.max(m.emissive) > 0]
    candidates = np.nonzero(np.isin(scene.material_index, emissive_mats) & (scene.triangle_areas > 0))[0]
    gathered = np.zeros(t_count, bool)
    if not len(candidates):
        return EmitterSet(candidates, np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, bool), gathered)
    tri = np.repeat(candidates, len(TRIANGLE_RULE_WEIGHTS))
    bary = np.tile(TRIANGLE_RULE_BARY, (len(candidates), 1))
    le = surface_emission(scene, tri, bary).reshape(len(candidates), len(TRIANGLE_RULE_WEIGHTS), 3)
    mean = np.einsum("q,nqc->nc", TRIANGLE_RULE_WEIGHTS, le)
    power = mean.max(axis=1) * scene.triangle_areas[candidates]
    keep = power > 0
    candidates, mean, power = candidates[keep], mean[keep], power[keep]
    # by power, ties by triangle index (relative rounding keeps the order the same at any scale)
    order = np.lexsort((candidates, -np.round(power / power.max(), 9)))
    analytic = order[:max_analytic]
    gathered[candidates[order[max_analytic:]]] = True
    ids = candidates[analytic]
    left = float(power[order[max_analytic:]].sum() / max(power.sum(), 1e-300))
    return EmitterSet(ids, triangles_local[ids], mean[analytic], scene.triangle_double_sided()[ids], gathered,
                      left)


def emitter_visibility(caster: RayCaster, points: np.ndarray, weights_normal: np.ndarray | None,
                       emitters: EmitterSet, pair_point: np.ndarray, pair_emitter: np.ndarray,
                       samples: int, seed: int, eps: float) -> np.ndarray:
    """Visible fraction (pairs,) of emitter triangles from points, by `samples` shadow rays to
    stratified points on the triangle, weighted by their contribution (ratio estimator)."""
    if not len(pair_point):
        return np.zeros(0)
    # The random choices depend only on (seed, samples) and on each pair's own indices, never on
    # how many pairs came before, so a bake does not change when rounding moves one pair in or out.
    bary = triangle_samples(samples, np.random.default_rng([seed, samples]))   # (S, 3)
    tri = emitters.triangles[pair_emitter]                                      # (n, 3, 3)
    # rotate the sample set per pair (cyclic shift of barycentrics) to decorrelate neighbours
    shift = (pair_point.astype(np.int64) * 2654435761 + pair_emitter.astype(np.int64) * 40503 + seed) % 3
    rotated = np.stack([bary, bary[:, [1, 2, 0]], bary[:, [2, 0, 1]]])          # (3, S, 3)
    origin = points[pair_point]                                             # (n, 3)
    et = emitters.triangles
    n_e = np.cross(et[:, 1] - et[:, 0], et[:, 2] - et[:, 0])
    n_e /= np.maximum(np.linalg.norm(n_e, axis=1, keepdims=True), 1e-300)

    def rays(rows: np.ndarray | slice, cols: slice) -> tuple[np.ndarray, np.ndarray]:
        """Unit directions (r, s, 3) and distances (r, s) to samples `cols` of pairs `rows`."""
        delta = np.matmul(rotated[shift[rows]][:, cols], tri[rows]) - origin[rows, None, :]
        dist = np.sqrt(np.square(delta).sum(axis=2))
        return delta / np.maximum(dist[..., None], 1e-30), dist

    def weights(rows: np.ndarray | slice, dirs: np.ndarray, dist: np.ndarray) -> np.ndarray:
        w = np.abs(np.matmul(dirs, n_e[pair_emitter[rows], :, None])[..., 0]) / np.maximum(dist, 1e-30) ** 2
        if weights_normal is not None:
            w *= np.maximum(np.matmul(dirs, weights_normal[pair_point[rows], :, None])[..., 0], 0.0)
        return w

    # Adaptive: a first quarter of the (stratified, shuffled) samples; pairs on which they all
    # agree (fully visible or fully blocked: most pairs) stop there (their ratio estimate is exactly
    # 1 or 0, so their other samples' weights are never formed), the rest trace them all.
    first = samples if samples <= 8 else max(4, samples // 4)
    n = len(pair_point)
    dirs, dist = rays(slice(None), slice(0, first))
    hits = caster.trace(np.repeat(origin, first, axis=0), dirs.reshape(-1, 3), t_min=eps,
                        t_max=(dist * (1.0 - 1e-4) - eps).reshape(-1), any_hit=True)
    seen = (~hits.hit).reshape(n, first)
    unanimous = seen.all(axis=1) | ~seen.any(axis=1)
    frac = seen[:, 0].astype(float)
    rest = np.nonzero(~unanimous)[0]
    if len(rest):
        visible = np.zeros((len(rest), samples), bool)
        visible[:, :first] = seen[rest]
        w = np.zeros((len(rest), samples))
        w[:, :first] = weights(rest, dirs[rest], dist[rest])
        if first < samples:
            more_dirs, more_dist = rays(rest, slice(first, samples))
            more = caster.trace(np.repeat(origin[rest], samples - first, axis=0), more_dirs.reshape(-1, 3),
                                t_min=eps, t_max=(more_dist * (1.0 - 1e-4) - eps).reshape(-1), any_hit=True)
            visible[:, first:] = (~more.hit).reshape(len(rest), samples - first)
            w[:, first:] = weights(rest, more_dirs, more_dist)
        total = w.sum(axis=1)
        frac[rest] = np.divide((w * visible).sum(axis=1), total, out=visible.mean(axis=1).astype(float),
                               where=total > 0)
    return frac


_NEAR_EMITTER = 2.0       # x a lattice point's step: nearer an emitter triangle, its light is its support's mean
_FOOTPRINT_SAMPLES = 64   # stratified points on an emitter triangle for that mean (`_footprint_emitter_irradiance`)
_MASS_TAPS = 16           # taps per cell for the points' interpolation masses there
_FOOTPRINT_BATCH = 1 << 17   # (sample, cell) pairs evaluated at once (bounded memory, few numpy calls)
_ACROSS = 0.5             # |cos| between an emitter's and a point's normals below which the emitter crosses it
_FOOTPRINT_GATHER = True  # lattice points gather from their supports (`_FootprintSampler`)
_FOOTPRINT_EVERY = True   # ... every lattice point's (False: only those of cut cells, before issue 12)


def lattice_footprints(cache: SurfaceCache) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per cache point (M of them): its local lattice index (M,) (-1 on cluster and level-0
    points, which have no lattice), its side (M,) int (0 front, 1 back), its triangle's corners
    (M, 3, 3) (local frame, unshrunk: the surface the lookups' hits lie on) and its lattice step
    (M,), the longest edge / level (0 without a lattice). Derived from the cache's own points
    (the corners are its corner points, un-shrunk by _SHRINK), not from the scene."""
    m = cache.size
    local = np.full(m, -1, np.int64)
    corners = np.zeros((m, 3, 3))
    step = np.zeros(m)
    tri = cache.triangle
    level = cache.tri_level[tri] if m else np.zeros(0, np.int64)
    base1 = cache.tri_base[tri, 1] if m else np.zeros(0, np.int64)
    points = np.arange(m)
    side = ((base1 >= 0) & (points >= base1)).astype(np.int64)
    base = np.where(side == 1, base1, cache.tri_base[tri, 0] if m else base1)
    lattice = (level >= 1) & (base >= 0) & (points >= base) & (points - base < lattice_size(level))
    for lv in np.unique(level[lattice]):
        rows = np.nonzero(lattice & (level == lv))[0]
        k = int(lv)
        local[rows] = points[rows] - base[rows]
        first = base[rows]
        shrunk = np.stack([cache.position[first + int(lattice_index(k, 0, 0))],
                           cache.position[first + int(lattice_index(k, k, 0))],
                           cache.position[first + int(lattice_index(k, 0, k))]], axis=1)
        centre = shrunk.mean(axis=1, keepdims=True)
        corners[rows] = centre + (shrunk - centre) / (1.0 - _SHRINK)
        step[rows] = np.linalg.norm(corners[rows] - np.roll(corners[rows], 1, axis=1), axis=2).max(axis=1) / k
    return local, side, corners, step


@lru_cache(maxsize=64)
def _cells_around(level: int) -> np.ndarray:
    """(V, 6) the cells (`lattice_cell_vertices` rows) that hold each vertex of a level >= 1
    lattice, -1 padded (read-only: cached per level)."""
    cells = lattice_cell_vertices(level)
    out = np.full((int(lattice_size(np.array(level))), 6), -1, np.int64)
    fill = np.zeros(len(out), np.int64)
    for c in np.nonzero(cells[:, 0] >= 0)[0]:
        for v in cells[c]:
            out[v, fill[v]] = c
            fill[v] += 1
    out.setflags(write=False)
    return out


@lru_cache(maxsize=64)
def _support_tables(level: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A level >= 1 lattice's supports (`_FootprintSampler`), per vertex v (V of them) and each
    of its cells in turn (the valid ones of `_cells_around` first): count (V,) cells, role
    (V, 6, 3) int8 of each cell slot (0 the vertex itself, 1 the next slot, 2 the other) and
    bary (V, 6, 3, 2) the (u, v) of the cell's corners (read-only: cached per level)."""
    around = _cells_around(level)
    count = (around >= 0).sum(axis=1)
    ordered = np.take_along_axis(around, np.argsort(around < 0, axis=1, kind="stable"), axis=1)
    verts = lattice_cell_vertices(level)[ordered]                            # (V, 6, 3); -1 rows unread
    at = np.argmax(verts == np.arange(len(around))[:, None, None], axis=2)   # (V, 6) the vertex's slot
    role = ((np.arange(3)[None, None, :] - at[..., None]) % 3).astype(np.int8)
    bary = lattice_barycentrics(level)[verts]
    for a in (count, role, bary):
        a.setflags(write=False)
    return count, role, bary


@lru_cache(maxsize=16)
def _support_ray_tables(rays: int) -> tuple[np.ndarray, np.ndarray]:
    """Per cell count c (rows 1..6 of 7) and support sample r < rays: slot (7, rays) the cell it
    falls in (r mod c) and own (7, rays) the point's own barycentric there, Beta(2, 2) by
    inversion at the stratum ((r // c) + 1/2) / ceil(rays / c) (read-only: cached)."""
    r = np.arange(rays)
    slot = np.zeros((7, rays), np.int64)
    own = np.zeros((7, rays))
    for c in range(1, 7):
        slot[c] = r % c
        q = ((r // c) + 0.5) / -(-rays // c)
        own[c] = 0.5 - np.sin(np.arcsin(1.0 - 2.0 * q) / 3.0)
    slot.setflags(write=False)
    own.setflags(write=False)
    return slot, own


def _barycentric_uv(x: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) (N,) of points x (N, 3) on triangles (N, 3, 3) (u weighs corner 1, v corner 2)."""
    e1, e2, d = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0], x - corners[:, 0]
    a, b, c = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    p, q = (d * e1).sum(1), (d * e2).sum(1)
    det = np.maximum(a * c - b * b, 1e-300)
    return (c * p - b * q) / det, (a * q - b * p) / det


def _footprint_emitter_irradiance(cache: SurfaceCache, rows: np.ndarray, tri: np.ndarray, double_sided: bool,
                                  footprints, seed: int, eps: float) -> np.ndarray:
    """(R,) unshadowed irradiance per unit radiance from emitter triangle `tri` (3, 3) at lattice
    points `rows` (R,), as the interpolation hands it out: the integral of the irradiance times
    the point's lookup weight over its six cells, over the integral of that weight (cuts
    included: `lookup_plain`). The integral is taken from the emitter's side (reciprocity):
    `_FOOTPRINT_SAMPLES` stratified points y on the emitter, each cell's polygon irradiance at y
    (the analytic Lambert term, clipped to the emitter's and the receiver's fronts), handed to
    the cell's vertices with their lookup weights at the point the cell's light from y centres
    on (along the polygon's vector moment). Weights sum to 1 there, so the light that reaches the
    cells is kept whole, however thin the emitter (a lamp's 1 cm sides, which a point sample
    on the ceiling beside them read as 100x their cells' mean)."""
    local, side, corners, _ = footprints
    m = cache.size
    # the cells around each point, once each (cell id within its triangle side's lattice)
    keys_base, keys_cell, keys_row = [], [], []
    levels = cache.tri_level[cache.triangle[rows]]
    for lv in np.unique(levels):
        sel = rows[levels == lv]
        around = _cells_around(int(lv))[local[sel]]                       # (r, 6)
        ok = around >= 0
        keys_base.append(np.repeat(sel - local[sel], 6)[ok.ravel()])
        keys_cell.append(around[ok])
        keys_row.append(np.repeat(sel, 6)[ok.ravel()])
    base = np.concatenate(keys_base)
    cell = np.concatenate(keys_cell)
    rep = np.concatenate(keys_row)            # a point on the cell's lattice (its corners, side, normal)
    _, first = np.unique(np.stack([base, cell], axis=1), axis=0, return_index=True)
    base, cell, rep = base[first], cell[first], rep[first]
    k = cache.tri_level[cache.triangle[rep]]
    verts = np.empty((len(cell), 3), np.int64)
    for lv in np.unique(k):
        sel = k == lv
        verts[sel] = lattice_cell_vertices(int(lv))[cell[sel]]
    uv = np.empty((len(cell), 3, 2))
    for lv in np.unique(k):
        sel = k == lv
        uv[sel] = lattice_barycentrics(int(lv))[verts[sel]]
    uv = np.stack(shrunk_uv(uv[..., 0], uv[..., 1]), axis=-1)   # the cells between the (shrunk) points
    bary = np.stack([1.0 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], axis=2)   # (C, 3 vertices, 3)
    poly = np.einsum("cvk,ckj->cvj", bary, corners[rep])                                 # (C, 3, 3) the cells
    tris, back, n_x = cache.triangle[rep], side[rep].astype(bool), cache.normal[rep]
    area = 0.5 * np.linalg.norm(np.cross(poly[:, 1] - poly[:, 0], poly[:, 2] - poly[:, 0]), axis=1)

    # the points' masses: the integral of their lookup weight over these cells
    mass = np.zeros(m)
    taps = triangle_samples(_MASS_TAPS, np.random.default_rng([seed, _MASS_TAPS, 17]))
    per = max(1, _FOOTPRINT_BATCH // max(len(poly), 1))       # taps x cells looked up at once
    for t0 in range(0, len(taps), per):
        t = taps[t0:t0 + per]
        x = np.einsum("sk,ckj->scj", t, poly).reshape(-1, 3)                # (S C, 3) tap-major
        c = np.tile(np.arange(len(poly)), len(t))
        u, v = _barycentric_uv(x, corners[rep[c]])
        idx, w = cache.lookup_plain(tris[c], back[c], u, v, x)
        np.add.at(mass, idx, w * (area[c] / len(taps))[:, None])

    n_e = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    a_e = 0.5 * float(np.linalg.norm(n_e))
    n_e = n_e / max(2.0 * a_e, 1e-300)
    ys = triangle_samples(_FOOTPRINT_SAMPLES, np.random.default_rng([seed, _FOOTPRINT_SAMPLES, 16])) @ tri
    num = np.zeros(m)
    for s0 in range(0, len(ys), per):          # (sample, cell) pairs in batches of ~_FOOTPRINT_BATCH
        yb = ys[s0:s0 + per]
        ahead = np.einsum("scj,cj->sc", yb[:, None, :] - poly[None, :, 0], n_x) > eps   # y before the receiving side
        si, facing = np.nonzero(ahead)
        for sign in ((1.0, -1.0) if double_sided else (1.0,)):
            if not len(facing):
                break
            y = yb[si]
            rel = poly[facing] - y[:, None, :]
            normal = np.broadcast_to(sign * n_e, (len(facing), 3))
            moment = polygon_vector_moment(clip_triangle_to_hemisphere(rel, normal))
            p = np.maximum(0.0, moment @ (sign * n_e))
            lit = np.nonzero(p > 0)[0]
            if not len(lit):
                continue
            c, y_lit = facing[lit], y[lit]
            d = moment[lit] / np.maximum(np.linalg.norm(moment[lit], axis=1, keepdims=True), 1e-300)
            down = (d * n_x[c]).sum(axis=1)                 # < 0: the direction meets the cell's plane
            reach = ((poly[c, 0] - y_lit) * n_x[c]).sum(axis=1) / np.where(down < -1e-12, down, -1.0)
            x = np.where((down < -1e-12)[:, None], y_lit + d * reach[:, None], poly[c].mean(axis=1))
            u, v = _barycentric_uv(x, corners[rep[c]])
            idx, w = cache.lookup_plain(tris[c], back[c], u, v, x)
            np.add.at(num, idx, w * (p[lit] * a_e / len(ys))[:, None])
    out = num[rows] / np.maximum(mass[rows], 1e-300)
    return np.where(mass[rows] > 0, out, 0.0)


def direct_emitter_irradiance(cache: SurfaceCache, emitters: EmitterSet, caster: RayCaster,
                              samples: int, seed: int, eps: float,
                              budget_rays: int = 8_000_000) -> tuple[np.ndarray, dict]:
    """(M, 3) irradiance at cache points from analytic emitters, shadowed: the Lambert polygon
    term times the visible fraction from `samples` shadow rays. Where an emitter triangle is within
    `_NEAR_EMITTER` footprints of a lattice point, the polygon term is its average over the point's
    footprint (`lattice_footprints`), not its value at the point: near an emitter it varies within
    one lattice step, and a point sample stood for the whole step (issue 16: cornellbox_vinc3r's
    ceiling lattice at level 32 or 64 put points 1.5 mm beside the lamp's 1 cm sides, where the
    irradiance is 100x the step's mean, and the probes came out 3-7% too bright)."""
    m = cache.size
    irradiance = np.zeros((m, 3))
    pairs = 0
    near_pairs = 0
    if not emitters.count or not m:
        return irradiance, {"emitter_pairs": 0, "emitter_footprint_pairs": 0}
    origins = cache.position + cache.normal * eps
    footprints = lattice_footprints(cache)
    reach = _NEAR_EMITTER * footprints[3]
    chunk = max(1, budget_rays // max(samples, 1) // 4)
    # pairs (point, emitter) of every emitter are traced together, `chunk` at a time (a pair's shadow
    # rays depend on its own indices only); each point sums its emitters in index order
    pending: list[tuple[np.ndarray, int, np.ndarray]] = []
    held = 0

    def flush() -> None:
        rows = np.concatenate([r for r, _, _ in pending])
        js = np.concatenate([np.full(len(r), j) for r, j, _ in pending])
        e_geo = np.concatenate([e for _, _, e in pending])
        pending.clear()
        for start in range(0, len(rows), chunk):
            checkpoint()
            r, j = rows[start:start + chunk], js[start:start + chunk]
            vis = emitter_visibility(caster, origins, cache.normal, emitters, r, j, samples, seed, eps)
            np.add.at(irradiance, r, (e_geo[start:start + chunk] * vis)[:, None] * emitters.radiance[j])

    for j in range(emitters.count):
        tri = emitters.triangles[j]
        n_e = np.cross(tri[1] - tri[0], tri[2] - tri[0])
        # within reach of the triangle's bounding box (never farther than the triangle itself)
        gap = np.linalg.norm(np.maximum(np.maximum(tri.min(axis=0) - cache.position, cache.position - tri.max(axis=0)),
                                        0.0), axis=1)
        # ... and thin along the point's normal (a lamp's 1 cm side): an emitter that rises by more
        # than `_NEAR_EMITTER` steps over the surface (a wall's next wall) varies slowly within a step
        rise = np.ptp(tri @ cache.normal.T, axis=0) if m else np.zeros(0)
        # and across the surface, not along it: a panel parallel to a ceiling a hair below it lights
        # the ceiling behind itself, which no one sees (bevy_cornell_box: its cells' mean spread that
        # light past the panel's edge, band 0 4% too bright); its point samples stay
        across = np.abs(cache.normal @ (n_e / max(float(np.linalg.norm(n_e)), 1e-300))) < _ACROSS
        near = (gap < reach) & (rise < reach) & across & (reach > 0)
        near &= cache.triangle != emitters.ids[j]
        # a point on the emitter's plane (a ceiling the lamp's top face lies on) sees none of it
        front = (cache.position - tri[0]) @ (n_e / max(float(np.linalg.norm(n_e)), 1e-300)) > eps
        facing = front if not emitters.double_sided[j] else np.ones(m, bool)
        facing &= (cache.triangle != emitters.ids[j]) & ~near
        rows = np.nonzero(facing)[0]
        near_rows = np.nonzero(near)[0]
        if not len(rows) and not len(near_rows):
            continue
        checkpoint()
        e_geo = lambert_polygon_irradiance(tri[None] - cache.position[rows, None, :], cache.normal[rows])
        if len(near_rows):
            rows = np.concatenate([rows, near_rows])
            e_geo = np.concatenate([e_geo, _footprint_emitter_irradiance(
                cache, near_rows, tri, bool(emitters.double_sided[j]), footprints, seed, eps)])
            order = np.argsort(rows, kind="stable")
            rows, e_geo = rows[order], e_geo[order]
        lit = e_geo > 0
        pending.append((rows[lit], j, e_geo[lit]))
        held += int(lit.sum())
        pairs += int(lit.sum())
        near_pairs += int(lit[np.isin(rows, near_rows)].sum()) if len(near_rows) else 0
        if held >= chunk:
            flush()
            held = 0
    if pending:
        flush()
    return irradiance, {"emitter_pairs": int(pairs), "emitter_footprint_pairs": int(near_pairs)}


def punctual_irradiance(points: np.ndarray, normals: np.ndarray | None, lights, origin: np.ndarray,
                        caster: RayCaster, eps: float) -> np.ndarray:
    """(N, 3) irradiance from KHR_lights_punctual lights (glTF units, no conversion), shadowed.
    normals None: the light arriving at a point from each light's direction (cosine = 1).
    The points a light cannot reach (behind their normal, out of its range) are dropped before
    the falloff and the shadow rays are computed (a relight's texels: half of them or more);
    when a light reaches every point nothing is gathered or scattered (the same sums: a room's
    point light lights most sub-texel samples, whose copies were half this pass). Each point's
    value is its own: with a caster safe from several threads (Embree) ranges of points run in
    parallel (renderer/parallel.py), bit for bit the serial result."""
    points = np.asarray(points, np.float64)
    if getattr(caster, "thread_safe", False) and len(points) >= 2 * PUNCTUAL_MIN_ROWS:
        parts = map_rows(lambda r: _punctual_irradiance(points[r], None if normals is None else normals[r], lights,
                                                        origin, caster, eps), len(points), PUNCTUAL_MIN_ROWS)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)
    return _punctual_irradiance(points, normals, lights, origin, caster, eps)


PUNCTUAL_MIN_ROWS = 1 << 13   # points per thread of punctual_irradiance, at least


def _punctual_irradiance(points: np.ndarray, normals: np.ndarray | None, lights, origin: np.ndarray,
                         caster: RayCaster, eps: float) -> np.ndarray:
    """`punctual_irradiance` of points (N, 3) float64 in one thread."""
    n = len(points)
    total: np.ndarray | None = None   # made by the first light that reaches every point, else zeros
    for light in lights:
        color = np.asarray(light.color, float) * float(light.intensity)
        rows: np.ndarray | None   # None: every point
        if light.kind == "directional":
            direction = -np.asarray(light.direction, float)
            cos = np.ones(n) if normals is None else np.maximum(normals @ direction, 0.0)
            rows = _subset(cos > 0)
            weight = cos if rows is None else cos[rows]
            to_light = np.broadcast_to(direction, (len(weight), 3))
            t_max: np.ndarray | float = 3e38
        else:
            delta = (np.asarray(light.position, float) - origin) - points
            rows = None
            if normals is not None:   # cos > 0 first: the rest is computed for those rows only
                facing = np.einsum("ij,ij->i", delta, normals)
                rows = _subset(facing > 0)
                if rows is not None:
                    delta, facing = delta[rows], facing[rows]
            dist = np.sqrt(np.einsum("ij,ij->i", delta, delta))
            inv = 1.0 / np.maximum(dist, 1e-30)
            to_light = np.multiply(delta, inv[:, None], out=delta)
            weight = inv * inv
            if normals is not None:
                weight *= facing * inv   # the cosine
            if np.isfinite(light.range) and light.range > 0:
                weight *= np.clip(1.0 - (dist / light.range) ** 4, 0.0, 1.0) ** 2
            if light.kind == "spot":
                cos_outer, cos_inner = np.cos(light.outer_cone), np.cos(light.inner_cone)
                cd = -to_light @ np.asarray(light.direction, float)
                scale = 1.0 / max(cos_inner - cos_outer, 1e-4)
                weight *= np.clip((cd - cos_outer) * scale, 0.0, 1.0) ** 2
            keep = _subset(weight > 0)
            if keep is not None:
                rows = keep if rows is None else rows[keep]
                to_light, weight, dist = to_light[keep], weight[keep], dist[keep]
            t_max = dist * (1 - 1e-6) - eps
        if not len(weight):
            continue
        if normals is None:
            start = points if rows is None else points[rows]
        else:
            start = points + normals * eps if rows is None else points[rows] + normals[rows] * eps
        hits = caster.trace(start, to_light, t_min=eps, t_max=t_max, any_hit=True)
        lit = (weight * ~hits.hit)[:, None] * color
        if rows is None and total is None:
            total = lit
        elif rows is None:
            total += lit
        else:
            if total is None:
                total = np.zeros((n, 3))
            total[rows] += lit
    return np.zeros((n, 3)) if total is None else total


def _subset(mask: np.ndarray) -> np.ndarray | None:
    """The rows where mask holds, or None when it holds everywhere (no gather needed)."""
    return None if mask.all() else np.flatnonzero(mask)


_EARLY_STRIDE = 4        # gather: every 4th ray of the set first; points these find buried stop there
_EARLY_BURIED = 0.75     # ... when more than this fraction of those rays hit back faces


def cache_punctual_irradiance(cache: SurfaceCache, light, origin: np.ndarray, caster: RayCaster,
                              eps: float) -> np.ndarray:
    """(M, 3) irradiance from one punctual light at the cache points; a cluster point's is the mean
    over its members (shadows fall within a cell)."""
    e = punctual_irradiance(cache.position, cache.normal, [light], origin, caster, eps)
    mem = cache.members
    if mem is not None and len(mem.point):
        e = cache.average_over_members(e, punctual_irradiance(mem.position, mem.normal, [light], origin, caster, eps))
    return e


def gather_matrix(cache: SurfaceCache, caster: RayCaster, rays: int, rng: np.random.Generator,
                  eps: float, invalid_backface: float = 0.5, sky=None,
                  sky_out: np.ndarray | None = None, progress=None,
                  sky_escapes: list | None = None) -> tuple[sp.csr_matrix, np.ndarray, int]:
    """Trace `rays` cosine rays per cache point. Returns T (M x M float32 CSR, rows sum to the hit
    fraction), the miss fraction (M,) and the number of rays traced; marks `cache.valid`. With
    `sky` (a function of (N, 3) directions -> (N, 3) radiance, renderer/environment.py) the rays
    that escape look it up: sky_out (M, 3) receives the mean over each point's traced rays of
    V x L_sky, i.e. E_sky / pi (the rays are cosine-distributed); sky_escapes, when given, receives
    per chunk (rows (E,) int64, directions (E, 3) float32, traced (n,) rays per point of the
    chunk, radiance (E, 3) float32) of the rays that escaped (environment.guide_cache_sky).
    progress(f), when given, is
    called with the fraction of points traced after each chunk.

    Two passes per chunk: every `_EARLY_STRIDE`-th ray of the shared set first; a point more than
    `_EARLY_BURIED` of whose early rays hit back faces is buried (inside other geometry: half of
    Sponza's points) and keeps those rays only, the others trace the rest of the set, so their
    rows are the same as with one pass. A buried point's value is used only where every vertex
    of a lookup is buried (`renormalise_valid`)."""
    m = cache.size
    local = cosine_directions(rays).astype(np.float32)
    sampler = _MemberSampler(cache, rays) if cache.members is not None and len(cache.members.point) else None
    footprint = _FootprintSampler(cache, rays, _FOOTPRINT_EVERY) if _FOOTPRINT_GATHER else None
    salt = int(rng.integers(1 << 62))   # the origins' pairings with the directions (`ray_pairings`)
    tangent, bitangent = orthonormal_frames(cache.normal)
    frames = np.stack([tangent, bitangent, cache.normal], axis=1).astype(np.float32)   # (M, 3, 3) rows t, b, n
    early = np.arange(0, rays, _EARLY_STRIDE) if rays >= 4 * _EARLY_STRIDE else np.arange(rays)
    later = np.setdiff1d(np.arange(rays), early)
    records: list = []   # per chunk a tuple, None once its block is built
    miss = np.zeros(m)
    back_fraction = np.zeros(m)
    traced_total = 0
    chunk = max(1, GATHER_CHUNK_RAYS // rays)
    for start in range(0, m, chunk):
        checkpoint()
        stop = min(m, start + chunk)
        n = stop - start
        phi = rng.uniform(0, 2 * np.pi, n)
        c, s = np.cos(phi).astype(np.float32), np.sin(phi).astype(np.float32)
        # rotate each point's frame about its normal by phi, then map the shared local set
        spin = frames[start:stop].copy()
        spin[:, 0] = c[:, None] * frames[start:stop, 0] + s[:, None] * frames[start:stop, 1]
        spin[:, 1] = -s[:, None] * frames[start:stop, 0] + c[:, None] * frames[start:stop, 1]
        dirs = np.matmul(local[None], spin)        # (n, rays, 3): the local set in each spun frame
        lifted = cache.position[start:stop] + cache.normal[start:stop] * eps    # (n, 3) every ray's origin
        origin = None                              # (n, rays, 3) per ray, only where cluster members differ
        if sampler is not None and sampler.has[start:stop].any():
            # a cluster's rays leave from its members, by area, each in its own frame
            dirs, origin = sampler.rays(start, stop, local, phi, dirs, np.repeat(lifted, rays, axis=0), eps, salt)
            origin = origin.reshape(n, rays, 3)
        if footprint is not None and footprint.has[start:stop].any():
            # lattice points: their rays leave from their supports (`_FootprintSampler`)
            flat = origin.reshape(-1, 3) if origin is not None else np.repeat(lifted, rays, axis=0)
            origin = footprint.origins(start, stop, flat, eps, salt).reshape(n, rays, 3)
        first = _trace_gather(caster, cache, _ray_origins(lifted, origin, slice(None), early), dirs[:, early], eps)
        buried = first["back"].mean(axis=1) > _EARLY_BURIED if len(later) else np.zeros(n, bool)
        rest = np.nonzero(~buried)[0]
        second = _trace_gather(caster, cache, _ray_origins(lifted, origin, rest, later),
                               dirs[rest[:, None], later[None, :]], eps)
        traced = np.where(buried, len(early), rays)
        traced_total += int(traced.sum())
        miss_count = (~first["hit"]).sum(axis=1).astype(np.float64)
        back_count = first["back"].sum(axis=1).astype(np.float64)
        miss_count[rest] += (~second["hit"]).sum(axis=1)
        back_count[rest] += second["back"].sum(axis=1)
        miss[start:stop] = miss_count / traced
        back_fraction[start:stop] = back_count / traced
        point = np.concatenate([first["point"], rest[second["point"]]]).astype(np.int32)   # row within the chunk
        idx = np.concatenate([first["idx"], second["idx"]])
        w = np.concatenate([first["w"], second["w"]])
        records.append((start, stop, point, idx, w, (1.0 / traced).astype(np.float32)))
        if sky is not None and sky_out is not None:   # escaped rays see the environment (issue 11)
            seen = np.zeros((n, 3))
            rows1, cols1 = np.nonzero(~first["hit"])
            rows2, cols2 = np.nonzero(~second["hit"])
            d1 = dirs[:, early][rows1, cols1]
            d2 = dirs[rest][:, later][rows2, cols2]
            l1, l2 = sky(d1.astype(np.float64)), sky(d2.astype(np.float64))
            np.add.at(seen, rows1, l1)
            np.add.at(seen, rest[rows2], l2)
            sky_out[start:stop] = seen / traced[:, None]
            if sky_escapes is not None:
                sky_escapes.append((np.concatenate([rows1, rest[rows2]]) + start, np.concatenate([d1, d2]), traced,
                                    np.concatenate([l1, l2]).astype(np.float32)))
        del first, second, origin, dirs, lifted
        if progress is not None:
            progress(stop / m)
    # a point most of whose rays hit back faces is buried (under a block, in a sealed gap):
    # nothing sees it, and its value must not bleed into its neighbours' interpolation
    cache.valid = (back_fraction <= invalid_backface).astype(np.float64)
    cache.dilation = dilation = buried_dilation(cache)
    buried_any = not bool(cache.valid.all())   # else the dilation is the identity
    blocks = []
    for k, (start, stop, point, idx, w, scale) in enumerate(records):
        checkpoint()
        w = renormalise_valid(idx, w.astype(np.float64), cache.valid) * scale[point, None]
        keep = (w > 0).ravel()
        data, row, col = w.ravel()[keep], np.repeat(point, 3)[keep], idx.ravel()[keep].astype(np.int64)
        if buried_any:
            # a lookup whose three points are all buried (a visible sliver of a cell whose points lie
            # under a column: 4% of Sponza's gathered light) reads their valid neighbours instead: the
            # entries of buried columns are replaced by their rows of the dilation (block @ dilation,
            # without multiplying the whole block)
            data, row, col = _dilate_entries(data, row, col, cache.valid, dilation)
        # float32 weights (a ray's weight is 1/rays; rounding ~6e-8 of it): half the memory of float64
        block = sp.csr_matrix((data.astype(np.float32), (row, col)), shape=(stop - start, m), dtype=np.float32)
        block.sum_duplicates()
        blocks.append(block)
        records[k] = None
    matrix = sp.vstack(blocks, format="csr", dtype=np.float32) if blocks else sp.csr_matrix((m, m), dtype=np.float32)
    return matrix, miss, traced_total


def _dilate_entries(data: np.ndarray, row: np.ndarray, col: np.ndarray, valid: np.ndarray,
                    dilation: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matrix entries (E,) as triplets -> the triplets of (that matrix) @ dilation: an entry in a
    buried column c becomes one entry per stored value of the dilation's row c, the others stay."""
    buried = valid[col] < 1
    if not buried.any():
        return data, row, col
    sel = np.flatnonzero(buried)
    c = col[sel]
    first, count = dilation.indptr[c], np.diff(dilation.indptr)[c]
    k = np.repeat(np.arange(len(sel)), count)
    pos = np.repeat(first - np.concatenate([[0], np.cumsum(count)[:-1]]), count) + np.arange(int(count.sum()))
    stay = ~buried
    return (np.concatenate([data[stay], data[sel][k] * dilation.data[pos]]),
            np.concatenate([row[stay], row[sel][k]]), np.concatenate([col[stay], dilation.indices[pos]]))


def lattice_neighbours(cache: SurfaceCache) -> sp.csr_matrix:
    """(M, M) 0/1 adjacency of the cache's lattice points: the six neighbours of (i, j) within the
    same triangle side's lattice (cluster points have none)."""
    m = cache.size
    rows, cols = [], []
    for k in np.unique(cache.tri_level):
        k = int(k)
        if k < 1:
            continue
        jj, ii = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        inside = ii + jj <= k
        i, j = ii[inside], jj[inside]
        pairs_a: list[np.ndarray] = []
        pairs_b: list[np.ndarray] = []
        for di, dj in ((1, 0), (0, 1), (-1, 1)):
            i2, j2 = i + di, j + dj
            ok = (i2 >= 0) & (i2 + j2 <= k)
            pairs_a.append(lattice_index(k, i[ok], j[ok]))
            pairs_b.append(lattice_index(k, i2[ok], j2[ok]))
        a, b = np.concatenate(pairs_a), np.concatenate(pairs_b)
        for side in (0, 1):
            base = cache.tri_base[(cache.tri_level == k) & (cache.tri_base[:, side] >= 0), side]
            rows.append((base[:, None] + a[None]).ravel())
            cols.append((base[:, None] + b[None]).ravel())
    r = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    adj = sp.csr_matrix((np.ones(2 * len(r)), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(m, m))
    adj.data[:] = 1.0
    return adj


def buried_dilation(cache: SurfaceCache) -> sp.csr_matrix:
    """(M, M) P: the identity on valid points; a buried (invalid) point's row is the mean of its
    nearest valid points on its own lattice, ring by ring (a lightmapper's dilation), so that
    X[buried] := (P X)[buried] is what its visible neighbours hold. Buried points with no valid
    point on their lattice (a side wholly inside a solid, a buried cluster) keep their own row.
    Lookups renormalise over valid points (`renormalise_valid`) and read buried ones only where
    all three are buried: there P gives them their neighbours' light instead of the dark value
    of a point inside geometry."""
    m = cache.size
    if cache.valid is None or not m:
        return sp.identity(m, format="csr", dtype=np.float64)
    defined = cache.valid > 0
    if defined.all():
        return sp.identity(m, format="csr", dtype=np.float64)
    adj = lattice_neighbours(cache)
    dil = sp.diags(defined.astype(np.float64), format="csr")
    while True:
        checkpoint()
        todo = np.flatnonzero(~defined)
        near = adj[todo].multiply(defined[None, :].astype(np.float64)).tocsr()
        count = np.asarray(near.sum(axis=1)).ravel()
        new = count > 0
        if not new.any():
            break
        rows = sp.diags(1.0 / count[new]) @ near[new] @ dil                   # (n_new, M)
        keep = np.ones(m)
        keep[todo[new]] = 0.0
        place = sp.csr_matrix((np.ones(int(new.sum())), (todo[new], np.arange(int(new.sum())))),
                              shape=(m, int(new.sum())))
        dil = (sp.diags(keep) @ dil + place @ rows).tocsr()
        defined[todo[new]] = True
    return (dil + sp.diags((~defined).astype(np.float64))).tocsr()


def _ray_origins(lifted: np.ndarray, origin: np.ndarray | None, rows: np.ndarray | slice,
                 cols: np.ndarray) -> np.ndarray:
    """(r, c, 3) origins of rays `cols` of points `rows`: each point's one lifted origin (n, 3), or
    the per-ray origins (n, rays, 3) where cluster members send the rays."""
    if origin is None:
        picked = lifted[rows]
        return np.broadcast_to(picked[:, None], (len(picked), len(cols), 3))
    return origin[rows][:, cols]


def _trace_gather(caster: RayCaster, cache: SurfaceCache, origin: np.ndarray, dirs: np.ndarray, eps: float) -> dict:
    """Trace (n, r, 3) gather rays; per ray hit / back-face flags (n, r), and per hit its row
    point (H,), lattice indices (H, 3) int32 and weights (H, 3) float32 (no valid renormalisation)."""
    n, r = origin.shape[:2]
    if not n or not r:
        return {"hit": np.zeros((n, r), bool), "back": np.zeros((n, r), bool), "point": np.zeros(0, np.int64),
                "idx": np.zeros((0, 3), np.int32), "w": np.zeros((0, 3), np.float32)}
    o = origin.reshape(-1, 3)
    d = dirs.reshape(-1, 3)
    hits = caster.trace(o, d, t_min=eps)
    hit = hits.hit
    hit_pos = (o[hit] + d[hit] * hits.t[hit, None]).astype(np.float64)
    idx, w = cache.lookup_plain(hits.triangle[hit], hits.back[hit], hits.u[hit], hits.v[hit], hit_pos)
    return {"hit": hit.reshape(n, r), "back": (hit & hits.back).reshape(n, r),
            "point": np.nonzero(hit)[0] // r, "idx": idx.astype(np.int32), "w": w.astype(np.float32)}


class _FootprintSampler:
    """Ray r of a lattice point leaves from a point of its support drawn as its interpolation
    weight (one of the six cells around it in turn, each holding the same share of that weight;
    within the cell its own barycentric ~ Beta(2, 2), the rest split between the other two
    vertices), lifted by eps; around a cut cell (`lattice_cuts`: a lamp's side, a block's foot)
    only on the point's side of the cuts (else from the point itself). The gather then estimates
    the light the interpolation hands out over the support (the weight-averaged irradiance, so
    that the interpolated light keeps its integral over the triangle), as cluster points' rays
    leave from their members. A point sample stood for its whole cells wherever the light
    changes within a few percent of a cell next to the point: a point 1.5 mm beside a lamp's
    1 cm side saw it over half its hemisphere, its cells over a few percent (issue 16); a point
    on a wall's top edge, 2.5 mm under a lit 2 cm chamfer, read 1.4x the wall's light below it,
    and Sponza's brightest probe, 5 cm from that wall, its second bounce 10% too bright
    (issue 12). `every` False: only the points of cut cells (the earlier rule)."""

    def __init__(self, cache: SurfaceCache, rays: int, every: bool = True) -> None:
        self.cache = cache
        self.footprints = lattice_footprints(cache)
        has = np.zeros(cache.size, bool)
        if cache.cut_offset is not None and cache.cut_plane is not None:
            active = np.abs(cache.cut_plane[:, :, :3]).sum(axis=2).max(axis=1) > 0      # (P,) a cut cell
            for level in np.unique(cache.tri_level):
                if level < 1:
                    continue
                cells = lattice_cell_vertices(int(level))
                for side in (0, 1):
                    tri = np.nonzero((cache.tri_level == level) & (cache.cut_offset[:, side] >= 0))[0]
                    if not len(tri):
                        continue
                    rows = cache.cut_offset[tri, side][:, None] + np.arange(len(cells))[None]
                    g, c = np.nonzero(active[rows] & (cells[:, 0] >= 0)[None])
                    has[(cache.tri_base[tri[g], side][:, None] + cells[c]).ravel()] = True
        self.cut = has                                       # points whose support a cut splits
        self.has = has | (self.footprints[0] >= 0) if every else has
        self.rays = rays

    def origins(self, start: int, stop: int, origin: np.ndarray, eps: float, salt: int) -> np.ndarray:
        """origin (n * rays, 3) of the chunk's points start..stop, ray-major per point, with the
        rays of the points this sampler owns moved onto their supports, in an order of their own
        (`ray_pairings` with `salt`: which support point a direction leaves from). The per-ray
        choices (cell, own barycentric, the split of the rest) are drawn at the paired index
        directly, from per-level and per-count tables (`_support_tables`, `_support_ray_tables`)."""
        cache = self.cache
        local, side, corners, _ = self.footprints
        pts = np.nonzero(self.has[start:stop])[0] + start
        if not len(pts):
            return origin
        rays = self.rays
        slot_table, own_table = _support_ray_tables(rays)
        out = origin.reshape(stop - start, rays, 3).copy()
        k = cache.tri_level[cache.triangle[pts]]
        for lv in np.unique(k):
            p = pts[k == lv]
            count_table, role_table, bary_table = _support_tables(int(lv))
            v = local[p]
            count = count_table[v][:, None]
            perm = ray_pairings(p, rays, salt)                  # (n, rays): ray r leaves from support sample perm[r]
            cell = slot_table[count, perm]                      # (n, rays) which of the point's cells
            own = own_table[count, perm]                        # its own barycentric there, ~ Beta(2, 2)
            split = (perm * 0.6180339887498949 + (p[:, None] * 0.7548776662466927) % 1.0) % 1.0
            rest = 1.0 - own
            weights = np.stack([own, rest * split, rest * (1.0 - split)], axis=2)     # own, next, other vertex
            w = np.take_along_axis(weights, role_table[v[:, None], cell].astype(np.intp), axis=2)  # per cell slot
            corner_uv = bary_table[v[:, None], cell]                                  # (n, rays, 3, 2)
            uv = w[..., 0, None] * corner_uv[..., 0, :] + w[..., 1, None] * corner_uv[..., 1, :] \
                + w[..., 2, None] * corner_uv[..., 2, :]
            # the support as the lookups read it: over the whole triangle (they clamp the margin
            # LATTICE_SHRINK keeps clear of the edges to the edge points' values), each origin then
            # moved into the shrunk triangle (rays from the edges could start past a wall there).
            # With the shrunk cells alone, the margin's light was left out of the edge points' mean:
            # a 3 mm margin beside a 1 cm strip lost 30% of what the strip gives the floor.
            lo = _SHRINK / 3.0
            b1, b2 = np.maximum(uv[..., 0], lo), np.maximum(uv[..., 1], lo)
            b0 = np.maximum(1.0 - uv[..., 0] - uv[..., 1], lo)
            total = b0 + b1 + b2
            b0, b1, b2 = b0 / total, b1 / total, b2 / total
            c = corners[p]
            x = b0[..., None] * c[:, None, 0] + b1[..., None] * c[:, None, 1] + b2[..., None] * c[:, None, 2]
            # only a cut can take a support point's weight off the point (its own barycentric is
            # > 0 in its own cell): the lookups that check so are made for the cut points alone,
            # and their rays that would leave from the other side keep the point's own origin
            cut = np.nonzero(self.cut[p])[0]
            ok = None
            if len(cut):
                pc = p[cut]
                idx, wt = cache.lookup_plain(np.repeat(cache.triangle[pc], rays),
                                             np.repeat(side[pc].astype(bool), rays),
                                             b1[cut].ravel(), b2[cut].ravel(), x[cut].reshape(-1, 3))
                ok = ((wt * (idx == np.repeat(pc, rays)[:, None])).sum(axis=1) > 0).reshape(len(pc), rays)
            x += cache.normal[p][:, None, :] * eps
            row = p - start
            if ok is not None:
                x[cut] = np.where(ok[..., None], x[cut], np.take_along_axis(out[row[cut]], perm[cut, :, None], axis=1))
            out[row] = x
        return out.reshape(-1, 3)


def ray_pairings(points: np.ndarray, rays: int, salt: int) -> np.ndarray:
    """(n, rays) int64: per cache point (points (n,) indices) a random permutation of its
    stratified ray origins, so that which origin direction r (of the shared cosine set, ordered
    from the normal to the horizon) leaves from is independent of r. In the fixed order the k-th
    origin went with the k-th direction: a footprint's grazing rays all left from next to the
    point, its steep ones from its cells' far corners, and a point under a lit chamfer read its
    support's mean 10% too bright (issue 12). From a hash of (salt, point, ray), not a stream:
    a point's pairing does not depend on which other points the cache holds."""
    keys = np.asarray(points, np.int64)[:, None] * np.int64(rays) + np.arange(rays, dtype=np.int64)[None, :]
    return np.argsort(_hash_unit(keys, salt), axis=1)


class _MemberSampler:
    """Ray r of cluster point c leaves from one of c's members, drawn at area quantiles
    (j + 1/2) / rays (stratified by area) in an order of the point's own (`ray_pairings`),
    lifted by eps along that member's normal, its direction the shared local set in that
    member's frame (spun by the point's phi): the gather then averages what the whole cluster
    sees, not what one member in a crevice sees."""

    def __init__(self, cache: SurfaceCache, rays: int) -> None:
        mem = cache.members
        assert mem is not None  # built only for a cache with cluster members
        order = np.argsort(mem.point, kind="stable")
        self.point = mem.point[order]
        self.position = mem.position[order]
        self.normal = mem.normal[order]
        area = np.maximum(mem.area[order], 1e-300)
        cum = np.cumsum(area)
        first = np.searchsorted(self.point, np.arange(cache.size), side="left")
        last = np.searchsorted(self.point, np.arange(cache.size), side="right")
        self.has = last > first
        before = np.where(first > 0, cum[np.maximum(first - 1, 0)], 0.0)
        total = np.where(self.has, cum[np.maximum(last - 1, 0)] - before, 0.0)
        self.before, self.total, self.first, self.last, self.cum = before, total, first, last, cum
        self.quantile = (np.arange(rays) + 0.5) / rays

    def rays(self, start, stop, local, phi, dirs, origin, eps, salt: int):
        rows = np.nonzero(self.has[start:stop])[0]
        if not len(rows):
            return dirs, origin
        pts = rows + start
        quantile = self.quantile[ray_pairings(pts, len(self.quantile), salt)]                # (n, R)
        target = self.before[pts, None] + quantile * self.total[pts, None]
        k = np.searchsorted(self.cum, target.ravel(), side="left")
        k = np.clip(k, np.repeat(self.first[pts], len(self.quantile)), np.repeat(self.last[pts] - 1,
                                                                                 len(self.quantile)))
        n = self.normal[k]
        t, b = orthonormal_frames(n)
        c = np.repeat(np.cos(phi[rows]), len(self.quantile))[:, None]
        s = np.repeat(np.sin(phi[rows]), len(self.quantile))[:, None]
        t, b = c * t + s * b, -s * t + c * b
        lr = np.tile(local, (len(rows), 1)).astype(np.float64)
        d = lr[:, :1] * t + lr[:, 1:2] * b + lr[:, 2:3] * n
        dirs = dirs.copy()
        dirs[rows] = d.reshape(len(rows), -1, 3).astype(dirs.dtype)
        o = origin.reshape(stop - start, -1, 3)
        o[rows] = (self.position[k] + n * eps).reshape(len(rows), -1, 3)
        return dirs, o.reshape(-1, 3)


MATVEC_MIN_ROWS = 1 << 11   # gather-matrix rows per thread of transfer_matvec, at least (~100 nonzeros each)


def transfer_matvec(transfer: sp.csr_matrix, x: np.ndarray) -> np.ndarray:
    """transfer (M, M) CSR @ x (M, C): scipy's multi-vector product, one pass over the matrix for
    all C columns (x C-contiguous). Measured on the bench scenes' gather matrices (3-4 M nonzeros,
    float32, C = 3, 2 shared cores): 1.2-1.5x faster than one CSR matvec per column (GMRES solve
    cornell_room 0.34 -> 0.23 s, bevy_pccm_room 0.18 -> 0.12 s), with bit-identical sums (the same
    per-row order). Row ranges run in parallel (renderer/parallel.py: scipy's product releases
    the GIL), each a CSR view of the matrix's rows: the same sums."""
    if x.ndim == 1:
        return transfer @ x
    x = np.ascontiguousarray(x)
    rows = transfer.shape[0]
    if rows < 2 * MATVEC_MIN_ROWS or getattr(transfer, "format", None) != "csr":
        return transfer @ x
    out = np.empty((rows, x.shape[1]), np.result_type(transfer.dtype, x.dtype))
    indptr = transfer.indptr

    def part(r: slice) -> None:
        a, b = int(indptr[r.start]), int(indptr[r.stop])
        block = sp.csr_matrix((transfer.data[a:b], transfer.indices[a:b], indptr[r.start:r.stop + 1] - a),
                              shape=(r.stop - r.start, transfer.shape[1]), copy=False)
        out[r] = block @ x

    map_rows(part, rows, MATVEC_MIN_ROWS)
    return out


def solve_bounces(source: np.ndarray, albedo: np.ndarray, transfer: sp.csr_matrix, tolerance: float,
                  max_bounces: int) -> tuple[np.ndarray, dict]:
    """Iterate X = source + albedo * (T X) from X0 = source until the largest relative change
    is under `tolerance`; then add the geometric tail. Returns X (M, 3) and convergence stats."""
    x = source.copy()
    history: list[float] = []
    delta = source.copy()
    prev_norm = None
    ratio = 0.0
    bounces = 0
    scale_floor = 1e-3 * max(float(np.abs(source).mean()), 1e-300)
    vector_dtype = np.float32 if transfer.dtype == np.float32 else np.float64   # no per-bounce upcast copy
    while bounces < max_bounces:
        checkpoint()
        delta = albedo * transfer_matvec(transfer, delta.astype(vector_dtype))
        x = x + delta
        bounces += 1
        norm = float(np.abs(delta).max())
        rel = float((np.abs(delta) / np.maximum(np.abs(x), scale_floor)).max()) if len(x) else 0.0
        history.append(rel)
        if prev_norm and prev_norm > 0:
            ratio = norm / prev_norm
        prev_norm = norm
        if rel < tolerance or norm == 0.0:
            break
    tail_added = False
    if 0.0 < ratio < 0.999 and bounces > 2:
        x = x + delta * (ratio / (1.0 - ratio))
        tail_added = True
    stats = {"bounces": bounces, "solver": "jacobi", "last_relative_change": history[-1] if history else 0.0,
             "convergence_ratio": ratio, "tail_added": tail_added,
             "converged": bool(history and history[-1] < tolerance) or not history or bounces == 0}
    return x, stats
