"""The sampled probes of a bench.large_scene run, baked alone (python -m bench.large_scene_probes).

A diagnostic for issues 12 and 16: bench.large_scene's 1 m lattice takes minutes to capture ~2,800
probes, but its score comes from 16. This bakes the same Sponza copy with one tiny 2 x 2 x 2 volume
per sampled capture position (its first probe exactly there, `capture_empty_probes` on) plus a
2 x 2 x 2 lattice over the run's volume box (so that the cache's focus, hence its spacing, is the
run's), and scores those probes against the same reference, per probe, with each probe's band-0
ratio. `--gt-depth 2` scores against the reference's direct light alone (Mitsuba path depth 2),
for a bake with `{"max_bounces": 0}`: the capture's direct term without the cache's indirect one.

Usage: --from RESULT.json (a bench.large_scene result: sample_positions, volume), --settings '{..}',
--out OUT.json (per-probe errors, band-0 ratios, our and the reference's SH, timings).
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


def probe_volumes(positions: np.ndarray, box: dict) -> list[dict]:
    """positions (P, 3) -> P tiny volumes whose first probe (the min corner) lies at each position,
    then the run's box as a 2 x 2 x 2 lattice (the cache's focus follows the volumes)."""
    vols = [{"name": f"probe{i}", "min": [float(x) for x in p], "max": [float(x) + 2e-3 for x in p],
             "resolution": [2, 2, 2]} for i, p in enumerate(positions)]
    vols.append({"name": "box", "min": list(box["min"]), "max": list(box["max"]), "resolution": [2, 2, 2]})
    return vols


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--from", dest="source", required=True, help="a bench.large_scene result JSON")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--settings", default="{}", help="JSON object of setting overrides")
    parser.add_argument("--gt-rays", type=int, default=1 << 18, help="reference rays per probe")
    parser.add_argument("--gt-depth", type=int, default=-1, help="reference path depth (-1: all bounces)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    root = os.environ.get("PROBEBAKE_SCENES", "")
    from bench.large_scene import RESULTS, SPONZA, sponza_scene

    if not root or not (Path(root) / SPONZA).is_file():
        print(f"large_scene_probes skipped: {SPONZA} not under PROBEBAKE_SCENES={root!r}", file=sys.stderr)
        return 0
    from bench import metrics
    from bench import reference as R
    from renderer.bake import bake_scene

    source = json.loads(Path(args.source).read_text())
    wanted = np.asarray(source["sample_positions"], np.float64).reshape(-1, 3)
    overrides = {"capture_empty_probes": True, **json.loads(args.settings)}
    scene = sponza_scene(root)
    with tempfile.TemporaryDirectory(prefix="probebake-large-probes-") as out:
        t0 = time.perf_counter()
        stats = bake_scene(scene, probe_volumes(wanted, source["volume"]), out, preset=args.preset,
                           settings=overrides)
        seconds = time.perf_counter() - t0
        data = np.load(Path(out) / "probes.npz")
        ours, positions = [], []
        for i, p in enumerate(wanted):
            pos = np.asarray(data[f"v{i}_positions"], np.float64)
            j = int(np.argmin(np.linalg.norm(pos - p, axis=1)))
            ours.append(np.asarray(data[f"v{i}_sh"], np.float64)[j])
            positions.append(pos[j])
    sh, pos = np.array(ours), np.array(positions)
    gt = R.ground_truth_sh(scene, pos, rays_per_probe=args.gt_rays, max_depth=args.gt_depth,
                           cache_dir=RESULTS / "cache")
    band0 = sh[:, 0].mean(axis=1) / np.maximum(gt.sh[:, 0].mean(axis=1), 1e-300)
    result = {
        "source": args.source, "preset": args.preset, "settings": overrides, "gt_depth": args.gt_depth,
        "seconds": round(seconds, 2), "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "timings": stats.get("timings"), "transport": stats.get("transport"),
        "surface_cache": stats.get("surface_cache"),
        "moved_m": float(np.linalg.norm(pos - wanted, axis=1).max()),
        "sh_rel_err": metrics.sh_rel_err(sh, gt.sh),
        "per_probe_err": metrics.per_probe_err(sh, gt.sh).round(4).tolist(),
        "band0_ratio": band0.round(4).tolist(), "gt_rel_noise": np.round(gt.rel_noise, 5).tolist(),
        "sh": np.round(sh, 7).tolist(), "sh_reference": np.round(gt.sh, 7).tolist(),
    }
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"sh_rel_err {result['sh_rel_err']:.4f} in {seconds:.0f} s (load {result['load_average_1_5_15'][0]}); "
          f"per probe {result['per_probe_err']}; band 0 {result['band0_ratio']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
