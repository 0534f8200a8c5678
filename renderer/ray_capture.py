"""Ray-traced cube capture: the rasterised capture's atlas, made by casting each texel's ray.

Design note: on a software rasteriser a 262k-triangle scene costs ~160 ms per probe of
vertex work whatever the face size, while the texel rays of one probe (6 R^2, 6,144 at
R = 32) cost a few ms through Embree. `RayCapture` writes exactly the atlas `ProbeCapture`
rasterises (rgb = the surface cache's radiance of the first surface the texel-centre ray hits,
looked up by `surface_radiance` of include/surface_cache.glsl from the same buffers;
a = radial distance, -1 for a miss), and the same `CubeProjector` projects it. Rays come from
the bake's ray caster: Embree's hits are uploaded and shaded by shaders/capture_rays.comp; with
the compute-shader caster (a GPU) the same shader traces its BVH itself (TRACE_IN_SHADER), so
nothing is read back. `choose_capture_method` picks rasterisation or rays per device and
scene size (the `capture_method` setting forces either); bench/capture.py measures both.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import moderngl
import numpy as np

from .cancel import timed_units
from .capture import (
    RASTER_NS_PER_TRIANGLE,
    CubeAtlas,
    CubeProjector,
    ProbeCapture,
    SurfaceCacheGpu,
    light_refine_project,
)
from .gpu import GpuContext, uniform
from .lookups import gpu_lookups
from .raycast import EmbreeRayCaster, RayCaster
from .sh import cube_directions, face_matrices
from .transport import SurfaceCache

if TYPE_CHECKING:   # texel_light and capture_aa import this module
    from .capture_aa import EdgeHits, EdgeRefiner
    from .texel_light import TexelPunctualLight

_LOCAL_SIZE = 64
_MAX_GROUPS_X = 65535

CAPTURE_METHODS = ("auto", "raster", "rays")

# bench/capture.py on llvmpipe + Embree (2 cores): rasterising costs ~2.8 us per triangle per
# probe (6 faces, vertex-bound, whatever the face size) over a fixed cost both methods share
# (projection, read-back); the texel rays add ~0.6 us per texel (trace, upload, shading). Rays
# win when triangles x the first exceed 6 R^2 x the second: ~1,300 triangles at R = 32
# (RASTER_NS_PER_TRIANGLE lives in renderer/capture.py).
RAY_NS_PER_TEXEL = 600.0
# the first capture unit's estimate (renderer/cancel.py's timed_units): a large scene's texel ray
# costs more than the small scenes' 0.6 us (Sponza: 51 ms per probe at R = 32, ~8 us a texel)
UNIT_NS_PER_TEXEL = 8000.0


def choose_capture_method(method: str, software_gl: bool, caster, triangles: int, resolution: int) -> str:
    """'raster' or 'rays'. 'auto': rays on a software rasteriser with the Embree caster when the
    scene's vertex work outweighs the texel rays (bench/capture.py's per-triangle and per-ray
    costs); rasterisation on a GPU (it rasterises millions of triangles per ms) or without Embree."""
    if method not in CAPTURE_METHODS:
        raise ValueError(f"capture_method must be one of {', '.join(CAPTURE_METHODS)}, got {method!r}")
    if method != "auto":
        return method
    if not software_gl or not isinstance(caster, EmbreeRayCaster):
        return "raster"
    raster = triangles * RASTER_NS_PER_TRIANGLE
    rays = 6 * resolution * resolution * RAY_NS_PER_TEXEL
    return "rays" if raster > rays else "raster"


class RayCapture:
    """Cube atlases by ray casting, shaded from the surface cache; `ProbeCapture`'s interface."""

    method = "rays"

    def __init__(self, gpu: GpuContext, triangles_local: np.ndarray, cache: SurfaceCache,
                 resolution: int, batch: int, depth_size: int, depth_far: float,
                 environment: np.ndarray, caster: EmbreeRayCaster | RayCaster, reshade: str | None = None) -> None:
        """reshade: None traces the texels' rays; 'rays' or 'raster' reshades the hit records an
        earlier capture of that method kept (`capture(positions, hits)`: a relight), tracing nothing."""
        self.gpu = gpu
        self.batch = batch
        self.resolution = resolution
        self.depth_far = float(depth_far)
        self.environment = np.asarray(environment, float)
        self.caster = caster
        self.atlas = CubeAtlas(gpu, batch, resolution)
        self.projector = CubeProjector(gpu, self.atlas, depth_size)
        self.surface = SurfaceCacheGpu(gpu, len(triangles_local), cache)
        dirs = cube_directions(resolution).reshape(-1, 3)           # (6 R^2, 3) [face, row, column]
        self.directions = dirs                                      # float64, for the CPU tracer
        packed = np.zeros((len(dirs), 4), np.float32)
        packed[:, :3] = dirs
        self.direction_buffer = gpu.buffer(np.ascontiguousarray(packed))
        self.probes = gpu.buffer(reserve=batch * 16)
        if reshade not in (None, "rays", "raster"):
            raise ValueError(f"reshade must be None, 'rays' or 'raster', got {reshade!r}")
        self.reshade = reshade
        self.trace_in_shader = isinstance(caster, RayCaster) and reshade is None
        self.hits = None if self.trace_in_shader else gpu.buffer(reserve=batch * len(dirs) * 16)
        self.program = gpu.compute("capture_rays.comp", TRACE_IN_SHADER=int(self.trace_in_shader),
                                   RASTER_DIRECTIONS=int(reshade == "raster"), SAMPLE_LIST=0)
        if reshade == "raster":
            uniform(self.program, "face_matrix").write(np.ascontiguousarray(
                face_matrices().transpose(0, 2, 1).astype(np.float32)).tobytes())
        self.keep_hits = False   # keep each batch's hit records in `last_hits` (a relight's state)
        self.last_hits: np.ndarray | None = None
        # ... and their cache lookups (B * 6 R^2, lookups.LOOKUP_WIDTH) (a relight's numpy reshade)
        self.last_lookups: np.ndarray | None = None
        self.lookups_out: moderngl.Buffer | None = None   # their GL buffer, made on first use
        # probe_gradients: face normals (F, 3) to read the texel gradient with; its last batch's (B, 3, 9, 3)
        self.gradient_normals: np.ndarray | None = None
        self.last_gradients: np.ndarray | None = None
        self.texels_reshaded = 0   # texels shaded from kept hit records, no ray traced
        # the rasteriser's near plane: nothing closer than this is seen
        self.near = 1e-6 * self.depth_far
        self.texels_traced = 0   # texel rays traced and shaded so far
        self.texel_light: TexelPunctualLight | None = None   # applied before projection
        self.edge_refiner: EdgeRefiner | None = None          # then this (renderer/capture_aa.py)

    def set_cache_radiance(self, texel_radiance: np.ndarray, valid: np.ndarray | None = None) -> None:
        """(M, 3) radiance the capture shows for each cache point; valid (M,) 1/0 (alpha)."""
        self.surface.set_radiance(texel_radiance, valid)

    def trace_texels(self, positions: np.ndarray, texels: slice | None = None) -> np.ndarray:
        """positions (B, 3) local frame -> (B * 6 R^2, 4) hit records [code, t, u, v] (code int32:
        triangle, -2 - triangle for a back face, -1 a miss), [probe, face, row, column]; `texels`:
        only those of the B * 6 R^2 (each ray is traced alone: the same records either way)."""
        n_dir = len(self.directions)
        index = np.arange(*(texels or slice(None)).indices(len(positions) * n_dir))
        origins = np.asarray(positions, np.float64)[index // n_dir]
        dirs = self.directions[index % n_dir]
        hits = self.caster.trace(origins, dirs, t_min=self.near, t_max=self.depth_far)
        records = np.zeros((len(origins), 4), np.float32)
        code = np.where(hits.hit, np.where(hits.back, -2 - hits.triangle, hits.triangle), -1)
        records.view(np.int32)[:, 0] = code.astype(np.int32)
        records[:, 1] = hits.t
        records[:, 2] = hits.u
        records[:, 3] = hits.v
        return records

    def render(self, positions: np.ndarray, hits: np.ndarray | None = None) -> None:
        """positions : (B, 3) local frame, B <= batch -> atlas filled (every texel of B probes);
        hits : (B * 6 R^2, 4) kept hit records (`trace_texels`' or capture.hit_records') to reshade."""
        count = len(positions)
        self.last_hits = None
        self.last_lookups = None
        if count == 0:
            return
        if (hits is None) != (self.reshade is None):
            raise ValueError("a reshading RayCapture takes hit records, a tracing one none")
        if hits is not None and hits.shape != (count * len(self.directions), 4):
            raise ValueError(f"hit records of shape {hits.shape}, expected {(count * len(self.directions), 4)}")
        kept = np.empty((count * len(self.directions), 4), np.float32) if self.keep_hits and hits is None else None
        data = np.zeros((self.batch, 4), np.float32)
        data[:count, :3] = positions
        self.probes.write(data.tobytes())
        prog = self.program
        # with the hits kept (traced on the CPU here): their lookups, what a numpy reshade reads later
        lookups = kept is not None and not self.trace_in_shader
        if lookups:
            if self.lookups_out is None:
                self.lookups_out = self.gpu.buffer(reserve=self.batch * len(self.directions) * 32)
            prog = self.gpu.compute("capture_rays.comp", TRACE_IN_SHADER=0, RASTER_DIRECTIONS=0, SAMPLE_LIST=0,
                                    LOOKUP_OUT=1)
            self.lookups_out.bind_to_storage_buffer(11)
        caster = self.caster
        if isinstance(caster, RayCaster):   # = self.trace_in_shader
            caster.nodes.bind_to_storage_buffer(8)
            caster.tris.bind_to_storage_buffer(9)
            prog["bvh_leaf_count"] = caster.leaf_count
            prog["bvh_tie"] = caster.tie
            prog["bvh_tie_back"] = 0     # what a texel sees: the front face wins ties
        else:
            assert self.hits is not None  # made when rays are traced on the CPU
            self.hits.bind_to_storage_buffer(8)
        self.surface.bind()
        self.probes.bind_to_storage_buffer(4)
        self.direction_buffer.bind_to_storage_buffer(7)
        self.atlas.color.bind_to_image(0, read=False, write=True)
        self.atlas.aux.bind_to_image(1, read=False, write=True)
        uniforms = {"resolution": self.resolution, "tiles": self.atlas.tiles, "probe_count": count,
                    "near_plane": self.near, "depth_far": self.depth_far,
                    "environment": tuple(float(x) for x in self.environment)}
        for name, value in uniforms.items():
            if name in prog:        # the compiler drops what a variant does not read (near_plane)
                prog[name] = value
        # one trace + dispatch of the batch cannot be interrupted: texel ranges of about
        # cancel.UNIT_SECONDS each, every texel traced and shaded alone (the same atlas either way)
        for a, b in timed_units(count * len(self.directions), UNIT_NS_PER_TEXEL * 1e-9):
            assert self.hits is not None or self.trace_in_shader
            if hits is not None:
                assert self.hits is not None
                self.hits.write(np.ascontiguousarray(hits[a:b], np.float32), offset=a * 16)
                self.texels_reshaded += b - a
            elif self.trace_in_shader:
                caster.rays_traced += b - a
            else:
                assert self.hits is not None
                records = self.trace_texels(positions, slice(a, b))
                if kept is not None:
                    kept[a:b] = records
                self.hits.write(records, offset=a * 16)
            prog["texel_base"], prog["texel_end"] = a, b
            groups = (b - a + _LOCAL_SIZE - 1) // _LOCAL_SIZE
            gx = min(groups, _MAX_GROUPS_X)
            prog.run(group_x=gx, group_y=(groups + gx - 1) // gx)
            self.gpu.ctx.finish()   # the unit's work is done before the next check
            if hits is None:
                self.texels_traced += b - a
        self.gpu.memory_barrier()
        self.last_hits = kept
        if lookups:
            assert self.lookups_out is not None   # = lookups
            n = count * len(self.directions)
            self.last_lookups = gpu_lookups(self.lookups_out.read(size=n * 32), n)

    def capture(self, positions: np.ndarray, hits: np.ndarray | None = None,
                edge_hits: EdgeHits | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Trace (or reshade `hits`) and project one batch -> (B, 9, 3), (B, 9, 2), (B, D, D, 2)
        (edge_hits: the edge refiner's kept sub-texel records of these probes)."""
        self.render(positions, hits)
        return light_refine_project(self, positions, edge_hits)


def make_probe_capture(gpu: GpuContext, method: str, triangles_local: np.ndarray, cache: SurfaceCache,
                       resolution: int, batch: int, depth_size: int, depth_far: float,
                       environment: np.ndarray, caster, reshade: bool = False) -> ProbeCapture | RayCapture:
    """The capture `method` ('raster' or 'rays', as `choose_capture_method` resolved it) names;
    reshade: a `RayCapture` that reshades hit records that method kept (a relight, no primary rays)."""
    if reshade:
        if method not in ("rays", "raster"):
            raise ValueError(f"unknown capture method {method!r}")
        return RayCapture(gpu, triangles_local, cache, resolution, batch, depth_size, depth_far,
                          environment, caster, reshade=method)
    if method == "rays":
        return RayCapture(gpu, triangles_local, cache, resolution, batch, depth_size, depth_far,
                          environment, caster)
    if method == "raster":
        return ProbeCapture(gpu, triangles_local, cache, resolution, batch, depth_size, depth_far,
                            environment)
    raise ValueError(f"unknown capture method {method!r}")
