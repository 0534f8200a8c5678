"""The exports against their consumers, and the viewer's time to first render.

    python -m bench.viewer_exports      -> bench/results/viewer_exports.json

1. Exports of a bake of tests/scenes.py's Cornell room (an axis-aligned 6x5x6 volume and a rotated
   one), each read back by its consumer:
   - threejs: three.js's own LightProbeGrid (the pinned `three`, WebGLRenderer in Debian's headless
     chromium, tests/js/threejs_grid_sample.mjs) at 2000 random points and normals against our
     plain trilinear irradiance (`renderer.exports.common.trilinear_irradiance`, no backface /
     visibility / confidence weights, the same clamping): max and mean relative difference (by the
     mean irradiance); and what our full weights change (`sample_volume_irradiance` against the plain
     trilinear value at the same points);
   - bevy: the KTX2 files re-read by ktx-parse, RGB9E5 decoded, against the float ambient cubes
     (largest error relative to each texel's brightest channel), and the ambient cube's own
     approximation of the L2 irradiance over 256 normals per probe (HL2's basis is coarser than L2);
   - gltf: the Khronos glTF-Validator's error / warning counts on probes.gltf.
2. Time to first render of the page on godot_zdm2 (58,772 triangles, $PROBEBAKE_SCENES): a real
   `probebake serve`, headless chromium (SwiftShader, CPU), upload then 3 reloads.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
JS = ROOT / "tests" / "js"
VOLUMES = [
    {"name": "room", "min": [-0.9, 0.1, -0.9], "max": [0.9, 1.9, 0.9], "resolution": [6, 5, 6]},
    {"name": "tilted", "center": [0.2, 1.0, 0.1], "half_extents": [0.5, 0.4, 0.5],
     "rotation": [0, 0.3826834, 0, 0.9238795], "resolution": [3, 2, 3]},
]


def node(script: str, *args, timeout: float = 900) -> dict:
    proc = subprocess.run(["node", str(JS / script), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"{script}: {proc.stderr[-3000:]}")
    return json.loads(proc.stdout)


def exports_roundtrip(work: Path) -> dict:
    sys.path.insert(0, str(ROOT))
    from renderer.bake import bake_scene
    from renderer.exports import export_bake
    from renderer.exports.bevy import ambient_cube, decode_rgb9e5
    from renderer.exports.common import engine_sh, trilinear_irradiance
    from renderer.sampling import load_bake, sample_volume_irradiance
    from renderer.sh import fibonacci_sphere, sh_irradiance
    from tests import scenes

    bake_dir = work / "bake"
    t = time.perf_counter()
    bake_scene(scenes.cornell_room(), VOLUMES, bake_dir, preset="draft")
    bake_s = time.perf_counter() - t
    bake = load_bake(bake_dir)
    out: dict = {"scene": "tests.scenes.cornell_room", "volumes": VOLUMES, "bake_s": round(bake_s, 3)}

    timings = {}
    for fmt in ("threejs", "bevy", "gltf"):
        t = time.perf_counter()
        export_bake(bake_dir, fmt, work / fmt)
        timings[fmt] = round(time.perf_counter() - t, 4)
    out["export_s"] = timings

    # three.js
    vol = bake.volumes[0]
    rng = np.random.default_rng(7)
    count = 2000
    points = rng.uniform(vol.center - vol.half_extents * 1.2, vol.center + vol.half_extents * 1.2, (count, 3))
    normals = rng.normal(size=(count, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    query = work / "query.json"
    query.write_text(json.dumps({"volume": 0, "points": points.tolist(), "normals": normals.tolist()}))
    t = time.perf_counter()
    three = node("threejs_grid_sample.mjs", work / "threejs", query)
    browser_s = time.perf_counter() - t
    got = np.array(three["irradiance"])
    plain = trilinear_irradiance(vol, points + normals * vol.cell_size * 0.5, normals)
    level = float(plain.mean())
    rel = np.abs(got - plain).max(axis=1) / level
    # what our own sampler gives at the same surface points (its own biases and weights)
    ours, _ = sample_volume_irradiance(bake, 0, points, normals)
    ours = np.maximum(ours, 0.0)
    full = np.abs(ours - plain).max(axis=1) / level
    out["threejs"] = {"points": count, "webgl_renderer": three["renderer"], "max_rel": float(rel.max()),
                      "mean_rel": float(rel.mean()), "browser_run_s": round(browser_s, 2),
                      "full_weights_vs_plain_mean_rel": float(full.mean()),
                      "full_weights_vs_plain_max_rel": float(full.max()),
                      "skipped_volumes": json.loads((work / "threejs" / "lightprobegrid.json").read_text())["skipped"],
                      "relative_to": "mean plain trilinear irradiance over the points"}

    # Bevy
    meta = json.loads((work / "bevy" / "bevy.json").read_text())
    worst, fit = 0.0, []
    dirs = fibonacci_sphere(256)
    for entry in meta["volumes"]:
        v = bake.volumes[entry["volume"]]
        nx, ny, nz = (int(k) for k in v.resolution)
        doc = node("read_ktx2.mjs", work / "bevy" / entry["file"])
        texels = decode_rgb9e5(np.frombuffer(base64.b64decode(doc["levels"][0]["data"]), "<u4"))
        texels = texels.reshape(3 * nz, 2 * ny, nx, 3)
        cube = ambient_cube(v)
        for axis in range(3):
            for sign in range(2):
                want = cube[:, :, :, 2 * axis + sign]
                got_t = texels[axis * nz:(axis + 1) * nz, sign * ny:(sign + 1) * ny]
                scale = np.maximum(want.max(axis=-1, keepdims=True), 1e-30)
                worst = max(worst, float((np.abs(got_t - want) / scale).max()))
        # the ambient cube's approximation of L2 irradiance: E(n)/pi ~ sum n_i^2 C(sign n_i)
        e = sh_irradiance(engine_sh(v), dirs) / np.pi                     # (P, K, 3)
        c = cube.reshape(-1, 6, 3)
        pick = np.where(dirs < 0, 1, 0)                                  # (K, 3) +axis 0, -axis 1
        approx = sum((dirs[:, a] ** 2)[None, :, None] * c[:, 2 * a + pick[:, a]] for a in range(3))
        e = np.maximum(e, 0)
        fit.append(float(np.sqrt(np.mean((approx - e) ** 2)) / max(float(e.mean()), 1e-30)))
    out["bevy"] = {"volumes": len(meta["volumes"]), "rgb9e5_max_rel": worst, "ambient_cube_vs_l2_rel_rms": fit,
                   "example_file": None}
    scenes_dir = os.environ.get("PROBEBAKE_SCENES")
    example = Path(scenes_dir or "/nonexistent") / "bevy_irradiance_volume_example" / "Example.vxgi.ktx2"
    if example.is_file():
        doc = node("read_ktx2.mjs", example)
        values = decode_rgb9e5(np.frombuffer(base64.b64decode(doc["levels"][0]["data"]), "<u4"))
        out["bevy"]["example_file"] = {"vkFormat": doc["vkFormat"], "size": [doc["pixelWidth"], doc["pixelHeight"],
                                       doc["pixelDepth"]], "max_value": float(values.max()),
                                       "same_dfd_as_ours": doc["dataFormatDescriptor"] == node(
                                           "read_ktx2.mjs", work / "bevy" / "v0.ktx2")["dataFormatDescriptor"]}

    # glTF
    report = node("validate_gltf.mjs", work / "gltf" / "probes.gltf")
    out["gltf"] = {"errors": report["issues"]["numErrors"], "warnings": report["issues"]["numWarnings"],
                   "infos": report["issues"]["numInfos"], "validator": report.get("validatorVersion"),
                   "accessors": len(json.loads((work / "gltf" / "probes.gltf").read_text())["accessors"])}
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def first_render(work: Path) -> dict | None:
    import httpx

    scenes_dir = os.environ.get("PROBEBAKE_SCENES")
    scene = Path(scenes_dir or "/nonexistent") / "godot_zdm2" / "zdm2.glb"
    if not scene.is_file():
        return None
    port = _free_port()
    exe = Path(sys.executable).parent / "probebake"
    cmd = [str(exe) if exe.is_file() else "probebake", "serve", "--port", str(port), "--data", str(work / "data"),
           "--log-level", "warning", "--workers", "0"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(base + "/openapi.json", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        r = node("first_render.mjs", base, scene, 3)
    finally:
        proc.terminate()
        proc.wait(30)
    up = r["upload"]
    return {"scene": "godot_zdm2/zdm2.glb", "triangles": 58772, "bytes": scene.stat().st_size,
            "webgl_renderer": r["renderer"],
            "upload_click_to_first_render_s": round((up["firstRender"] - up["clicked"]) / 1000, 3),
            "upload_scene_fetch_to_first_render_s": round((up["firstRender"] - up["sceneRequested"]) / 1000, 3),
            "reload_navigation_to_first_render_s": [round(x["firstRender"] / 1000, 3) for x in r["reloads"]],
            "reload_scene_fetch_to_first_render_s": [round((x["firstRender"] - x["sceneRequested"]) / 1000, 3)
                                                     for x in r["reloads"]],
            "lit_fraction": r["lit_fraction"], "console_errors": r["console_errors"]}


def format_table(data: dict) -> str:
    t, b, g = data["exports"]["threejs"], data["exports"]["bevy"], data["exports"]["gltf"]
    lines = ["| check | result |", "|---|---|",
             f"| three.js LightProbeGrid in Chromium vs our plain trilinear, {t['points']} random points | "
             f"max {t['max_rel']:.1e}, mean {t['mean_rel']:.1e} (relative to the mean irradiance) |",
             f"| our full weights (backface, visibility, confidence) vs plain trilinear, same points | "
             f"mean {100 * t['full_weights_vs_plain_mean_rel']:.1f}%, "
             f"max {100 * t['full_weights_vs_plain_max_rel']:.0f}% |",
             f"| Bevy KTX2 re-read by ktx-parse, RGB9E5 vs float ambient cubes | max {b['rgb9e5_max_rel']:.1e} "
             f"of each texel's brightest channel |",
             f"| Bevy ambient cube vs L2 irradiance, 256 normals per probe | "
             f"{', '.join(f'{100 * x:.1f}%' for x in b['ambient_cube_vs_l2_rel_rms'])} RMS (per volume) |"]
    if b.get("example_file"):
        e = b["example_file"]
        lines.append(f"| Bevy's Example.vxgi.ktx2 read by the same reader | vkFormat {e['vkFormat']}, "
                     f"{'x'.join(map(str, e['size']))}, same data format descriptor as ours: {e['same_dfd_as_ours']} |")
    lines.append(f"| glTF-Validator {g['validator']} on probes.gltf ({g['accessors']} accessors) | "
                 f"{g['errors']} errors, {g['warnings']} warnings |")
    f = data.get("first_render")
    if f:
        lines.append(f"| page: time to first render, {f['scene']} ({f['triangles']:,} triangles, "
                     f"{f['bytes'] / 1e6:.1f} MB), headless Chromium on the CPU | upload click to first frame "
                     f"{f['upload_click_to_first_render_s']:.2f} s; reload to first frame "
                     f"{', '.join(f'{x:.2f}' for x in f['reload_navigation_to_first_render_s'])} s |")
    return "\n".join(lines)


def main() -> int:
    work = Path(tempfile.mkdtemp(prefix="viewer_exports_"))
    try:
        data = {**provenance(), "exports": exports_roundtrip(work), "first_render": first_render(work)}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "viewer_exports.json").write_text(json.dumps(data, indent=2))
    print(format_table(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
