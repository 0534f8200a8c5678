"""Capture anti-aliasing (renderer/capture_aa.py): SH error and bake time, with and without edge
sub-texel rays, against raising cube_resolution, A/B in one run.

    python -m bench.capture_aa [--only window,cornell_room,two_rooms,bevy_cornell_box] [--edge 2,4]
                               [--inner 0,0.25,1] [--out PATH]

Cases: the window room of bench/sky.py (48 probes, default preset) under its constant sky and its
HDR image sky, against 2^20-ray reference SH; bench/run.py's quick scenes (3^3 probes, 2^19-ray
reference) at draft and default. Per bake: wall and CPU seconds (this process, all threads: the
machine is shared, so both are noisy), the capture stage's seconds, edge texels refined and their
rays, and (`--inner`: capture_edge_inner_contrast values, the adaptive refinement's) `sh_diff_full`:
the SH difference from the same preset's bake with the full n x n pattern in every edge texel
(capture_edge_inner_contrast 0), relative to its norm. Writes bench/results/capture_aa.json (or --out) and
prints a table.
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

from bench.metrics import sh_rel_err
from bench.provenance import provenance

RESULTS = Path(__file__).resolve().parent / "results"
FINER = [True]   # emptied by --no-finer
ROOM_GT_RAYS = 1 << 20


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


CONTRASTS: list[float] = []   # --contrast: capture_edge_contrast values (else the preset's)
INNER: list[float] = []       # --inner: capture_edge_inner_contrast values (rows beside the preset's own)


def _variants(preset: str, edges: list[int], finer: tuple[int, ...]) -> list[tuple[str, dict]]:
    out: list[tuple[str, dict]] = [(preset, {"capture_edge_samples": 0}), (preset, {})]   # off, the preset's
    out += [(preset, {"capture_edge_samples": e, **({"capture_edge_contrast": c} if c else {})})
            for e in edges for c in (CONTRASTS or [0.0])]
    out += [(preset, {"capture_edge_inner_contrast": v}) for v in INNER]
    out += [(preset, {"capture_edge_samples": 0, "cube_resolution": r}) for r in finer]
    return out


def _diff_full(rows: list[dict]) -> None:
    """Each row's `sh_diff_full`: ||sh - sh_full|| / ||sh_full|| against the row of the same case,
    preset and capture method with capture_edge_inner_contrast 0 (the full n x n pattern), where there is one."""
    import numpy as np
    full = {(r["case"], r["preset"], r["settings"].get("capture_method")): r for r in rows
            if r["settings"].get("capture_edge_inner_contrast") == 0
            and set(r["settings"]) <= {"capture_edge_inner_contrast", "capture_method"}}
    for r in rows:
        ref = full.get((r["case"], r["preset"], r["settings"].get("capture_method")))
        if ref is not None:
            a, b = np.asarray(r["_sh"]), np.asarray(ref["_sh"])
            r["sh_diff_full"] = float(np.linalg.norm(a - b) / np.linalg.norm(b))
    for r in rows:
        r.pop("_sh", None)


def _row(case: str, preset: str, settings: dict, sh, gt, seconds: float, cpu: float, stats: dict) -> dict:
    cap = stats.get("capture", {})
    row = {"case": case, "preset": preset, "settings": settings, "sh_rel_err": sh_rel_err(sh, gt),
           "seconds": round(seconds, 3), "cpu_seconds": round(cpu, 3),
           "capture_seconds": round(float(stats.get("timings", {}).get("capture", 0.0)), 3),
           "capture_method": cap.get("method"), "edge_texels": cap.get("edge_texels_refined", 0),
           "edge_rays": cap.get("edge_rays_traced", 0), "primary_rays": cap.get("primary_rays_traced", 0),
           "edge_texels_full_pattern": cap.get("edge_texels_full_pattern"),
           "_sh": [float(x) for x in sh.ravel()]}   # for `_diff_full`, dropped before writing
    print(f"  {case:28s} {preset:8s} {json.dumps(settings):48s} err {row['sh_rel_err']:.4%}  "
          f"{seconds:6.2f} s  cpu {cpu:6.2f} s  capture {row['capture_seconds']:.2f} s  "
          f"edge texels {row['edge_texels']} rays {row['edge_rays']}", flush=True)
    return row


def window_cases(work: Path, edges: list[int]) -> list[dict]:
    from bench import sky
    from bench.receivers import timed_bake
    from bench.reference import ground_truth_sh
    from renderer.environment import Environment
    from tests import scenes

    hdr_path, image = sky._sky_image(work)
    skies = (("window room, constant sky", {"color": sky.SKY_COLOR}, Environment.constant(sky.SKY_COLOR), None),
             ("window room, HDR image sky", {"image": hdr_path.name, "intensity": 1.0, "rotation_deg": 25.0},
              Environment(image=image, rotation_deg=25.0, source="image", name=hdr_path.name), hdr_path.parent))
    rows = []
    for name, env_settings, env, asset_dir in skies:
        scene = scenes.window_room(ground=True)
        scene.environment_map = env
        gt = None
        rays = [("default", {"capture_method": "rays", "capture_edge_samples": 0}),
                ("default", {"capture_method": "rays"})]
        rays += [("default", {"capture_method": "rays", "capture_edge_inner_contrast": 0.0})] if INNER else []
        variants = _variants("default", edges, (48, 64) if FINER else ()) + rays
        for preset, extra in variants:
            c0 = _cpu()
            out, stats, seconds = timed_bake(scene, [sky.ROOM_VOLUME], work, preset,
                                             {"environment": env_settings, **extra}, asset_dir)
            cpu = _cpu() - c0
            data, keep = sky._captured(out)
            if gt is None:
                gt = ground_truth_sh(scene, data["v0_positions"][keep], ROOM_GT_RAYS).sh
            rows.append(_row(name, preset, extra, data["v0_sh"][keep], gt, seconds, cpu, stats))
    return rows


def run_cases(names: list[str], edges: list[int]) -> list[dict]:
    from bench import reference as R
    from bench.run import QUICK, build_cases, load_bake_api, run_bake

    bake = load_bake_api()
    rows = []
    for case in build_cases(QUICK, set(names)):
        gt = None
        for preset in ("draft", "default"):
            for _, extra in _variants(preset, edges, (2 * (16 if preset == "draft" else 32),) if FINER else ()):
                c0 = _cpu()
                b = run_bake(bake, case, preset, extra)
                cpu = _cpu() - c0
                if gt is None:
                    keep = b["valid"]
                    gt = R.ground_truth_sh(case.scene, b["positions"][keep], QUICK.gt_rays).sh
                rows.append(_row(case.name, preset, extra, b["sh"][keep], gt, b["seconds"], cpu, b["stats"]))
    return rows


def _setting_label(preset: str, settings: dict) -> str:
    if not settings:
        return f"{preset} (its anti-aliasing)"
    return f"{preset}, " + ", ".join(f"{k} {v}" for k, v in settings.items())


def format_table(data: dict) -> str:
    """The README's table (bench/readme_tables.py): one row per bake, in the order run."""
    lines = ["| case | setting | sh_rel_err | SH vs full pattern | bake s | CPU s | capture s | edge texels | "
             "edge rays / primary rays |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        share = f"{r['edge_rays'] / r['primary_rays']:.2f}" if r.get("primary_rays") else "-"
        full = f"{r['sh_diff_full']:.3%}" if "sh_diff_full" in r else "-"
        lines.append(f"| {r['case']} | {_setting_label(r['preset'], r['settings'])} | {r['sh_rel_err']:.2%} | "
                     f"{full} | {r['seconds']:.2f} | {r['cpu_seconds']:.2f} | {r['capture_seconds']:.2f} | "
                     f"{r['edge_texels']:,} | {share} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="window,cornell_room,two_rooms,bevy_cornell_box")
    parser.add_argument("--edge", default="", help="more capture_edge_samples values (rows: 0, the preset's, these)")
    parser.add_argument("--contrast", default="", help="capture_edge_contrast values (default: the preset's)")
    parser.add_argument("--inner", default="", help="capture_edge_inner_contrast values (0: the full pattern, "
                        "the rows' sh_diff_full reference)")
    parser.add_argument("--no-finer", action="store_true", help="leave out the finer cube_resolution rows")
    parser.add_argument("--out", default=None, help="default bench/results/capture_aa.json")
    args = parser.parse_args(argv)
    CONTRASTS[:] = [float(c) for c in args.contrast.split(",") if c]
    INNER[:] = [float(v) for v in args.inner.split(",") if v]
    if args.no_finer:
        FINER.clear()
    names = [n for n in args.only.split(",") if n]
    edges = [int(e) for e in args.edge.split(",") if e]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        if "window" in names:
            rows += window_cases(Path(tmp), edges)
        others = [n for n in names if n != "window"]
        if others:
            rows += run_cases(others, edges)
    _diff_full(rows)
    for r in rows:
        if "sh_diff_full" in r:
            print(f"  {r['case']:28s} {r['preset']:8s} {json.dumps(r['settings']):48s} "
                  f"vs full pattern {r['sh_diff_full']:.4%}  edge rays {r['edge_rays']}")
    out = Path(args.out) if args.out else RESULTS / "capture_aa.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"script": "bench/capture_aa.py", **provenance(),
                                                         "rows": rows}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    t = time.perf_counter()
    code = main()
    print(f"done in {time.perf_counter() - t:.0f} s")
    raise SystemExit(code)
