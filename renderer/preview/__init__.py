"""Preview images of a scene lit by its baked probes (DESIGN.md step 7): the public facade.

`render_preview` / `render_previews` draw a bake's preview for one or several cameras and
write PNG (tonemapped) and OpenEXR (linear) files; `render_bake_previews` writes every view of
every camera into a bake folder. The parts, one job each:

- camera.py: CAMERA.json validation, default / glTF cameras, view and projection matrices;
- scene_file.py: `scene.npz`, the scene as the preview needs it, in a bake folder;
- scene_buffers.py: the scene packed into the G-buffer and shadow-ray buffers (numpy);
- volume_grid.py: the volume acceleration grid and its numpy twin;
- probe_spheres.py: the probe-sphere debug views' mesh and records;
- renderer.py: the GL passes (`PreviewRenderer`, `PreviewFrame`);
- views.py: lit / indirect / irradiance / probes / state / weights, HDR and 8-bit;
- tonemap.py: exposure, ACES fitted, sRGB;
- image_files.py: PNG and EXR files.

Tonemap: exposure (auto by default: key 0.18 over the log-average luminance of the surface
pixels; or a given linear multiplier), then the ACES filmic curve as fitted by Stephen Hill
(BakingLab's "ACES fitted"), then the sRGB transfer function, 8-bit PNG.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..cancel import checkpoint
from ..environment import camera_view_directions, load_bake_environment
from ..gpu import GpuContext
from ..sampling import load_bake
from ..scene_types import Scene
from .camera import default_camera, look_at, perspective, scene_cameras, validate_camera
from .image_files import read_exr, write_exr, write_png
from .renderer import DEBUG_VIEWS, PreviewFrame, PreviewRenderer
from .scene_file import PREVIEW_SCENE_FILE, PREVIEW_SCENE_VERSION, load_preview_scene, save_preview_scene
from .tonemap import TONEMAP, aces_fitted, auto_exposure, linear_to_srgb, luminance, tonemap
from .views import (
    IMAGE_FORMATS,
    VIEWS,
    check_view,
    compose_image,
    debug_mode,
    preview_file_name,
    view_auto_exposure,
    view_hdr,
)
from .volume_grid import MAX_CANDIDATES, VolumeGrid, build_volume_grid, select_candidates_from_grid

__all__ = [
    "BAKE_HDR_VIEWS", "DEBUG_VIEWS", "IMAGE_FORMATS", "MAX_CANDIDATES", "PREVIEW_SCENE_FILE", "PREVIEW_SCENE_VERSION",
    "TONEMAP",
    "VIEWS", "PreviewFrame", "PreviewRenderer", "VolumeGrid", "aces_fitted", "auto_exposure", "build_volume_grid",
    "check_view", "compose_image", "debug_mode", "default_camera", "linear_to_srgb", "load_preview_scene",
    "look_at", "luminance", "perspective", "preview_file_name", "read_exr", "render_bake_previews",
    "render_preview", "render_previews", "save_preview_scene", "scene_cameras", "select_candidates_from_grid",
    "tonemap", "validate_camera", "view_auto_exposure", "view_hdr", "write_exr", "write_png",
]

BAKE_HDR_VIEWS = ("lit",)   # views a bake also writes as EXR (render_bake_previews)

# one output of a camera: (view, PNG path or None, EXR path or None)
_Output = tuple[str, Path | None, Path | None]


def _check_exposure(exposure) -> None:
    if exposure is not None and not (isinstance(exposure, int | float) and not isinstance(exposure, bool)
                                     and math.isfinite(exposure) and exposure > 0):
        raise ValueError(f"exposure must be a positive number, got {exposure!r}")


def _resolve_view(view: str | None, debug: str | None) -> str:
    """The view asked for by `view` or by the older `debug` argument (None / "none" = "lit")."""
    if debug not in (None, "none"):
        if debug not in DEBUG_VIEWS:
            raise ValueError(f"debug must be one of {', '.join(DEBUG_VIEWS)} (or None), got {debug!r}")
        if view not in (None, debug):
            raise ValueError(f"debug={debug!r} and view={view!r} disagree: give one")
        return debug
    return check_view("lit" if view is None else view)


def _write_outputs(frame: PreviewFrame, view: str, exposure: float | None, png: Path | None,
                   exr: Path | None) -> float:
    """Write one view's PNG and EXR (either may be None); returns the exposure used."""
    used = exposure if exposure is not None else view_auto_exposure(frame, view)
    if png is not None:
        write_png(png, compose_image(frame, used, view))
    if exr is not None:
        write_exr(exr, view_hdr(frame, view))
    return float(used)


def _render_cameras(bake_dir: Path | str, cameras: list, size: tuple[int, int], outputs: list[list[_Output]],
                    scene: Scene | None, exposure: float | None, gpu: GpuContext | None) -> list[dict]:
    """Upload once, then per camera render one frame per debug pass its outputs need and write
    them. Returns one stats dict per camera, about its first output (plus "views" when several)."""
    start = time.perf_counter()
    _check_exposure(exposure)
    bake_dir = Path(bake_dir)
    width, height = int(size[0]), int(size[1])
    if scene is None:
        scene = load_preview_scene(bake_dir)
    chosen = []
    for camera in cameras:
        if camera is None:
            camera = scene_cameras(scene)[0] if scene.cameras else default_camera(scene.bounds, aspect=width / height)
        chosen.append(validate_camera(camera))
    bake = load_bake(bake_dir)
    sky = load_bake_environment(bake_dir, bake.manifest)
    owner = gpu is None
    context = GpuContext() if gpu is None else gpu
    results = []
    try:
        checkpoint()
        renderer = PreviewRenderer(context, scene, bake)
        checkpoint()
        try:
            for camera, outs in zip(chosen, outputs, strict=True):
                checkpoint()
                frames = renderer.render_modes(camera, (width, height), sorted(
                    {debug_mode(view) for view, _, _ in outs}, key=str))
                if sky is not None and None in frames:   # the bake's sky behind openings (issue 11)
                    f = frames[None]
                    behind = ~f.mask
                    f.radiance[behind] = sky.radiance(
                        camera_view_directions(camera, width, height)[behind]).astype(np.float32)
                written: dict[str, dict] = {}
                for view, png, exr in outs:
                    checkpoint()
                    mode = debug_mode(view)
                    used = _write_outputs(frames[mode], view, exposure, png, exr)
                    written[view] = {"png": png.name if png else None, "exr": exr.name if exr else None,
                                     "exposure": used}
                first_view, first_png, first_exr = outs[0]
                frame = frames[debug_mode(first_view)]
                stats = {"file": first_png.name if first_png else None,
                         "hdr_file": first_exr.name if first_exr else None, "view": first_view,
                         "size": [width, height], "gbuffer_ms": round(frame.gbuffer_ms, 3),
                         "lighting_ms": round(frame.lighting_ms, 3), "timing": frame.timing,
                         "exposure": written[first_view]["exposure"],
                         "exposure_mode": "auto" if exposure is None else "fixed", "tonemap": TONEMAP,
                         "debug": debug_mode(first_view), "camera": camera, "volumes": len(renderer.volumes),
                         "grid": renderer.grid.stats}
                if len(outs) > 1:
                    stats["views"] = written
                stats["total_ms"] = round((time.perf_counter() - start) * 1e3, 3)
                start = time.perf_counter()
                results.append(stats)
        finally:
            renderer.release()
    finally:
        if owner:
            context.release()
    return results


def _optional_path(path: Path | str | None) -> Path | None:
    return None if path is None else Path(path)


def render_preview(bake_dir: Path | str, camera=None, size: tuple[int, int] = (512, 512),
                   out_png: Path | str | None = None, stats_path: Path | str | None = None, scene: Scene | None = None,
                   debug: str | None = None, exposure: float | None = None, gpu: GpuContext | None = None,
                   view: str | None = None, out_hdr: Path | str | None = None) -> dict:
    """Render a bake's preview. camera: a CAMERA.json dict, a scene_types.Camera, or None (the
    scene's first glTF camera, else `default_camera` framing the scene). scene: the baked Scene
    (else the bake's scene.npz). view: one of VIEWS (default "lit"; `debug` "probes", "state"
    or "weights" is the older spelling). exposure: linear multiplier (None: auto). gpu: a
    GpuContext to use (else one is made and released). Writes out_png (tonemapped sRGB),
    out_hdr (linear float32 RGB OpenEXR) and stats_path (JSON) when given; returns the stats
    dict (gbuffer_ms, lighting_ms, total_ms, timing, size, file, hdr_file, view, exposure,
    tonemap, camera, volumes, grid)."""
    start = time.perf_counter()
    _check_exposure(exposure)
    chosen = _resolve_view(view, debug)
    stats = _render_cameras(bake_dir, [camera], size, [[(chosen, _optional_path(out_png), _optional_path(out_hdr))]],
                            scene, exposure, gpu)[0]
    stats["total_ms"] = round((time.perf_counter() - start) * 1e3, 3)
    if stats_path is not None:
        Path(stats_path).write_text(json.dumps(stats, indent=2, allow_nan=False))
    return stats


def render_previews(bake_dir: Path | str, cameras: list, size: tuple[int, int] = (512, 512),
                    out_pngs: Sequence[Path | str | None] | None = None, scene: Scene | None = None,
                    debug: str | None = None, exposure: float | None = None, gpu: GpuContext | None = None,
                    view: str | None = None, out_hdrs: Sequence[Path | str | None] | None = None) -> list[dict]:
    """`render_preview` for several cameras with one context and one upload of the scene and the
    probes (what a bake with K cameras wants). out_pngs, out_hdrs: one path (or None) per
    camera. Returns one stats dict per camera; total_ms of each counts the shared set-up once,
    in the first."""
    chosen = _resolve_view(view, debug)
    pngs = list(out_pngs) if out_pngs is not None else [None] * len(cameras)
    hdrs = list(out_hdrs) if out_hdrs is not None else [None] * len(cameras)
    if len(pngs) != len(cameras) or len(hdrs) != len(cameras):
        raise ValueError("give one output path (or None) per camera")
    outputs: list[list[tuple[str, Path | None, Path | None]]] = [
        [(chosen, _optional_path(p), _optional_path(h))] for p, h in zip(pngs, hdrs, strict=True)]
    return _render_cameras(bake_dir, cameras, size, outputs, scene, exposure, gpu)


def render_bake_previews(bake_dir: Path | str, cameras: list, size: tuple[int, int] = (512, 512),
                         scene: Scene | None = None, views: Sequence[str] = VIEWS,
                         hdr_views: Sequence[str] = BAKE_HDR_VIEWS, gpu: GpuContext | None = None) -> list[dict]:
    """Write `views` of every camera into the bake folder as PNG, and those also in `hdr_views`
    as EXR, named by `preview_file_name` (preview-K.png / .exr for "lit", preview-K-VIEW.png /
    .exr for the others), with auto exposure. The "lit" view comes first in each camera's stats
    (which list the files under "views"). By default only "lit" is written as EXR: a 512 x 512
    float32 RGB EXR is ~3 MB (float noise barely compresses), six per camera would be ~18 MB."""
    bake_dir = Path(bake_dir)
    ordered = ["lit", *[check_view(v) for v in views if v != "lit"]]
    hdr = {check_view(v) for v in hdr_views}
    outputs: list[list[tuple[str, Path | None, Path | None]]] = [[(v, bake_dir / preview_file_name(k, v, "png"),
                 bake_dir / preview_file_name(k, v, "exr") if v in hdr else None)
                for v in ordered] for k in range(len(cameras))]
    return _render_cameras(bake_dir, cameras, size, outputs, scene, None, gpu)
