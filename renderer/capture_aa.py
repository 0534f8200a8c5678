"""Anti-aliased cube capture: sub-texel rays in the texels at a radiance edge (issues 11, 12).

Design note: a capture texel is one sample (its centre ray or the rasteriser's centre), so an
edge (a window frame against the lit ground, a block's silhouette, a shadow's border) puts the
wrong radiance in every texel it crosses; along an edge aligned with the cube's axes the errors
add up, and at R = 32 they were most of the window room's and cornell_room's SH error. Raising
R everywhere costs R^2 rays, texel lights and projections; `EdgeRefiner` refines only the texels
whose second difference along a face axis (a step between neighbours, across face edges too;
a smooth gradient has none) exceeds `contrast` x the probe's mean radiance: each is replaced
by the solid-angle weighted mean of n x n sub-texel samples at the centres of the (n R)-cube's
texels inside it, traced by the bake's ray caster (Embree or the compute-shader BVH, whichever
capture made the atlas), shaded by shaders/capture_rays.comp (SAMPLE_LIST: the same
`surface_radiance` lookup) and lit by the texel light's punctual term, so that an edge texel
holds what the (n R)-cube's texels would project as. Distances (alpha) stay the centre's; the
projection (shaders/project_sh.comp) is unchanged. `refine_numpy` is the reference.

Adaptive refinement (issue 12, `inner_contrast` = capture_edge_inner_contrast): a step between
two texels marks both, and the one beside it (a smooth texel next to a silhouette) holds no edge of
its own, so for n >= 3 each edge texel first traces the 4 corner sub-texels of its n x n pattern
(`corner_index`: sub-rows and sub-columns 0 and n - 1, symmetric about the texel's centre). It goes
on to the other n^2 - 4 only where `edge_texels`' test, at sub-texel scale, finds a step inside
it: the second difference through its centre sample along either diagonal, |L00 + L11 - 2 L| or
|L01 + L10 - 2 L|, exceeds inner_contrast x the probe's mean radiance in any channel
(`channel_scale`; `goes_on`). A linear gradient has none, and there the corners' mean, each corner
weighted by the exact solid angle of its quarter of the texel (`quadrant_weights`), is the texel's
mean to within the solid angle's variation across it: the texel takes that value. Elsewhere it is
the full pattern's mean, the corners reused: exactly the non-adaptive value. Corners, not a 2 x 2
pattern of its own (quarter centres), because they are sub-texels of the full pattern (a texel
that goes on costs n^2 rays, not n^2 + 4) and they span more of the texel (an edge near its border
is seen). The samples' spread (max - min against the same threshold) was tried first: it also
sends on the texels of a smooth gradient, which the corners integrate, and traced more rays for
about the same SH difference from the full pattern (bench.capture_aa, default preset at 0.25:
cornell_room 134 k rays, 0.011%, against 116 k, 0.010%; bevy_cornell_box 243 k against 206 k;
Sponza 1 m 44.6 M against 43.2 M). inner_contrast = 0, or n = 2 (the corners are the pattern),
is the non-adaptive refinement. Kept sub-texel records (a relight's) mark the sub-texels not traced
(`UNTRACED_T`: t NaN); a relight traces those its own light then needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from .cancel import checkpoint
from .capture import CubeAtlas, SurfaceCacheGpu
from .gpu import GpuContext
from .sh import face_matrices, texel_solid_angles

if TYPE_CHECKING:
    from .texel_light import TexelPunctualLight

_LOCAL_SIZE = 64
SAMPLES_PER_CHUNK = 1 << 18   # sub-texel samples traced and shaded at once
TABLE_MAX_SAMPLES = 1 << 21   # every texel's sub-texel directions and weights precomputed up to this many
_MAX_GROUPS_X = 65535
UNTRACED_T = np.float32(np.nan)   # a kept sub-texel record's t when its ray was not traced (code -1)


def texel_index(directions: np.ndarray, resolution: int) -> np.ndarray:
    """directions (N, 3) -> (N,) flat index [face, row, column] of the cube texel each falls in."""
    m = face_matrices()
    face = np.argmax(directions @ m[:, 2, :].T, axis=1)
    stm = np.einsum("nji,ni->nj", m[face], directions)
    s, t = stm[:, 0] / stm[:, 2], stm[:, 1] / stm[:, 2]
    col = np.clip(np.floor((s + 1.0) * 0.5 * resolution), 0, resolution - 1).astype(np.int64)
    row = np.clip(np.floor((t + 1.0) * 0.5 * resolution), 0, resolution - 1).astype(np.int64)
    return (face * resolution + row) * resolution + col


def cube_neighbours(resolution: int) -> np.ndarray:
    """(6 R^2, 4) flat index [face, row, column] of each texel's neighbours one texel along +s, -s,
    +t, -t on its face's plane (on the adjacent face past an edge)."""
    r = resolution
    c = (np.arange(r) + 0.5) / r * 2.0 - 1.0
    t, s = np.meshgrid(c, c, indexing="ij")
    step = 2.0 / r
    m = face_matrices()
    out = []
    for ds, dt in ((step, 0.0), (-step, 0.0), (0.0, step), (0.0, -step)):
        st1 = np.stack([s + ds, t + dt, np.ones_like(s)], axis=-1)          # (R, R, 3)
        d = np.einsum("fji,rcj->frci", m, st1).reshape(-1, 3)              # M_f^T (s, t, 1)
        out.append(texel_index(d / np.linalg.norm(d, axis=1, keepdims=True), r))
    return np.stack(out, axis=1)


def channel_scale(rgb: np.ndarray) -> np.ndarray:
    """rgb (B, 6, R, R, 3) captured radiance -> (B, 3) float32 1 / the probe's solid-angle mean
    radiance per channel (0 for a dark channel: nothing there is ever an edge)."""
    b, _, r = rgb.shape[:3]
    omega = np.broadcast_to(texel_solid_angles(r), (6, r, r)).reshape(-1)
    level = np.einsum("btc,t->bc", rgb.reshape(b, -1, 3).astype(np.float64), omega) / (4.0 * np.pi)   # (B, 3)
    return np.where(level > 0, 1.0 / np.maximum(level, 1e-300), 0.0).astype(np.float32)


def edge_texels(rgb: np.ndarray, neighbours: np.ndarray, contrast: float,
                scale: np.ndarray | None = None) -> np.ndarray:
    """rgb (B, 6, R, R, 3) captured radiance -> (B, 6, R, R) bool: texels whose second difference
    along s or t (L(+) + L(-) - 2 L: a step between neighbours, not a smooth gradient) exceeds
    contrast x the probe's solid-angle mean radiance, in any channel against that channel's mean.
    Per channel, so that scaling a channel (a sky of another colour lighting the same scene)
    selects the same texels: relighting from stored sky occlusion stays exact. neighbours: the
    (6 R^2, 4) `cube_neighbours` (read for the faces' border texels; inside a face the neighbours
    are the adjacent texels, taken by slicing a face padded with its neighbours' border: the same
    float32 steps as gathering every texel's, tests/test_capture_aa.py). scale: the (B, 3)
    `channel_scale(rgb)`, when the caller has it."""
    b, _, r = rgb.shape[:3]
    flat = rgb.reshape(b, -1, 3)
    scale = channel_scale(rgb) if scale is None else scale
    idx = np.arange(6 * r * r).reshape(6, r, r)
    pad = np.empty((b, 6, r + 2, r + 2, 3), rgb.dtype)   # its corners are never read
    pad[:, :, 1:-1, 1:-1] = rgb
    pad[:, :, 1:-1, -1] = flat[:, neighbours[idx[:, :, -1], 0]]   # +s past the last column
    pad[:, :, 1:-1, 0] = flat[:, neighbours[idx[:, :, 0], 1]]     # -s
    pad[:, :, -1, 1:-1] = flat[:, neighbours[idx[:, -1, :], 2]]   # +t past the last row
    pad[:, :, 0, 1:-1] = flat[:, neighbours[idx[:, 0, :], 3]]     # -t
    twice = 2.0 * rgb
    diff = np.zeros(rgb.shape[:4], np.float32)
    for plus, minus in ((pad[:, :, 1:-1, 2:], pad[:, :, 1:-1, :-2]), (pad[:, :, 2:, 1:-1], pad[:, :, :-2, 1:-1])):
        second = plus + minus
        second -= twice
        np.abs(second, out=second)
        second *= scale[:, None, None, None, :]
        np.maximum(diff, np.maximum(np.maximum(second[..., 0], second[..., 1]), second[..., 2]), out=diff)
    return diff > contrast


def sub_texel_samples(face: np.ndarray, row: np.ndarray, col: np.ndarray, resolution: int,
                      sub: int) -> tuple[np.ndarray, np.ndarray]:
    """Texels (K,) [face, row, column] of the R-cube -> directions (K, n^2, 3) of the (n R)-cube's
    texel centres inside each and weights (K, n^2): their exact solid angles over the texel's."""
    fine = resolution * sub
    j, i = np.divmod(np.arange(sub * sub), sub)                       # sub-row, sub-column
    frow = np.asarray(row)[:, None] * sub + j[None, :]                # (K, n^2) fine indices
    fcol = np.asarray(col)[:, None] * sub + i[None, :]
    s0, t0 = fcol * 2.0 / fine - 1.0, frow * 2.0 / fine - 1.0
    h = 2.0 / fine
    st1 = np.stack([s0 + 0.5 * h, t0 + 0.5 * h, np.ones(s0.shape)], axis=-1)
    d = np.einsum("kji,ksj->ksi", face_matrices()[np.asarray(face)], st1)   # M_f^T (s, t, 1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)

    def area(x: np.ndarray, y: np.ndarray) -> np.ndarray:   # texel_solid_angles' corner formula
        return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))

    omega = area(s0 + h, t0 + h) - area(s0, t0 + h) - area(s0 + h, t0) + area(s0, t0)
    return d, omega / omega.sum(axis=1, keepdims=True)


def corner_index(sub: int) -> np.ndarray:
    """(4,) indices into a texel's n x n sub-texels (sub-row major, as `sub_texel_samples`) of its
    corners [(0, 0), (0, n-1), (n-1, 0), (n-1, n-1)]: the adaptive refinement's first pattern."""
    last = sub - 1
    return np.array([0, last, last * sub, last * sub + last], np.int64)


def quadrant_weights(row: np.ndarray, col: np.ndarray, resolution: int) -> np.ndarray:
    """Texels (K,) [row, column] of an R-cube face (every face's layout is the same) -> (K, 4) exact
    solid angles of their quarters (split at the texel's centre, in `corner_index` order: (low t,
    low s), (low t, high s), (high t, low s), (high t, high s)) over the texel's: the weight of the
    corner sub-texel that stands for each."""
    h = 2.0 / resolution
    s0 = np.asarray(col, np.float64) * h - 1.0
    t0 = np.asarray(row, np.float64) * h - 1.0

    def area(x: np.ndarray, y: np.ndarray) -> np.ndarray:   # texel_solid_angles' corner formula
        return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))

    out = []
    for dt, ds in ((0.0, 0.0), (0.0, 0.5), (0.5, 0.0), (0.5, 0.5)):
        a0, b0 = s0 + ds * h, t0 + dt * h
        a1, b1 = a0 + 0.5 * h, b0 + 0.5 * h
        out.append(area(a1, b1) - area(a0, b1) - area(a1, b0) + area(a0, b0))
    w = np.stack(out, axis=-1)
    return w / w.sum(axis=-1, keepdims=True)


def sub_texels(resolution: int, sub: int) -> tuple[np.ndarray, np.ndarray]:
    """Every texel's `sub_texel_samples`: directions (6, R, R, n^2, 3), weights (6, R, R, n^2)."""
    f, r, c = np.meshgrid(np.arange(6), np.arange(resolution), np.arange(resolution), indexing="ij")
    d, w = sub_texel_samples(f.ravel(), r.ravel(), c.ravel(), resolution, sub)
    return d.reshape(6, resolution, resolution, sub * sub, 3), w.reshape(6, resolution, resolution, sub * sub)


@lru_cache(maxsize=4)
def texel_tables(resolution: int, sub: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`cube_neighbours` (6 R^2, 4) and `sub_texels` flattened: directions (6 R^2, n^2, 3), weights
    (6 R^2, n^2); made once per (R, n) in a process (a worker's bakes, a bench's bake and relight
    share them), read-only."""
    d, w = sub_texels(resolution, sub)
    out = (cube_neighbours(resolution), d.reshape(-1, sub * sub, 3), w.reshape(-1, sub * sub))
    for a in out:
        a.flags.writeable = False
    return out


def goes_on(corners: np.ndarray, centre: np.ndarray, scale: np.ndarray, inner_contrast: float) -> np.ndarray:
    """The adaptive test: corners (K, 4, 3) radiance of K texels' corner sub-texels (`corner_index`
    order), centre (K, 3) their centre samples, scale (K, 3) their probes' `channel_scale` -> (K,)
    bool: the second difference along either diagonal exceeds inner_contrast in some channel."""
    second = np.maximum(np.abs(corners[:, 0] + corners[:, 3] - 2.0 * centre),
                        np.abs(corners[:, 1] + corners[:, 2] - 2.0 * centre))
    return (second * scale).max(axis=1) > inner_contrast


def refine_numpy(coarse: np.ndarray, fine: np.ndarray, sub: int, contrast: float,
                 neighbours: np.ndarray | None = None, inner_contrast: float = 0.0) -> np.ndarray:
    """The reference: coarse (B, 6, R, R, 4) atlas, fine (B, 6, n R, n R, 4) the (n R)-cube of the
    same probes -> the refined coarse atlas (edge texels' rgb = their fine texels' solid-angle mean;
    inner_contrast > 0 and n >= 3: where the 4 corner fine texels and the coarse centre show no step
    (diagonal second differences at most inner_contrast x the probe's channel mean), the corners'
    `quadrant_weights` mean instead)."""
    b, _, r = coarse.shape[:3]
    nb = cube_neighbours(r) if neighbours is None else neighbours
    edge = edge_texels(coarse[..., :3], nb, contrast)
    omega = texel_solid_angles(r * sub).reshape(r, sub, r, sub)
    blocks = fine[..., :3].astype(np.float64).reshape(b, 6, r, sub, r, sub, 3)
    mean = np.einsum("pfisjtc,isjt->pfijc", blocks, omega) / omega.sum(axis=(1, 3))[None, None, :, :, None]
    if inner_contrast > 0 and sub >= 3:
        last = sub - 1
        c00, c01, c10, c11 = (blocks[:, :, :, a, :, c] for a, c in ((0, 0), (0, last), (last, 0), (last, last)))
        centre = coarse[..., :3].astype(np.float64)
        level = channel_scale(coarse[..., :3])[:, None, None, None, :]          # 1 / mean, (B, 1, 1, 1, 3)
        step = np.maximum(np.abs(c00 + c11 - 2.0 * centre), np.abs(c01 + c10 - 2.0 * centre)) * level
        row, col = np.meshgrid(np.arange(r), np.arange(r), indexing="ij")
        wq = quadrant_weights(row.ravel(), col.ravel(), r).reshape(r, r, 4)
        corner_mean = np.einsum("qpfijc,ijq->pfijc", np.stack([c00, c01, c10, c11]), wq)
        mean = np.where((step.max(axis=-1) > inner_contrast)[..., None], mean, corner_mean)
    out = coarse.copy()
    out[..., :3][edge] = mean[edge].astype(np.float32)
    return out


@dataclass
class EdgeHits:
    """Sub-texel hit records of refined texels (geometry only): keys (K,) int64 ascending flat
    texel index [probe, face, row, column] over the probes captured together, records (K, n^2, 4)
    float32 `EdgeRefiner.trace` records of each texel's n x n sub-texel rays; a sub-texel the
    adaptive refinement did not trace has t = NaN (`UNTRACED_T`, `traced`)."""

    keys: np.ndarray
    records: np.ndarray

    def traced(self) -> np.ndarray:
        """(K, n^2) bool: the sub-texels whose rays were traced."""
        return ~np.isnan(self.records[..., 1])

    def union(self, other: EdgeHits, disjoint: bool = False) -> EdgeHits:
        """Both sets of texels (a key in both: this one's records; disjoint: the caller knows none is)."""
        if not disjoint:
            new = ~np.isin(other.keys, self.keys)
            other = EdgeHits(other.keys[new], other.records[new])
        if not len(other.keys):
            return self
        at = np.searchsorted(self.keys, other.keys)   # both ascending: insert other's rows there
        return EdgeHits(np.insert(self.keys, at, other.keys), np.insert(self.records, at, other.records, axis=0))

    def select(self, lo: int, hi: int) -> EdgeHits:
        """The texels with keys in [lo, hi), their keys less lo (one batch of probes)."""
        a, b = np.searchsorted(self.keys, [lo, hi])
        return EdgeHits(self.keys[a:b] - lo, self.records[a:b])

    @staticmethod
    def join(parts: list[EdgeHits], offsets: list[int], sub: int) -> tuple[np.ndarray, list[np.ndarray]]:
        """Batches' hits (keys from 0 each, part i's moved by offsets[i], ascending) as one set:
        keys (K,) int64 and the records as their parts (K in all; not joined: the state writes them
        as one array, formats.write_npz), so that a large capture's records are never copied."""
        if not parts:
            return np.zeros(0, np.int64), [np.zeros((0, sub * sub, 4), np.float32)]
        return (np.concatenate([h.keys + o for h, o in zip(parts, offsets, strict=True)]).astype(np.int64),
                [h.records for h in parts])


class EdgeRefiner:
    """Refines the edge texels of a capture's atlas in place (`refine`), after its texel light."""

    def __init__(self, gpu: GpuContext, surface: SurfaceCacheGpu, caster, resolution: int, sub: int,
                 contrast: float, near: float, depth_far: float, environment: np.ndarray,
                 inner_contrast: float = 0.0) -> None:
        if sub < 2:
            raise ValueError(f"edge refinement needs >= 2 sub-texels per side, got {sub}")
        if not inner_contrast >= 0:
            raise ValueError(f"the adaptive refinement's inner contrast must be >= 0, got {inner_contrast}")
        self.gpu = gpu
        self.surface = surface
        self.caster = caster
        self.resolution = int(resolution)
        self.sub = int(sub)
        self.contrast = float(contrast)
        self.near = float(near)
        self.depth_far = float(depth_far)
        self.environment = np.asarray(environment, float)
        # adaptive (module note): the 4 corner sub-texels first, the others where they and the centre
        # show a step over inner_contrast x the probe's mean; at n = 2 the corners are the whole pattern
        self.inner_contrast = float(inner_contrast)
        self.adaptive = self.sub >= 3 and self.inner_contrast > 0
        self.corners = corner_index(self.sub)
        rows, cols = np.divmod(np.arange(self.resolution ** 2), self.resolution)
        self.quadrants = quadrant_weights(rows, cols, self.resolution)   # (R^2, 4) [row, column]
        # (6 R^2, n^2, 3) directions and (6 R^2, n^2) weights of every texel (`texel_tables`), up to
        # TABLE_MAX_SAMPLES (64 MiB; R = 64 at n = 8): a lookup instead of sub_texel_samples per chunk
        if 6 * (self.resolution * self.sub) ** 2 <= TABLE_MAX_SAMPLES:
            self.neighbours, dirs, weights = texel_tables(self.resolution, self.sub)
            self.table: tuple[np.ndarray, np.ndarray] | None = (dirs, weights)
        else:
            self.neighbours, self.table = cube_neighbours(self.resolution), None
        self.program = gpu.compute("capture_rays.comp", TRACE_IN_SHADER=0, RASTER_DIRECTIONS=0, SAMPLE_LIST=1)
        self.probes = gpu.buffer(reserve=16)
        self.samples = gpu.buffer(reserve=16)
        self.hits = gpu.buffer(reserve=16)
        self.out = gpu.buffer(reserve=32)
        self.texels_refined = 0   # edge texels replaced by their sub-texel mean
        self.texels_reused = 0    # ... of which found in kept sub-texel hit records (reshaded; rays only
        #                           for the sub-texels they lack that the adaptive test then needs)
        self.texels_full = 0      # ... of which took the full n x n pattern's mean (all, unless adaptive)
        self.rays_traced = 0      # sub-texel rays
        self.keep_hits = False    # keep each batch's sub-texel hit records in `last_hits` (a relight's state)
        self.last_hits: EdgeHits | None = None

    def _fit(self, buf, size: int) -> None:
        if buf.size < size:
            buf.orphan(size)

    def trace(self, positions: np.ndarray, probe: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Sub-texel hit records: probe (S,) index into positions (B, 3), dirs (S, 3) -> (S, 4) float32
        [code (int32 bits): triangle, -2 - triangle for a back face, -1 a miss; t; u; v]."""
        n = len(dirs)
        hits = self.caster.trace(np.asarray(positions, np.float64)[probe], dirs, t_min=self.near,
                                 t_max=self.depth_far)
        self.rays_traced += n
        records = np.zeros((n, 4), np.float32)
        records.view(np.int32)[:, 0] = np.where(hits.hit, np.where(hits.back, -2 - hits.triangle, hits.triangle),
                                                -1).astype(np.int32)
        records[:, 1], records[:, 2], records[:, 3] = hits.t, hits.u, hits.v
        return records

    def shade(self, positions: np.ndarray, probe: np.ndarray, dirs: np.ndarray,
              records: np.ndarray | None = None) -> np.ndarray:
        """Shade samples from their hit records (`trace`'s, traced here when None): probe (S,) index
        into positions (B, 3), dirs (S, 3) -> (S, 2, 4) float32 [radiance, t (-1 a miss)], [albedo, hit code]."""
        n = len(dirs)
        if records is None:
            records = self.trace(positions, probe, dirs)
        packed = np.zeros((n, 4), np.float32)
        packed[:, :3] = dirs
        packed[:, 3] = probe
        data = np.zeros((len(positions), 4), np.float32)
        data[:, :3] = positions
        for buf, arr in ((self.probes, data), (self.samples, packed), (self.hits, records)):
            self._fit(buf, arr.nbytes)
            buf.write(np.ascontiguousarray(arr))
        self._fit(self.out, n * 32)
        prog = self.program
        self.surface.bind()
        self.probes.bind_to_storage_buffer(4)
        self.samples.bind_to_storage_buffer(7)
        self.hits.bind_to_storage_buffer(8)
        self.out.bind_to_storage_buffer(10)
        for name, value in {"texel_base": 0, "texel_end": n, "depth_far": self.depth_far,
                            "environment": tuple(float(x) for x in self.environment)}.items():
            if name in prog:
                prog[name] = value
        groups = (n + _LOCAL_SIZE - 1) // _LOCAL_SIZE
        gx = min(groups, _MAX_GROUPS_X)
        prog.run(group_x=gx, group_y=(groups + gx - 1) // gx)
        self.gpu.memory_barrier()
        return np.frombuffer(self.out.read(size=n * 32), np.float32).reshape(n, 2, 4)

    def _radiance(self, positions: np.ndarray, probe: np.ndarray, sub_dirs: np.ndarray, records: np.ndarray,
                  want: np.ndarray, texel_light: TexelPunctualLight | None) -> np.ndarray:
        """Radiance of the wanted sub-texels of K texels: probe (K,) index into positions (B, 3),
        sub_dirs (K, n^2, 3), records (K, n^2, 4) (the untraced among the wanted traced here, in
        place), want (K, n^2) bool -> (W, 3) float64, in the mask's row-major order (texel_light:
        its punctual term added where a sample hits)."""
        probes = np.broadcast_to(probe[:, None], want.shape)
        untraced = want & np.isnan(records[..., 1])
        if untraced.any():
            records[untraced] = self.trace(positions, probes[untraced], sub_dirs[untraced])
        dirs, probe_w = sub_dirs[want], probes[want]
        out = self.shade(positions, probe_w, dirs, records[want])
        rad = out[:, 0, :3].astype(np.float64)
        if texel_light is not None and texel_light.lights:
            hit = out[:, 0, 3] >= 0.0
            if hit.all():   # a closed room: every sample hits, nothing to gather or scatter
                points = np.asarray(positions, np.float64)[probe_w] + dirs * out[:, 0, 3:4].astype(np.float64)
                rad += out[:, 1, :3].astype(np.float64) / np.pi * texel_light.irradiance_at(points, out[:, 1, 3])
            else:
                points = np.asarray(positions, np.float64)[probe_w[hit]] \
                    + dirs[hit] * out[hit, 0, 3:4].astype(np.float64)
                e = texel_light.irradiance_at(points, out[hit, 1, 3])
                rad[hit] += out[hit, 1, :3].astype(np.float64) / np.pi * e
        return rad

    def refine(self, atlas: CubeAtlas, positions: np.ndarray, texel_light: TexelPunctualLight | None = None,
               kept: EdgeHits | None = None) -> None:
        """Replace the edge texels of the first len(positions) probes' tiles of `atlas` by their
        sub-texel mean (texel_light: its punctual term added to every sub-sample that hits;
        adaptive: the corners' mean where they agree, module note). kept: sub-texel hit records of
        an earlier capture of these probes (a relight): the sub-texels it holds are reshaded from
        them, the others traced where needed. With `keep_hits`, `last_hits` is then the union of
        `kept` and this refine's records (these texels' own, geometry only: a later relight's)."""
        count = len(positions)
        m = self.sub * self.sub
        if kept is not None and kept.records.shape[1:] != (m, 4):
            raise ValueError(f"kept sub-texel records of shape {kept.records.shape}, expected (K, {m}, 4)")
        self.last_hits = None
        if count == 0:
            return
        color = atlas.read_cubes(count)
        scale = channel_scale(color[..., :3])   # (B, 3): the edge test's and the adaptive one's
        edge = edge_texels(color[..., :3], self.neighbours, self.contrast, scale)
        keys = np.flatnonzero(edge)          # [probe, face, row, column] flat, ascending
        records = np.zeros((len(keys), m, 4), np.float32)
        records.view(np.int32)[..., 0] = -1
        records[..., 1] = UNTRACED_T
        have = np.zeros(len(keys), bool)
        if kept is not None and len(kept.keys) and len(keys):
            at = np.minimum(np.searchsorted(kept.keys, keys), len(kept.keys) - 1)
            have = kept.keys[at] == keys
            records[have] = kept.records[at[have]]
        self.texels_reused += int(have.sum())
        p, f, r, c = np.unravel_index(keys, edge.shape)
        corner = np.zeros(m, bool)
        corner[self.corners] = True
        step = max(1, SAMPLES_PER_CHUNK // m)   # bounds the working arrays whatever the edge count
        for lo in range(0, len(keys), step):
            checkpoint()
            k = slice(lo, lo + step)
            if self.table is not None:
                texel = (f[k] * self.resolution + r[k]) * self.resolution + c[k]
                sub_dirs = self.table[0][texel]
                weights = self.table[1][texel]
            else:
                sub_dirs, weights = sub_texel_samples(f[k], r[k], c[k], self.resolution, self.sub)
            chunk = records[k]   # a view: what is traced here lands in `records`
            n_k = len(chunk)
            if not self.adaptive:
                rad = self._radiance(positions, p[k], sub_dirs, chunk, np.ones((n_k, m), bool), texel_light)
                value = np.einsum("ksc,ks->kc", rad.reshape(n_k, m, 3), weights)
                self.texels_full += n_k
            else:   # the corners; the rest of the pattern where they and the centre show a step
                first = self._radiance(positions, p[k], sub_dirs, chunk, np.broadcast_to(corner, (n_k, m)),
                                       texel_light).reshape(n_k, 4, 3)
                centre = color[p[k], f[k], r[k], c[k], :3].astype(np.float64)
                full = goes_on(first, centre, scale[p[k]], self.inner_contrast)
                value = np.einsum("kqc,kq->kc", first, self.quadrants[r[k] * self.resolution + c[k]])
                if full.any():
                    want = np.zeros((n_k, m), bool)
                    want[full] = ~corner
                    rest = self._radiance(positions, p[k], sub_dirs, chunk, want, texel_light)
                    whole = np.empty((int(full.sum()), m, 3))
                    whole[:, corner] = first[full]
                    whole[:, ~corner] = rest.reshape(len(whole), m - 4, 3)
                    value[full] = np.einsum("ksc,ks->kc", whole, weights[full])
                self.texels_full += int(full.sum())
            color[p[k], f[k], r[k], c[k], :3] = value.astype(np.float32)
        self.texels_refined += len(keys)
        if self.keep_hits:   # these texels' records (the kept ones' with what was traced now), then kept's others
            mine = EdgeHits(keys, records)
            self.last_hits = mine if kept is None else mine.union(kept)
        if len(keys):
            atlas.write_cubes(color)
