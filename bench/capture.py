"""Rasterised against ray-traced cube capture, per scene size (python -m bench.capture).

For each scene (a 52-triangle Cornell-style room, godot_occlusion_room at 64k triangles,
Sponza at 262k) the bench builds the surface cache once, gives its points a fixed radiance
field (albedo x a smooth cosine of the position, so that both material edges and smooth
variation are seen), and captures the same probes with each method at the default face size:
`raster` (ProbeCapture: one instanced draw per batch), `rays` (RayCapture with the bake's ray
caster: Embree here) and `rays_gl` (RayCapture tracing in the compute shader, what a GPU runs).
Every method's SH are scored against a reference capture of the same cache at 4x the face size
(ray-traced, 16x the texels): `sh_rel_err` is each method's own discretisation error, and
`vs_raster` is how far the ray capture is from the rasterised one. Time is ms per probe of
capture + projection after a warm-up batch (uploads timed apart as `setup_s`).

Also records what `capture_method: auto` picks for each scene on this machine. Writes
bench/results/capture.json. Options: --scenes small,64k,262k, --probes N (per scene, scaled
down for large scenes), --resolution R.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from bench.provenance import provenance

RESULTS = Path(__file__).parent / "results"
SOURCE = provenance()   # taken at import: before a run rewrites the tracked result files
SCENES = ("small", "64k", "262k")


def load_bench_scene(name: str):
    """(label, Scene) for 'small', '64k' or '262k'."""
    if name == "small":
        from tests import scenes

        return "cornell_room", scenes.cornell_room()
    root = os.environ.get("PROBEBAKE_SCENES")
    if not root:
        raise SystemExit("PROBEBAKE_SCENES must point at the shared scenes for the 64k and 262k scenes")
    if name == "64k":
        from renderer.scene import load_scene

        return "godot_occlusion_room", load_scene(Path(root) / "godot_occlusion_room" / "room.glb")
    if name == "262k":
        from bench.large_scene import sponza_scene

        return "sponza", sponza_scene(root)
    raise SystemExit(f"unknown scene {name!r}: choose from {', '.join(SCENES)}")


def cache_field(cache, diagonal: float) -> np.ndarray:
    """(M, 3) a fixed radiance per cache point: albedo x (0.6 + 0.4 cos(2 pi k . x / diagonal)); no
    emission (the bake shows emitters analytically, only their texture detail in the capture)."""
    k = np.array([2.0, 3.0, 1.5])
    smooth = 0.6 + 0.4 * np.cos(2 * np.pi * (cache.position @ k) / diagonal)
    return cache.albedo * smooth[:, None]


def probe_positions(tris_local: np.ndarray, count: int, caster, seed: int = 0) -> np.ndarray:
    """(count, 3) random points in the middle 60% of the scene's bounds (local frame) that a bake
    would capture: under 25% of 64 random rays hit a back face (placement's inside test), so
    no probe sits inside a block, where coincident faces (a block's bottom on the floor) make a
    tie that both methods break differently and a bake never captures."""
    pts = tris_local.reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(64, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    kept: list[np.ndarray] = []
    while sum(len(k) for k in kept) < count:
        cand = rng.uniform(lo + 0.2 * (hi - lo), hi - 0.2 * (hi - lo), (4 * count, 3))
        hits = caster.trace(np.repeat(cand, len(dirs), axis=0), np.tile(dirs, (len(cand), 1)), t_min=1e-6)
        back = (hits.hit & hits.back).reshape(len(cand), len(dirs)).mean(axis=1)
        kept.append(cand[back < 0.25])
    return np.concatenate(kept)[:count]


def run_capture(capture, positions: np.ndarray, batch: int) -> tuple[np.ndarray, float]:
    """-> SH (N, 9, 3), ms per probe (capture + projection, after one warm-up batch)."""
    capture.capture(positions[:min(batch, len(positions))])          # compile, first-use costs
    out = []
    start = time.perf_counter()
    for i in range(0, len(positions), batch):
        out.append(capture.capture(positions[i:i + batch])[0])
    ms = (time.perf_counter() - start) * 1e3 / len(positions)
    return np.concatenate(out), ms


def measure(name: str, probes: int, resolution: int, batch: int = 64) -> dict:
    from renderer.capture import ProbeCapture
    from renderer.gpu import GpuContext
    from renderer.ray_capture import RayCapture, choose_capture_method
    from renderer.raycast import EmbreeRayCaster, RayCaster
    from renderer.settings import BakeSettings
    from renderer.transport import build_surface_cache

    label, scene = load_bench_scene(name)
    bounds = scene.bounds
    origin = (bounds[0] + bounds[1]) / 2
    tris = scene.triangles - origin
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    eps = 2e-5 * diagonal
    depth_far = 8.0 * diagonal
    settings = BakeSettings.from_preset("default")
    row: dict = {"scene": label, "triangles": int(scene.triangle_count), "probes": probes,
                 "resolution": resolution, "methods": {}}
    with GpuContext() as gpu:
        row["gl_renderer"] = gpu.renderer
        embree = EmbreeRayCaster(tris)
        positions = probe_positions(tris, probes, embree)
        t0 = time.perf_counter()
        cache = build_surface_cache(scene, tris, settings, diagonal, embree, eps)
        row["cache_points"], row["cache_s"] = cache.size, round(time.perf_counter() - t0, 2)
        field = cache_field(cache, diagonal)
        env = np.zeros(3)

        ref = RayCapture(gpu, tris, cache, 4 * resolution, batch // 4, 8, depth_far, env, embree)
        ref.set_cache_radiance(field, cache.valid)
        reference, _ = run_capture(ref, positions, batch // 4)
        ref_norm = float(np.linalg.norm(reference))

        t0 = time.perf_counter()
        gl_caster = RayCaster(gpu, tris)
        gl_build_s = time.perf_counter() - t0
        makers = {
            "raster": lambda: ProbeCapture(gpu, tris, cache, resolution, batch, 8, depth_far, env),
            "rays": lambda: RayCapture(gpu, tris, cache, resolution, batch, 8, depth_far, env, embree),
            "rays_gl": lambda: RayCapture(gpu, tris, cache, resolution, batch, 8, depth_far, env, gl_caster),
        }
        sh = {}
        for method, make in makers.items():
            t0 = time.perf_counter()
            cap = make()
            cap.set_cache_radiance(field, cache.valid)
            setup = time.perf_counter() - t0 + (gl_build_s if method == "rays_gl" else 0.0)
            sh[method], ms = run_capture(cap, positions, batch)
            row["methods"][method] = {
                "ms_per_probe": round(ms, 3), "setup_s": round(setup, 3),
                "sh_rel_err": float(np.linalg.norm(sh[method] - reference) / ref_norm)}
        raster_norm = float(np.linalg.norm(sh["raster"]))
        for method in ("rays", "rays_gl"):
            row["methods"][method]["vs_raster"] = float(np.linalg.norm(sh[method] - sh["raster"]) / raster_norm)
        row["auto_picks"] = choose_capture_method("auto", gpu.software, embree, scene.triangle_count, resolution)
        gpu.check_error()
    r = row["methods"]
    row["raster_over_rays"] = round(r["raster"]["ms_per_probe"] / r["rays"]["ms_per_probe"], 3)
    faster = "rays" if r["rays"]["ms_per_probe"] < r["raster"]["ms_per_probe"] else "raster"
    row["auto_picked_the_faster"] = row["auto_picks"] == faster
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default=",".join(SCENES))
    parser.add_argument("--probes", type=int, default=128, help="probes on the small scene (64k: /2, 262k: /4)")
    parser.add_argument("--resolution", type=int, default=32)
    parser.add_argument("--out", default=str(RESULTS / "capture.json"))
    args = parser.parse_args(argv)
    rows = []
    for name in args.scenes.split(","):
        probes = {"small": args.probes, "64k": args.probes // 2, "262k": args.probes // 4}.get(name, args.probes)
        row = measure(name, max(probes, 8), args.resolution)
        rows.append(row)
        m = row["methods"]
        print(f"{row['scene']:>22} {row['triangles']:>7} tris  " + "  ".join(
            f"{k}: {v['ms_per_probe']:.2f} ms/probe err {v['sh_rel_err']:.2e}" for k, v in m.items())
            + f"  rays vs raster {m['rays']['vs_raster']:.2e}  auto -> {row['auto_picks']}", flush=True)
    out = {**SOURCE, "bench": "capture", "load_average": list(os.getloadavg()), "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
