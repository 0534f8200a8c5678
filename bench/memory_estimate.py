"""The memory estimate (renderer/memory.py) against real peak RSS, bake by bake.

Each case bakes in a fresh process (its VmHWM is that bake's own peak; ru_maxrss would carry the parent's) and records
the measured peak RSS, the worker-side estimate (with the surface cache's real size, from
stats.json's `memory_estimate_bytes`), the service-side estimate (before the bake: the
cache's size bounded by `cache_max_points`), their ratios to the measured peak, and the
seconds. `python -m bench.memory_estimate` writes bench/results/memory_estimate.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from bench.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
SOURCE = provenance()

CASES = [
    # name, scene (procedural name or shared file), volumes, preset, settings
    ("cornell 8x6x8 draft", "cornell_room", [8, 6, 8], "draft", {}),
    ("cornell 8x6x8 default", "cornell_room", [8, 6, 8], "default", {}),
    ("cornell gather_rays 1024", "cornell_room", [8, 6, 8], "default", {"gather_rays": 1024}),
    ("cornell 60x30x60 draft (108k probes)", "cornell_room", [60, 30, 60], "draft", {}),
    ("cornell depth 64, batch 512", "cornell_room", [12, 9, 12], "draft",
     {"depth_resolution": 64, "batch_probes": 512, "cube_resolution": 64}),
    ("furnished house classify_rays 1024", "furnished_house", [24, 8, 24], "draft", {"classify_rays": 1024}),
    ("godot_zdm2 auto default", "godot_zdm2/zdm2.glb", "auto", "default", {}),
]

CHILD = r"""
import json, sys, tempfile
from pathlib import Path
spec = json.loads(sys.argv[1])
from renderer.bake import bake_scene
from renderer.memory import peak_rss_bytes
if spec["scene"].endswith(".glb"):
    from renderer.scene import load_scene
    scene = load_scene(Path(spec["scenes_dir"]) / spec["scene"])
else:
    from tests import scenes
    scene = getattr(scenes, spec["scene"])()
lo, hi = scene.bounds
vols = spec["volumes"]
if vols != "auto":
    pad = (hi - lo) * 0.05
    vols = [{"min": (lo + pad).tolist(), "max": (hi - pad).tolist(), "resolution": vols}]
with tempfile.TemporaryDirectory() as out:
    stats = bake_scene(scene, vols, out, preset=spec["preset"], settings=spec["settings"])
probes = sum(v["probe_count"] for v in stats["volumes"])
print(json.dumps({"peak_rss_bytes": peak_rss_bytes(),
                  "estimate_bytes": stats["memory_estimate_bytes"], "probes": probes,
                  "triangles": scene.triangle_count, "cache_points": stats["surface_cache"]["points"]}))
"""


def run_case(name: str, scene: str, volumes, preset: str, settings: dict, scenes_dir: str | None) -> dict | None:
    from renderer.memory import estimate_bake_memory
    from renderer.settings import BakeSettings

    if scene.endswith(".glb") and not (scenes_dir and (Path(scenes_dir) / scene).is_file()):
        print(f"  {name}: skipped ({scene} not found; set PROBEBAKE_SCENES)")
        return None
    spec = {"scene": scene, "volumes": volumes, "preset": preset, "settings": settings, "scenes_dir": scenes_dir}
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(spec)], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    seconds = time.perf_counter() - t0
    got = json.loads(out.stdout.strip().splitlines()[-1])
    s = BakeSettings.from_preset(preset, settings)
    before = estimate_bake_memory(got["triangles"], got["probes"], s).bytes   # the service's, cache size bounded
    row = {"case": name, "preset": preset, "settings": settings, **got, "service_estimate_bytes": before,
           "estimate_ratio": got["estimate_bytes"] / got["peak_rss_bytes"],
           "service_estimate_ratio": before / got["peak_rss_bytes"], "seconds": round(seconds, 2)}
    print(f"  {name}: peak {got['peak_rss_bytes'] / 2**20:.0f} MiB, estimate {got['estimate_bytes'] / 2**20:.0f} "
          f"MiB ({row['estimate_ratio']:.2f}x), before the bake {before / 2**20:.0f} MiB "
          f"({row['service_estimate_ratio']:.2f}x), {seconds:.1f} s")
    return row


def format_table(data: dict) -> str:
    lines = ["| case | triangles | probes | cache points | peak RSS MiB | estimate MiB (ratio) | "
             "before the bake MiB (ratio) | seconds |", "|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        lines.append(f"| {r['case']} | {r['triangles']:,} | {r['probes']:,} | {r['cache_points']:,} | "
                     f"{r['peak_rss_bytes'] / 2**20:.0f} | {r['estimate_bytes'] / 2**20:.0f} "
                     f"({r['estimate_ratio']:.2f}x) | {r['service_estimate_bytes'] / 2**20:.0f} "
                     f"({r['service_estimate_ratio']:.2f}x) | {r['seconds']:.1f} |")
    under = [r["case"] for r in data["rows"] if r["estimate_ratio"] < 1]
    lines.append("")
    lines.append("Cases whose estimate is under the measured peak: " + (", ".join(under) if under else "none") + ".")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", default="", help="comma-separated substrings of case names (default: all)")
    args = parser.parse_args(argv)
    scenes_dir = os.environ.get("PROBEBAKE_SCENES")
    wanted = [c for c in args.cases.split(",") if c]
    rows = []
    for case in CASES:
        if wanted and not any(w in case[0] for w in wanted):
            continue
        row = run_case(*case, scenes_dir)
        if row is not None:
            rows.append(row)
    data = {**SOURCE, "provenance": SOURCE, "rows": rows}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "memory_estimate.json").write_text(json.dumps(data, indent=1))
    print(format_table(data))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
