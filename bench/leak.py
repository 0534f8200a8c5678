"""Light-leak benchmark (DESIGN.md `leak_ratio`): two sealed rooms, only the left one lit.

    python -m bench.leak [--preset default] [--no-mitsuba] [--out bench/results/leak.json]

Scenes: tests/scenes.two_rooms with a 2 cm wall and with a zero-thickness double-sided wall.
One volume covers both rooms at two probe spacings (0.5 m and 1 m) and two layouts:
`centred` (the lattice inset by half a cell from the rooms' bounds, as "auto" volumes are;
the wall lies between two probe planes) and `wall` (a probe plane lies in the wall, so
those probes must be relocated). Every bake writes both depth kinds (settings depth "sh"
keeps the seed's SH depth beside the octahedral maps), and each is sampled three ways:
no visibility test, the SH depth, octahedral moments.

leak_ratio = mean irradiance (probebake's sampling, normal up) on an 8 x 8 grid of points
1 cm above the dark room's floor / the same on the lit room's floor (exact answer 0).
lit_err = RMS over the lit floor's points of (E - E_ref) / mean(E_ref), against Mitsuba's
path-traced irradiance at the same points when bench/reference.py can run (cached), else
against a dense-probe baseline (probes captured at the sample points themselves).
Targets: leak <= 0.1% (2 cm wall), <= 1% (zero-thickness), lit_err not worse than "none".
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.provenance import provenance
from renderer.bake import bake_scene
from renderer.gpu import GpuContext
from renderer.sampling import load_bake, sample_irradiance
from tests import scenes

RESULTS = Path(__file__).resolve().parent / "results"
SOURCE = provenance()   # taken at import: before a run rewrites the tracked result files

WALLS = (("2cm", 0.02), ("zero", 0.0))
SPACINGS = (0.5, 1.0)
LAYOUTS = ("centred", "wall")
VARIANTS = ("none", "sh", "octahedral")
TARGETS = {"2cm": 1e-3, "zero": 1e-2}
GRID = 8
FLOOR_HEIGHT = 0.01
MID_HEIGHT = 1.0   # a second lit grid inside the lattice (interpolation, not extrapolation)


def floor_points(thickness: float, side: str, height: float = FLOOR_HEIGHT) -> np.ndarray:
    """(GRID^2, 3) points `height` above one room's floor, cell-centred, x-major."""
    t = thickness / 2
    x0 = -2 - t if side == "left" else t
    c = (np.arange(GRID) + 0.5) / GRID * 2.0
    x, z = np.meshgrid(x0 + c, -1 + c, indexing="ij")
    return np.stack([x.ravel(), np.full(x.size, height), z.ravel()], axis=1)


def leak_volume(thickness: float, spacing: float, layout: str) -> dict:
    """One volume over both rooms (x in [-2 - t, 2 + t], y in [0, 2], z in [-1, 1])."""
    t = thickness / 2
    half_yz = [1 - spacing / 2, 1 - spacing / 2]
    if layout == "centred":
        hx = 2 + t - spacing / 2
    else:  # a probe plane at x = 0, inside the wall
        hx = spacing * np.floor((2 + t - spacing / 2) / spacing + 1e-9)
    return {"name": f"{layout}-{spacing}", "center": [0.0, 1.0, 0.0], "half_extents": [float(hx), *half_yz],
            "spacing": spacing}


def dense_baseline(scene, points: np.ndarray, preset: str, work: Path) -> np.ndarray:
    """Irradiance (normal up) from probes captured at the points themselves (a GRID x GRID
    grid at one height: the lower layer of a volume of 2 probe layers 1 mm apart)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    spec = {"name": "dense", "min": [lo[0], lo[1], lo[2]], "max": [hi[0], lo[1] + 1e-3, hi[2]],
            "resolution": [GRID, 2, GRID]}
    bake_scene(scene, [spec], work, preset=preset)
    bake = load_bake(work)
    vol = bake.volumes[0]
    from renderer.sh import sh_irradiance
    e = sh_irradiance(vol.sh, np.array([[0.0, 1.0, 0.0]]))[:, 0]
    rows = np.arange(len(e)).reshape(GRID, 2, GRID)[:, 0, :]  # z, y, x -> the lower layer
    lower = e[rows.ravel()].reshape(GRID, GRID, 3)  # [z, x]
    return lower.transpose(1, 0, 2).reshape(-1, 3)  # points are x-major: [x, z]


def reference_irradiance(scene, points: np.ndarray, use_mitsuba: bool, preset: str,
                         work: Path) -> tuple[np.ndarray, str]:
    if use_mitsuba:
        try:
            from bench.reference import ground_truth_irradiance, mitsuba_available
            if mitsuba_available():
                e = ground_truth_irradiance(scene, points, np.array([[0.0, 1.0, 0.0]]), rays=1 << 14)
                return e[:, 0], "mitsuba"
        except Exception as exc:  # the reference is optional: say why and use the baseline
            print(f"mitsuba reference unavailable ({exc}); using the dense-probe baseline")
    return dense_baseline(scene, points, preset, work), "dense-probes"


def run(preset: str, use_mitsuba: bool) -> dict:
    rows = []
    refs = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for wall, thickness in WALLS:
            scene = scenes.two_rooms(thickness)
            lit_pts, dark_pts = floor_points(thickness, "left"), floor_points(thickness, "right")
            mid_pts = floor_points(thickness, "left", MID_HEIGHT)
            up = np.tile([0.0, 1.0, 0.0], (len(lit_pts), 1))
            e_ref, ref_kind = reference_irradiance(scene, lit_pts, use_mitsuba, preset, tmp / f"dense-{wall}")
            e_mid_ref, _ = reference_irradiance(scene, mid_pts, use_mitsuba, preset, tmp / f"dense-mid-{wall}")
            refs[wall] = {"kind": ref_kind, "mean_lit_irradiance": float(e_ref.mean()),
                          "mean_mid_irradiance": float(e_mid_ref.mean())}
            for spacing in SPACINGS:
                for layout in LAYOUTS:
                    spec = leak_volume(thickness, spacing, layout)
                    out = tmp / f"{wall}-{spacing}-{layout}"
                    t0 = time.perf_counter()
                    stats = bake_scene(scene, [spec], out, preset=preset, settings={"depth": "sh"})
                    bake_s = time.perf_counter() - t0
                    bake = load_bake(out)
                    for variant in VARIANTS:
                        with GpuContext() as gpu:
                            t0 = time.perf_counter()
                            e_lit = sample_irradiance(bake, lit_pts, up, depth=variant, gpu=gpu)
                            e_dark = sample_irradiance(bake, dark_pts, up, depth=variant, gpu=gpu)
                            sample_s = time.perf_counter() - t0
                            e_mid = sample_irradiance(bake, mid_pts, up, depth=variant, gpu=gpu)
                        leak = float(e_dark.mean() / e_lit.mean())
                        lit_err = float(np.sqrt(np.mean((e_lit - e_ref) ** 2)) / e_ref.mean())
                        mid_err = float(np.sqrt(np.mean((e_mid - e_mid_ref) ** 2)) / e_mid_ref.mean())
                        rows.append({
                            "wall": wall, "spacing": spacing, "layout": layout, "variant": variant,
                            "leak_ratio": leak, "lit_err": lit_err, "lit_bias": float(e_lit.mean() / e_ref.mean() - 1),
                            "mid_err": mid_err,
                            "target": TARGETS[wall], "meets_target": leak <= TARGETS[wall],
                            "probes": int(np.prod(bake.volumes[0].resolution)),
                            "probe_states": stats["probe_states"], "bake_seconds": round(bake_s, 3),
                            "sample_seconds": round(sample_s, 4),
                        })
    for row in rows:  # lit side not worse than without the visibility test
        base = next(r for r in rows if r["wall"] == row["wall"] and r["spacing"] == row["spacing"]
                    and r["layout"] == row["layout"] and r["variant"] == "none")
        row["lit_err_vs_none"] = row["lit_err"] - base["lit_err"]
        row["mid_err_vs_none"] = row["mid_err"] - base["mid_err"]
    return {"preset": preset, "reference": refs, "floor_grid": GRID, "floor_height": FLOOR_HEIGHT,
            "mid_height": MID_HEIGHT, "rows": rows, "inside_probes": inside_probe_counts(preset)}


def _blocks_room(double_sided: bool):
    """tests/scenes.cornell_room's closed blocks standing on the floor, optionally double-sided."""
    scene = scenes.cornell_room()
    if double_sided:
        for m in scene.materials:
            m.double_sided = True
    return scene


BLOCKS = (([-0.6, 0.0, -0.5], [-0.1, 1.2, 0.0]), ([0.15, 0.0, 0.1], [0.65, 0.6, 0.6]))


def inside_probe_counts(preset: str, spacings=(0.25, 0.15)) -> list[dict]:
    """A 2 m room with two closed blocks on its floor, a lattice at each spacing over the room:
    how many lattice points lie inside a block (or on a block's face), how many of those were
    relocated out or marked invalid, and how many captured probes lie inside a block (must be 0)."""
    out = []
    cases = [(label, ds, spacing) for spacing in spacings
             for label, ds in (("single-sided blocks", False), ("double-sided blocks", True))]
    with tempfile.TemporaryDirectory() as tmp:
        for label, ds, spacing in cases:
            h = 1 - spacing / 2
            spec = {"name": "room", "center": [0, 1, 0], "half_extents": [h, h, h], "spacing": spacing}
            t0 = time.perf_counter()
            work = Path(tmp) / f"{label}-{spacing}"
            stats = bake_scene(_blocks_room(ds), [spec], work, preset=preset)
            seconds = time.perf_counter() - t0
            data = np.load(work / "probes.npz")
            grid, pos, state = data["v0_grid_positions"], data["v0_positions"], data["v0_state"]

            def inside(p, grow=0.0):
                return np.any([((p > np.add(lo, -grow)) & (p < np.add(hi, grow))).all(axis=1)
                               for lo, hi in BLOCKS], axis=0)

            in_block = inside(grid)
            on_face = inside(grid, 1e-6) & ~inside(grid, -1e-6)
            captured = state <= 1
            out.append({
                "scene": label, "spacing": spacing, "probes": int(len(grid)),
                "lattice_points_inside_blocks": int(in_block.sum()),
                "relocated_out": int((in_block & (state == 1) & ~inside(pos)).sum()),
                "invalid": int((in_block & (state == 3)).sum()),
                "lattice_points_on_block_faces": int(on_face.sum()),
                "on_face_relocated": int((on_face & (state == 1)).sum()),
                "on_face_invalid": int((on_face & (state == 3)).sum()),
                "captured_inside_geometry": int((captured & inside(pos)).sum()),
                "probe_states": stats["probe_states"], "bake_seconds": round(seconds, 3),
            })
    return out


def format_table(result: dict) -> str:
    lines = [f"leak benchmark (preset {result['preset']}; lit_err against "
             + ", ".join(f"{w}: {r['kind']}" for w, r in result["reference"].items()) + ")",
             f"{'wall':5} {'spacing':>7} {'layout':8} {'probes':>6} {'relocated':>9} "
             + " ".join(f"{'leak ' + v:>15}" for v in VARIANTS) + " "
             + " ".join(f"{'lit_err ' + v:>18}" for v in VARIANTS)]
    keys = sorted({(r["wall"], r["spacing"], r["layout"]) for r in result["rows"]},
                  key=lambda k: ([w for w, _ in WALLS].index(k[0]), k[1], LAYOUTS.index(k[2])))
    for key in keys:
        group = {r["variant"]: r for r in result["rows"] if (r["wall"], r["spacing"], r["layout"]) == key}
        first = group[VARIANTS[0]]
        lines.append(f"{key[0]:5} {key[1]:7.2f} {key[2]:8} {first['probes']:6d} "
                     f"{first['probe_states']['relocated']:9d} "
                     + " ".join(f"{100 * group[v]['leak_ratio']:14.4f}%" for v in VARIANTS) + " "
                     + " ".join(f"{100 * group[v]['lit_err']:17.2f}%" for v in VARIANTS))
    lines.append(f"mid_err (points {MID_HEIGHT} m above the lit floor, inside the lattice):")
    for key in keys:
        group = {r["variant"]: r for r in result["rows"] if (r["wall"], r["spacing"], r["layout"]) == key}
        lines.append(f"  {key[0]:5} {key[1]:4.2f} {key[2]:8} "
                     + " ".join(f"{v} {100 * group[v]['mid_err']:.2f}%" for v in VARIANTS))
    lines.append("targets: leak <= 0.1% (2cm wall), <= 1% (zero-thickness wall)")
    lines.append("inside-probe counts (2 m room, two closed blocks on the floor):")
    for r in result.get("inside_probes", []):
        lines.append(f"  {r['scene']:20} spacing {r['spacing']} m: {r['probes']} probes, "
                     f"{r['lattice_points_inside_blocks']} lattice points inside blocks -> "
                     f"{r['relocated_out']} relocated out, {r['invalid']} invalid; "
                     f"{r['lattice_points_on_block_faces']} on block faces -> {r['on_face_relocated']} relocated, "
                     f"{r['on_face_invalid']} invalid; captured inside geometry: {r['captured_inside_geometry']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--no-mitsuba", action="store_true", help="use the dense-probe baseline as reference")
    parser.add_argument("--out", default=str(RESULTS / "leak.json"))
    args = parser.parse_args(argv)
    result = run(args.preset, not args.no_mitsuba)
    table = format_table(result)
    print(table)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**SOURCE, **result, "table": table.splitlines()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
