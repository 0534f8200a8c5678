"""Time against error at a realistic probe count (python -m bench.scaling).

bench/run.py scores bakes of 27-64 probes, where probebake's fixed cost (the surface
cache) dominates. Engines bake hundreds of probes per room, so this benchmark times both
methods on the SAME 8 x 8 x 8 = 512 probe positions, side by side in one run, and measures
each setting's error on a 4 x 4 x 4 subset that has a 2M-ray ground truth (per-probe error
does not depend on how many probes are baked: for probebake the cache is shared, for the
reference every probe is traced on its own).

Writes bench/results/scaling.json and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.metrics import irr_rel_rms, max_probe_err, sh_rel_err
from bench.provenance import provenance
from bench.reference import ground_truth_sh, incident_radiance_sh
from renderer.bake import bake_scene

RESULTS = Path(__file__).parent / "results"
SOURCE = provenance()   # taken at import: before a run rewrites the tracked result files



def _volume(lo, hi, n):
    return {"name": "v", "min": list(lo), "max": list(hi), "resolution": [n, n, n]}


def run(scene_name: str, scene, lo, hi, presets, ref_rays, gt_rays: int) -> list[dict]:
    """Rows of both methods on the same 512 positions. probebake bakes warm, as a service worker
    does (one GpuContext across bakes: its compiled programs kept; the untimed 64-probe bake of
    the same preset before each timed one), the reference after an untimed run of the same rays."""
    from renderer.gpu import GpuContext

    gpu = GpuContext()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        small, big = _volume(lo, hi, 4), _volume(lo, hi, 8)
        bake_scene(scene, [small], tmp / "pos", preset="draft", gpu=gpu)
        z = np.load(tmp / "pos" / "probes.npz")
        pos = z["v0_positions"].astype(np.float64)
        keep = z["v0_state"] <= 1
        gt = ground_truth_sh(scene, pos, rays_per_probe=gt_rays, cache_dir=RESULTS / "cache")
        bake_scene(scene, [big], tmp / "pos8", preset="draft", gpu=gpu)
        pos8 = np.load(tmp / "pos8" / "probes.npz")["v0_positions"].astype(np.float64)
        for preset in presets:
            bake_scene(scene, [small], tmp / "s", preset=preset, gpu=gpu)
            sh = np.load(tmp / "s" / "probes.npz")["v0_sh"].astype(np.float64)
            t0 = time.perf_counter()
            stats = bake_scene(scene, [big], tmp / "b", preset=preset, gpu=gpu)
            seconds = time.perf_counter() - t0
            rows.append({"scene": scene_name, "method": "probebake", "setting": preset, "probes": len(pos8),
                         "seconds": seconds, "sh_rel_err": sh_rel_err(sh[keep], gt.sh[keep]),
                         "irr_rel_rms": irr_rel_rms(sh[keep], gt.sh[keep]),
                         "max_probe_err": max_probe_err(sh[keep], gt.sh[keep]), "timings": stats["timings"]})
            print(rows[-1], flush=True)
        for rays in ref_rays:
            sh = incident_radiance_sh(scene, pos, rays, seed=1)
            t0 = time.perf_counter()
            incident_radiance_sh(scene, pos8, rays, seed=1)   # seed 1 again: the warm kernels
            seconds = time.perf_counter() - t0
            rows.append({"scene": scene_name, "method": "mitsuba", "setting": f"{rays // 1024}k rays",
                         "probes": len(pos8), "seconds": seconds, "sh_rel_err": sh_rel_err(sh[keep], gt.sh[keep]),
                         "irr_rel_rms": irr_rel_rms(sh[keep], gt.sh[keep]),
                         "max_probe_err": max_probe_err(sh[keep], gt.sh[keep])})
            print(rows[-1], flush=True)
        rows.append({"scene": scene_name, "ground_truth_rays": gt_rays, "ground_truth_noise": gt.rel_noise})
    return rows


def seconds_at(rows: list[dict], method: str, target: float) -> float | None:
    """Log-log interpolation of the time a method needs to reach `target` sh_rel_err."""
    pts = sorted((r["sh_rel_err"], r["seconds"]) for r in rows if r.get("method") == method)
    for (e0, t0), (e1, t1) in zip(pts[:-1], pts[1:], strict=True):
        if e0 <= target <= e1:
            w = (np.log(target) - np.log(e1)) / (np.log(e0) - np.log(e1))
            return float(np.exp(np.log(t1) + w * (np.log(t0) - np.log(t1))))
    ok = [t for e, t in pts if e <= target]
    return min(ok) if ok else None


def main(argv=None) -> int:
    from tests import scenes as procedural

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rays", default="4096,16384,65536,262144", help="reference rays per probe")
    args = parser.parse_args(argv)
    ref_rays = [int(v) for v in args.rays.split(",")]
    rows = run("cornell_room", procedural.cornell_room(), (-0.8, 0.15, -0.8), (0.8, 1.85, 0.8),
               ("draft", "default", "high"), ref_rays, 1 << 21)
    print(f"\n{'scene':14s} {'method':10s} {'setting':12s} {'probes':>6s} {'seconds':>8s} {'sh_rel_err':>10s} "
          f"{'irr_rel_rms':>11s} {'max_probe':>9s}")
    for r in rows:
        if "method" in r:
            print(f"{r['scene']:14s} {r['method']:10s} {r['setting']:12s} {r['probes']:6d} {r['seconds']:8.2f} "
                  f"{r['sh_rel_err']:10.4f} {r['irr_rel_rms']:11.4f} {r['max_probe_err']:9.4f}")
    summary = {}
    for target in (0.02, 0.01, 0.007):   # issue 12's figure is at <= 2%
        ours, theirs = seconds_at(rows, "probebake", target), seconds_at(rows, "mitsuba", target)
        summary[str(target)] = {"probebake_s": ours, "mitsuba_s": theirs,
                                "ratio": (ours / theirs) if ours and theirs else None}
        print(f"at sh_rel_err {target:.1%}: probebake {ours} s, mitsuba {theirs} s, ratio "
              f"{summary[str(target)]['ratio']}")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "scaling.json").write_text(json.dumps({**SOURCE, "rows": rows, "summary": summary}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
