"""Preview images of a scene lit by its baked probes (DESIGN.md step 7).

Design note. `render_preview` draws, at the requested size:

1. a **G-buffer** pass (shaders/preview_gbuffer.*): world position, the face normal by
   winding (flipped towards the camera on the back of a double-sided material; single-sided
   materials are culled from behind, as glTF asks of renderers), albedo and emission from
   the material factors and textures (the same bilinear, wrap-mode, KHR_texture_transform
   lookups as renderer/materials.py, done per pixel on the GPU from one texel SSBO of half
   floats; textures over 1024 x 1024 texels are box-filtered down first: no mipmaps);
2. a **lighting** pass (shaders/preview_lighting.frag): emission, plus albedo / pi times the
   irradiance from the probes and from the punctual lights. The punctual lights' direct term
   (glTF units as given, range falloff, spot cones: renderer/transport.py's conventions) is
   shadowed by one any-hit ray query per light against the scene's BVH (the include
   shaders/include/raycast.glsl): exact, with no shadow-map resolution or bias to tune, and
   the same visibility the bake used. It is skipped when the bake's manifest says the probes
   already hold it (`include_punctual_direct`). The probes' term goes through the **volume
   acceleration grid** (`build_volume_grid`): a world grid of cells over the volumes' reach
   (box + blend_distance), each cell listing at most 8 candidate volumes (highest priority
   first, then by how much of the cell each reaches), held in an SSBO. A pixel reads its own
   cell's list only, evaluates those volumes' weights and picks the 3 that matter most in
   renderer/sampling.py `select_candidates`' order (weighted first, priority, weight, nearest
   box; `select_candidates_from_grid` is the numpy twin), then hands them to
   `sample_irradiance_blended` of shaders/include/probe_sampling.glsl, the one sampler
   (8-probe trilinear, backface and Chebyshev weights, priority, renormalisation, fallback to
   the nearest box). So the pass costs the same with 1 or with hundreds of volumes over the
   same space (bench/preview_volumes.py measures it), and equals `probebake sample` at the
   pixels' surface points (tests/test_preview.py);
3. **tonemap** on the CPU: exposure (auto by default: key 0.18 over the log-average
   luminance of the surface pixels; or a given linear multiplier), then the ACES filmic curve
   as fitted by Stephen Hill (BakingLab's "ACES fitted": sRGB -> ACES input matrix, the RRT+ODT
   rational fit, output matrix, clamp), then the sRGB transfer function, 8-bit PNG (pillow).

Debug views (`debug=`): "probes" draws a sphere per probe lit by that probe's own SH (a
white Lambert ball: E(n) / pi), "state" draws the spheres in state colours (valid green,
relocated yellow, inactive grey, invalid red), "weights" colours each pixel by the blend of its
volumes (one hue per volume index, mixed by weight; dimmed where every weight vanishes and
the nearest box lights the point alone).

Timing: `gbuffer_ms` and `lighting_ms` come from GL timer queries around each pass. Mesa's
llvmpipe answers GL_TIME_ELAPSED with the time it took to queue the commands, not to rasterise
them (measured: 9 ms reported for a pass that takes 230 ms), so on llvmpipe/softpipe the pass
is bracketed by glFinish and timed by the wall clock instead; `timing` in the stats names the
source.

A bake folder holds `scene.npz` (`save_preview_scene`): the scene as the preview needs it
(triangles, materials with their texture images, UV sets, lights, environment, cameras), so
that `probebake preview DIR` works without the original glTF file.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import moderngl
import numpy as np

from .bvh import build_bvh
from .gpu import GpuContext
from .materials import transform_uv
from .sampling import BakeData, ProbeVolumesGpu, VolumeData, load_bake
from .scene_types import Camera, Light, Material, Scene, Texture

PREVIEW_SCENE_FILE = "scene.npz"
PREVIEW_SCENE_VERSION = 1
MAX_CANDIDATES = 8        # volumes listed per grid cell (shaders/preview_lighting.frag)
BLEND_VOLUMES = 3         # volumes blended per pixel (sample_irradiance_blended)
MAX_GRID_CELLS = 1 << 18  # cap on acceleration-grid cells
DEBUG_VIEWS = ("probes", "state", "weights")
STATE_COLORS = np.array([[0.10, 0.80, 0.20], [0.95, 0.80, 0.10], [0.45, 0.45, 0.45], [0.90, 0.10, 0.10]],
                        np.float32)  # valid, relocated, inactive, invalid
TONEMAP = "aces_fitted"   # Stephen Hill's fit of the ACES RRT + sRGB ODT
KEY_VALUE = 0.18
AUTO_EXPOSURE_RANGE = (1e-6, 1e4)   # auto exposure is clamped: a black scene is not amplified into noise
MAX_TEXTURE_TEXELS = 1 << 20        # larger textures are box-filtered by 2 until they fit (1024 x 1024)
_WRAP_CODE = {10497: 0, 33071: 1, 33648: 2}


# ---- cameras -------------------------------------------------------------------------------------

def validate_camera(camera) -> dict:
    """CAMERA.json dict (or a scene_types.Camera) -> normalised dict {eye, target, up, fov_y[, name]}.

    Raises ValueError naming the problem: eye/target/up must be finite 3-vectors, eye != target,
    up not parallel to the view direction, 1 <= fov_y <= 170 degrees."""
    if isinstance(camera, Camera):
        camera = {"eye": camera.eye, "target": camera.target, "up": camera.up, "fov_y": camera.fov_y,
                  "name": camera.name}
    if not isinstance(camera, dict):
        raise ValueError("camera must be a JSON object with eye, target, up and fov_y")
    unknown = set(camera) - {"eye", "target", "up", "fov_y", "name"}
    if unknown:
        raise ValueError(f"camera: unknown field(s) {', '.join(sorted(unknown))}")
    out: dict = {}
    for key, default in (("eye", None), ("target", None), ("up", (0.0, 1.0, 0.0))):
        value = camera.get(key, default)
        if value is None:
            raise ValueError(f"camera: {key} is required (a list of 3 numbers)")
        try:
            vec = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"camera: {key} must be a list of 3 numbers") from None
        if vec.shape != (3,) or not np.isfinite(vec).all():
            raise ValueError(f"camera: {key} must be a list of 3 finite numbers, got {value!r}")
        out[key] = [float(v) for v in vec]
    fov = camera.get("fov_y", 60.0)
    if isinstance(fov, bool) or not isinstance(fov, int | float | np.floating | np.integer) \
            or not math.isfinite(float(fov)) or not 1.0 <= float(fov) <= 170.0:
        raise ValueError(f"camera: fov_y must be a number of degrees within 1..170, got {fov!r}")
    out["fov_y"] = float(fov)
    view = np.subtract(out["target"], out["eye"])
    length = float(np.linalg.norm(view))
    if not length > 1e-9 * (1.0 + float(np.linalg.norm(out["eye"]))):
        raise ValueError("camera: eye and target must differ")
    up = np.asarray(out["up"])
    if np.linalg.norm(np.cross(view / length, up)) < 1e-6 * max(float(np.linalg.norm(up)), 1e-300):
        raise ValueError("camera: up must not be zero or parallel to the view direction")
    if camera.get("name"):
        out["name"] = str(camera["name"])
    return out


def default_camera(bounds: np.ndarray, fov_y: float = 50.0, aspect: float = 1.0) -> dict:
    """A camera framing the whole of `bounds` (2, 3) from the front-right, above (+Z is glTF's front)."""
    lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    half = math.radians(fov_y) / 2
    half_fit = min(half, math.atan(math.tan(half) * aspect))
    direction = np.array([0.55, 0.45, 1.0])
    direction /= np.linalg.norm(direction)
    eye = centre + direction * radius / math.sin(half_fit) * 1.02
    return {"eye": eye.tolist(), "target": centre.tolist(), "up": [0.0, 1.0, 0.0], "fov_y": float(fov_y),
            "name": "default"}


def scene_cameras(scene: Scene) -> list[dict]:
    """The glTF file's perspective cameras as CAMERA.json dicts (renderer/scene.py reads them)."""
    return [validate_camera(c) for c in scene.cameras]


def look_at(eye, target, up) -> np.ndarray:
    """(4, 4) float64 world -> view matrix (right-handed, looking down -Z)."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    """(4, 4) float64 OpenGL projection (clip z in [-w, w])."""
    f = 1.0 / math.tan(math.radians(fov_y) / 2)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def _clip_planes(eye: np.ndarray, bounds: np.ndarray) -> tuple[float, float]:
    lo, hi = bounds
    diagonal = max(float(np.linalg.norm(hi - lo)), 1e-6)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    far = float(np.linalg.norm(corners - eye, axis=1).max()) * 1.05 + 1e-3 * diagonal
    outside = float(np.linalg.norm(np.maximum(lo - eye, 0) + np.maximum(eye - hi, 0)))
    near = max(0.5 * outside, 1e-4 * diagonal, far * 1e-6)
    return near, far


# ---- the scene as the preview needs it (scene.npz in a bake folder) ---------------------------------

def save_preview_scene(out_dir: Path | str, scene: Scene) -> Path:
    """Write `scene.npz` into a bake folder: what `render_preview` needs when it is not given the
    Scene (the `probebake preview` CLI): triangles (T, 3, 3) float64, material_index (T,), UV sets,
    the materials (factors, double_sided, texture images as float16 with their UV set, transform
    and wrap modes), lights, environment and cameras as JSON. Returns the path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {
        "version": np.array(PREVIEW_SCENE_VERSION, np.int64),
        "triangles": np.ascontiguousarray(scene.triangles, np.float64),
        "material_index": np.ascontiguousarray(scene.material_index, np.int32),
        "environment": np.asarray(scene.environment, np.float64),
    }
    for k, uv in enumerate(scene.uv_sets):
        arrays[f"uv{k}"] = np.ascontiguousarray(uv, np.float32)
    textures: list[Texture] = []

    def texture_entry(tex: Texture | None):
        if tex is None:
            return None
        for i, known in enumerate(textures):
            if known is tex:
                return i
        textures.append(tex)
        return len(textures) - 1

    materials = []
    for m in scene.materials:
        entry = {"name": m.name, "base_color": np.asarray(m.base_color, float).tolist(),
                 "emissive": np.asarray(m.emissive, float).tolist(), "double_sided": bool(m.double_sided),
                 "base_color_texture": texture_entry(m.base_color_texture),
                 "emissive_texture": texture_entry(m.emissive_texture)}
        materials.append(entry)
    texture_meta = []
    for i, tex in enumerate(textures):
        arrays[f"texture{i}"] = np.asarray(tex.image, np.float32).astype(np.float16)
        texture_meta.append({"uv_transform": np.asarray(tex.uv_transform, float).tolist(),
                             "texcoord": int(tex.texcoord), "wrap_s": int(tex.wrap_s), "wrap_t": int(tex.wrap_t)})
    lights = [{"kind": light.kind, "color": np.asarray(light.color, float).tolist(),
               "intensity": float(light.intensity), "position": np.asarray(light.position, float).tolist(),
               "direction": np.asarray(light.direction, float).tolist(),
               "range": None if not math.isfinite(light.range) else float(light.range),
               "inner_cone": float(light.inner_cone), "outer_cone": float(light.outer_cone),
               "name": light.name} for light in scene.lights]
    cameras = [validate_camera(c) for c in scene.cameras]
    meta = {"materials": materials, "textures": texture_meta, "lights": lights, "cameras": cameras,
            "uv_sets": len(scene.uv_sets), "source_hash": scene.source_hash}
    arrays["meta_json"] = np.array(json.dumps(meta))
    path = out_dir / PREVIEW_SCENE_FILE
    tmp = out_dir / "scene.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)
    return path


def load_preview_scene(bake_dir: Path | str) -> Scene:
    """The Scene saved by `save_preview_scene`; else the glTF file named in manifest["scene"]["path"].
    Raises ValueError when neither is there."""
    bake_dir = Path(bake_dir)
    path = bake_dir / PREVIEW_SCENE_FILE
    if path.is_file():
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta_json"]))
            textures = []
            for i, t in enumerate(meta["textures"]):
                textures.append(Texture(image=data[f"texture{i}"].astype(np.float32),
                                        uv_transform=np.asarray(t["uv_transform"], float), texcoord=t["texcoord"],
                                        wrap_s=t["wrap_s"], wrap_t=t["wrap_t"]))

            def tex(i):
                return None if i is None else textures[i]

            materials = [Material(m["name"], np.asarray(m["base_color"], float), tex(m["base_color_texture"]),
                                  np.asarray(m["emissive"], float), tex(m["emissive_texture"]), m["double_sided"])
                         for m in meta["materials"]]
            lights = [Light(kind=li["kind"], color=np.asarray(li["color"], float), intensity=li["intensity"],
                            position=np.asarray(li["position"], float),
                            direction=np.asarray(li["direction"], float),
                            range=float("inf") if li["range"] is None else li["range"],
                            inner_cone=li["inner_cone"], outer_cone=li["outer_cone"], name=li["name"])
                      for li in meta["lights"]]
            cameras = [Camera(np.asarray(c["eye"], float), np.asarray(c["target"], float),
                              np.asarray(c["up"], float), c["fov_y"], c.get("name", "")) for c in meta["cameras"]]
            return Scene(data["triangles"], data["material_index"], materials, lights,
                         [data[f"uv{k}"] for k in range(meta["uv_sets"])], data["environment"], cameras,
                         source_hash=meta.get("source_hash", ""))
    manifest_path = bake_dir / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    source = (manifest.get("scene") or {}).get("path")
    if source and Path(source).is_file():
        from .scene import load_scene
        return load_scene(source)
    raise ValueError(f"{bake_dir} holds no {PREVIEW_SCENE_FILE} and its manifest names no scene file that "
                     "exists: bake it again (bakes write scene.npz) or pass the scene")


# ---- the volume acceleration grid ----------------------------------------------------------------------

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
    """(3,) half extents of the box within which a volume's weight can be non-zero: its box grown
    by blend_distance (renderer/sampling.py volume_weight fades outside the box)."""
    return np.asarray(v.half_extents, float) + v.blend_distance


def build_volume_grid(volumes: list[VolumeData], max_candidates: int = MAX_CANDIDATES,
                      max_cells: int = MAX_GRID_CELLS) -> VolumeGrid:
    """The per-bake acceleration structure: a world grid over the union of the volumes' reach
    (box grown by blend_distance), cells about half the median volume's smallest extent (at most
    `max_cells` cells). Each cell lists the volumes whose reach overlaps its interior
    (separating-axis test on the 3 world and 3 box axes: conservative; boxes that only touch the
    cell are left out), the best `max_candidates` by priority, then coverage (the fraction of 27
    points spread over the cell that lie within the reach), then index. Cells that no volume
    reaches copy the list of the nearest cell that has one, and points outside the grid use the
    nearest border cell: where every weight vanishes the sampler falls back to the nearest
    listed box."""
    if not volumes:
        raise ValueError("a bake with no volumes has nothing to preview")
    from scipy.ndimage import distance_transform_edt

    reach = np.stack([_volume_reach(v) for v in volumes])
    rot = np.stack([v.rotation for v in volumes])
    centers = np.stack([v.center for v in volumes])
    world_half = np.einsum("vij,vj->vi", np.abs(rot), reach)
    lo = (centers - world_half).min(0)
    hi = (centers + world_half).max(0)
    extent = np.maximum(hi - lo, 1e-9)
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
    rows_cell, rows_vol, rows_prio, rows_cov = [], [], [], []
    for vi, v in enumerate(volumes):
        first = np.clip(np.floor((centers[vi] - world_half[vi] - lo) / cell_size).astype(np.int64), 0, dims - 1)
        last = np.clip(np.floor((centers[vi] + world_half[vi] - lo) / cell_size).astype(np.int64), 0, dims - 1)
        axes = [np.arange(first[k], last[k] + 1) for k in range(3)]
        iz, iy, ix = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        ijk = np.stack([ix.ravel(), iy.ravel(), iz.ravel()], 1)
        cc = lo + (ijk + 0.5) * cell_size
        d = cc - v.center
        touch = 1e-7 * float(extent.max())   # boxes that only touch a cell face do not overlap it
        box_axes_ok = (np.abs(d @ v.rotation) < reach[vi] + half_cell @ np.abs(v.rotation) - touch).all(1)
        world_ok = (np.abs(d) < world_half[vi] + half_cell - touch).all(1)
        keep = box_axes_ok & world_ok
        ijk, cc = ijk[keep], cc[keep]
        if not len(ijk):
            continue
        local = ((cc[:, None, :] + sub[None]) - v.center) @ v.rotation
        coverage = (np.abs(local) <= reach[vi] * (1 + 1e-9)).all(2).mean(1)
        rows_cell.append((ijk[:, 2] * dims[1] + ijk[:, 1]) * dims[0] + ijk[:, 0])
        rows_vol.append(np.full(len(ijk), vi))
        rows_prio.append(np.full(len(ijk), v.priority))
        rows_cov.append(coverage)
    n_cells = int(np.prod(dims))
    cells = np.full((n_cells, max_candidates), -1, np.int32)
    if rows_cell:
        c = np.concatenate(rows_cell)
        vol = np.concatenate(rows_vol)
        prio = np.concatenate(rows_prio)
        cov = np.concatenate(rows_cov)
        order = np.lexsort((vol, -cov, -prio, c))
        c, vol = c[order], vol[order]
        starts = np.searchsorted(c, c, side="left")
        rank = np.arange(len(c)) - starts
        per_cell = np.bincount(c, minlength=n_cells)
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
    from .sampling import volume_outside, volume_weight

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


# ---- tonemap ----------------------------------------------------------------------------------------------

_ACES_IN = np.array([[0.59719, 0.35458, 0.04823], [0.07600, 0.90834, 0.01566], [0.02840, 0.13383, 0.83777]])
_ACES_OUT = np.array([[1.60475, -0.53108, -0.07367], [-0.10208, 1.10813, -0.00605], [-0.00327, -0.07276, 1.07602]])


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance of (..., 3) linear RGB."""
    return rgb @ np.array([0.2126, 0.7152, 0.0722])


def auto_exposure(hdr: np.ndarray, mask: np.ndarray | None = None, key: float = KEY_VALUE) -> float:
    """key / log-average luminance (Reinhard et al. 2002) of (H, W, 3) linear radiance over `mask`
    (the surface pixels; all pixels when the mask is empty), clamped to AUTO_EXPOSURE_RANGE.
    1.0 for a black image."""
    lum = luminance(np.asarray(hdr, np.float64).reshape(-1, 3))
    if mask is not None and np.asarray(mask).any():
        lum = lum[np.asarray(mask).reshape(-1)]
    lum = lum[np.isfinite(lum)]
    if not len(lum) or lum.max() <= 0:
        return 1.0
    delta = 1e-6 * float(lum.max())
    average = float(np.exp(np.mean(np.log(delta + np.maximum(lum, 0.0)))))
    return float(np.clip(key / average, *AUTO_EXPOSURE_RANGE))


def aces_fitted(rgb: np.ndarray) -> np.ndarray:
    """Stephen Hill's ACES fit (BakingLab, MIT): linear sRGB (..., 3) -> display-linear [0, 1]."""
    v = np.asarray(rgb, np.float64) @ _ACES_IN.T
    a = v * (v + 0.0245786) - 0.000090537
    b = v * (0.983729 * v + 0.4329510) + 0.238081
    return np.clip((a / b) @ _ACES_OUT.T, 0.0, 1.0)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def tonemap(hdr: np.ndarray, exposure: float) -> np.ndarray:
    """(H, W, 3) linear radiance -> (H, W, 3) uint8 sRGB: exposure, ACES fitted, sRGB encode."""
    display = linear_to_srgb(aces_fitted(np.nan_to_num(hdr, nan=0.0, posinf=1e6) * exposure))
    return np.round(display * 255.0).astype(np.uint8)


# ---- the renderer -----------------------------------------------------------------------------------------

def _halve_texture(img: np.ndarray) -> np.ndarray:
    """(H, W, C) -> (ceil(H / 2), ceil(W / 2), C): 2 x 2 box filter (odd edges replicated)."""
    if img.shape[0] % 2:
        img = np.concatenate([img, img[-1:]], axis=0)
    if img.shape[1] % 2:
        img = np.concatenate([img, img[:, -1:]], axis=1)
    h, w = img.shape[0] // 2, img.shape[1] // 2
    return img.reshape(h, 2, w, 2, -1).mean(axis=(1, 3))


def _is_software_gl(renderer: str) -> bool:
    name = renderer.lower()
    return "llvmpipe" in name or "softpipe" in name or "swrast" in name


def _make_current(gpu: GpuContext) -> None:
    """Make gpu's context current again: creating and releasing another GpuContext in the same
    thread (bake_scene does) leaves no context current, and moderngl does not switch back."""
    gpu.ctx.mglo.__enter__()


class _PassTimer:
    """Times one GPU pass: a GL timer query, and the wall clock between two glFinish calls."""

    def __init__(self, gpu: GpuContext) -> None:
        self.gpu = gpu
        self.query = gpu.ctx.query(time=True)  # moderngl queries have no release()
        self.wall_ms = 0.0

    def __enter__(self) -> _PassTimer:
        self.gpu.ctx.finish()
        self._start = time.perf_counter()
        self.query.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.query.__exit__(*exc)
        self.gpu.ctx.finish()
        self.wall_ms = (time.perf_counter() - self._start) * 1e3

    def milliseconds(self, software: bool) -> float:
        return self.wall_ms if software else self.query.elapsed / 1e6


def _sphere_mesh(subdivisions: int = 2) -> np.ndarray:
    """(3 F, 3) float32 unit-sphere triangle corners (an icosphere)."""
    t = (1 + 5 ** 0.5) / 2
    verts = [np.array(v, float) for v in [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
                                            (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
             (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    tris = np.array([[verts[i] for i in f] for f in faces])
    for _ in range(subdivisions):
        a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tris = np.concatenate([np.stack(x, 1) for x in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    tris /= np.linalg.norm(tris, axis=2, keepdims=True)
    return tris.reshape(-1, 3).astype(np.float32)


@dataclass
class PreviewFrame:
    """One rendered frame. radiance (H, W, 3) float32 linear, row 0 at the top; overlay (H, W, 4)
    (debug colours composited after the tonemap where alpha > 0); mask (H, W) bool surface pixels;
    gbuffer_ms, lighting_ms; timing: the source of those numbers; auto_exposure: `auto_exposure`
    of the lit image before any debug spheres were drawn; position, normal (H, W, 3) float32:
    the G-buffer's world position and shading normal (zeros where mask is False)."""

    radiance: np.ndarray
    overlay: np.ndarray
    mask: np.ndarray
    gbuffer_ms: float
    lighting_ms: float
    timing: str
    auto_exposure: float = 1.0
    position: np.ndarray | None = None
    normal: np.ndarray | None = None


class PreviewRenderer:
    """A scene and a bake's probes uploaded once to a GpuContext; `render` draws frames.

    Upload: the scene's triangles, materials and texels (G-buffer), its BVH and lights
    (shadow rays), the probe volumes and the volume acceleration grid (lighting)."""

    def __init__(self, gpu: GpuContext, scene: Scene, bake: BakeData) -> None:
        self.gpu = gpu
        _make_current(gpu)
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
        self.software = _is_software_gl(gpu.renderer)
        self._own: list = []
        self._default_fbo = gpu.ctx.detect_framebuffer(0)  # GL name 0: nothing to release
        self._upload_scene()
        self._upload_volumes()

    # -- uploads -------------------------------------------------------------------------------------
    def _buffer(self, array: np.ndarray):
        data = np.ascontiguousarray(array)
        buf = self.gpu.buffer(data if data.nbytes else np.zeros(4, np.float32))
        self._own.append(buf)
        return buf

    def _upload_scene(self) -> None:
        scene = self.scene
        t_count = scene.triangle_count
        texel_offset: dict[int, int] = {}   # id(texture) -> first texel
        texel_size: dict[int, tuple[int, int]] = {}
        texel_chunks: list[np.ndarray] = []
        total = 0

        def descriptor(tex: Texture | None) -> list[int]:
            """(first texel or -1, width, height, wrap_s | wrap_t << 4) of the texel SSBO."""
            nonlocal total
            if tex is None:
                return [-1, 1, 1, 0]
            img = np.asarray(tex.image, np.float32)
            if img.ndim == 2:
                img = img[..., None]
            h, w = img.shape[:2]
            if h == 0 or w == 0:
                return [-1, 1, 1, 0]
            if id(tex) not in texel_offset:
                rgba = np.ones((h, w, 4), np.float32)   # as materials.py: grey replicated, alpha 1
                ch = img.shape[2]
                if ch in (1, 2):
                    rgba[..., :3] = img[..., :1]
                    if ch == 2:
                        rgba[..., 3] = img[..., 1]
                else:
                    rgba[..., :min(ch, 4)] = img[..., :min(ch, 4)]
                while rgba.shape[0] * rgba.shape[1] > MAX_TEXTURE_TEXELS:
                    rgba = _halve_texture(rgba)
                h, w = rgba.shape[:2]
                texel_offset[id(tex)] = total
                texel_size[id(tex)] = (w, h)
                texel_chunks.append(rgba.astype(np.float16).reshape(-1, 4))
                total += h * w
            w, h = texel_size[id(tex)]
            wrap = _WRAP_CODE.get(int(tex.wrap_s), 0) | (_WRAP_CODE.get(int(tex.wrap_t), 0) << 4)
            return [texel_offset[id(tex)], int(w), int(h), wrap]

        factors = np.zeros((len(scene.materials), 2, 4), np.float32)
        descs = np.zeros((len(scene.materials), 2, 4), np.int32)
        uv_base = np.zeros((t_count, 3, 2), np.float32)
        uv_emissive = np.zeros((t_count, 3, 2), np.float32)
        for m, mat in enumerate(scene.materials):
            factors[m, 0, :3] = np.asarray(mat.base_color, float)
            factors[m, 0, 3] = 1.0 if mat.double_sided else 0.0
            factors[m, 1, :3] = np.asarray(mat.emissive, float)
            descs[m, 0] = descriptor(mat.base_color_texture)
            descs[m, 1] = descriptor(mat.emissive_texture)
            rows = np.nonzero(scene.material_index == m)[0]
            for tex, target in ((mat.base_color_texture, uv_base), (mat.emissive_texture, uv_emissive)):
                if tex is None or not len(rows) or tex.texcoord >= len(scene.uv_sets):
                    continue
                uv = np.asarray(scene.uv_sets[tex.texcoord][rows], np.float64).reshape(-1, 2)
                with np.errstate(over="ignore", invalid="ignore"):
                    mapped = np.nan_to_num(transform_uv(tex, uv), nan=0.0, posinf=0.0, neginf=0.0)
                target[rows] = np.clip(mapped, -1e6, 1e6).reshape(-1, 3, 2)
        if total >= 1 << 24:
            raise ValueError(f"textures hold {total} texels in all; the preview takes at most {1 << 24}")
        texels = np.concatenate(texel_chunks) if texel_chunks else np.zeros((1, 4), np.float16)
        vertices = np.concatenate([scene.triangles.astype(np.float32), uv_base, uv_emissive], axis=2)
        normals = np.zeros((t_count, 4), np.float32)
        normals[:, :3] = scene.face_normals
        normals[:, 3] = scene.material_index
        self.vertex_buffer = self._buffer(vertices.astype(np.float32).reshape(-1, 7))
        self.vertex_triangle_buffer = self._buffer(np.repeat(np.arange(t_count, dtype=np.int32), 3))
        self.triangle_buffer = self._buffer(normals)
        self.factor_buffer = self._buffer(factors)
        self.descriptor_buffer = self._buffer(descs)
        self.texel_buffer = self._buffer(texels.view(np.uint32))
        self.gbuffer_program = self.gpu.program("preview_gbuffer.vert", "preview_gbuffer.frag")
        vao = self.gpu.ctx.vertex_array(self.gbuffer_program, [
            (self.vertex_buffer, "3f 2f 2f", "in_position", "in_uv_base", "in_uv_emissive"),
            (self.vertex_triangle_buffer, "1i", "in_triangle")])
        self.gbuffer_vao = self.gpu.track(vao)
        self._own.append(vao)

        bvh = build_bvh(scene.triangles - self.origin)
        self.bvh_leaf_count = bvh.leaf_count
        self.bvh_nodes = self._buffer(bvh.node_bounds)
        self.bvh_tris = self._buffer(bvh.leaf_triangles)
        lights = np.zeros((max(len(scene.lights), 1), 4, 4), np.float32)
        kinds = {"point": 0, "spot": 1, "directional": 2}
        for i, light in enumerate(scene.lights):
            lights[i, 0, :3] = light.position
            lights[i, 0, 3] = kinds[light.kind]
            lights[i, 1, :3] = light.direction
            lights[i, 1, 3] = light.range if math.isfinite(light.range) and light.range > 0 else -1.0
            lights[i, 2, :3] = np.asarray(light.color, float) * float(light.intensity)
            cos_outer, cos_inner = math.cos(light.outer_cone), math.cos(light.inner_cone)
            lights[i, 3, 0] = cos_outer
            lights[i, 3, 1] = 1.0 / max(cos_inner - cos_outer, 1e-4)
        self.light_buffer = self._buffer(lights)

    def _upload_volumes(self) -> None:
        self.probe_volumes = ProbeVolumesGpu(self.gpu, self.bake)   # bindings 10..14
        self._own.extend(self.probe_volumes.buffers.values())
        self.grid = build_volume_grid(self.volumes)
        self.grid_buffer = self._buffer(self.grid.cells.reshape(-1))
        self.probe_count = sum(v.probe_count for v in self.volumes)

    # -- frames ----------------------------------------------------------------------------------------------
    def render(self, camera: dict, size: tuple[int, int] = (512, 512), debug: str | None = None,
               lighting_repeats: int = 1, scan_all_volumes: bool = False) -> PreviewFrame:
        """Draw one frame. `lighting_repeats` > 1 runs the lighting pass that many times and reports
        the median; `scan_all_volumes` chooses the candidates by scanning every volume instead of
        the grid cell's list (the seed's way): both are for benchmarks."""
        camera = validate_camera(camera)
        _make_current(self.gpu)
        if debug not in (None, "none", *DEBUG_VIEWS):
            raise ValueError(f"debug must be one of {', '.join(DEBUG_VIEWS)} (or None), got {debug!r}")
        width, height = int(size[0]), int(size[1])
        if not (0 < width <= 16384 and 0 < height <= 16384):
            raise ValueError(f"size must be positive and at most 16384, got {size!r}")
        ctx = self.gpu.ctx
        eye = np.asarray(camera["eye"], float)
        near, far = _clip_planes(eye, self.bounds)
        view_proj = perspective(camera["fov_y"], width / height, near, far) @ look_at(eye, camera["target"],
                                                                                      camera["up"])
        vp_bytes = view_proj.T.astype(np.float32).tobytes()
        created = []

        def make(obj):
            created.append(obj)
            return self.gpu.track(obj)

        try:
            gtex = [make(ctx.texture((width, height), 4, dtype="f4")) for _ in range(4)]
            for t in gtex:
                t.filter = (moderngl.NEAREST, moderngl.NEAREST)
            depth = make(ctx.depth_texture((width, height)))
            gfbo = make(ctx.framebuffer(color_attachments=gtex, depth_attachment=depth))
            radiance = make(ctx.texture((width, height), 4, dtype="f4"))
            overlay = make(ctx.texture((width, height), 4, dtype="f4"))
            lfbo = make(ctx.framebuffer(color_attachments=[radiance, overlay]))
            dfbo = make(ctx.framebuffer(color_attachments=[radiance, overlay], depth_attachment=depth))

            # G-buffer
            prog = self.gbuffer_program
            prog["view_projection"].write(vp_bytes)
            prog["eye"].value = tuple(eye.astype(float))
            self.triangle_buffer.bind_to_storage_buffer(0)
            self.factor_buffer.bind_to_storage_buffer(1)
            self.descriptor_buffer.bind_to_storage_buffer(2)
            self.texel_buffer.bind_to_storage_buffer(3)
            gfbo.use()
            ctx.viewport = (0, 0, width, height)
            gfbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            ctx.disable(moderngl.BLEND | moderngl.CULL_FACE)  # culling is per material, in the fragment stage
            ctx.enable(moderngl.DEPTH_TEST)
            timer = _PassTimer(self.gpu)
            with timer:
                self.gbuffer_vao.render(moderngl.TRIANGLES, vertices=3 * self.scene.triangle_count)
            gbuffer_ms = timer.milliseconds(self.software)

            # lighting
            weights = debug == "weights"
            lprog = self.gpu.program("preview_fullscreen.vert", "preview_lighting.frag", MAX_CANDIDATES=MAX_CANDIDATES,
                                     DEBUG_WEIGHTS=int(weights), ALL_VOLUMES=int(scan_all_volumes))
            for unit, t in enumerate(gtex):
                t.use(location=unit)
            for unit, name in enumerate(("g_position", "g_normal", "g_albedo", "g_emission")):
                if name in lprog:
                    lprog[name].value = unit
            self.bvh_nodes.bind_to_storage_buffer(0)
            self.bvh_tris.bind_to_storage_buffer(1)
            self.light_buffer.bind_to_storage_buffer(2)
            self.grid_buffer.bind_to_storage_buffer(3)
            self.probe_volumes.bind()
            uniforms = {"bvh_leaf_count": self.bvh_leaf_count, "light_count": len(self.scene.lights),
                        "add_punctual_direct": int(self.add_punctual_direct),
                        "scene_origin": tuple(self.origin.astype(float)), "ray_epsilon": 2e-5 * self.diagonal,
                        "eye": tuple(eye.astype(float)), "environment": tuple(self.scene.environment.astype(float)),
                        "grid_min": tuple(self.grid.origin.astype(float)),
                        "grid_cell_size": tuple(self.grid.cell_size.astype(float)),
                        "grid_dims": tuple(int(d) for d in self.grid.dims)}
            for key, value in uniforms.items():
                if key in lprog:
                    lprog[key].value = value
            vao = make(ctx.vertex_array(lprog, []))
            lfbo.use()
            ctx.disable(moderngl.DEPTH_TEST)
            ctx.viewport = (0, 0, 1, 1)  # warm-up: llvmpipe compiles the shader at its first draw
            vao.render(moderngl.TRIANGLES, vertices=3)
            ctx.viewport = (0, 0, width, height)
            times = []
            for _ in range(max(1, int(lighting_repeats))):
                timer = _PassTimer(self.gpu)
                with timer:
                    vao.render(moderngl.TRIANGLES, vertices=3)
                times.append(timer.milliseconds(self.software))
                lighting_ms = float(np.median(times))
            position = np.frombuffer(gtex[0].read(), np.float32).reshape(height, width, 4)[::-1]
            normal = np.frombuffer(gtex[1].read(), np.float32).reshape(height, width, 4)[::-1, :, :3]
            mask = position[..., 3] > 0.5
            lit = np.frombuffer(radiance.read(), np.float32).reshape(height, width, 4)[::-1, :, :3]
            exposure = auto_exposure(lit, mask)

            if debug in ("probes", "state"):
                self._draw_probe_spheres(dfbo, vp_bytes, eye, np.asarray(camera["target"], float), debug == "state",
                                         make)
            rad = np.frombuffer(radiance.read(), np.float32).reshape(height, width, 4)[::-1]
            over = np.frombuffer(overlay.read(), np.float32).reshape(height, width, 4)[::-1]
            self.gpu.check_error()
        finally:
            ctx.disable(moderngl.DEPTH_TEST)
            # moderngl rebinds "the current framebuffer" after creating one: never leave a freed one current
            self._default_fbo.use()
            self.gpu.free(*reversed(created))
        return PreviewFrame(np.ascontiguousarray(rad[..., :3]), np.ascontiguousarray(over), mask, gbuffer_ms,
                            lighting_ms, "wall_clock_finish" if self.software else "gl_timer_query", exposure,
                            np.ascontiguousarray(position[..., :3]), np.ascontiguousarray(normal))

    def _draw_probe_spheres(self, fbo, vp_bytes: bytes, eye: np.ndarray, target: np.ndarray, by_state: bool,
                            make) -> None:
        ctx = self.gpu.ctx
        records = []
        for v in self.volumes:
            n = len(v.positions)
            rec = np.zeros((n, 11, 4), np.float32)
            rec[:, 0, :3] = v.positions
            rec[:, 0, 3] = 0.12 * float(v.cell_size.min())
            rec[:, 1, :3] = STATE_COLORS[np.minimum(v.state, 3)]
            rec[:, 1, 3] = v.state
            rec[:, 2:, :3] = v.sh
            records.append(rec)
        data = np.concatenate(records)
        buf = make(ctx.buffer(data.tobytes()))
        mesh = make(ctx.buffer(_sphere_mesh().tobytes()))
        prog = self.gpu.program("preview_probes.vert", "preview_probes.frag", COLOR_BY_STATE=int(by_state))
        prog["view_projection"].write(vp_bytes)
        if "eye_direction" in prog:
            d = target - eye
            prog["eye_direction"].value = tuple((d / np.linalg.norm(d)).astype(float))
        vao = make(ctx.vertex_array(prog, [(mesh, "3f", "in_direction")]))
        buf.bind_to_storage_buffer(0)
        fbo.use()
        ctx.enable(moderngl.DEPTH_TEST)
        vao.render(moderngl.TRIANGLES, vertices=mesh.size // 12, instances=len(data))
        ctx.disable(moderngl.DEPTH_TEST)

    def release(self) -> None:
        self.gpu.free(*reversed(self._own))
        self._own.clear()
        self.probe_volumes.buffers = {}


def compose_image(frame: PreviewFrame, exposure: float) -> np.ndarray:
    """(H, W, 3) uint8 sRGB: the tonemapped radiance with the debug overlay on top."""
    image = tonemap(frame.radiance, exposure)
    drawn = frame.overlay[..., 3] > 0.5
    if drawn.any():
        image[drawn] = np.round(linear_to_srgb(frame.overlay[drawn, :3]) * 255).astype(np.uint8)
    return image


def _check_exposure(exposure) -> None:
    if exposure is not None and not (isinstance(exposure, int | float) and not isinstance(exposure, bool)
                                     and math.isfinite(exposure) and exposure > 0):
        raise ValueError(f"exposure must be a positive number, got {exposure!r}")


def _frame_stats(frame: PreviewFrame, renderer: PreviewRenderer, camera: dict, size: tuple[int, int],
                 out_png: Path | None, debug: str | None, exposure: float | None) -> tuple[dict, np.ndarray]:
    used = exposure if exposure is not None else frame.auto_exposure
    image = compose_image(frame, used)
    stats = {"file": out_png.name if out_png else None, "size": [int(size[0]), int(size[1])],
             "gbuffer_ms": round(frame.gbuffer_ms, 3), "lighting_ms": round(frame.lighting_ms, 3),
             "timing": frame.timing, "exposure": float(used), "exposure_mode": "auto" if exposure is None else "fixed",
             "tonemap": TONEMAP, "debug": debug, "camera": camera, "volumes": len(renderer.volumes),
             "grid": renderer.grid.stats}
    if out_png is not None:
        from PIL import Image

        out_png.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(image, "RGB").save(out_png)
    return stats, image


def render_preview(bake_dir: Path | str, camera=None, size: tuple[int, int] = (512, 512),
                   out_png: Path | str | None = None, stats_path: Path | str | None = None, scene: Scene | None = None,
                   debug: str | None = None, exposure: float | None = None, gpu: GpuContext | None = None) -> dict:
    """Render a bake's preview. camera: a CAMERA.json dict, a scene_types.Camera, or None (the
    scene's first glTF camera, else `default_camera` framing the scene). scene: the baked Scene
    (else the bake's scene.npz). exposure: linear multiplier (None: auto). debug: None,
    "probes", "state" or "weights". gpu: a GpuContext to use (else one is made and released).
    Writes out_png (and stats_path, JSON) when given; returns the stats dict (gbuffer_ms,
    lighting_ms, total_ms, timing, size, file, exposure, tonemap, camera, volumes, grid)."""
    start = time.perf_counter()
    _check_exposure(exposure)
    stats = render_previews(bake_dir, [camera], size, [out_png], scene, debug, exposure, gpu)[0]
    stats["total_ms"] = round((time.perf_counter() - start) * 1e3, 3)
    if stats_path is not None:
        Path(stats_path).write_text(json.dumps(stats, indent=2, allow_nan=False))
    return stats


def render_previews(bake_dir: Path | str, cameras: list, size: tuple[int, int] = (512, 512),
                    out_pngs: list[Path | str | None] | None = None, scene: Scene | None = None,
                    debug: str | None = None, exposure: float | None = None,
                    gpu: GpuContext | None = None) -> list[dict]:
    """`render_preview` for several cameras with one context and one upload of the scene and the
    probes (what a bake with K cameras wants). out_pngs: one path (or None) per camera. Returns
    one stats dict per camera; total_ms of each counts the shared set-up once, in the first."""
    start = time.perf_counter()
    _check_exposure(exposure)
    bake_dir = Path(bake_dir)
    out_pngs = list(out_pngs) if out_pngs is not None else [None] * len(cameras)
    if len(out_pngs) != len(cameras):
        raise ValueError("give one output path (or None) per camera")
    width, height = int(size[0]), int(size[1])
    if scene is None:
        scene = load_preview_scene(bake_dir)
    chosen = []
    for camera in cameras:
        if camera is None:
            camera = scene_cameras(scene)[0] if scene.cameras else default_camera(scene.bounds, aspect=width / height)
        chosen.append(validate_camera(camera))
    bake = load_bake(bake_dir)
    owner = gpu is None
    if owner:
        gpu = GpuContext()
    results = []
    try:
        renderer = PreviewRenderer(gpu, scene, bake)
        try:
            for camera, out_png in zip(chosen, out_pngs, strict=True):
                frame = renderer.render(camera, (width, height), debug)
                stats, _ = _frame_stats(frame, renderer, camera, (width, height),
                                        None if out_png is None else Path(out_png), debug, exposure)
                stats["total_ms"] = round((time.perf_counter() - start) * 1e3, 3)
                start = time.perf_counter()
                results.append(stats)
        finally:
            renderer.release()
    finally:
        if owner:
            gpu.release()
    return results
