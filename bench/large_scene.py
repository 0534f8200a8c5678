"""A large real scene against the reference (python -m bench.large_scene).

Crytek Sponza (262k triangles, `$PROBEBAKE_SCENES/khronos_sponza/Sponza.gltf`) as issue 16 tried it:
an untextured, opaque, double-sided copy built here in code (so that the Mitsuba reference sees
exactly the same scene), one 400 cd white point light at (0, 3, 0), a 14 x 7 x 6 lattice over the
atrium, baked whole at one preset (default: `default`) and timed from the call to its return. A
deterministic sample of 16 captured probes is scored against the bench's own reference
(bench/reference.py, 262k rays per probe by default, cached like bench/run.py's ground truth) at the
positions the bake captured them; Mitsuba at 16k rays/probe is scored beside it for scale.

`--spacing 1` is issue 12's case instead: a lattice of ~1 m cells over the building's interior
(`interior_volume`, 3,744 lattice points, the ~2,000 outside walls and columns captured), the
same scoring, written to bench/results/large_scene_1m.json.

Writes bench/results/large_scene.json (commit, machine, time, peak RSS, cache points, warnings,
sh_rel_err, band-0 ratios) and prints a summary. Options: --preset, --gt-rays, --sample,
--settings '{"cache_max_points": 400000}', --out, --variants '[{"cache_density": 96}]' (each
variant baked and scored the same way in its own process, so that its peak RSS is its own, and
summarised under `variants`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
SPONZA = "khronos_sponza/Sponza.gltf"
LIGHT_POSITION = (0.0, 3.0, 0.0)
LIGHT_INTENSITY = 400.0
ATRIUM = {"name": "atrium", "min": [-11.0, 0.5, -3.2], "max": [11.0, 9.0, 3.2], "resolution": [14, 7, 6]}
# the building's inside (not the file's box, which holds the roof, the eaves and the ground outside):
# found by rays from the atrium, the arcades and the galleries; the ground floor's walls stand at
# x -11.4 / 10.4 and z -5.2 / 4.6, the upper floor's at x -12.0 / 11.0 and z -6.3 / 5.4, its ceiling
# at y 11.0. Lattice points inside walls and columns are classified inside and not captured.
INTERIOR_MIN = (-12.0, 0.25, -6.2)
INTERIOR_MAX = (11.0, 10.8, 5.4)


def interior_volume(spacing: float) -> dict:
    """A lattice over the building's inside with cells of about `spacing` metres (issue 12's
    "1 m lattice over its interior": 24 x 12 x 13 = 3,744 probes at 1 m)."""
    lo, hi = np.array(INTERIOR_MIN), np.array(INTERIOR_MAX)
    res = [max(2, int(round(e / spacing)) + 1) for e in hi - lo]
    return {"name": f"interior_{spacing:g}m", "min": list(INTERIOR_MIN), "max": list(INTERIOR_MAX),
            "resolution": res}


def sponza_scene(root: str | os.PathLike):
    """The shared Sponza, untextured, opaque (the loader keeps no alpha), double-sided, lit by
    one 400 cd point light at (0, 3, 0) and nothing else (no environment)."""
    from renderer.scene import load_scene
    from renderer.scene_types import Light

    scene = load_scene(Path(root) / SPONZA)
    scene.materials = [dataclasses.replace(m, base_color_texture=None, emissive_texture=None,
                                           double_sided=True) for m in scene.materials]
    scene.lights = [Light("point", color=np.ones(3), intensity=LIGHT_INTENSITY,
                          position=np.array(LIGHT_POSITION), name="bench_light")]
    scene.environment = np.zeros(3)
    scene.source_hash = ""
    return scene


def git_commit() -> dict:
    """The commit this ran from and whether its code had uncommitted changes (bench/provenance.py)."""
    from bench.provenance import git_commit as commit_of_code

    return commit_of_code()


def peak_rss_bytes() -> int:
    from renderer.memory import peak_rss_bytes as own_peak  # VmHWM: not the spawning parent's ru_maxrss

    return own_peak()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--settings", default="{}", help="JSON object of setting overrides")
    parser.add_argument("--gt-rays", type=int, default=1 << 18, help="reference rays per probe")
    parser.add_argument("--sample", type=int, default=16, help="probes scored against the reference")
    parser.add_argument("--spacing", type=float, default=None,
                        help="a lattice of ~SPACING m cells over the building's interior instead of the atrium's "
                             "14 x 7 x 6 (default out: bench/results/large_scene_<SPACING>m.json)")
    parser.add_argument("--out", default=None, help="default bench/results/large_scene.json")
    parser.add_argument("--variants", default="[]", help="JSON list of setting overrides, each run in its own process")
    args = parser.parse_args(argv)
    if args.spacing is not None and not args.spacing > 0:
        parser.error(f"--spacing must be > 0 metres, got {args.spacing}")
    volume = ATRIUM if args.spacing is None else interior_volume(args.spacing)
    if args.out is None:
        name = "large_scene.json" if args.spacing is None else f"large_scene_{args.spacing:g}m.json"
        args.out = str(RESULTS / name)
    root = os.environ.get("PROBEBAKE_SCENES", "")
    if not root or not (Path(root) / SPONZA).is_file():
        print(f"large_scene skipped: {SPONZA} not under PROBEBAKE_SCENES={root!r}", file=sys.stderr)
        return 0
    from bench import metrics
    from bench import reference as R
    from bench.run import black_reference_probes, machine_info
    from renderer.bake import bake_scene

    overrides = json.loads(args.settings)
    scene = sponza_scene(root)
    print(f"Sponza: {scene.triangle_count} triangles, volume {volume['name']} {volume['resolution']}, "
          f"preset {args.preset} {overrides or ''}", flush=True)
    with tempfile.TemporaryDirectory(prefix="probebake-large-") as out:
        t0 = time.perf_counter()
        stats = bake_scene(scene, [volume], out, preset=args.preset, settings=overrides)
        seconds = time.perf_counter() - t0
        rss_after_bake = peak_rss_bytes()
        data = np.load(Path(out) / "probes.npz")
        sh = np.asarray(data["v0_sh"], np.float64)
        positions = np.asarray(data["v0_positions"], np.float64)
        captured = np.flatnonzero(np.asarray(data["v0_state"]) <= 1)
    print(f"baked in {seconds:.1f} s, peak RSS {rss_after_bake / 2**30:.2f} GiB, "
          f"{stats['surface_cache']['points']} cache points, {len(captured)} probes captured", flush=True)
    for w in stats.get("warnings", []):
        print(f"   warning: {w['message'] if isinstance(w, dict) else w}", flush=True)
    pick = np.sort(np.random.default_rng(16).choice(captured, size=min(args.sample, len(captured)),
                                                    replace=False))
    t1 = time.perf_counter()
    gt = R.ground_truth_sh(scene, positions[pick], rays_per_probe=args.gt_rays, cache_dir=RESULTS / "cache")
    gt_seconds = time.perf_counter() - t1
    t2 = time.perf_counter()
    mi16 = R.incident_radiance_sh(scene, positions[pick], 1 << 14, seed=7)
    mi_seconds = time.perf_counter() - t2
    ours = sh[pick]
    ref0 = gt.sh[:, 0].mean(axis=1)
    band0 = ours[:, 0].mean(axis=1) / np.maximum(ref0, metrics.PROBE_NORM_FLOOR * ref0.mean())
    black = black_reference_probes(gt.sh)
    lit = np.ones(len(pick), bool)
    lit[black] = False
    result = {
        **git_commit(), "machine": machine_info(), "scene": SPONZA, "triangles": scene.triangle_count,
        "light": {"kind": "point", "intensity_cd": LIGHT_INTENSITY, "position": list(LIGHT_POSITION)},
        "volume": volume, "preset": args.preset, "settings": overrides,
        "seconds": round(seconds, 2), "peak_rss_bytes": rss_after_bake,
        # the machine's load when the bake ended: on a shared machine wall times stretch with it
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "bake_peak_rss_bytes": stats.get("peak_rss_bytes"),
        "cache_points": stats["surface_cache"]["points"], "surface_cache": stats["surface_cache"],
        "timings": stats.get("timings"), "warnings": stats.get("warnings", []),
        "probes_captured": int(len(captured)), "probes_total": int(len(positions)),
        "capture_method": stats.get("capture_method"), "capture": stats.get("capture"),
        "texel_direct_light": stats.get("texel_direct_light"), "sample": pick.tolist(),
        "sample_positions": np.round(positions[pick], 4).tolist(),
        "gt_rays": int(args.gt_rays), "gt_rel_noise": gt.rel_noise, "gt_traced": gt.traced,
        "gt_seconds": round(gt_seconds, 2),
        "sh_rel_err": metrics.sh_rel_err(ours, gt.sh), "irr_rel_rms": metrics.irr_rel_rms(ours, gt.sh),
        "max_probe_err": metrics.max_probe_err(ours, gt.sh),
        "band0_ratio": [round(float(b), 4) for b in band0],
        # as bench/run.py: probes the reference sees as black (sealed pockets) stay in the headline,
        # listed here, with the error over the others beside it
        "black_reference_probes": pick[black].tolist(),
        "sh_rel_err_lit_probes": metrics.sh_rel_err(ours[lit], gt.sh[lit]) if lit.any() else None,
        "sh_sample": np.round(ours, 7).tolist(), "sh_reference": np.round(gt.sh, 7).tolist(),
        "mitsuba_16k": {"sh_rel_err": metrics.sh_rel_err(mi16, gt.sh), "seconds": round(mi_seconds, 2)},
    }
    print(f"sh_rel_err {result['sh_rel_err']:.4f} (reference noise {gt.rel_noise:.4f}; Mitsuba 16k rays "
          f"{result['mitsuba_16k']['sh_rel_err']:.4f}), irr_rel_rms {result['irr_rel_rms']:.4f}, "
          f"max_probe_err {result['max_probe_err']:.4f}, band 0 ratio {band0.min():.3f}..{band0.max():.3f}; "
          f"{len(black)} probe(s) black in the reference, without them {result['sh_rel_err_lit_probes']}",
          flush=True)
    result["variants"] = run_variants(json.loads(args.variants), args)
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=2))
    print(f"wrote {out_path}")
    return 0


def run_variants(variants: list[dict], args) -> list[dict]:
    """Each settings dict baked and scored by this script in a child process (its own peak RSS);
    their headline figures."""
    rows = []
    for overrides in variants:
        with tempfile.TemporaryDirectory(prefix="probebake-large-variant-") as tmp:
            out = Path(tmp) / "variant.json"
            cmd = [sys.executable, "-m", "bench.large_scene", "--preset", args.preset, "--gt-rays", str(args.gt_rays),
                   "--sample", str(args.sample), *(["--spacing", str(args.spacing)] if args.spacing else []),
                   "--settings", json.dumps(overrides), "--out", str(out)]
            subprocess.run(cmd, check=True)
            data = json.loads(out.read_text())
        rows.append({k: data.get(k) for k in ("settings", "seconds", "peak_rss_bytes", "bake_peak_rss_bytes",
                                             "cache_points", "timings", "sh_rel_err", "irr_rel_rms",
                                             "max_probe_err", "band0_ratio", "warnings")})
        print(f"variant {overrides}: sh_rel_err {data['sh_rel_err']:.4f}, {data['seconds']:.0f} s, "
              f"peak RSS {data['peak_rss_bytes'] / 2**30:.2f} GiB", flush=True)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
