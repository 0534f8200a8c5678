"""settings.target_error: how well the ladder's error estimate tracks the path tracer's truth.

`python -m bench.target_error [--scenes a,b] [--targets 0.02,0.01,0.005]` takes `make bench-quick`'s
scenes and lattices (bench.run: 3^3 probes, godot_occlusion_room left out: its high level alone
takes minutes) and, per scene:

1. bakes every accuracy level of renderer/target_error.py on its own (same probes) and scores
   each against the reference (bench/reference.py, 512k rays per probe): `measured`;
2. computes each level's estimate from its difference to the level below, as the ladder does:
   `estimated` (and estimated / measured: 1 is perfect tracking; < 1 underestimates);
3. bakes with `settings.target_error` for each target through `bake_scene` itself and records
   the level it chose, its estimate, the measured error of what it returned, whether the target
   was really met, and its seconds beside the plain default bake's.

Writes bench/results/target_error.json (bench/provenance.py header) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import metrics
from bench.provenance import provenance
from bench.run import QUICK, build_cases

RESULTS = Path(__file__).resolve().parent / "results"
SKIP = {"godot_occlusion_room"}


def _bake(case, settings: dict, work: Path) -> tuple[Path, dict, float]:
    from renderer.bake import bake_scene

    out = Path(tempfile.mkdtemp(dir=work))
    t = time.perf_counter()
    stats = bake_scene(case.scene, case.volumes, out, preset="default", settings=settings)
    return out, stats, time.perf_counter() - t


def _measured(out: Path, gt_sh: np.ndarray, positions: np.ndarray) -> float:
    data = np.load(out / "probes.npz")
    keep = data["v0_state"] <= 1
    assert np.array_equal(data["v0_positions"][keep], positions), "levels captured different probes"
    return metrics.sh_rel_err(data["v0_sh"][keep], gt_sh)


def bench_scene(case, targets: list[float], work: Path) -> dict:
    from bench import reference as R
    from renderer.target_error import LEVELS, estimated_error, level_settings, sh_difference

    print(f"\n== {case.name} ({case.scene.triangle_count} triangles)", flush=True)
    levels = []
    folders = []
    for level in LEVELS:
        out, stats, seconds = _bake(case, level_settings("default", {}, level), work)
        folders.append(out)
        levels.append({"level": level, "seconds": round(seconds, 2)})
        print(f"   {level}: {seconds:.1f} s", flush=True)
    data = np.load(folders[0] / "probes.npz")
    positions = data["v0_positions"][data["v0_state"] <= 1]
    gt = R.ground_truth_sh(case.scene, positions, QUICK.gt_rays)
    for k, (row, out) in enumerate(zip(levels, folders, strict=True)):
        row["measured"] = _measured(out, gt.sh, positions)
        if k:
            row["difference_to_previous"] = sh_difference(folders[k - 1], out)
            row["estimated"] = estimated_error(row["difference_to_previous"], row["level"])
            row["estimated_over_measured"] = row["estimated"] / max(row["measured"], 1e-30)
    runs = []
    default_seconds = next(x["seconds"] for x in levels if x["level"] == "default")
    for target in targets:
        out, stats, seconds = _bake(case, {"target_error": target}, work)
        record = stats["target_error"]
        measured = _measured(out, gt.sh, positions)
        runs.append({"target": target, "chosen_level": record["chosen_level"], "estimated": record["estimated_error"],
                     "reached_by_estimate": record["reached"], "measured": measured,
                     "met": bool(measured <= target), "seconds": round(seconds, 2),
                     "seconds_over_default": round(seconds / default_seconds, 2)})
        print(f"   target {target:g}: {record['chosen_level']}, estimated {record['estimated_error']:.4f}, "
              f"measured {measured:.4f}, {seconds:.1f} s", flush=True)
    return {"scene": case.name, "triangles": case.scene.triangle_count, "probes": int(len(positions)),
            "gt_rays": gt.rays, "gt_rel_noise": gt.rel_noise, "levels": levels, "runs": runs}


def run(scenes: set[str] | None, targets: list[float]) -> dict:
    cases = [c for c in build_cases(QUICK, scenes) if c.name not in SKIP]
    from renderer.target_error import LEVEL_ERROR_RATIO

    with tempfile.TemporaryDirectory() as tmp:
        rows = [bench_scene(c, targets, Path(tmp)) for c in cases]
    return {"script": "bench/target_error.py", **provenance(), "targets": targets,
            "level_error_ratio": LEVEL_ERROR_RATIO, "rows": rows}


def format_table(result: dict) -> str:
    lines = ["Each accuracy level baked on its own: measured SH error against the path tracer, and the "
             "ladder's estimate from the level below (estimate / measured: 1 is exact, < 1 underestimates).", "",
             "| scene | reference noise | coarse measured | draft measured / estimated | "
             "default measured / estimated | high measured / estimated | seconds coarse / draft / default / high |",
             "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lv = {x["level"]: x for x in r["levels"]}

        def both(name, lv=lv):
            x = lv.get(name)
            if x is None:     # a result from before the coarse level (draft was the first level)
                return "-"
            if "estimated" not in x:
                return f"{100 * x['measured']:.2f}% / -"
            return f"{100 * x['measured']:.2f}% / {100 * x['estimated']:.2f}% ({x['estimated_over_measured']:.2f}x)"
        coarse = f"{100 * lv['coarse']['measured']:.2f}%" if "coarse" in lv else "-"
        seconds = " / ".join(str(lv[k]["seconds"]) if k in lv else "-" for k in ("coarse", "draft", "default", "high"))
        lines.append(f"| {r['scene']} | {100 * r['gt_rel_noise']:.2f}% | {coarse} | {both('draft')} | "
                     f"{both('default')} | {both('high')} | {seconds} |")
    lines += ["", "Baked with `settings.target_error` (what `bake_scene` chose and returned; time over the plain "
              "default bake's):", "", "| scene | target | chosen | estimated | measured | met | seconds (x default) |",
              "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        for x in r["runs"]:
            lines.append(f"| {r['scene']} | {100 * x['target']:g}% | {x['chosen_level']} | "
                         f"{100 * x['estimated']:.2f}% | {100 * x['measured']:.2f}% | {'yes' if x['met'] else 'no'} | "
                         f"{x['seconds']} ({x['seconds_over_default']}x) |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default="", help="comma-separated subset of bench.run's scenes")
    parser.add_argument("--targets", default="0.02,0.01,0.005")
    parser.add_argument("--out", default=str(RESULTS / "target_error.json"))
    args = parser.parse_args(argv)
    only = set(args.scenes.split(",")) if args.scenes else None
    result = run(only, [float(t) for t in args.targets.split(",")])
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(format_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
