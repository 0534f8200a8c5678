"""Transport's fixed per-scene cost, before and after, in one run (python -m bench.transport_cost).

Per scene (bench.run's procedural and shared scenes, plus Sponza as bench.large_scene builds it),
one whole bake at the default preset of a 2 x 2 x 2 lattice (the probe-count-independent part
dominates), timed per stage from stats.json: `cache` (layout, buried sides, lattice cuts),
`direct` (emitters, punctual lights) and `transport` (gather rays, matrix, bounces), and the
bake's process CPU time (all threads: steadier than wall time on a shared machine). Reported:
cache points, gather rays, seconds, seconds per cache point and per triangle, peak RSS (each bake
in its own process), and the probes' sh_rel_err against the bench reference at --gt-rays per probe
(so that a cheaper transport that is less accurate shows it). `--before DIR` measures the same
in a subprocess on the renderer of another checkout (e.g. main) and puts both side by side.

Writes bench/results/transport_cost.json (provenance of both) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
HERE = Path(__file__).resolve()


def _scenes(only: set[str] | None):
    from bench.large_scene import SPONZA, sponza_scene
    from bench.run import QUICK, build_cases

    out = [(c.name, c.scene) for c in build_cases(QUICK, only)]
    root = os.environ.get("PROBEBAKE_SCENES", "")
    if (only is None or "sponza" in only) and root and (Path(root) / SPONZA).is_file():
        out.append(("sponza", sponza_scene(root)))
    return out


def _volume(bounds: np.ndarray) -> list[dict]:
    lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
    inset = 0.25 * (hi - lo)
    return [{"name": "cost", "min": (lo + inset).tolist(), "max": (hi - inset).tolist(), "resolution": [2, 2, 2]}]


def measure_one(name: str, preset: str, gt_rays: int) -> dict:
    """Bake one scene (in this process) and score its probes."""
    from bench import metrics
    from bench import reference as R
    from renderer.bake import bake_scene

    scene = dict(_scenes({name}))[name]
    with tempfile.TemporaryDirectory(prefix="probebake-cost-") as out:
        t0, c0 = time.perf_counter(), time.process_time()
        stats = bake_scene(scene, _volume(scene.bounds), out, preset=preset)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        data = np.load(Path(out) / "probes.npz")
        keep = np.asarray(data["v0_state"]) <= 1
        sh = np.asarray(data["v0_sh"], np.float64)[keep]
        pos = np.asarray(data["v0_positions"], np.float64)[keep]
    t = stats["timings"]
    transport_s = float(t.get("cache", 0) + t.get("direct", 0) + t.get("transport", 0))
    points = int(stats["surface_cache"]["points"])
    row = {"scene": name, "triangles": int(scene.triangle_count), "cache_points": points,
           "gather_rays": int(stats["transport"].get("gather_rays", 0)), "bounces": stats["transport"].get("bounces"),
           "bake_seconds": round(seconds, 3), "bake_cpu_seconds": round(cpu, 3),
           "timings": t, "transport_seconds": round(transport_s, 3),
           "us_per_cache_point": round(1e6 * transport_s / max(points, 1), 2),
           "us_per_triangle": round(1e6 * transport_s / max(scene.triangle_count, 1), 2),
           "peak_rss_bytes": stats.get("peak_rss_bytes"), "probes": int(len(sh))}
    if gt_rays and len(sh):
        gt = R.ground_truth_sh(scene, pos, rays_per_probe=gt_rays, cache_dir=RESULTS / "cache")
        row.update(sh_rel_err=metrics.sh_rel_err(sh, gt.sh), gt_rel_noise=gt.rel_noise)
    return row


def _run_one(name: str, preset: str, gt_rays: int, source: Path | None) -> dict | None:
    """One scene in its own process (peak RSS per bake); `source`: the checkout whose renderer runs."""
    env = dict(os.environ)
    root = Path(source).resolve() if source else HERE.parent.parent
    env["PYTHONPATH"] = str(root) + (os.pathsep + str(HERE.parent.parent) if source else "")
    cmd = [sys.executable, str(HERE), "--one", name, "--preset", preset, "--gt-rays", str(gt_rays)]
    proc = subprocess.run(cmd, env=env, cwd=str(root), capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"{name}: failed\n{proc.stderr[-2000:]}", file=sys.stderr)
        return None
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    label = "before" if source else "after"
    print(f"  {label:6s} {name:22s} {row['triangles']:>8d} tris {row['cache_points']:>8d} pts  "
          f"transport {row['transport_seconds']:7.2f} s  {row['us_per_cache_point']:7.1f} us/pt  "
          f"{row['us_per_triangle']:7.1f} us/tri  cpu {row['bake_cpu_seconds']:6.2f} s  "
          f"sh_rel_err {row.get('sh_rel_err', float('nan')):.4f}",
          file=sys.stderr, flush=True)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--gt-rays", type=int, default=1 << 16, help="reference rays per probe (0: no error)")
    parser.add_argument("--scenes", default=None, help="comma-separated subset")
    parser.add_argument("--before", default=None, metavar="DIR", help="another checkout to measure beside this one")
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=str(RESULTS / "transport_cost.json"))
    args = parser.parse_args(argv)
    if args.one:
        if str(HERE.parent.parent) not in sys.path:
            sys.path.append(str(HERE.parent.parent))
        print(json.dumps(measure_one(args.one, args.preset, args.gt_rays)))
        return 0
    sys.path.insert(0, str(HERE.parent.parent))
    from bench.provenance import git_commit
    from bench.run import machine_info

    only = set(args.scenes.split(",")) if args.scenes else None
    result = {**git_commit(), "machine": machine_info(), "preset": args.preset, "gt_rays": args.gt_rays}
    before, after = [], []
    if args.before:
        result["before"] = {"source": str(args.before), "rows": before,
                            "commit": subprocess.run(["git", "-C", args.before, "rev-parse", "HEAD"],
                                                     capture_output=True, text=True).stdout.strip()}
    result["after"] = {"rows": after}
    # before and after alternate scene by scene, so that a change in the machine's load hits both alike
    for name in [n for n, _ in _scenes(only)]:
        if args.before:
            row = _run_one(name, args.preset, args.gt_rays, Path(args.before))
            if row is not None:
                before.append(row)
        row = _run_one(name, args.preset, args.gt_rays, None)
        if row is not None:
            after.append(row)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, default=float))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
