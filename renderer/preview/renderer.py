"""The preview's GL passes (DESIGN.md step 7): `PreviewRenderer` uploads a scene and a bake's
probes once; `render` draws a `PreviewFrame`.

1. **G-buffer** (shaders/preview_gbuffer.*): world position, the face normal by winding
   (flipped towards the camera on the back of a double-sided material; single-sided materials
   are culled from behind, as glTF asks of renderers), albedo and emission from the material
   factors and textures (the same bilinear, wrap-mode, KHR_texture_transform lookups as
   renderer/materials.py, per pixel from one texel SSBO of half floats: scene_buffers.py).
2. **Lighting** (shaders/preview_lighting.frag): emission, plus albedo / pi times the
   irradiance from the probes and from the punctual lights. The punctual lights' direct term
   (glTF units as given, range falloff, spot cones: renderer/transport.py's conventions) is
   shadowed by one any-hit ray query per light against the scene's BVH
   (shaders/include/raycast.glsl), and skipped when the bake's manifest says the probes already
   hold it (`punctual_direct_included`). The probes' term reads the pixel's cell of the volume
   grid (volume_grid.py), picks the 3 volumes that matter most and hands them to
   `sample_irradiance_blended` of shaders/include/probe_sampling.glsl, the one sampler; so the
   pass costs the same with 1 or hundreds of volumes over the same space, and equals
   `probebake sample` at the pixels' surface points (tests/test_preview.py). A second output
   holds the probes' irradiance alone (the `irradiance` and `indirect` views).
3. Debug passes: `debug="probes"` draws a sphere per probe lit by its own SH (a white Lambert
   ball: E(n) / pi) into the radiance, `"state"` draws them in state colours into the overlay
   (probe_spheres.py), `"weights"` replaces the lighting pass by a per-volume weight heat map
   in the overlay.

Timing: `gbuffer_ms` and `lighting_ms` come from the context's GL timer query around each
pass. Mesa's llvmpipe answers GL_TIME_ELAPSED with the time it took to queue the commands, not
to rasterise them (measured: 9 ms reported for a pass that takes 230 ms), so on
llvmpipe/softpipe the pass is bracketed by glFinish and timed by the wall clock instead (no
query is made); `timing` in the stats names the source.

Every GPU object is made through the GpuContext (renderer/gpu.py): the uploads in one
`GpuResources` group released by `release()`, each frame's targets in a group released when
the frame is read back.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import moderngl
import numpy as np

from ..cancel import checkpoint
from ..gpu import GpuContext, GpuResources, uniform
from ..sampling import BakeData, ProbeVolumesGpu
from ..scene_types import Scene
from .camera import clip_planes, look_at, perspective, validate_camera
from .probe_spheres import probe_sphere_records, sphere_mesh
from .scene_buffers import pack_scene
from .tonemap import auto_exposure
from .volume_grid import MAX_CANDIDATES, build_volume_grid

DEBUG_VIEWS = ("probes", "state", "weights")
MAX_IMAGE_SIZE = 16384     # pixels per side

SPHERE_BATCH = 4096   # probe spheres per draw (x 176-byte records: 256-byte aligned offsets)
LIGHTING_BAND_ROWS = 64   # rows of the lighting pass per draw (a cancel check between bands on the CPU)


def is_software_gl(renderer: str) -> bool:
    """True for Mesa's CPU rasterisers (GL_RENDERER names llvmpipe, softpipe or swrast)."""
    name = renderer.lower()
    return "llvmpipe" in name or "softpipe" in name or "swrast" in name


class _PassTimer:
    """Times one GPU pass: the context's GL timer query on a GPU, the wall clock between two
    glFinish calls on a software rasteriser."""

    def __init__(self, gpu: GpuContext, software: bool) -> None:
        self.gpu = gpu
        self.query = None if software else gpu.timer_query()
        self.wall_ms = 0.0

    def __enter__(self) -> _PassTimer:
        self.gpu.ctx.finish()
        self._start = time.perf_counter()
        if self.query is not None:
            self.query.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.query is not None:
            self.query.__exit__(*exc)
        self.gpu.ctx.finish()
        self.wall_ms = (time.perf_counter() - self._start) * 1e3

    def milliseconds(self) -> float:
        return self.wall_ms if self.query is None else self.query.elapsed / 1e6


@dataclass
class PreviewFrame:
    """One rendered frame, row 0 at the top. radiance (H, W, 3) float32 linear (the lit image,
    with probe spheres for debug="probes"); overlay (H, W, 4) (debug colours composited after
    the tonemap where alpha > 0); mask (H, W) bool surface pixels; gbuffer_ms, lighting_ms;
    timing: the source of those numbers; auto_exposure: `auto_exposure` of the lit image before
    any debug spheres were drawn; position (H, W, 3) float64 world (the G-buffer's position,
    rendered relative to the scene's centre, plus that centre), normal, albedo (H, W, 3) float32:
    the G-buffer's shading normal and albedo (zeros where mask is False); irradiance
    (H, W, 3) float32: the probes' irradiance at each surface pixel (zeros elsewhere and in the
    "weights" view)."""

    radiance: np.ndarray
    overlay: np.ndarray
    mask: np.ndarray
    gbuffer_ms: float
    lighting_ms: float
    timing: str
    auto_exposure: float = 1.0
    position: np.ndarray | None = None
    normal: np.ndarray | None = None
    albedo: np.ndarray | None = None
    irradiance: np.ndarray | None = None


def _read_rgba(texture: moderngl.Texture, width: int, height: int) -> np.ndarray:
    """(H, W, 4) float32 of an RGBA float texture, row 0 at the top."""
    return np.frombuffer(texture.read(), np.float32).reshape(height, width, 4)[::-1]


class PreviewRenderer:
    """A scene and a bake's probes uploaded once to a GpuContext; `render` draws frames.

    Upload: the scene's triangles, materials and texels (G-buffer), its BVH and lights
    (shadow rays), the probe volumes and the volume acceleration grid (lighting)."""

    def __init__(self, gpu: GpuContext, scene: Scene, bake: BakeData) -> None:
        self.gpu = gpu
        gpu.make_current()
        self.scene = scene
        self.bake = bake
        self.volumes = bake.volumes
        if not self.volumes:
            raise ValueError("the bake has no volumes: nothing to light the preview with")
        conventions = bake.manifest.get("conventions") or {}
        self.add_punctual_direct = not bool(conventions.get("punctual_direct_included", False))
        self.bounds = scene.bounds
        self.diagonal = max(float(np.linalg.norm(self.bounds[1] - self.bounds[0])), 1e-6)
        self.origin = (self.bounds[0] + self.bounds[1]) / 2
        self.software = is_software_gl(gpu.renderer)
        self._own: GpuResources = gpu.resources()
        self._default_fbo = gpu.ctx.detect_framebuffer(0)  # GL name 0: nothing to release
        self.probe_volumes: ProbeVolumesGpu | None = None
        try:
            self._upload_scene()
            self._upload_volumes()
        except Exception:
            self.release()
            raise

    # -- uploads -------------------------------------------------------------------------------------
    def _buffer(self, array: np.ndarray) -> moderngl.Buffer:
        data = np.ascontiguousarray(array)
        return self._own.buffer(data if data.nbytes else np.zeros(4, np.float32))

    def _upload_scene(self) -> None:
        packed = pack_scene(self.scene, self.origin)
        self.vertex_buffer = self._buffer(packed.vertices)
        self.vertex_triangle_buffer = self._buffer(packed.vertex_triangle)
        self.triangle_buffer = self._buffer(packed.triangles)
        self.factor_buffer = self._buffer(packed.factors)
        self.descriptor_buffer = self._buffer(packed.descriptors)
        self.texel_buffer = self._buffer(packed.texels)
        self.gbuffer_program = self.gpu.program("preview_gbuffer.vert", "preview_gbuffer.frag")
        self.gbuffer_vao = self._own.vertex_array(self.gbuffer_program, [
            (self.vertex_buffer, "3f 2f 2f", "in_position", "in_uv_base", "in_uv_emissive"),
            (self.vertex_triangle_buffer, "1i", "in_triangle")])
        self.bvh_leaf_count = packed.bvh_leaf_count
        self.bvh_nodes = self._buffer(packed.bvh_nodes)
        self.bvh_tris = self._buffer(packed.bvh_tris)
        self.light_buffer = self._buffer(packed.lights)

    def _upload_volumes(self) -> None:
        # every pass works relative to self.origin (the scene's centre): float32 world positions are
        # 8 mm apart 1e5 m from the world origin
        self.probe_volumes = ProbeVolumesGpu(self.gpu, self.bake, origin=self.origin)   # bindings 10..16
        self.grid = build_volume_grid(self.volumes)
        self.grid_buffer = self._buffer(self.grid.cells.reshape(-1))
        self.probe_count = sum(v.probe_count for v in self.volumes)

    # -- frames ----------------------------------------------------------------------------------------------
    def render(self, camera: dict, size: tuple[int, int] = (512, 512), debug: str | None = None,
               lighting_repeats: int = 1, scan_all_volumes: bool = False) -> PreviewFrame:
        """Draw one frame. debug: None, "probes", "state" or "weights". `lighting_repeats` > 1
        runs the lighting pass that many times and reports the median; `scan_all_volumes`
        chooses the candidates by scanning every volume instead of the grid cell's list (the
        seed's way): both are for benchmarks."""
        if debug not in (None, "none", *DEBUG_VIEWS):
            raise ValueError(f"debug must be one of {', '.join(DEBUG_VIEWS)} (or None), got {debug!r}")
        mode = None if debug == "none" else debug
        return self.render_modes(camera, size, (mode,), lighting_repeats, scan_all_volumes)[mode]

    def render_modes(self, camera: dict, size: tuple[int, int], modes, lighting_repeats: int = 1,
                     scan_all_volumes: bool = False) -> dict[str | None, PreviewFrame]:
        """Frames for several debug modes (None, "probes", "state"; "weights" alone) of one
        camera from one G-buffer and lighting pass: the sphere passes are drawn one after the
        other onto the lit image (state after probes, over the same spheres) and read back after
        each. Returns {mode: PreviewFrame}."""
        modes = [None if m == "none" else m for m in modes]
        for m in modes:
            if m not in (None, *DEBUG_VIEWS):
                raise ValueError(f"debug must be one of {', '.join(DEBUG_VIEWS)} (or None), got {m!r}")
        if "weights" in modes and len(set(modes)) > 1:
            split = self.render_modes(camera, size, [m for m in modes if m != "weights"], lighting_repeats,
                                      scan_all_volumes)
            split.update(self.render_modes(camera, size, ["weights"], lighting_repeats, scan_all_volumes))
            return split
        camera = validate_camera(camera)
        self.gpu.make_current()
        debug = modes[0] if modes else None
        width, height = int(size[0]), int(size[1])
        if not (0 < width <= MAX_IMAGE_SIZE and 0 < height <= MAX_IMAGE_SIZE):
            raise ValueError(f"size must be positive and at most {MAX_IMAGE_SIZE}, got {size!r}")
        ctx = self.gpu.ctx
        eye = np.asarray(camera["eye"], float)
        near, far = clip_planes(eye, self.bounds)
        target = np.asarray(camera["target"], float)
        view_proj = perspective(camera["fov_y"], width / height, near, far) @ look_at(
            eye - self.origin, target - self.origin, camera["up"])
        vp_bytes = view_proj.T.astype(np.float32).tobytes()
        frame_objects = self.gpu.resources()
        try:
            gtex = [frame_objects.texture((width, height), 4, dtype="f4") for _ in range(4)]
            for t in gtex:
                t.filter = (moderngl.NEAREST, moderngl.NEAREST)
            depth = frame_objects.depth_texture((width, height))
            gfbo = frame_objects.framebuffer(gtex, depth)
            radiance = frame_objects.texture((width, height), 4, dtype="f4")
            overlay = frame_objects.texture((width, height), 4, dtype="f4")
            probe_irradiance = frame_objects.texture((width, height), 4, dtype="f4")
            lfbo = frame_objects.framebuffer([radiance, overlay, probe_irradiance])
            dfbo = frame_objects.framebuffer([radiance, overlay], depth)

            # G-buffer
            prog = self.gbuffer_program
            uniform(prog, "view_projection").write(vp_bytes)
            prog["eye"] = tuple((eye - self.origin).astype(float))
            self.triangle_buffer.bind_to_storage_buffer(0)
            self.factor_buffer.bind_to_storage_buffer(1)
            self.descriptor_buffer.bind_to_storage_buffer(2)
            self.texel_buffer.bind_to_storage_buffer(3)
            gfbo.use()
            ctx.viewport = (0, 0, width, height)
            gfbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            ctx.disable(moderngl.BLEND | moderngl.CULL_FACE)  # culling is per material, in the fragment stage
            ctx.enable(moderngl.DEPTH_TEST)
            timer = _PassTimer(self.gpu, self.software)
            with timer:
                self.gbuffer_vao.render(moderngl.TRIANGLES, vertices=3 * self.scene.triangle_count)
            gbuffer_ms = timer.milliseconds()
            checkpoint()

            # lighting
            weights = debug == "weights"
            lprog = self.gpu.program("preview_fullscreen.vert", "preview_lighting.frag", MAX_CANDIDATES=MAX_CANDIDATES,
                                     DEBUG_WEIGHTS=int(weights), ALL_VOLUMES=int(scan_all_volumes))
            for unit, t in enumerate(gtex):
                t.use(location=unit)
            for unit, name in enumerate(("g_position", "g_normal", "g_albedo", "g_emission")):
                if name in lprog:
                    lprog[name] = unit
            self.bvh_nodes.bind_to_storage_buffer(0)
            self.bvh_tris.bind_to_storage_buffer(1)
            self.light_buffer.bind_to_storage_buffer(2)
            self.grid_buffer.bind_to_storage_buffer(3)
            assert self.probe_volumes is not None  # uploaded in __init__
            self.probe_volumes.bind()
            uniforms = {"bvh_leaf_count": self.bvh_leaf_count, "light_count": len(self.scene.lights),
                        "add_punctual_direct": int(self.add_punctual_direct),
                        "scene_origin": (0.0, 0.0, 0.0), "ray_epsilon": 2e-5 * self.diagonal,
                        "eye": tuple((eye - self.origin).astype(float)),
                        "environment": tuple(self.scene.environment.astype(float)),
                        "grid_min": tuple((self.grid.origin - self.origin).astype(float)),
                        "grid_cell_size": tuple(self.grid.cell_size.astype(float)),
                        "grid_dims": tuple(int(d) for d in self.grid.dims)}
            for key, value in uniforms.items():
                if key in lprog:
                    lprog[key] = value
            vao = frame_objects.vertex_array(lprog)
            lfbo.use()
            ctx.disable(moderngl.DEPTH_TEST)
            ctx.viewport = (0, 0, 1, 1)  # warm-up: llvmpipe compiles the shader at its first draw
            vao.render(moderngl.TRIANGLES, vertices=3)
            ctx.viewport = (0, 0, width, height)
            times = []
            for _ in range(max(1, int(lighting_repeats))):
                timer = _PassTimer(self.gpu, self.software)
                with timer:   # in bands of rows (scissor), with a cancel check after each finished band
                    for y0 in range(0, height, LIGHTING_BAND_ROWS):
                        ctx.scissor = (0, y0, width, min(LIGHTING_BAND_ROWS, height - y0))
                        vao.render(moderngl.TRIANGLES, vertices=3)
                        if self.software:
                            ctx.finish()
                            checkpoint()
                    ctx.scissor = None
                times.append(timer.milliseconds())
            lighting_ms = float(np.median(times))
            checkpoint()
            position = _read_rgba(gtex[0], width, height).astype(np.float64)
            position[..., :3] += np.where(position[..., 3:] > 0.5, self.origin, 0.0)   # back to world
            normal = _read_rgba(gtex[1], width, height)[..., :3]
            albedo = _read_rgba(gtex[2], width, height)[..., :3]
            irradiance = _read_rgba(probe_irradiance, width, height)[..., :3]
            mask = position[..., 3] > 0.5
            lit = _read_rgba(radiance, width, height)[..., :3]
            exposure = auto_exposure(lit, mask)
            timing = "wall_clock_finish" if self.software else "gl_timer_query"

            def frame() -> PreviewFrame:
                rad = _read_rgba(radiance, width, height)
                over = _read_rgba(overlay, width, height)
                return PreviewFrame(np.ascontiguousarray(rad[..., :3]), np.ascontiguousarray(over), mask, gbuffer_ms,
                                    lighting_ms, timing, exposure, np.ascontiguousarray(position[..., :3]),
                                    np.ascontiguousarray(normal), np.ascontiguousarray(albedo),
                                    np.ascontiguousarray(irradiance))

            frames: dict[str | None, PreviewFrame] = {}
            for mode in (None, "weights", "probes", "state"):   # spheres: probes first, state on top
                if mode not in modes:
                    continue
                checkpoint()
                if mode in ("probes", "state"):
                    self._draw_probe_spheres(dfbo, vp_bytes, eye, np.asarray(camera["target"], float),
                                             mode == "state", frame_objects)
                frames[mode] = frame()
            self.gpu.check_error()
        finally:
            ctx.disable(moderngl.DEPTH_TEST)
            # moderngl rebinds "the current framebuffer" after creating one: never leave a freed one current
            self._default_fbo.use()
            frame_objects.release()
        return frames

    def _draw_probe_spheres(self, fbo: moderngl.Framebuffer, vp_bytes: bytes, eye: np.ndarray, target: np.ndarray,
                            by_state: bool, frame_objects: GpuResources) -> None:
        ctx = self.gpu.ctx
        data = probe_sphere_records(self.volumes, self.origin)
        buf = frame_objects.buffer(data)
        mesh_data = sphere_mesh()
        mesh = frame_objects.buffer(mesh_data)
        prog = self.gpu.program("preview_probes.vert", "preview_probes.frag", COLOR_BY_STATE=int(by_state))
        uniform(prog, "view_projection").write(vp_bytes)
        if "eye_direction" in prog:
            d = target - eye
            prog["eye_direction"] = tuple((d / np.linalg.norm(d)).astype(float))
        vao = frame_objects.vertex_array(prog, [(mesh, "3f", "in_direction")])
        buf.bind_to_storage_buffer(0)
        fbo.use()
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.depth_func = "<="   # a second sphere pass draws over the first one's identical spheres
        # in batches (the storage buffer bound from each batch's first record, offsets 256-byte
        # aligned), drawn in order, with a cancel check between them: 10k spheres take seconds
        record = data.nbytes // max(len(data), 1)
        for start in range(0, len(data), SPHERE_BATCH):
            checkpoint()
            count = min(SPHERE_BATCH, len(data) - start)
            buf.bind_to_storage_buffer(0, offset=start * record, size=count * record)
            vao.render(moderngl.TRIANGLES, vertices=len(mesh_data), instances=count)
            ctx.finish()   # GL is asynchronous: wait here, so that the next check comes after this batch
        ctx.depth_func = "<"
        ctx.disable(moderngl.DEPTH_TEST)

    def release(self) -> None:
        """Free the uploads (the probe volumes' buffers included); the context stays."""
        if self.probe_volumes is not None:
            self.probe_volumes.release()
        self._own.release()
