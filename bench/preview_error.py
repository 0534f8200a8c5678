"""Preview against a path-traced image of the same camera (python -m bench.preview_error).

For each scene: bake (default preset, auto volume), render the preview's linear radiance
(renderer.preview.PreviewRenderer), and trace the same pixel-centre camera rays with the
Mitsuba reference (many samples per pixel, diffuse only, everything the preview shows:
emitters, punctual lights' direct light with shadows, all bounces). Both go through the
same exposure (the preview's auto exposure) and tonemap (renderer.preview.tonemap). Metrics:

- image_rel_mse = sum (ours - ref)^2 / sum ref^2 over the tonemapped [0, 1] RGB (DESIGN.md);
- hdr_rel_err = sqrt(sum (ours - ref)^2 / sum ref^2) over the linear radiance (all pixels and
  channels, before any exposure): the HDR relative error;
- mean_flip: NVIDIA's FLIP (flip-evaluator, LDR mode, 67 pixels per degree) between the two
  tonemapped sRGB images, mean over pixels (0 = indistinguishable, 1 = maximal).

Writes bench/results/preview_error.json (rows, the commit and machine) and per scene
bench/results/preview_vs_ref_<scene>.png: ours | path traced | FLIP error map (magma).
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.provenance import provenance
from bench.reference import reference_scene, trace_radiance
from renderer.bake import bake_scene
from renderer.gpu import GpuContext
from renderer.preview import PreviewRenderer, look_at, tonemap, validate_camera
from renderer.sampling import load_bake

RESULTS = Path(__file__).parent / "results"


def camera_rays(camera: dict, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre rays, row 0 at the top: origins, directions (H * W, 3)."""
    view = look_at(camera["eye"], camera["target"], camera["up"])
    right, up, back = view[0, :3], view[1, :3], view[2, :3]
    t = math.tan(math.radians(camera["fov_y"]) / 2)
    x = ((np.arange(width) + 0.5) / width * 2 - 1) * t * width / height
    y = (1 - (np.arange(height) + 0.5) / height * 2) * t
    yy, xx = np.meshgrid(y, x, indexing="ij")
    d = xx[..., None] * right + yy[..., None] * up - back
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.broadcast_to(np.asarray(camera["eye"], float), d.shape).reshape(-1, 3), d.reshape(-1, 3)


def path_traced(scene, camera: dict, width: int, height: int, spp: int) -> np.ndarray:
    """(H, W, 3) mean radiance of `spp` paths per pixel centre."""
    ref = reference_scene(scene)
    o, d = camera_rays(camera, width, height)
    acc = np.zeros((len(o), 3))
    for k in range(spp):
        acc += trace_radiance(ref, o.T.copy(), d.T.copy(), seed=1000 + k, max_depth=-1).T
    return (acc / spp).reshape(height, width, 3)


def run_case(name: str, scene, camera: dict, size=(128, 128), spp: int = 256) -> dict:
    width, height = size
    camera = validate_camera(camera)
    with tempfile.TemporaryDirectory() as tmp:
        stats = bake_scene(scene, "auto", tmp, preset="default")
        with GpuContext() as gpu:
            renderer = PreviewRenderer(gpu, scene, load_bake(tmp))
            try:
                t0 = time.perf_counter()
                frame = renderer.render(camera, (width, height), None)
                preview_s = time.perf_counter() - t0
            finally:
                renderer.release()
    t0 = time.perf_counter()
    ref = path_traced(scene, camera, width, height, spp)
    ref_s = time.perf_counter() - t0
    exposure = frame.auto_exposure
    ours8, ref8 = tonemap(frame.radiance, exposure), tonemap(ref.astype(np.float32), exposure)
    a, b = ours8.astype(np.float64) / 255, ref8.astype(np.float64) / 255
    rel_mse = float(((a - b) ** 2).sum() / max((b**2).sum(), 1e-300))
    lin_rel = float(np.abs(frame.radiance.mean() - ref.mean()) / max(ref.mean(), 1e-300))
    flip_map, mean_flip = flip_ldr(ours8, ref8)
    from PIL import Image

    RESULTS.mkdir(exist_ok=True)
    side = np.concatenate([ours8, ref8, flip_map], axis=1)
    Image.fromarray(side, "RGB").save(RESULTS / f"preview_vs_ref_{name}.png")
    return {"scene": name, "size": [width, height], "spp": spp, "image_rel_mse": rel_mse,
            "hdr_rel_err": hdr_rel_err(frame.radiance, ref), "mean_flip": mean_flip,
            "mean_radiance_rel_diff": lin_rel, "exposure": exposure, "preview_seconds": preview_s,
            "reference_seconds": ref_s, "bake_seconds": stats["timings"]["total"],
            "bake_bounces": stats["transport"]["bounces"]}


def hdr_rel_err(ours: np.ndarray, ref: np.ndarray) -> float:
    """sqrt(sum (ours - ref)^2 / sum ref^2) of two (H, W, 3) linear radiance images."""
    d = np.asarray(ours, np.float64) - np.asarray(ref, np.float64)
    return float(np.sqrt((d**2).sum() / max(float((np.asarray(ref, np.float64) ** 2).sum()), 1e-300)))


def flip_ldr(test8: np.ndarray, ref8: np.ndarray) -> tuple[np.ndarray, float]:
    """FLIP of two (H, W, 3) uint8 sRGB images: ((H, W, 3) uint8 magma error map, mean FLIP)."""
    import flip_evaluator

    error_map, mean, _ = flip_evaluator.evaluate(ref8.astype(np.float32) / 255, test8.astype(np.float32) / 255, "LDR")
    return np.round(np.clip(np.asarray(error_map), 0, 1) * 255).astype(np.uint8), float(mean)


def main(argv=None) -> int:
    from tests import scenes as procedural

    cases = [
        ("cornell_room", procedural.cornell_room(),
         {"eye": [0, 1.0, 0.95], "target": [0, 0.9, 0], "up": [0, 1, 0], "fov_y": 70}),
        ("two_rooms", procedural.two_rooms(),
         {"eye": [-1.0, 1.2, 0.9], "target": [-1.0, 0.8, -0.5], "up": [0, 1, 0], "fov_y": 70}),
    ]
    source = provenance()   # before this run rewrites the tracked result files
    rows = []
    for name, scene, camera in cases:
        rows.append(run_case(name, scene, camera))
        print(rows[-1], flush=True)
    (RESULTS / "preview_error.json").write_text(json.dumps({**source, "provenance": source, "rows": rows}, indent=2))
    print(f"\n{'scene':14s} {'image_rel_mse':>13s} {'hdr_rel_err':>11s} {'mean_flip':>9s} {'mean_rel_diff':>13s} "
          f"{'preview_s':>9s} {'reference_s':>11s}")
    for r in rows:
        print(f"{r['scene']:14s} {r['image_rel_mse']:13.2e} {r['hdr_rel_err']:11.4f} {r['mean_flip']:9.4f} "
              f"{r['mean_radiance_rel_diff']:13.4f} {r['preview_seconds']:9.3f} {r['reference_seconds']:11.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
