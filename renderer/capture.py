"""Cube G-buffer capture of many probes per draw, and its projection (DESIGN steps 3 and 5).

Design note: moderngl makes no depth texture arrays, so instead of layered rendering each
(probe, face) is an instance drawn into its own R x R tile of one 2D atlas; four clip
distances keep a face inside its tile, so one instanced draw renders a whole batch
(batch_probes x 6 faces). The fragment shader shades each texel from the surface cache
and writes radiance (rgb) and radial distance (a); depth is the linear radial distance.
`shaders/project_sh.comp` then projects every tile to L2 SH with precomputed float64
weights, and `shaders/depth_octahedral.comp` builds the distance moments.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import moderngl
import numpy as np

from .cancel import timed_units
from .gpu import GpuContext, uniform
from .lookups import LOOKUP_WIDTH, MAX_LOOKUP_POINTS
from .sh import cube_directions, face_matrices, sh_basis, texel_solid_angles
from .sh_gradient import atlas_gradients
from .transport import SurfaceCache

if TYPE_CHECKING:   # texel_light and capture_aa import this module
    from .capture_aa import EdgeHits, EdgeRefiner
    from .texel_light import TexelPunctualLight

# bench/capture.py on llvmpipe (2 cores): rasterising costs ~2.8 us per triangle per probe (6 faces,
# vertex-bound): the first estimate of a draw unit's length (renderer/cancel.py's timed_units)
RASTER_NS_PER_TRIANGLE = 2800.0


def _tile_runs(a: int, b: int, tris: int) -> list[tuple[int, int, int | None]]:
    """Items [a, b) of the (tile, triangle) sequence [tile * tris + triangle] as draws:
    (tile, stop_tile, None) for whole tiles [tile, stop_tile), (tile, first, last) for
    triangles [first, last) of one tile."""
    runs: list[tuple[int, int, int | None]] = []
    while a < b:
        tile, first = divmod(a, tris)
        if first == 0 and b - a >= tris:
            whole = (b - a) // tris
            runs.append((tile, tile + whole, None))
            a += whole * tris
        else:
            last = min(tris, first + b - a)
            runs.append((tile, first, last))
            a += last - first
    return runs


def atlas_layout(batch: int, resolution: int) -> tuple[int, int]:
    """(tiles per row, rows) for batch x 6 tiles, as square as possible."""
    tiles = batch * 6
    tx = int(math.ceil(math.sqrt(tiles)))
    ty = int(math.ceil(tiles / tx))
    return tx, ty


def projection_weights(resolution: int) -> np.ndarray:
    """(6, R, R, 9) float64: Y_lm(texel direction) * exact texel solid angle."""
    return sh_basis(cube_directions(resolution)) * texel_solid_angles(resolution)[None, :, :, None]


class CubeAtlas:
    """The atlas texture (RGBA32F: radiance, radial distance), its second target `aux` (RGBA32F:
    albedo, the hit's code: triangle, -2 - triangle for a back face, as a float) and their
    framebuffer, for `batch` probes at face size R. lookups: two more targets (RGBA32F) the
    rasteriser writes each texel's cache lookup to (capture.frag; `hit_lookups`)."""

    def __init__(self, gpu: GpuContext, batch: int, resolution: int, lookups: bool = False) -> None:
        self.gpu = gpu
        self.batch = batch
        self.resolution = resolution
        self.tiles = atlas_layout(batch, resolution)
        size = (self.tiles[0] * resolution, self.tiles[1] * resolution)
        self.color = gpu.texture(size, 4, dtype="f4")
        self.color.filter = (moderngl.NEAREST, moderngl.NEAREST)
        self.aux = gpu.texture(size, 4, dtype="f4")
        self.aux.filter = (moderngl.NEAREST, moderngl.NEAREST)
        # the rasterised hit's barycentrics (rg; ba unused), so that a relight reshades the texels
        # without rasterising (`hit_records`); the ray capture keeps its own hit records
        self.bary = gpu.texture(size, 4, dtype="f4")
        self.bary.filter = (moderngl.NEAREST, moderngl.NEAREST)
        targets = [self.color, self.aux, self.bary]
        self.lookup_index: moderngl.Texture | None = None    # the three cache points (rgb, as floats)
        self.lookup_weight: moderngl.Texture | None = None   # their weights (rgb)
        if lookups:
            self.lookup_index = gpu.texture(size, 4, dtype="f4")
            self.lookup_weight = gpu.texture(size, 4, dtype="f4")
            for tex in (self.lookup_index, self.lookup_weight):
                tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
                targets.append(tex)
        self.depth = gpu.depth_texture(size)
        self.fbo = gpu.framebuffer(targets, self.depth)
        self.size = size

    def write_cubes(self, cubes: np.ndarray) -> None:
        """cubes : (B, 6, R, R, 4) float32 [probe, face, row, column] -> the atlas's colour
        (tests; renderer/texel_light.py writes the lit tiles back)."""
        r = self.resolution
        tx, ty = self.tiles
        image = np.zeros((ty * r, tx * r, 4), np.float32)
        for tile in range(min(len(cubes) * 6, tx * ty)):
            p, f = divmod(tile, 6)
            x, y = (tile % tx) * r, (tile // tx) * r
            image[y:y + r, x:x + r] = cubes[p, f]
        self.color.write(image)   # the buffer as it is, no bytes copy

    def read_cubes(self, count: int, texture: moderngl.Texture | None = None) -> np.ndarray:
        """The atlas (or `texture`, e.g. `aux`) as (count, 6, R, R, 4) float32 cube maps
        [probe, face, row, column]."""
        r = self.resolution
        tx, _ = self.tiles
        image = np.frombuffer((texture or self.color).read(), np.float32).reshape(self.size[1], self.size[0], 4)
        out = np.empty((count, 6, r, r, 4), np.float32)
        for tile in range(count * 6):
            p, f = divmod(tile, 6)
            x, y = (tile % tx) * r, (tile // tx) * r
            out[p, f] = image[y:y + r, x:x + r]
        return out


def hit_records(atlas: CubeAtlas, count: int) -> np.ndarray:
    """The rasterised atlas's geometry-only part as (count * 6 R^2, 4) float32 hit records
    [code (int32 bits): triangle, -2 - triangle for a back face, -1 a miss; radial distance;
    barycentrics u, v], [probe, face, row, column]: what `RayCapture` reshades from."""
    color = atlas.read_cubes(count)
    aux = atlas.read_cubes(count, atlas.aux)
    bary = atlas.read_cubes(count, atlas.bary)
    hit = color[..., 3] >= 0.0
    records = np.zeros(color.shape[:4] + (4,), np.float32)
    records.view(np.int32)[..., 0] = np.where(hit, np.rint(aux[..., 3]), -1).astype(np.int32)
    records[..., 1] = np.where(hit, color[..., 3], -1.0)
    records[..., 2:] = bary[..., :2]
    return records.reshape(-1, 4)


def hit_lookups(atlas: CubeAtlas, count: int, hits: np.ndarray) -> np.ndarray:
    """The rasterised atlas's cache lookups as (count * 6 R^2, LOOKUP_WIDTH) records in
    `hit_records`' order (hits: those records; a miss's lookup is zeros), renderer/lookups.py."""
    assert atlas.lookup_index is not None and atlas.lookup_weight is not None   # an atlas made with lookups
    index = atlas.read_cubes(count, atlas.lookup_index).reshape(-1, 4)
    weight = atlas.read_cubes(count, atlas.lookup_weight).reshape(-1, 4)
    hit = np.ascontiguousarray(hits).view(np.int32)[:, 0] != -1
    out = np.zeros((len(index), LOOKUP_WIDTH), np.float32)
    out.view(np.int32)[hit, :3] = np.rint(index[hit, :3]).astype(np.int32)
    out[hit, 3:] = weight[hit, :3]
    return out


class CubeProjector:
    """Runs project_sh.comp and depth_octahedral.comp over an atlas."""

    def __init__(self, gpu: GpuContext, atlas: CubeAtlas, depth_size: int) -> None:
        self.gpu = gpu
        self.atlas = atlas
        self.depth_size = depth_size
        w = projection_weights(atlas.resolution).astype(np.float32)
        self.weights = gpu.buffer(np.ascontiguousarray(w))
        self.sh_out = gpu.buffer(reserve=atlas.batch * 9 * 2 * 16)
        self.depth_out = gpu.buffer(reserve=atlas.batch * depth_size * depth_size * 8)

    def project(self, count: int, miss_distance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> radiance SH (count, 9, 3), distance SH (count, 9, 2) [d, d^2], octahedral
        moments (count, D, D, 2) interior texels."""
        a = self.atlas
        prog = self.gpu.compute("project_sh.comp")
        a.color.use(0)
        self.weights.bind_to_storage_buffer(1)
        self.sh_out.bind_to_storage_buffer(2)
        prog["atlas"] = 0
        prog["resolution"] = a.resolution
        prog["tiles"] = a.tiles
        prog["probe_offset"] = 0
        prog["miss_distance"] = miss_distance
        prog.run(group_x=count)
        raw = np.frombuffer(self.sh_out.read(size=count * 9 * 2 * 16), np.float32).reshape(count, 9, 2, 4)
        sh = raw[:, :, 0, :3].astype(np.float64)
        dist_sh = np.stack([raw[:, :, 0, 3], raw[:, :, 1, 0]], axis=-1).astype(np.float64)

        d = self.depth_size
        prog = self.gpu.compute("depth_octahedral.comp")
        a.color.use(0)
        self.depth_out.bind_to_storage_buffer(1)
        prog["atlas"] = 0
        prog["resolution"] = a.resolution
        prog["tiles"] = a.tiles
        prog["depth_size"] = d
        prog["probe_offset"] = 0
        prog["miss_distance"] = miss_distance
        prog.run(group_x=(d + 7) // 8, group_y=(d + 7) // 8, group_z=count)
        moments = np.frombuffer(self.depth_out.read(size=count * d * d * 8), np.float32).reshape(count, d, d, 2)
        return sh, dist_sh, moments.astype(np.float64)


class SurfaceCacheGpu:
    """The surface cache's lookup tables on the GPU (the buffers `include/surface_cache.glsl`
    reads), shared by the rasterised and the ray-traced capture."""

    def __init__(self, gpu: GpuContext, triangle_count: int, cache: SurfaceCache) -> None:
        self.gpu = gpu
        t = int(triangle_count)
        info = np.zeros((max(t, 1), 4), np.int32)
        info[:t, 0:2] = cache.tri_base
        info[:t, 2] = cache.tri_level
        self.tris = gpu.buffer(np.ascontiguousarray(info))
        cut_index = np.full((max(t, 1), 2), -1, np.int32)
        cuts = np.zeros((1, 32), np.float32)    # per cut cell: 6 planes (vec4), then 2 ivec4 of masks
        if cache.cut_offset is not None:
            assert cache.cut_plane is not None and cache.cut_mask is not None  # set with cut_offset
            cut_index[:t] = cache.cut_offset
            cuts = np.zeros((len(cache.cut_plane), 32), np.float32)
            cuts[:, :24] = cache.cut_plane.reshape(-1, 24)
            cuts.view(np.int32)[:, 24:30] = cache.cut_mask
        self.cut_index = gpu.buffer(np.ascontiguousarray(cut_index))
        self.cuts = gpu.buffer(np.ascontiguousarray(cuts))
        self.radiance = gpu.buffer(reserve=max(cache.size, 1) * 16)
        albedo = np.zeros((max(cache.size, 1), 4), np.float32)
        albedo[:cache.size, :3] = cache.albedo
        self.albedo = gpu.buffer(np.ascontiguousarray(albedo))

    def set_radiance(self, texel_radiance: np.ndarray, valid: np.ndarray | None = None) -> None:
        """(M, 3) radiance the capture shows for each cache point; valid (M,) 1/0 (alpha)."""
        data = np.zeros((max(len(texel_radiance), 1), 4), np.float32)
        data[:len(texel_radiance), :3] = texel_radiance
        data[:len(texel_radiance), 3] = 1.0 if valid is None else valid
        self.radiance.write(data.tobytes())

    def bind(self) -> None:
        """Bind to the surface_cache.glsl bindings 0, 1, 3, 5, 6."""
        self.tris.bind_to_storage_buffer(0)
        self.radiance.bind_to_storage_buffer(1)
        self.albedo.bind_to_storage_buffer(3)
        self.cut_index.bind_to_storage_buffer(5)
        self.cuts.bind_to_storage_buffer(6)


class ProbeCapture:
    """Rasterises the scene into cube atlases, shaded from the surface cache."""

    method = "raster"

    def __init__(self, gpu: GpuContext, triangles_local: np.ndarray, cache: SurfaceCache,
                 resolution: int, batch: int, depth_size: int, depth_far: float,
                 environment: np.ndarray) -> None:
        self.gpu = gpu
        self.batch = batch
        self.depth_far = float(depth_far)
        self.environment = np.asarray(environment, float)
        # the texels' cache lookups are rasterised too, read back with the hits when the points'
        # indices are exact as floats (lookups.MAX_LOOKUP_POINTS)
        self.lookups = cache.size < MAX_LOOKUP_POINTS
        self.atlas = CubeAtlas(gpu, batch, resolution, lookups=self.lookups)
        self.projector = CubeProjector(gpu, self.atlas, depth_size)
        tris = np.asarray(triangles_local, np.float32)
        self.vertex_count = len(tris) * 3
        self.vbo = gpu.buffer(np.ascontiguousarray(tris.reshape(-1, 3)))
        tri_data = np.zeros((len(tris), 3, 4), np.float32)
        tri_data[:, 0, :3] = tris[:, 0]
        tri_data[:, 1, :3] = tris[:, 1] - tris[:, 0]
        tri_data[:, 2, :3] = tris[:, 2] - tris[:, 0]
        self.tri_data = gpu.buffer(np.ascontiguousarray(tri_data) if len(tris) else np.zeros(12, np.float32))
        self.surface = SurfaceCacheGpu(gpu, len(tris), cache)
        self.probes = gpu.buffer(reserve=batch * 16)
        self.program = gpu.program("capture.vert", "capture.frag")
        self.vao = gpu.vertex_array(self.program, [(self.vbo, "3f", "in_position")]) if len(tris) else None
        uniform(self.program, "face_matrix").write(np.ascontiguousarray(
            face_matrices().transpose(0, 2, 1).astype(np.float32)).tobytes())
        self.program["tiles"] = self.atlas.tiles
        self.program["resolution"] = int(resolution)
        self.near = 1e-6 * self.depth_far
        self.program["near_plane"] = self.near
        self.program["depth_far"] = self.depth_far
        self.tiles_drawn = 0.0   # (probe, face) tiles rasterised so far, a fraction for a part of one
        self.keep_hits = False   # keep each batch's hit records in `last_hits` (a relight's state)
        self.last_hits: np.ndarray | None = None
        self.last_lookups: np.ndarray | None = None   # ... and their cache lookups (`hit_lookups`)
        # probe_gradients: face normals (F, 3) to read the texel gradient with; its last batch's (B, 3, 9, 3)
        self.gradient_normals: np.ndarray | None = None
        self.last_gradients: np.ndarray | None = None
        self.texels_traced = 0   # no texel rays here (the ray capture's counter)
        self.texel_light: TexelPunctualLight | None = None   # applied before projection
        self.edge_refiner: EdgeRefiner | None = None          # then this (renderer/capture_aa.py)

    def set_cache_radiance(self, texel_radiance: np.ndarray, valid: np.ndarray | None = None) -> None:
        """(M, 3) radiance the capture shows for each cache point; valid (M,) 1/0 (alpha)."""
        self.surface.set_radiance(texel_radiance, valid)

    def clear_to_misses(self) -> None:
        """The one place a rasterised texel that sees no geometry gets its value: the atlas is
        cleared to it before the draw (the ray capture's counterpart is `miss_texel` in
        shaders/capture_rays.comp)."""
        r, g, b = (float(c) for c in self.environment.astype(np.float32))
        self.atlas.fbo.clear(r, g, b, -1.0, depth=1.0)

    def render(self, positions: np.ndarray) -> None:
        """positions : (B, 3) local frame, B <= batch -> atlas filled."""
        count = len(positions)
        data = np.zeros((self.batch, 4), np.float32)
        data[:count, :3] = positions
        self.probes.write(data.tobytes())
        ctx = self.gpu.ctx
        self.atlas.fbo.use()
        self.clear_to_misses()
        if self.vao is None or count == 0:
            return
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        ctx.depth_func = "<"
        self.surface.bind()
        self.tri_data.bind_to_storage_buffer(2)
        self.probes.bind_to_storage_buffer(4)
        self.program["probe_base"] = 0
        # one draw of the batch cannot be interrupted: it is cut into (tile, triangle) units of
        # about cancel.UNIT_SECONDS, each tile drawn where the whole draw puts it and its
        # triangles in their order (depth test "<"), so the atlas is the one draw's bit for bit
        tris = self.vertex_count // 3
        with self.gpu.clip_distances(4):
            for a, b in timed_units(count * 6 * tris, RASTER_NS_PER_TRIANGLE * 1e-9 / 6):
                for tile, first, last in _tile_runs(a, b, tris):
                    self.program["instance_base"] = tile
                    if last is None:   # whole tiles [tile, first)
                        self.vao.render(moderngl.TRIANGLES, vertices=self.vertex_count, instances=first - tile)
                    else:              # triangles [first, last) of one tile
                        self.vao.render(moderngl.TRIANGLES, vertices=3 * (last - first), first=3 * first,
                                        instances=1)
                ctx.finish()   # GL is asynchronous: the unit's work is done before the next check
                self.tiles_drawn += (b - a) / tris
        ctx.disable(moderngl.DEPTH_TEST)

    def capture(self, positions: np.ndarray, hits: np.ndarray | None = None,
                edge_hits: EdgeHits | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render and project one batch -> (B, 9, 3), (B, 9, 2), (B, D, D, 2) (hits: None; a
        relight reshades kept records with ray_capture.RayCapture instead; edge_hits: the edge
        refiner's kept sub-texel records of these probes)."""
        if hits is not None:
            raise ValueError("ProbeCapture rasterises: reshade hit records with RayCapture(reshade='raster')")
        self.render(positions)
        self.last_hits = hit_records(self.atlas, len(positions)) if self.keep_hits and len(positions) else None
        self.last_lookups = hit_lookups(self.atlas, len(positions), self.last_hits) \
            if self.last_hits is not None and self.lookups else None
        return light_refine_project(self, positions, edge_hits)


def light_refine_project(capture, positions: np.ndarray,
                         edge_hits: EdgeHits | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What both captures (`ProbeCapture`, ray_capture.RayCapture) do once their atlas holds the
    batch's primary hits shaded from the cache: add the texel light's punctual term, refine the
    edge texels (edge_hits: kept sub-texel records to reshade), project -> (B, 9, 3), (B, 9, 2),
    (B, D, D, 2) for positions (B, 3)."""
    if capture.texel_light is not None:
        capture.texel_light.apply(capture.atlas, positions)
    if capture.edge_refiner is not None:
        capture.edge_refiner.refine(capture.atlas, positions, capture.texel_light, edge_hits)
    elif edge_hits is not None:
        raise ValueError("sub-texel hit records given to a capture without an edge refiner")
    # probe_gradients: the capture's translational SH gradient (B, 3, 9, 3) from the final atlas
    normals = capture.gradient_normals
    capture.last_gradients = atlas_gradients(capture.atlas, len(positions), normals) if normals is not None else None
    return capture.projector.project(len(positions), miss_distance=capture.depth_far)
