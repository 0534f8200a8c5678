"""Preview lighting-pass time against the number of volumes covering the same room.

    python -m bench.preview_volumes [--size 512] [--repeats 7] [--quick]

One bake of a closed 8 x 4 x 8 m room (an emissive ceiling panel, four blocks, no punctual
lights, so the pass is the volume lookup plus probe sampling) with one 17 x 9 x 17 probe volume;
the same probes are then written as 8, 64 and 256 volumes tiling the room (neighbours share
their border probes: `split_bake`). For each count the lighting pass (renderer/preview.py, GL
timer query, or glFinish + wall clock on llvmpipe) is timed at --size^2 pixels, the median of
--repeats passes, the counts interleaved round by round so that a slow moment of the machine
hits all of them. Rows:

- `grid`, blend 0: the acceleration grid (what the preview uses), volumes that only abut;
- `grid`, blend 0.25 m: the same with overlapping fades (pixels near a border sample 2-3
  volumes; the extra cost is the blending itself, not the lookup);
- `scan`: the candidates chosen by scanning every volume (the seed's way), for comparison.

Every row also reports the image's difference from the one-volume image (mean and max
relative difference of the linear radiance over surface pixels): time and error side by side.
Prints a table and writes bench/results/preview_volumes.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.provenance import provenance

RESULTS = Path(__file__).resolve().parent / "results"
SOURCE = provenance()   # taken at import: before a run rewrites the tracked result files

ROOM = np.array([[-4.0, 0.0, -4.0], [4.0, 4.0, 4.0]])
VOLUME = np.array([[-3.8, 0.2, -3.8], [3.8, 3.8, 3.8]])
RESOLUTION = (17, 9, 17)
TILINGS = {1: (1, 1, 1), 8: (2, 2, 2), 64: (4, 4, 4), 256: (8, 4, 8)}
CAMERA = {"eye": [3.2, 2.6, 3.4], "target": [-1.5, 0.8, -2.0], "fov_y": 70}


def split_bake(src: Path, dst: Path, tiles: tuple[int, int, int], blend_distance: float = 0.0) -> int:
    """Write the probes of `src`'s volume 0 as tiles[0] x tiles[1] x tiles[2] volumes into `dst`
    (probes.npz, manifest.json, and scene.npz copied). Neighbouring tiles share their border
    probes, so every lattice cell lies in exactly one tile and the trilinear weights agree.
    Returns the number of volumes."""
    dst.mkdir(parents=True, exist_ok=True)
    with np.load(src / "probes.npz") as npz:
        d = {k: npz[k] for k in npz.files}
    res = d["v0_resolution"].astype(np.int64)
    tiles_xyz = np.asarray(tiles, np.int64)
    if ((res - 1) % tiles_xyz).any():
        raise ValueError(f"resolution {res.tolist()} does not split into {tiles_xyz.tolist()} tiles")
    step = (res - 1) // tiles_xyz
    arrays: dict[str, np.ndarray] = {"volume_count": np.array(int(np.prod(tiles_xyz)), np.int64)}

    def grid_of(key: str) -> np.ndarray:
        a = d[key]
        return a.reshape(res[2], res[1], res[0], *a.shape[1:])

    k = 0
    for tz in range(tiles_xyz[2]):
        for ty in range(tiles_xyz[1]):
            for tx in range(tiles_xyz[0]):
                sl = (slice(tz * step[2], tz * step[2] + step[2] + 1), slice(ty * step[1], ty * step[1] + step[1] + 1),
                      slice(tx * step[0], tx * step[0] + step[0] + 1))
                g = grid_of("v0_grid_positions")[sl].reshape(-1, 3)
                arrays[f"v{k}_resolution"] = (step + 1).astype(np.int64)
                arrays[f"v{k}_grid_positions"] = g
                for key in ("positions", "sh", "state", "depth", "depth_sh"):
                    if f"v0_{key}" in d:
                        a = grid_of(f"v0_{key}")[sl]
                        arrays[f"v{k}_{key}"] = a.reshape(-1, *a.shape[3:])
                arrays[f"v{k}_center"] = ((g.min(0) + g.max(0)) / 2).astype(np.float32)
                arrays[f"v{k}_half_extents"] = ((g.max(0) - g.min(0)) / 2).astype(np.float32)
                arrays[f"v{k}_rotation"] = np.array([0, 0, 0, 1], np.float32)
                arrays[f"v{k}_priority"] = np.array(0.0, np.float32)
                arrays[f"v{k}_blend_distance"] = np.array(blend_distance, np.float32)
                k += 1
    np.savez(dst / "probes.npz", **arrays)
    manifest = json.loads((src / "manifest.json").read_text())
    manifest["volumes"] = [{"name": f"tile{i}"} for i in range(k)]
    (dst / "manifest.json").write_text(json.dumps(manifest))
    if (src / "scene.npz").is_file():
        shutil.copy(src / "scene.npz", dst / "scene.npz")
    return k


def room_scene():
    """The benchmark room: closed, inward-facing walls, an emissive ceiling panel, four blocks."""
    from renderer.scene_types import Material
    from tests import scenes

    white = Material("white", base_color=np.full(3, 0.7))
    warm = Material("warm", base_color=np.array([0.75, 0.45, 0.3]))
    light = Material("panel", base_color=np.zeros(3), emissive=np.full(3, 12.0))
    parts = [(scenes.box_triangles(ROOM[0], ROOM[1], inward=True), white)]
    for x, z, h in ((-2.0, -2.0, 1.5), (2.0, -1.5, 0.8), (-1.5, 2.0, 1.0), (1.8, 2.2, 2.2)):
        parts.append((scenes.box_triangles([x - 0.5, 0.0, z - 0.5], [x + 0.5, h, z + 0.5]), warm))
    s = 0.8
    panel = np.array([[-s, 3.999, -s], [s, 3.999, -s], [s, 3.999, s], [-s, 3.999, s]])  # faces -Y
    parts.append((scenes.quad_triangles(panel), light))
    return scenes.make_scene(parts)


def run(size: int = 512, repeats: int = 7, quick: bool = False) -> dict:
    from renderer.bake import bake_scene
    from renderer.gpu import GpuContext
    from renderer.preview import PreviewRenderer, save_preview_scene
    from renderer.sampling import load_bake

    scene = room_scene()
    work = Path(tempfile.mkdtemp(prefix="probebake-preview-bench-"))
    try:
        one = work / "v1"
        t0 = time.perf_counter()
        bake_scene(scene, [{"min": VOLUME[0].tolist(), "max": VOLUME[1].tolist(), "resolution": list(RESOLUTION)}],
                   one, preset="draft")
        save_preview_scene(one, scene)
        bake_seconds = time.perf_counter() - t0
        variants = []   # (label, count, blend, scan_all, folder)
        for count, tiles in TILINGS.items():
            folder = one if count == 1 else work / f"v{count}"
            if count > 1:
                split_bake(one, folder, tiles)
            variants.append(("grid", count, 0.0, False, folder))
        for count, tiles in TILINGS.items():
            if count > 1:
                folder = work / f"v{count}_blend"
                split_bake(one, folder, tiles, blend_distance=0.25)
                variants.append(("grid", count, 0.25, False, folder))
        for count in TILINGS:
            variants.append(("scan", count, 0.0, True, one if count == 1 else work / f"v{count}"))
        rounds = 2 if quick else repeats
        with GpuContext() as gpu:
            renderers = [PreviewRenderer(gpu, scene, load_bake(v[4])) for v in variants]
            times: list[list[float]] = [[] for _ in variants]
            images: list[np.ndarray | None] = [None] * len(variants)
            grids = [r.grid.stats for r in renderers]
            mask = None
            for _ in range(rounds):
                for i, (v, r) in enumerate(zip(variants, renderers, strict=True)):
                    frame = r.render(CAMERA, (size, size), scan_all_volumes=v[3])
                    times[i].append(frame.lighting_ms)
                    images[i] = frame.radiance
                    mask = frame.mask
                    timing = frame.timing
            for r in renderers:
                r.release()
            renderer_name = gpu.renderer
    finally:
        shutil.rmtree(work, ignore_errors=True)

    reference = images[0][mask].astype(np.float64)
    base_ms = float(np.median(times[0]))
    rows = []
    for i, (label, count, blend, _, _) in enumerate(variants):
        img = images[i][mask].astype(np.float64)
        rel = np.abs(img - reference).max(axis=1) / np.maximum(reference.max(axis=1), 1e-6)
        ms = float(np.median(times[i]))
        rows.append({"lookup": label, "volumes": count, "blend_distance": blend, "lighting_ms": round(ms, 3),
                     "ratio_to_1": round(ms / base_ms, 3), "lighting_ms_all": [round(t, 3) for t in times[i]],
                     "image_rel_diff_mean": float(rel.mean()), "image_rel_diff_max": float(rel.max()),
                     "grid": grids[i] if label == "grid" else None})
    result = {"benchmark": "preview_volumes", "size": [size, size], "repeats": rounds, "timing": timing,
              "gl_renderer": renderer_name, "machine": platform.machine(), "bake_seconds": round(bake_seconds, 2),
              "room": ROOM.tolist(), "resolution": list(RESOLUTION), "camera": CAMERA,
              "target": "64 volumes <= 1.1 x one volume (grid, blend 0)", "rows": rows}
    g64 = next(r for r in rows if r["lookup"] == "grid" and r["volumes"] == 64 and r["blend_distance"] == 0)
    result["target_met"] = bool(g64["ratio_to_1"] <= 1.1)
    return result


def print_table(result: dict) -> None:
    print(f"preview lighting pass, {result['size'][0]}x{result['size'][1]}, {result['gl_renderer']} "
          f"({result['timing']}, median of {result['repeats']})")
    print(f"{'lookup':<6} {'volumes':>7} {'blend m':>7} {'ms':>9} {'x one':>6} {'img diff mean':>13} "
          f"{'img diff max':>12}")
    for r in result["rows"]:
        print(f"{r['lookup']:<6} {r['volumes']:>7} {r['blend_distance']:>7.2f} {r['lighting_ms']:>9.2f} "
              f"{r['ratio_to_1']:>6.3f} {r['image_rel_diff_mean']:>13.2e} {r['image_rel_diff_max']:>12.2e}")
    print(f"target {result['target']}: {'met' if result['target_met'] else 'NOT met'}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--quick", action="store_true", help="two rounds only")
    parser.add_argument("--out", type=Path, default=RESULTS / "preview_volumes.json")
    args = parser.parse_args(argv)
    result = run(args.size, args.repeats, args.quick)
    print_table(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({**SOURCE, **result}, indent=2))
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
