"""Numerical stability: the same probes at any scale and any distance from the world origin (issue 15).

`python -m bench.stability [--quick]` bakes three scenes as they are and transformed (every
position x -> s x + t; point-light intensity x s^2, so irradiance is unchanged; volumes and
receivers mapped by the same transform) and compares each transformed bake with the original:

- `state_flips`: lattice points whose state (valid / relocated / inactive / invalid) differs;
- `sh_rel_max`: max |L - L_ref| over every captured probe, coefficient and channel, over
  max |L_ref| (the issue's target: 1e-3, 2e-3 beyond 1e4 m);
- `irr_rel_max`: max |E - E_ref| over receivers and channels, over max |E_ref|, with E sampled
  by `renderer.sampling.sample_irradiance` (the GPU path, llvmpipe here) at receivers 2 mm off
  the surfaces mapped by the same transform (target 1e-3);
- `position_rel_max`: max |x - x_ref| of the capture points (mapped back), over the smallest cell;
- `nan`: non-finite values in the SH and the sampled irradiance.

Scenes: `room_with_blocks` (tests/scenes.py cornell_room: two blocks on the floor, a panel and a
point light), `two_rooms` (the leak scene), `panel_room` (the Cornell room turned about Y with a
panel of two single-sided faces back to back: the root cause of godot_zdm2's difference, small),
and godot_zdm2 (58,772 triangles, from $PROBEBAKE_SCENES) with a point light added
(godot_occlusion_room when zdm2 is missing). Sweep:
scale 1e-4..1e5 at the origin, offsets up to 1e5 m at scale 1, and scale 1e3 at 1e5 m.

Writes bench/results/stability.json (bench/provenance.py header) and prints a table.
tests/test_scale_offset.py runs a small case of each kind through the same functions.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.provenance import provenance
from renderer.bake import bake_scene
from renderer.sampling import sample_irradiance
from renderer.scene_types import Light, Scene
from tests import scenes

RESULTS = Path(__file__).resolve().parent / "results"
OFFSET = 0.002   # receivers sit this far off their surface (in the untransformed scene's metres)

SCALES = [1e-4, 1e-3, 1e-2, 1e2, 1e3, 1e4, 1e5]
OFFSETS = [(1e2, -30.0, 70.0), (1e3, -3e2, 7e2), (8e3, -2e3, 6e3), (1e4, -3e3, 7e3), (3e4, -1e4, 2e4),
           (1e5, -3e4, 7e4)]
COMBINED = [(1e3, (1e5, -3e4, 7e4)), (1e-3, (1e2, -30.0, 70.0))]


@dataclass
class Case:
    """A scene, its volume specs (world, untransformed), receivers (points, normals) and settings."""

    name: str
    scene: Scene
    volumes: list[dict]
    receivers: tuple[np.ndarray, np.ndarray]
    settings: dict = field(default_factory=dict)
    preset: str = "draft"


def transform(scene: Scene, scale: float, offset) -> Scene:
    """scene with x -> scale x + offset; point and spot intensities x scale^2 (same irradiance)."""
    out = scenes.transform_scene(scene, scale=scale, translation=offset)
    out.lights = [Light(li.kind, li.color, li.intensity * (scale * scale if li.kind != "directional" else 1.0),
                        li.position, li.direction, li.range, li.inner_cone, li.outer_cone) for li in out.lights]
    return out


def transform_volume(vol: dict, scale: float, offset) -> dict:
    t = np.asarray(offset, float)
    out = dict(vol)
    if "min" in vol:
        out["min"] = (np.asarray(vol["min"], float) * scale + t).tolist()
        out["max"] = (np.asarray(vol["max"], float) * scale + t).tolist()
    else:
        out["center"] = (np.asarray(vol["center"], float) * scale + t).tolist()
        out["half_extents"] = (np.asarray(vol["half_extents"], float) * scale).tolist()
    if "spacing" in vol:
        out["spacing"] = float(vol["spacing"]) * scale
    if "blend_distance" in vol:
        out["blend_distance"] = float(vol["blend_distance"]) * scale
    return out


def bake_case(case: Case, scale: float, offset, out_dir: Path) -> dict:
    """Bake the case transformed; -> {"states": [(N,)...], "sh": [...], "positions": [...] (mapped back),
    "cell": [min cell per volume], "irradiance": (R, 3), "seconds": float}."""
    t = np.asarray(offset, float)
    scene = transform(case.scene, scale, t)
    vols = [transform_volume(v, scale, t) for v in case.volumes]
    start = time.perf_counter()
    bake_scene(scene, vols, out_dir, preset=case.preset, settings=case.settings)
    seconds = time.perf_counter() - start
    data = np.load(out_dir / "probes.npz")
    count = int(data["volume_count"])
    pts, nrm = case.receivers
    irr = sample_irradiance(out_dir, pts * scale + t, nrm)
    return {"states": [data[f"v{i}_state"] for i in range(count)],
            "sh": [data[f"v{i}_sh"].astype(np.float64) for i in range(count)],
            "positions": [(data[f"v{i}_positions"].astype(np.float64) - t) / scale for i in range(count)],
            "cell": [float((2 * data[f"v{i}_half_extents"] / np.maximum(data[f"v{i}_resolution"] - 1, 1)).min()
                           ) / scale for i in range(count)],
            "irradiance": irr, "seconds": seconds}


def compare(ref: dict, got: dict) -> dict:
    """The figures of one transformed bake against the original (see the module note)."""
    flips, sh_num, sh_den, pos = 0, 0.0, 0.0, 0.0
    flipped = []
    nan = 0
    for v, (a, b) in enumerate(zip(ref["states"], got["states"], strict=True)):
        diff = np.nonzero(a != b)[0]
        flips += len(diff)
        flipped += [{"volume": v, "probe": int(i), "ref": int(a[i]), "got": int(b[i])} for i in diff]
        nan += int((~np.isfinite(got["sh"][v])).sum())
        keep = (a <= 1) & (b <= 1)
        if keep.any():
            sh_num = max(sh_num, float(np.abs(got["sh"][v][keep] - ref["sh"][v][keep]).max()))
            sh_den = max(sh_den, float(np.abs(ref["sh"][v][keep]).max()))
            d = np.linalg.norm(got["positions"][v][keep] - ref["positions"][v][keep], axis=1).max()
            pos = max(pos, float(d) / ref["cell"][v])
    e_ref, e = ref["irradiance"], got["irradiance"]
    nan += int((~np.isfinite(e)).sum())
    irr = float(np.abs(e - e_ref).max() / max(float(np.abs(e_ref).max()), 1e-300))
    return {"state_flips": flips, "flipped": flipped[:20], "sh_rel_max": sh_num / max(sh_den, 1e-300),
            "irr_rel_max": irr, "position_rel_max": pos, "nan": nan}


# ------------------------------------------------------------------------------------ the cases

def _grid_receivers(lo, hi, axis: int, value: float, normal, n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """n x n points on the plane coordinate[axis] = value (+ OFFSET along normal) over lo..hi."""
    others = [k for k in range(3) if k != axis]
    a, b = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n), indexing="ij")
    p = np.zeros((n * n, 3))
    p[:, axis] = value
    p[:, others[0]], p[:, others[1]] = a.ravel(), b.ravel()
    nrm = np.broadcast_to(np.asarray(normal, float), p.shape).copy()
    return p + OFFSET * nrm, nrm


def _stack(parts):
    return np.concatenate([p for p, _ in parts]), np.concatenate([n for _, n in parts])


def room_with_blocks_case(resolution=(4, 3, 4)) -> Case:
    """cornell_room (blocks standing on the floor, panel, point light) with a 4 x 3 x 4 lattice whose
    bottom row (0.2 m above the floor) puts a point inside the low block, which before the fix was
    relocated at scale 1 and invalid at 1e-3 and 1e3 (the block's bottom and the floor coincide)."""
    receivers = _stack([
        _grid_receivers((-0.9, -0.9), (0.9, 0.9), 1, 0.0, (0, 1, 0)),        # floor (also under the blocks)
        _grid_receivers((-0.9, -0.9), (0.9, 0.9), 1, 2.0, (0, -1, 0)),       # ceiling
        _grid_receivers((0.1, -0.9), (1.9, 0.9), 0, -1.0, (1, 0, 0)),        # red wall
        _grid_receivers((-0.9, 0.1), (0.9, 1.9), 2, 1.0, (0, 0, -1)),        # back wall
        _grid_receivers((0.2, 0.15), (0.6, 0.55), 1, 0.6, (0, 1, 0), 3),     # the low block's top
    ])
    return Case("room_with_blocks", scenes.cornell_room(),
                [{"min": [-0.6, 0.2, -0.96], "max": [0.93, 1.74, 0.94], "resolution": list(resolution)}], receivers)


def two_rooms_case(resolution=(6, 3, 3)) -> Case:
    """two_rooms (2 cm wall, the left room lit) with one lattice over both rooms."""
    receivers = _stack([
        _grid_receivers((-1.9, -0.9), (-0.1, 0.9), 1, 0.0, (0, 1, 0)),       # lit floor
        _grid_receivers((0.1, -0.9), (1.9, 0.9), 1, 0.0, (0, 1, 0)),         # dark floor
        _grid_receivers((0.1, -0.9), (1.9, 0.9), 1, 2.0, (0, -1, 0)),        # dark ceiling
        _grid_receivers((0.1, -0.9), (1.9, 0.9), 0, -0.01, (-1, 0, 0)),      # the wall, lit side
        _grid_receivers((0.1, -0.9), (1.9, 0.9), 0, 0.01, (1, 0, 0)),        # the wall, dark side
    ])
    return Case("two_rooms", scenes.two_rooms(),
                [{"min": [-1.8, 0.2, -0.8], "max": [1.8, 1.8, 0.8], "resolution": list(resolution)}], receivers)


def panel_room_case(resolution=(4, 3, 4), angle: float = 0.37) -> Case:
    """panel_room (tests/scenes.py): the Cornell room turned by `angle` about Y holding a panel
    modelled as two single-sided faces back to back, the root cause of godot_zdm2's scale
    difference (which face a ray reported was rounding: 4e-2 SH and a state flip before the fix);
    receivers on the floor and on both sides of the panel (turned with the scene)."""
    c, s_ = np.cos(angle), np.sin(angle)
    rot = np.array([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]])
    pts, nrm = _stack([
        _grid_receivers((-0.65, -0.65), (0.65, 0.65), 1, 0.0, (0, 1, 0)),    # floor
        _grid_receivers((0.2, -0.8), (1.35, 0.0), 0, 0.31, (1, 0, 0)),       # the panel's +X face
        _grid_receivers((0.2, -0.8), (1.35, 0.0), 0, 0.31, (-1, 0, 0)),      # its -X face
    ])
    return Case("panel_room", scenes.panel_room(angle),
                [{"min": [-0.7, 0.2, -0.7], "max": [0.7, 1.8, 0.7], "resolution": list(resolution)}],
                (pts @ rot.T, nrm @ rot.T))


def large_scene_case(root: str | None) -> Case | None:
    """godot_zdm2 (or godot_occlusion_room) with a point light, a 5 x 3 x 5 lattice over 70% of its
    bounds and receivers on its surfaces (bench.receivers' sampler)."""
    if not root:
        return None
    from bench.receivers import surface_receivers
    from renderer.scene import load_scene
    found = [(name, Path(root) / rel) for name, rel in (("godot_zdm2", "godot_zdm2/zdm2.glb"),
                                                       ("godot_occlusion_room", "godot_occlusion_room/room.glb"))
             if (Path(root) / rel).is_file()]
    if not found:
        return None
    name, path = found[0]
    scene = load_scene(path)
    lo, hi = scene.bounds
    centre, size = (lo + hi) / 2, hi - lo
    scene.lights = list(scene.lights) + [Light("point", color=np.ones(3), intensity=float(size.max() ** 2) * 2.0,
                                               position=centre + np.array([0.0, 0.25, 0.0]) * size)]
    region = (centre - 0.4 * size, centre + 0.4 * size)
    pts, nrm = surface_receivers(scene, 200, region, np.random.default_rng(7))
    vol = {"min": (centre - 0.35 * size).tolist(), "max": (centre + 0.35 * size).tolist(), "resolution": [5, 3, 5]}
    return Case(name, scene, [vol], (pts, nrm), settings={"cache_max_points": 60_000})


# ------------------------------------------------------------------------------------ table

def format_table(data: dict) -> str:
    """The README's table: one row per scene and transform."""
    lines = ["| scene | scale | offset (m) | state flips | SH rel. diff | irradiance rel. diff | NaN |",
             "|---|---|---|---|---|---|---|"]
    for scene in data["scenes"]:
        for r in scene["cases"]:
            off = max(abs(o) for o in r["offset"])
            lines.append(f"| {scene['scene']} | {r['scale']:g} | {off:g} | {r['state_flips']} | "
                         f"{r['sh_rel_max']:.1e} | {r['irr_rel_max']:.1e} | {r['nan']} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ main

def run_case(case: Case, sweep: list[tuple[float, tuple]], tmp: Path, log=print) -> dict:
    ref = bake_case(case, 1.0, (0.0, 0.0, 0.0), tmp / f"{case.name}_ref")
    rows = []
    for k, (scale, offset) in enumerate(sweep):
        got = bake_case(case, scale, offset, tmp / f"{case.name}_{k}")
        row = {"scale": scale, "offset": list(map(float, offset)), **compare(ref, got),
               "bake_seconds": round(got["seconds"], 2)}
        rows.append(row)
        log(f"{case.name:22s} scale {scale:8.0e} offset {max(abs(o) for o in offset):8.0e} m  "
            f"flips {row['state_flips']:3d}  sh {row['sh_rel_max']:.2e}  irr {row['irr_rel_max']:.2e}  "
            f"pos {row['position_rel_max']:.1e} cells  nan {row['nan']}  ({row['bake_seconds']:.1f} s)")
    captured = int(sum(int((s <= 1).sum()) for s in ref["states"]))
    return {"scene": case.name, "triangles": int(case.scene.triangle_count), "volumes": case.volumes,
            "receivers": int(len(case.receivers[0])), "probes": int(sum(len(s) for s in ref["states"])),
            "captured": captured, "preset": case.preset, "settings": case.settings,
            "ref_bake_seconds": round(ref["seconds"], 2), "cases": rows}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="scale 1e-3, 1e3 and offset 1e4 m only")
    parser.add_argument("--scenes", default="room_with_blocks,two_rooms,panel_room,large")
    parser.add_argument("--out", default=str(RESULTS / "stability.json"))
    args = parser.parse_args(argv)
    if args.quick:
        sweep = [(1e-3, (0.0, 0.0, 0.0)), (1e3, (0.0, 0.0, 0.0)), (1.0, (1e4, -3e3, 7e3))]
    else:
        sweep = ([(s, (0.0, 0.0, 0.0)) for s in SCALES] + [(1.0, o) for o in OFFSETS] + COMBINED)
    wanted = args.scenes.split(",")
    cases = []
    if "room_with_blocks" in wanted:
        cases.append(room_with_blocks_case())
    if "two_rooms" in wanted:
        cases.append(two_rooms_case())
    if "panel_room" in wanted:
        cases.append(panel_room_case())
    if "large" in wanted:
        large = large_scene_case(os.environ.get("PROBEBAKE_SCENES"))
        if large is None:
            print("PROBEBAKE_SCENES has no godot_zdm2 / godot_occlusion_room: the large scene is left out")
        else:
            cases.append(large)
    results = []
    start = time.perf_counter()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            results.append(run_case(case, sweep, Path(tmp)))
    worst = {"state_flips": sum(r["state_flips"] for c in results for r in c["cases"]),
             "sh_rel_max": max((r["sh_rel_max"] for c in results for r in c["cases"]), default=0.0),
             "irr_rel_max": max((r["irr_rel_max"] for c in results for r in c["cases"]), default=0.0),
             "nan": sum(r["nan"] for c in results for r in c["cases"])}
    out = {**provenance(), "bench": "stability", "quick": bool(args.quick),
           "targets": {"state_flips": 0, "sh_rel_max": 1e-3, "sh_rel_max_beyond_1e4_m": 2e-3,
                       "irr_rel_max": 1e-3, "nan": 0},
           "metrics": {"sh_rel_max": "max |L - L_ref| / max |L_ref| over captured probes, 9 coefficients, RGB",
                       "irr_rel_max": "max |E - E_ref| / max |E_ref| over receivers (sample_irradiance, GPU path)",
                       "position_rel_max": "max capture-point distance (mapped back) / smallest cell"},
           "worst": worst, "seconds": round(time.perf_counter() - start, 1),
           # the bake seconds are those of a machine shared with other jobs when this is high
           "load_average_1min": {"start": round(load_before[0], 2), "end": round(os.getloadavg()[0], 2)},
           "scenes": results}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"worst: {worst}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
