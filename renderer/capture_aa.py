"""Anti-aliased cube capture: sub-texel rays in the texels at a radiance edge (issues 11, 12).

Design note: a capture texel is one sample (its centre ray or the rasteriser's centre), so an
edge (a window frame against the lit ground, a block's silhouette, a shadow's border) puts the
wrong radiance in every texel it crosses; along an edge aligned with the cube's axes the errors
add up, and at R = 32 they were most of the window room's and cornell_room's SH error. Raising
R everywhere costs R^2 rays, texel lights and projections; `EdgeRefiner` refines only the texels
whose second difference along a face axis (a step between neighbours, across face edges too;
a smooth gradient has none) exceeds `contrast` x the probe's mean radiance, and then, pass
after pass, the neighbours into which a refined texel's border sub-texels show something their
centre sample missed (`crossings`: a sliver between texel centres): each is replaced
by the solid-angle weighted mean of n x n sub-texel samples at the centres of the (n R)-cube's
texels inside it, traced by the bake's ray caster (Embree or the compute-shader BVH, whichever
capture made the atlas), shaded by shaders/capture_rays.comp (SAMPLE_LIST: the same
`surface_radiance` lookup) and lit by the texel light's punctual term, so that an edge texel
holds what the (n R)-cube's texels would project as. Distances (alpha) stay the centre's; the
projection (shaders/project_sh.comp) is unchanged. `refine_numpy` is the reference.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from .cancel import checkpoint
from .capture import CubeAtlas, SurfaceCacheGpu
from .gpu import GpuContext
from .lookups import LOOKUP_WIDTH, gpu_lookups
from .parallel import cpu_threads, map_rows
from .reshade import CpuCacheShader
from .sh import face_matrices, texel_solid_angles

if TYPE_CHECKING:
    from .texel_light import TexelPunctualLight

_LOCAL_SIZE = 64
SAMPLES_PER_CHUNK = 1 << 18   # sub-texel samples traced and shaded at once
TABLE_MAX_SAMPLES = 1 << 21   # every texel's sub-texel directions and weights precomputed up to this many
_MAX_GROUPS_X = 65535
TRACE_MIN_ROWS = 1 << 14      # sub-texel rays per thread, at least (renderer/parallel.py)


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


def inverse_level(rgb: np.ndarray) -> np.ndarray:
    """rgb (B, 6, R, R, 3) -> (B, 3) float32: 1 / each probe's solid-angle mean radiance per
    channel (0 for a black channel: nothing there is ever an edge)."""
    b, _, r = rgb.shape[:3]
    omega = np.broadcast_to(texel_solid_angles(r), (6, r, r)).reshape(-1)
    level = np.einsum("btc,t->bc", rgb.reshape(b, -1, 3).astype(np.float64), omega) / (4.0 * np.pi)
    return np.where(level > 0, 1.0 / np.maximum(level, 1e-300), 0.0).astype(np.float32)


def edge_texels(rgb: np.ndarray, neighbours: np.ndarray, contrast: float) -> np.ndarray:
    """rgb (B, 6, R, R, 3) captured radiance -> (B, 6, R, R) bool: texels whose second difference
    along s or t (L(+) + L(-) - 2 L: a step between neighbours, not a smooth gradient) exceeds
    contrast x the probe's solid-angle mean radiance, in any channel against that channel's mean.
    Per channel, so that scaling a channel (a sky of another colour lighting the same scene)
    selects the same texels: relighting from stored sky occlusion stays exact. These are where
    the refinement starts; `crossings` carries it on along what the sub-texels find. neighbours:
    the (6 R^2, 4) `cube_neighbours`, read for the faces' border texels; inside a face the
    neighbours are the adjacent texels, taken by slicing each face padded with its neighbours'
    borders (the same float32 steps as gathering every texel's four: tests/test_capture_aa.py)."""
    b, _, r = rgb.shape[:3]
    flat = rgb.reshape(b, -1, 3)
    scale = inverse_level(rgb)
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


@lru_cache(maxsize=16)
def border_samples(sub: int) -> np.ndarray:
    """(4, n) indices into a texel's n x n sub-texels (row-major: sub-row along t, sub-column
    along s) of those on its border towards neighbour k of `cube_neighbours` (+s, -s, +t, -t)."""
    i = np.arange(sub)
    out = np.stack([i * sub + sub - 1, i * sub, (sub - 1) * sub + i, i])
    out.setflags(write=False)
    return out


def crossings(keys: np.ndarray, samples: np.ndarray, coarse: np.ndarray, scale: np.ndarray,
              neighbours: np.ndarray, sub: int, contrast: float) -> np.ndarray:
    """Where the refinement goes next: keys (K,) flat [probe, face, row, column] texels just
    refined, samples (K, n^2, 3) their sub-texel radiance, coarse (B, 6 R^2, 3) the centre samples,
    scale (B, 3) `inverse_level` -> flat keys (ascending, unique) of the neighbours whose centre
    sample differs from a sub-texel on the shared border by more than contrast x the mean (any
    channel): what the refined texel shows at that border runs on into the neighbour, and its
    centre missed it.

    A bright feature thinner than a texel (a strip of lit floor seen at grazing angle past a step)
    steps in the texels whose centres hit it and in none of those between them whose centres miss
    it. Refining the first alone replaced their too-bright centre samples by their means and kept
    the others' dark ones: the light the strip's centre samples stood for was lost (Sponza's
    probe 23 cm above the floor: its direct light 16% too dark with the refinement, 2% too bright
    without it, issue 12). Followed along its sub-texels, the strip is refined where it runs."""
    if not len(keys):
        return np.zeros(0, np.int64)
    per_probe = neighbours.shape[0]
    probe, texel = np.divmod(np.asarray(keys, np.int64), per_probe)
    border = border_samples(sub)
    found = []
    for k in range(4):
        j = neighbours[texel, k]
        at = samples[:, border[k], :].astype(np.float32)                        # (K, n, 3)
        step = np.abs(at - coarse[probe, j][:, None, :]) * scale[probe][:, None, :]
        found.append(probe[step.max(axis=(1, 2)) > contrast] * per_probe + j[step.max(axis=(1, 2)) > contrast])
    return np.unique(np.concatenate(found))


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


def refine_numpy(coarse: np.ndarray, fine: np.ndarray, sub: int, contrast: float,
                 neighbours: np.ndarray | None = None, passes: int | None = None) -> np.ndarray:
    """The reference: coarse (B, 6, R, R, 4) atlas, fine (B, 6, n R, n R, 4) the (n R)-cube of the
    same probes -> the refined coarse atlas (edge texels' rgb = their fine texels' solid-angle
    mean; the edge texels `edge_texels` finds, then those `crossings` leads to, pass after pass,
    at most `passes` (default `EdgeRefiner.passes`: R) in all)."""
    b, _, r = coarse.shape[:3]
    nb = cube_neighbours(r) if neighbours is None else neighbours
    edge = edge_texels(coarse[..., :3], nb, contrast).reshape(-1)
    omega = texel_solid_angles(r * sub).reshape(r, sub, r, sub)
    blocks = fine[..., :3].astype(np.float64).reshape(b, 6, r, sub, r, sub, 3)
    mean = np.einsum("pfisjtc,isjt->pfijc", blocks, omega) / omega.sum(axis=(1, 3))[None, None, :, :, None]
    samples = blocks.transpose(0, 1, 2, 4, 3, 5, 6).reshape(b * 6 * r * r, sub * sub, 3)   # [texel][sub-row, sub-col]
    flat = coarse[..., :3].reshape(b, -1, 3)
    scale = inverse_level(coarse[..., :3])
    keys = np.flatnonzero(edge)
    for _ in range(r if passes is None else passes):
        if not len(keys):
            break
        new = crossings(keys, samples[keys], flat, scale, nb, sub, contrast)
        keys = new[~edge[new]]
        edge[keys] = True
    out = coarse.copy()
    out[..., :3][edge.reshape(b, 6, r, r)] = mean[edge.reshape(b, 6, r, r)].astype(np.float32)
    return out


@dataclass
class EdgeHits:
    """Sub-texel hit records of refined texels (geometry only): keys (K,) int64 ascending flat
    texel index [probe, face, row, column] over the probes captured together, records (K, n^2, 4)
    float32 `EdgeRefiner.trace` records of each texel's n x n sub-texel rays and, when kept, their
    cache lookups (K, n^2, lookups.LOOKUP_WIDTH) (what a relight reshades from in numpy)."""

    keys: np.ndarray
    records: np.ndarray
    lookups: np.ndarray | None = None

    def _rows(self, rows) -> EdgeHits:
        return EdgeHits(self.keys[rows], self.records[rows], None if self.lookups is None else self.lookups[rows])

    def union(self, other: EdgeHits, disjoint: bool = False) -> EdgeHits:
        """Both sets of texels (a key in both: this one's records; disjoint: the caller knows none is);
        lookups only when both hold them."""
        if not disjoint:
            other = other._rows(~np.isin(other.keys, self.keys))
        if not len(other.keys):
            return self
        if not len(self.keys):
            return other
        at = np.searchsorted(self.keys, other.keys)   # both ascending: insert other's rows there
        lookups = np.insert(self.lookups, at, other.lookups, axis=0) \
            if self.lookups is not None and other.lookups is not None else None
        return EdgeHits(np.insert(self.keys, at, other.keys), np.insert(self.records, at, other.records, axis=0),
                        lookups)

    def select(self, lo: int, hi: int) -> EdgeHits:
        """The texels with keys in [lo, hi), their keys less lo (one batch of probes)."""
        a, b = np.searchsorted(self.keys, [lo, hi])
        part = self._rows(slice(a, b))
        part.keys = part.keys - lo
        return part

    @staticmethod
    def join(parts: list[EdgeHits], offsets: list[int],
             sub: int) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray] | None]:
        """Batches' hits (keys from 0 each, part i's moved by offsets[i], ascending) as one set:
        keys (K,) int64, the records as their parts and the lookups' parts (None unless every part
        holds them) (K in all; not joined: the state writes them as one array, formats.write_npz),
        so that a large capture's records are never copied."""
        if not parts:
            return np.zeros(0, np.int64), [np.zeros((0, sub * sub, 4), np.float32)], \
                [np.zeros((0, sub * sub, LOOKUP_WIDTH), np.float32)]
        lookups = [h.lookups for h in parts if h.lookups is not None]
        return (np.concatenate([h.keys + o for h, o in zip(parts, offsets, strict=True)]).astype(np.int64),
                [h.records for h in parts], lookups if len(lookups) == len(parts) else None)


class EdgeRefiner:
    """Refines the edge texels of a capture's atlas in place (`refine`), after its texel light."""

    def __init__(self, gpu: GpuContext | None, surface: SurfaceCacheGpu | CpuCacheShader, caster, resolution: int,
                 sub: int, contrast: float, near: float, depth_far: float, environment: np.ndarray) -> None:
        """gpu None: `surface` is a reshade.CpuCacheShader and the samples are shaded in numpy
        (a relight's CPU capture, renderer/reshade.py); else capture_rays.comp shades them."""
        if sub < 2:
            raise ValueError(f"edge refinement needs >= 2 sub-texels per side, got {sub}")
        self.gpu = gpu
        self.surface = surface
        self.caster = caster
        self.resolution = int(resolution)
        self.sub = int(sub)
        self.contrast = float(contrast)
        self.near = float(near)
        self.depth_far = float(depth_far)
        self.environment = np.asarray(environment, float)
        # (6 R^2, n^2, 3) directions and (6 R^2, n^2) weights of every texel (`texel_tables`), up to
        # TABLE_MAX_SAMPLES (64 MiB; R = 64 at n = 8): a lookup instead of sub_texel_samples per chunk
        if 6 * (self.resolution * self.sub) ** 2 <= TABLE_MAX_SAMPLES:
            self.neighbours, dirs, weights = texel_tables(self.resolution, self.sub)
            self.table: tuple[np.ndarray, np.ndarray] | None = (dirs, weights)
        else:
            self.neighbours, self.table = cube_neighbours(self.resolution), None
        self.cpu: CpuCacheShader | None = None
        if gpu is None:
            if not isinstance(surface, CpuCacheShader):
                raise TypeError("an edge refiner without a GL context shades with a reshade.CpuCacheShader")
            self.cpu = surface
        else:
            self.program = gpu.compute("capture_rays.comp", TRACE_IN_SHADER=0, RASTER_DIRECTIONS=0, SAMPLE_LIST=1)
            self.lookups_out = gpu.buffer(reserve=32)
            self.probes = gpu.buffer(reserve=16)
            self.samples = gpu.buffer(reserve=16)
            self.hits = gpu.buffer(reserve=16)
            self.out = gpu.buffer(reserve=32)
        self.texels_refined = 0   # edge texels replaced by their sub-texel mean
        self.texels_reused = 0    # ... of which reshaded from kept sub-texel hit records (no rays)
        self.rays_traced = 0      # sub-texel rays
        self._count_lock = threading.Lock()
        self.keep_hits = False    # keep each batch's sub-texel hit records in `last_hits` (a relight's state)
        self.last_hits: EdgeHits | None = None
        # passes of `crossings` at most: a feature followed one texel further each pass, across a face
        self.passes = self.resolution

    def _fit(self, buf, size: int) -> None:
        if buf.size < size:
            buf.orphan(size)

    def trace(self, positions: np.ndarray, probe: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Sub-texel hit records: probe (S,) index into positions (B, 3), dirs (S, 3) -> (S, 4) float32
        [code (int32 bits): triangle, -2 - triangle for a back face, -1 a miss; t; u; v]."""
        n = len(dirs)
        origins = np.asarray(positions, np.float64)[probe]
        records = np.zeros((n, 4), np.float32)

        def part(r: slice) -> None:   # each ray alone: ranges of them in parallel with Embree (the same records)
            hits = self.caster.trace(origins[r], dirs[r], t_min=self.near, t_max=self.depth_far)
            records.view(np.int32)[r, 0] = np.where(hits.hit, np.where(hits.back, -2 - hits.triangle, hits.triangle),
                                                    -1).astype(np.int32)
            records[r, 1], records[r, 2], records[r, 3] = hits.t, hits.u, hits.v

        if getattr(self.caster, "thread_safe", False):
            map_rows(part, n, TRACE_MIN_ROWS)
        else:
            part(slice(0, n))
        with self._count_lock:   # refine's chunks may trace from several threads
            self.rays_traced += n
        return records

    def shade(self, positions: np.ndarray, probe: np.ndarray, dirs: np.ndarray,
              records: np.ndarray | None = None, lookups: np.ndarray | None = None,
              known: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Shade samples from their hit records (`trace`'s, traced here when None): probe (S,) index
        into positions (B, 3), dirs (S, 3) -> (S, 2, 4) float32 [radiance, t (-1 a miss)], [albedo,
        hit code], and the samples' cache lookups (S, LOOKUP_WIDTH) (the GL shader's only with
        `keep_hits`, else None). lookups (S, LOOKUP_WIDTH): kept ones, valid where known (S,) holds
        (the numpy shading looks up the others)."""
        n = len(dirs)
        if records is None:
            records = self.trace(positions, probe, dirs)
        if self.cpu is not None:
            if lookups is not None and known is not None and not known.all():
                lookups = lookups.copy()
                new = ~known
                lookups[new] = self.cpu.lookup(np.asarray(positions, np.float64)[probe[new]], dirs[new], records[new])
            elif known is None or not known.all():
                lookups = None
            return self.cpu.shade_samples(positions, probe, dirs, records, lookups)
        assert self.gpu is not None and isinstance(self.surface, SurfaceCacheGpu)   # a GL refiner's
        packed = np.zeros((n, 4), np.float32)
        packed[:, :3] = dirs
        packed[:, 3] = probe
        data = np.zeros((len(positions), 4), np.float32)
        data[:, :3] = positions
        for buf, arr in ((self.probes, data), (self.samples, packed), (self.hits, records)):
            self._fit(buf, arr.nbytes)
            buf.write(np.ascontiguousarray(arr))
        self._fit(self.out, n * 32)
        want = bool(self.keep_hits)   # the lookups are kept with the records (a relight's numpy reshade)
        prog = self.gpu.compute("capture_rays.comp", TRACE_IN_SHADER=0, RASTER_DIRECTIONS=0, SAMPLE_LIST=1,
                                LOOKUP_OUT=1) if want else self.program
        if want:
            self._fit(self.lookups_out, n * 32)
            self.lookups_out.bind_to_storage_buffer(11)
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
        out = np.frombuffer(self.out.read(size=n * 32), np.float32).reshape(n, 2, 4)
        return out, gpu_lookups(self.lookups_out.read(size=n * 32), n) if want else None

    def _refine_keys(self, color: np.ndarray, positions: np.ndarray, keys: np.ndarray, centre: np.ndarray,
                     scale: np.ndarray, texel_light: TexelPunctualLight | None,
                     kept: EdgeHits | None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
        """One pass of `refine`: texels `keys` (K,) of color (B, 6, R, R, 4) replaced (in place) by
        their sub-texel mean. Returns their hit records (K, n^2, 4), their samples' cache lookups
        (K, n^2, LOOKUP_WIDTH) (None unless a CPU refiner's or `keep_hits`), which of them came from
        `kept` (K,) and the texels `crossings` leads to next (flat keys, ascending)."""
        m = self.sub * self.sub
        records = np.empty((len(keys), m, 4), np.float32)
        have = np.zeros(len(keys), bool)
        # the samples' cache lookups: kept ones (a relight), else the shading's (kept with the records)
        lookups = np.zeros((len(keys), m, LOOKUP_WIDTH), np.float32) if self.cpu is not None or self.keep_hits \
            else None
        known = np.zeros(len(keys), bool)   # texels whose lookups are the kept ones
        if kept is not None and len(kept.keys) and len(keys):
            at = np.minimum(np.searchsorted(kept.keys, keys), len(kept.keys) - 1)
            have = kept.keys[at] == keys
            records[have] = kept.records[at[have]]
            if kept.lookups is not None and lookups is not None:
                lookups[have] = kept.lookups[at[have]]
                known = have
        self.texels_reused += int(have.sum())
        p, f, r, c = np.unravel_index(keys, color.shape[:4])
        step = max(1, SAMPLES_PER_CHUNK // m)   # bounds the working arrays whatever the edge count
        # numpy shading and a caster safe from several threads: chunks of texels in parallel (each
        # texel's samples alone: the same values), at least one a thread
        threads = cpu_threads() if self.cpu is not None and getattr(self.caster, "thread_safe", False) else 1
        if threads > 1:
            step = max(1, min(step, -(-len(keys) // threads)))

        def chunks(part: slice) -> list[np.ndarray]:
            found = []
            for i in range(part.start, part.stop):
                checkpoint()
                found.append(self._refine_chunk(slice(i * step, min((i + 1) * step, len(keys))), positions, keys,
                                                centre, scale, texel_light, m, p, f, r, c, records, lookups, have,
                                                known, color))
            return found

        n_chunks = -(-len(keys) // step)
        if threads > 1:
            onward = [x for part in map_rows(chunks, n_chunks, 1) for x in part]   # in chunk order
        else:
            onward = chunks(slice(0, n_chunks))
        return records, lookups, have, np.unique(np.concatenate(onward)) if onward else np.zeros(0, np.int64)

    def refine(self, atlas: CubeAtlas, positions: np.ndarray, texel_light: TexelPunctualLight | None = None,
               kept: EdgeHits | None = None) -> None:
        """Replace the edge texels of the first len(positions) probes' tiles of `atlas` by their
        sub-texel mean (texel_light: its punctual term added to every sub-sample that hits), then
        the texels `crossings` leads to from those, pass after pass (at most `passes`).
        kept: sub-texel hit records of an earlier capture of these probes (a relight): the edge
        texels it holds are reshaded from them, the others traced. With `keep_hits`, `last_hits`
        is then the union of `kept` and what was traced (geometry only: a later relight's)."""
        count = len(positions)
        m = self.sub * self.sub
        if kept is not None and kept.records.shape[1:] != (m, 4):
            raise ValueError(f"kept sub-texel records of shape {kept.records.shape}, expected (K, {m}, 4)")
        self.last_hits = None
        if count == 0:
            return
        color = atlas.read_cubes(count)
        centre = color[..., :3].reshape(count, -1, 3).copy()          # the centre samples (`crossings`)
        scale = inverse_level(color[..., :3])
        done = edge_texels(color[..., :3], self.neighbours, self.contrast).reshape(-1)
        keys = np.flatnonzero(done)          # [probe, face, row, column] flat, ascending
        passes_keys: list[np.ndarray] = []
        passes_records: list[np.ndarray] = []
        passes_lookups: list[np.ndarray | None] = []
        passes_new: list[np.ndarray] = []
        for _ in range(self.passes):
            if not len(keys):
                break
            records, lookups, have, onward = self._refine_keys(color, positions, keys, centre, scale, texel_light,
                                                               kept)
            passes_keys.append(keys)
            passes_records.append(records)
            passes_lookups.append(lookups)
            passes_new.append(~have)
            keys = onward[~done[onward]]
            done[keys] = True
        refined = np.concatenate(passes_keys) if passes_keys else np.zeros(0, np.int64)
        self.texels_refined += len(refined)
        if self.keep_hits:
            order = np.argsort(refined, kind="stable")
            records = np.concatenate(passes_records)[order] if passes_records else np.zeros((0, m, 4), np.float32)
            held = [x for x in passes_lookups if x is not None]   # keep_hits: every pass's (`_refine_keys`)
            lookups = (np.concatenate(held)[order] if held else np.zeros((0, m, LOOKUP_WIDTH), np.float32)) \
                if len(held) == len(passes_lookups) else None
            refined, fresh = refined[order], (np.concatenate(passes_new)[order] if passes_new else np.zeros(0, bool))
            found = EdgeHits(refined, records, lookups)
            self.last_hits = found if kept is None else kept.union(found._rows(fresh), disjoint=True)
        if len(refined):
            atlas.write_cubes(color)

    def _refine_chunk(self, k: slice, positions: np.ndarray, keys: np.ndarray, centre: np.ndarray,
                      scale: np.ndarray, texel_light: TexelPunctualLight | None, m: int,
                      p: np.ndarray, f: np.ndarray, r: np.ndarray, c: np.ndarray, records: np.ndarray,
                      lookups: np.ndarray | None, have: np.ndarray, known: np.ndarray,
                      color: np.ndarray) -> np.ndarray:
        """`_refine_keys` of the texels keys[k] (their rows of records, lookups and color written);
        returns where `crossings` leads from them."""
        if self.table is not None:
            texel = (f[k] * self.resolution + r[k]) * self.resolution + c[k]
            sub_dirs = self.table[0][texel]
            weights = self.table[1][texel]
        else:
            sub_dirs, weights = sub_texel_samples(f[k], r[k], c[k], self.resolution, self.sub)
        dirs = sub_dirs.reshape(-1, 3)
        probe = np.repeat(p[k], m)
        chunk = records[k]
        new = ~have[k]
        if new.any():   # texels no kept record covers: their sub-texel rays are traced now
            chunk[new] = self.trace(positions, probe.reshape(-1, m)[new].ravel(),
                                    sub_dirs[new].reshape(-1, 3)).reshape(-1, m, 4)
        out, chunk_lookups = self.shade(positions, probe, dirs, chunk.reshape(-1, 4),
                                        None if lookups is None else lookups[k].reshape(-1, LOOKUP_WIDTH),
                                        np.repeat(known[k], m))
        if lookups is not None and chunk_lookups is not None:
            lookups[k] = chunk_lookups.reshape(-1, m, LOOKUP_WIDTH)
        rad = out[:, 0, :3].astype(np.float64)
        if texel_light is not None and texel_light.lights:
            hit = out[:, 0, 3] >= 0.0
            if hit.all():   # a closed room: every sample hits, nothing to gather or scatter
                points = np.asarray(positions, np.float64)[probe] + dirs * out[:, 0, 3:4].astype(np.float64)
                rad += out[:, 1, :3].astype(np.float64) / np.pi * texel_light.irradiance_at(points, out[:, 1, 3])
            else:
                points = np.asarray(positions, np.float64)[probe[hit]] \
                    + dirs[hit] * out[hit, 0, 3:4].astype(np.float64)
                e = texel_light.irradiance_at(points, out[hit, 1, 3])
                rad[hit] += out[hit, 1, :3].astype(np.float64) / np.pi * e
        samples = rad.reshape(-1, m, 3)
        value = np.einsum("ksc,ks->kc", samples, weights)
        color[p[k], f[k], r[k], c[k], :3] = value.astype(np.float32)
        return crossings(keys[k], samples, centre, scale, self.neighbours, self.sub, self.contrast)
