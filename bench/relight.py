"""Relight without re-bake against a full bake, side by side (python -m bench.relight).

Per scene: a full bake (default preset, bench.run's quick 3^3 lattice) writes its transport state;
one point light is then moved and the moved scene is baked twice: in full, and as a relight of the
first bake (renderer/relight.py). Reported: both times and their ratio, the relight's difference to
the full bake (relative, over all probes' SH), the bounce solves' matvecs (full: Jacobi; relight:
GMRES), the capture's kept hit records and cache lookups and the relight's primary rays (none:
reshaded, in numpy from the kept lookups), the edge
refiner's sub-texel rays (full bake: all traced; relight: only the edge texels the kept ones lack),
and both against the bench reference (sh_rel_err at
--gt-rays per probe), so that speed and error come from one run. Writes bench/results/relight.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
SCENES = ("cornell_room", "godot_occlusion_room", "bevy_pccm_room")
MOVE = np.array([0.25, -0.1, 0.2])   # x the scene's extent


def _moved(scene):
    """The scene with its first point light moved by MOVE x its extent (kept inside the bounds)."""
    lo, hi = scene.bounds
    k = next((i for i, light in enumerate(scene.lights) if light.kind in ("point", "spot")), None)
    if k is None:
        return None
    old = scene.lights[k]
    pos = np.clip(np.asarray(old.position) + MOVE * (hi - lo), lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))
    lights = list(scene.lights)
    lights[k] = dataclasses.replace(old, position=pos)
    out = dataclasses.replace(scene, lights=lights)
    out.source_hash = ""
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", default=",".join(SCENES))
    parser.add_argument("--preset", default="default")
    parser.add_argument("--gt-rays", type=int, default=1 << 17)
    parser.add_argument("--out", default=str(RESULTS / "relight.json"))
    parser.add_argument("--note", default="", help="recorded in the result (e.g. how loaded the machine was)")
    args = parser.parse_args(argv)
    from bench import metrics
    from bench import reference as R
    from bench.provenance import git_commit
    from bench.run import QUICK, build_cases, machine_info
    from renderer.bake import bake_scene
    from renderer.relight import relight_bake

    rows = []
    for case in build_cases(QUICK, set(args.scenes.split(","))):
        moved = _moved(case.scene)
        if moved is None:
            print(f"{case.name}: no point or spot light to move, skipped")
            continue
        with tempfile.TemporaryDirectory(prefix="probebake-relight-") as tmp:
            tmp = Path(tmp)
            t0 = time.perf_counter()
            bake_scene(case.scene, case.volumes, tmp / "first", preset=args.preset)
            first_s = time.perf_counter() - t0
            t0, c0 = time.perf_counter(), time.process_time()
            full_stats = bake_scene(moved, case.volumes, tmp / "full", preset=args.preset)
            full_s, full_cpu = time.perf_counter() - t0, time.process_time() - c0
            t0, c0 = time.perf_counter(), time.process_time()
            relit_stats = relight_bake(moved, tmp / "first", tmp / "relit")
            relit_s, relit_cpu = time.perf_counter() - t0, time.process_time() - c0
            # the state's two files (renderer/relight.py); the relight's geometry is the first's, linked
            state_bytes = sum((tmp / "first" / f).stat().st_size for f in ("transport_state.npz",
                                                                            "transport_geometry.npz"))
            relit_linked = bool(relit_stats["relight"].get("geometry_linked", False))
            relit_state_bytes = sum((tmp / "relit" / f).stat().st_size for f in ("transport_state.npz",
                                    "transport_geometry.npz")[:1 if relit_linked else 2])
            full, relit, first = (np.load(tmp / d / "probes.npz") for d in ("full", "relit", "first"))
            keep = np.asarray(full["v0_state"]) <= 1
            sh_full = np.asarray(full["v0_sh"], np.float64)[keep]
            sh_relit = np.asarray(relit["v0_sh"], np.float64)[keep]
            sh_first = np.asarray(first["v0_sh"], np.float64)[keep]
            pos = np.asarray(full["v0_positions"], np.float64)[keep]
        gt = R.ground_truth_sh(moved, pos, rays_per_probe=args.gt_rays, cache_dir=RESULTS / "cache")
        row = {"scene": case.name, "triangles": int(case.scene.triangle_count), "probes": int(keep.sum()),
               "first_bake_seconds": round(first_s, 3), "full_bake_seconds": round(full_s, 3),
               "relight_seconds": round(relit_s, 3), "speedup": round(full_s / max(relit_s, 1e-9), 2),
               "full_bake_cpu_seconds": round(full_cpu, 3), "relight_cpu_seconds": round(relit_cpu, 3),
               "cpu_speedup": round(full_cpu / max(relit_cpu, 1e-9), 2),
               "relight_vs_full": float(np.linalg.norm(sh_relit - sh_full) / max(np.linalg.norm(sh_full), 1e-300)),
               "moved_vs_first": float(np.linalg.norm(sh_full - sh_first) / max(np.linalg.norm(sh_full), 1e-300)),
               "sh_rel_err_full": metrics.sh_rel_err(sh_full, gt.sh),
               "sh_rel_err_relight": metrics.sh_rel_err(sh_relit, gt.sh), "gt_rel_noise": gt.rel_noise,
               "state_bytes": int(state_bytes),
               "relight_geometry_linked": relit_linked,
               "relight_state_bytes_written": int(relit_state_bytes),
               # the bounce solve: Jacobi (full) against the relight's GMRES, matvecs of the gather matrix
               "full_solver": full_stats["transport"].get("solver", "jacobi"),
               "full_matvecs": int(full_stats["transport"]["bounces"]),
               "relight_solver": relit_stats["transport"].get("solver", "jacobi"),
               "relight_matvecs": int(relit_stats["transport"]["bounces"]),
               # primary visibility: the relight reshades the first bake's kept texel hits
               "capture_method": full_stats.get("capture", {}).get("method", full_stats.get("capture_method")),
               "kept_hits_bytes": int(full_stats.get("capture", {}).get("kept_hits_bytes", 0)),
               "relight_primary_rays": int(relit_stats.get("capture", {}).get("primary_rays_traced", -1)),
               "relight_tiles_rasterised": float(relit_stats.get("capture", {}).get("tiles_rasterised", -1)),
               "relight_reshaded_texels": int(relit_stats.get("capture", {}).get("texels_reshaded", 0)),
               # where: in numpy from the kept cache lookups (renderer/reshade.py), or on GL
               "relight_reshaded_on": relit_stats.get("capture", {}).get("reshaded_on"),
               "kept_lookups_bytes": int(full_stats.get("capture", {}).get("kept_lookups_bytes", 0)),
               # the edge refiner's sub-texel rays: the full bake traces them all, the relight reshades the
               # kept ones and traces the edge texels they lack (a moved shadow's border)
               "kept_edge_hits_bytes": int(full_stats.get("capture", {}).get("kept_edge_hits_bytes", 0)),
               "full_edge_rays": int(full_stats.get("capture", {}).get("edge_rays_traced", 0)),
               "relight_edge_rays": int(relit_stats.get("capture", {}).get("edge_rays_traced", 0)),
               "relight_edge_texels_reused": int(relit_stats.get("capture", {}).get("edge_texels_reused", 0)),
               "relight_edge_texels": int(relit_stats.get("capture", {}).get("edge_texels_refined", 0)),
               "full_timings": full_stats["timings"],
               "relight_timings": relit_stats["timings"]}
        rows.append(row)
        print(f"{case.name:22s} full {full_s:6.2f} s  relight {relit_s:6.2f} s  x{row['speedup']:.1f} "
              f"(CPU x{row['cpu_speedup']:.1f})  "
              f"relight vs full {row['relight_vs_full']:.1e}  sh_rel_err {row['sh_rel_err_relight']:.4f} "
              f"edge rays {row['full_edge_rays']} -> {row['relight_edge_rays']} "
              f"(moving the light changed the probes by {row['moved_vs_first']:.1%})", flush=True)
    result = {**git_commit(), "machine": machine_info(), "preset": args.preset, "gt_rays": args.gt_rays,
              "note": args.note,
              "rows": rows}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    if "PROBEBAKE_SCENES" not in os.environ:
        print("note: PROBEBAKE_SCENES is not set: only the procedural scenes run")
    raise SystemExit(main())
