"""The probe budget of `--volumes auto`, before and after it fitted the scene.

`python -m bench.auto_budget [--preset default]` bakes every shared scene under
`$PROBEBAKE_SCENES` that has light (and the procedural house, Cornell room and sunlit closed
room) twice in one run: with the old auto (one lattice over the file's bounds,
`renderer.auto_volumes.bounds_volume`, passed as an explicit volume) and with today's `auto`
(a lattice per enclosed space plus the bounds lattice for the rest). Records per scene the
volumes, lattice probes, captured probes, bake seconds and, for the procedural scenes, the share
of captured probes inside the room. Writes bench/results/auto_budget.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.provenance import provenance
from renderer.auto_volumes import bounds_volume
from renderer.bake import bake_scene
from renderer.settings import BakeSettings
from tests import scenes

RESULTS = Path(__file__).resolve().parent / "results"
SHARED = ["bevy_cornell_box/CornellBox.glb", "cornellbox_vinc3r_gltf/cornellBox-2.80-Eevee-gltf.gltf",
          "bevy_pccm_room/PCCMExample.glb", "bevy_mixed_lighting_example/MixedLightingExample.gltf",
          "khronos_LightsPunctualLamp/LightsPunctualLamp.glb", "godot_zdm2/zdm2.glb",
          "godot_occlusion_room/room.glb"]
ROOMS = {"furnished_house": ([0, 0, 0], [6, 3, 5]), "cornell_room": ([-1, 0, -1], [1, 2, 1]),
         "sun_over_closed_room": ([-1, 0, -1], [1, 2, 1])}


def _scenes():
    yield "furnished_house", scenes.furnished_house()
    yield "cornell_room", scenes.cornell_room()
    yield "sun_over_closed_room", scenes.sun_over_closed_room()
    root = os.environ.get("PROBEBAKE_SCENES")
    if not root:
        return
    from renderer.scene import load_scene

    for rel in SHARED:
        path = Path(root) / rel
        if path.exists():
            yield rel.split("/")[0], load_scene(path)


def _one(scene, volumes, preset: str, room) -> dict:
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        stats = bake_scene(scene, volumes, out, preset=preset)
        seconds = time.perf_counter() - t
        with np.load(Path(out) / "probes.npz") as z:
            count = int(z["volume_count"])
            state = np.concatenate([z[f"v{i}_state"] for i in range(count)])
            pos = np.concatenate([z[f"v{i}_positions"] for i in range(count)])
    captured = state <= 1
    row = {"volumes": len(stats["volumes"]), "lattice_probes": int(len(state)), "captured": int(captured.sum()),
           "bake_seconds": round(seconds, 2), "capture_seconds": stats["timings"].get("capture")}
    if room is not None:
        lo, hi = (np.asarray(r, float) for r in room)
        inside = ((pos > lo) & (pos < hi)).all(axis=1) & captured
        row["captured_in_room"] = int(inside.sum())
    return row


def run(preset: str) -> dict:
    s = BakeSettings.from_preset(preset)
    rows = []
    for name, scene in _scenes():
        room = ROOMS.get(name)
        before = _one(scene, [bounds_volume(scene.bounds, s.auto_probes_per_axis)], preset, room)
        after = _one(scene, "auto", preset, room)
        rows.append({"scene": name, "triangles": scene.triangle_count, "before": before, "after": after})
        print(name, before, after, flush=True)
    return {"script": "bench/auto_budget.py", **provenance(), "preset": preset, "rows": rows}


def format_table(result: dict) -> str:
    lines = ["| scene | triangles | before: captured (in room) / bake s "
             "| after: volumes, captured (in room) / bake s |", "|---|---|---|---|"]
    for r in result["rows"]:
        b, a = r["before"], r["after"]

        def room(x):
            return f" ({x['captured_in_room']})" if "captured_in_room" in x else ""
        lines.append(f"| {r['scene']} | {r['triangles']:,} | {b['captured']}{room(b)} / {b['bake_seconds']} | "
                     f"{a['volumes']}, {a['captured']}{room(a)} / {a['bake_seconds']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--out", default=str(RESULTS / "auto_budget.json"))
    args = parser.parse_args(argv)
    result = run(args.preset)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(format_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
