"""A relight's capture in numpy: the kept texel hits reshaded from the surface cache, no GL (issue 12).

Design note: a relight reshades the capture hits an earlier bake kept (renderer/relight.py). Through
`ray_capture.RayCapture(reshade=...)` that was an upload of every hit record, a compute dispatch on
llvmpipe, three atlas read-backs, the edge refiner's sub-texel samples uploaded, shaded and read
back again and a projection dispatch: 55-67% of the relight on the bench scenes went to moving
texels between numpy and a software GPU. Every texel's radiance is linear in the cache's radiance
(the lookup's three points and weights), and the first bake's capture shaders wrote each texel's
lookup beside its hit (renderer/lookups.py), so `CpuReshadeCapture` computes the same atlas in
numpy: rgb = one sparse product of the kept lookups with the cache's float32 [radiance, albedo]
(hits without a kept lookup are looked up here: `SurfaceCache.lookup`, the numpy twin of
include/surface_cache.glsl, from the GPU's float32 inputs), alpha = the radial distance (-1: a
miss), aux = (albedo, hit code); `CpuAtlas` holds it with CubeAtlas's read/write interface,
so the texel light (renderer/texel_light.py), the edge refiner (renderer/capture_aa.py, whose
sub-texel samples `CpuCacheShader.shade_samples` shades as SAMPLE_LIST does) and the gradients
(renderer/sh_gradient.py) run on it unchanged, and its projection is one float64 product with
the texels' Y_lm x solid angle. The distances do not depend on light: the radial distance SH and
the octahedral moments are the earlier bake's (kept with the hits, `TransportState.capture_depth`).
A relight shaded so equals the GL-shaded one to float32 rounding (tests/test_reshade.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .capture import light_refine_project, projection_weights
from .lookups import LOOKUP_WIDTH, lookup_matrix, pack_lookups
from .parallel import map_rows
from .sh import cube_directions
from .transport import SurfaceCache, renormalise_valid

if TYPE_CHECKING:
    from .capture_aa import EdgeHits, EdgeRefiner
    from .texel_light import TexelPunctualLight

CHUNK_TEXELS = 1 << 17   # texels looked up at once (bounds the float64 working arrays)
LOOKUP_MIN_ROWS = 1 << 13   # hits per thread of a lookup, at least (renderer/parallel.py)


class CpuAtlas:
    """A batch's cube maps as arrays: colour (batch, 6, R, R, 4) float32 [radiance, radial
    distance (-1: a miss)] and aux (the same shape) [albedo, hit code as a float], with
    `CubeAtlas`'s read_cubes / write_cubes: what reads them gets views (in-place edits land)."""

    def __init__(self, batch: int, resolution: int) -> None:
        self.batch = batch
        self.resolution = resolution
        self.color = np.zeros((batch, 6, resolution, resolution, 4), np.float32)
        self.aux = np.zeros((batch, 6, resolution, resolution, 4), np.float32)

    def read_cubes(self, count: int, texture: np.ndarray | None = None) -> np.ndarray:
        """(count, 6, R, R, 4) view of the colour (or `texture`: `aux`)."""
        return (self.color if texture is None else texture)[:count]

    def write_cubes(self, cubes: np.ndarray) -> None:
        """cubes (B, 6, R, R, 4) -> the colour (nothing to copy when they are its own view)."""
        if not np.shares_memory(cubes, self.color):
            self.color[:len(cubes)] = cubes


class CpuCacheShader:
    """shaders/capture_rays.comp's shading of hit records in numpy: the surface cache's lookup of
    each hit (its points and weights: kept ones, or `lookup` here) applied to the radiance and the
    albedo, from the float32 values the GPU reads. depth_far: a hit at or past it is a miss;
    environment (3,): a miss's radiance."""

    def __init__(self, cache: SurfaceCache, depth_far: float, environment: np.ndarray) -> None:
        self.cache = cache
        self.depth_far = float(depth_far)
        self.environment = np.asarray(environment, np.float32)
        # (M, 6) [radiance, albedo] as the GPU's float32 buffers hold them (the shader's sums are float32 too)
        self.table = np.zeros((cache.size, 6), np.float32)
        self.table[:, 3:] = np.asarray(cache.albedo, np.float32)
        self.valid: np.ndarray | None = None

    def set_radiance(self, texel_radiance: np.ndarray, valid: np.ndarray | None = None) -> None:
        """(M, 3) radiance shown for each cache point (rounded to float32 as the GPU's buffer);
        valid (M,) 1/0: buried points, left out of a lookup (`renormalise_valid`)."""
        self.table[:, :3] = np.asarray(texel_radiance, np.float32)
        self.valid = None if valid is None else np.asarray(valid, np.float32).astype(np.float64)

    def lookup(self, origins: np.ndarray, directions: np.ndarray, records: np.ndarray) -> np.ndarray:
        """origins, directions (N, 3), records (N, 4) float32 [code (int32 bits), t, u, v] ->
        (N, LOOKUP_WIDTH) lookup records (`surface_weights`; zeros for a miss or a black side)."""
        n = len(records)
        out = np.zeros((n, LOOKUP_WIDTH), np.float32)
        code = np.ascontiguousarray(records).view(np.int32)[:, 0].astype(np.int64)
        t = records[:, 1]
        rows = np.flatnonzero((code != -1) & (t < np.float32(self.depth_far)))

        def part(span: slice) -> None:   # each hit alone: ranges of them in parallel (renderer/parallel.py)
            for lo in range(span.start, span.stop, CHUNK_TEXELS):
                self._lookup_rows(rows[lo:min(lo + CHUNK_TEXELS, span.stop)], code, t, origins, directions,
                                  records, out)

        map_rows(part, len(rows), LOOKUP_MIN_ROWS)
        return out

    def _lookup_rows(self, r: np.ndarray, code: np.ndarray, t: np.ndarray, origins: np.ndarray,
                     directions: np.ndarray, records: np.ndarray, out: np.ndarray) -> None:
        """`lookup` of the hits r (K,) into out (N, LOOKUP_WIDTH)."""
        c = code[r]
        back = c <= -2
        # the hit's position as the shader forms it, from its float32 probe and direction
        position = np.asarray(origins[r], np.float32).astype(np.float64) \
            + np.asarray(directions[r], np.float32).astype(np.float64) * t[r, None].astype(np.float64)
        idx, w = self.cache.lookup_plain(np.where(back, -2 - c, c), back, records[r, 2].astype(np.float64),
                                         records[r, 3].astype(np.float64), position)
        out[r] = pack_lookups(idx, renormalise_valid(idx, w, self.valid))

    def shade(self, origins: np.ndarray | None, directions: np.ndarray | None, records: np.ndarray,
              lookups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """origins, directions (N, 3), records (N, 4) float32 [code (int32 bits), t, u, v], their
        kept lookups (N, LOOKUP_WIDTH) (None: looked up now, from the origins and directions) ->
        (N, 2, 4) float32 [radiance, t] ([environment, -1] for a miss), [albedo, hit code] ([0, -1]
        for a miss), and the lookups used."""
        if lookups is None:
            if origins is None or directions is None:
                raise ValueError("a lookup needs the samples' origins and directions")
            lookups = self.lookup(origins, directions, records)
        n = len(records)
        out = np.empty((n, 2, 4), np.float32)
        chosen = lookups

        def part(r: slice) -> None:   # each sample alone: ranges of them in parallel (renderer/parallel.py)
            code = np.ascontiguousarray(records[r]).view(np.int32)[:, 0]
            t = records[r, 1]
            hit = (code != -1) & (t < np.float32(self.depth_far))
            shaded = lookup_matrix(chosen[r], len(self.table)) @ self.table   # (n, 6) float32 radiance, albedo
            color, aux = out[r, 0], out[r, 1]
            color[:, :3] = shaded[:, :3]
            color[:, 3] = t
            aux[:, :3] = shaded[:, 3:]
            aux[:, 3] = code
            if not hit.all():   # misses: the environment, no distance, no albedo, no code (a miss's lookup is 0)
                miss = ~hit
                color[miss, :3] = self.environment
                color[miss, 3] = -1.0
                aux[miss] = (0.0, 0.0, 0.0, -1.0)

        map_rows(part, n, LOOKUP_MIN_ROWS)
        return out, lookups

    def shade_samples(self, positions: np.ndarray, probe: np.ndarray, dirs: np.ndarray, records: np.ndarray,
                      lookups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """`EdgeRefiner.shade`'s output for sub-texel samples: probe (S,) index into positions (B, 3),
        dirs (S, 3), records (S, 4), kept lookups (S, LOOKUP_WIDTH) or None -> (S, 2, 4) float32
        [radiance, t (-1 a miss)], [albedo, code] and the lookups used."""
        return self.shade(None if lookups is not None else np.asarray(positions, np.float64)[probe], dirs, records,
                          lookups)


class CpuProjector:
    """`CubeProjector.project` for a `CpuAtlas`: radiance SH in float64 over the texels; the
    distance SH and moments are set per batch (`depth`: the earlier bake's, geometry only)."""

    def __init__(self, atlas: CpuAtlas) -> None:
        self.atlas = atlas
        self.weights = np.ascontiguousarray(projection_weights(atlas.resolution).reshape(-1, 9))   # (6 R^2, 9)
        self.depth: tuple[np.ndarray, np.ndarray] | None = None

    def project(self, count: int, miss_distance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> radiance SH (count, 9, 3), distance SH (count, 9, 2), moments (count, D, D, 2)."""
        if self.depth is None or len(self.depth[0]) != count or len(self.depth[1]) != count:
            raise ValueError("the CPU projector needs the batch's kept distance SH and moments")
        rgb = self.atlas.color[:count, ..., :3].reshape(count, -1, 3).astype(np.float64)
        sh = np.matmul(self.weights.T[None], rgb)   # (B, 9, 3): one BLAS product per probe
        return sh, np.asarray(self.depth[0], np.float64), np.asarray(self.depth[1], np.float64)


class CpuReshadeCapture:
    """`RayCapture(reshade=...)`'s interface in numpy: `capture(positions, hits, edge_hits, depth)`
    shades a batch's kept hit records (B * 6 R^2, 4), adds the texel light, refines the edge texels
    and projects; nothing is traced, rasterised or drawn on a GL context."""

    method = "reshade"

    def __init__(self, cache: SurfaceCache, resolution: int, batch: int, depth_far: float,
                 environment: np.ndarray) -> None:
        self.batch = batch
        self.resolution = resolution
        self.depth_far = float(depth_far)
        self.environment = np.asarray(environment, float)
        self.atlas = CpuAtlas(batch, resolution)
        self.projector = CpuProjector(self.atlas)
        self.surface = CpuCacheShader(cache, depth_far, self.environment)
        self.directions = cube_directions(resolution).reshape(-1, 3)   # (6 R^2, 3) [face, row, column]
        self.near = 1e-6 * self.depth_far   # the captures' near plane (the edge refiner's rays start there)
        self.keep_hits = False               # the hits are kept already: nothing new to keep
        self.last_hits: np.ndarray | None = None
        self.gradient_normals: np.ndarray | None = None
        self.last_gradients: np.ndarray | None = None
        self.texels_reshaded = 0
        self.texels_traced = 0
        self.trace_in_shader = False
        self.texel_light: TexelPunctualLight | None = None
        self.edge_refiner: EdgeRefiner | None = None

    def set_cache_radiance(self, texel_radiance: np.ndarray, valid: np.ndarray | None = None) -> None:
        """(M, 3) radiance the capture shows for each cache point; valid (M,) 1/0."""
        self.surface.set_radiance(texel_radiance, valid)

    def render(self, positions: np.ndarray, hits: np.ndarray, lookups: np.ndarray | None = None) -> None:
        """positions (B, 3) local frame, hits (B * 6 R^2, 4) kept records and their kept lookups
        (B * 6 R^2, LOOKUP_WIDTH) (None: looked up now) -> the atlas's first B probes."""
        count = len(positions)
        n_dir = len(self.directions)
        if count > self.batch:
            raise ValueError(f"{count} probes in a batch of {self.batch}")
        if hits.shape != (count * n_dir, 4):
            raise ValueError(f"hit records of shape {hits.shape}, expected {(count * n_dir, 4)}")
        if lookups is not None and lookups.shape != (count * n_dir, LOOKUP_WIDTH):
            raise ValueError(f"lookup records of shape {lookups.shape}, expected {(count * n_dir, LOOKUP_WIDTH)}")
        origins = np.repeat(np.asarray(positions, np.float64), n_dir, axis=0) if lookups is None else None
        dirs = np.tile(self.directions, (count, 1)) if lookups is None else None
        out, _ = self.surface.shade(origins, dirs, hits, lookups)
        shape = (count, 6, self.resolution, self.resolution, 4)
        self.atlas.color[:count] = out[:, 0].reshape(shape)
        self.atlas.aux[:count] = out[:, 1].reshape(shape)
        self.texels_reshaded += count * n_dir

    def capture(self, positions: np.ndarray, hits: np.ndarray, edge_hits: EdgeHits | None,
                depth: tuple[np.ndarray, np.ndarray],
                lookups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reshade and project one batch -> (B, 9, 3), (B, 9, 2), (B, D, D, 2); depth: the batch's
        kept distance SH (B, 9, 2) and moments (B, D, D, 2); lookups: the hits' kept lookups."""
        self.render(positions, hits, lookups)
        self.projector.depth = depth
        return light_refine_project(self, positions, edge_hits)
