"""Benchmark harness: run time against error, probebake against a path tracer.

    python -m bench.run [--quick] [--scenes a,b] [--no-probebake] [--no-mitsuba]

For every scene: one probe volume (a lattice inside the scene's bounds), probebake's
presets (and, in the full run, single-setting variations) baked with
`renderer.bake.bake_scene` and timed whole; the Mitsuba reference at 4k..256k rays per
probe, timed; both scored against the reference's ground truth (>= 1M rays per probe in
the full run, fewer in --quick) on the SAME probe positions: the ones the bake wrote in
`v0_positions`, valid and relocated probes only. Both methods are timed warm: probebake bakes on one
GpuContext kept across bakes after an untimed warm-up bake (`load_bake_api`), the reference after an
untimed JIT warm-up; each still pays its own scene build per scene. Rows:
`scene, method, setting, seconds, sh_rel_err, irr_rel_rms, max_probe_err` (+ irr_true_rms,
probes). Writes bench/results/{quick,full}.json and one time-vs-error chart per scene
(bench/results/{quick,full}_<scene>.png).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from bench import metrics
from bench.provenance import provenance
from bench.sh import fibonacci_sphere

RESULTS = Path(__file__).resolve().parent / "results"
SOURCE = provenance()   # taken at import: before a run rewrites the tracked result files

INSET = 0.15  # probe lattice spans the bounds minus this fraction at each side
BIG_TRIANGLES = 20_000


@dataclass
class Case:
    """One benchmark scene: a probebake Scene and its probe volumes (CONTRACT.md specs)."""

    name: str
    scene: object
    volumes: list[dict]
    notes: list[str] = field(default_factory=list)


@dataclass
class Mode:
    quick: bool
    resolution: int           # probes per axis
    gt_rays: int              # ground-truth rays per probe
    irr_rays: int             # rays per normal for irr_true_rms
    sweep: tuple[int, ...]    # reference rays per probe
    variations: tuple[tuple[str, dict], ...]
    big_variations: tuple[tuple[str, dict], ...]  # for scenes of over BIG_TRIANGLES triangles
    repeats: int = 3          # each timed row is the fastest of this many warm runs, both methods

    @property
    def label(self) -> str:
        return "quick" if self.quick else "full"


# the quick sweep starts at 1k rays so that the reference's time at 2% SH error (the small scenes reach it
# below 4k rays) is interpolated, not the 4k point's upper bound
# the quick run's target_error row (issue 12: the time at <= 2% SH error with the settings the ladder picks)
TARGET_2PCT = ("default", {"target_error": 0.02})
QUICK = Mode(True, 3, 1 << 19, 1 << 11, (1 << 10, 1 << 12, 1 << 14, 1 << 16),
             (("draft", {}), ("default", {}), TARGET_2PCT),  # "high" alone takes ~30 s on the Cornell room
             (("draft", {}), ("default", {}), TARGET_2PCT))  # godot_occlusion_room (63k triangles): ~1.5 + 3.5 s
FULL = Mode(False, 4, 1 << 21, 1 << 12, (1 << 12, 1 << 14, 1 << 16, 1 << 18),
            (("draft", {}), ("default", {}), ("high", {}),
             ("default", {"cube_resolution": 16}), ("default", {"cube_resolution": 64}),
             ("default", {"bounce_tolerance": 1e-3}), ("default", {"bounce_tolerance": 1e-5}),
             ("default", {"gather_rays": 64}), ("default", {"gather_rays": 256})),
            (("draft", {}), ("default", {}), ("high", {})))


# --------------------------------------------------------------------------- scenes

def lattice_volume(bounds: np.ndarray, resolution, name: str = "v") -> dict:
    """A volume spec spanning `bounds` (2, 3) minus INSET at each side."""
    lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
    pad = INSET * (hi - lo)
    return {"name": name, "min": (lo + pad).tolist(), "max": (hi - pad).tolist(),
            "resolution": [int(r) for r in resolution]}


def lattice_positions(volume: dict) -> np.ndarray:
    """(N, 3) lattice points of an AABB volume from min to max inclusive, x fastest, then y, z."""
    axes = [np.linspace(volume["min"][i], volume["max"][i], volume["resolution"][i]) for i in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)


REAL_SCENES = (
    ("bevy_cornell_box", "bevy_cornell_box/CornellBox.glb"),
    ("cornellbox_vinc3r", "cornellbox_vinc3r_gltf/cornellBox-2.80-Eevee-gltf.gltf"),
    ("godot_occlusion_room", "godot_occlusion_room/room.glb"),
    ("bevy_pccm_room", "bevy_pccm_room/PCCMExample.glb"),
)


def build_cases(mode: Mode, only: set[str] | None) -> list[Case]:
    """Procedural scenes always; the real ones when PROBEBAKE_SCENES names their folder."""
    from renderer.scene_types import Light
    from tests import scenes as procedural

    n = mode.resolution
    cases = []
    for name, scene, res in (
        ("cornell_room", procedural.cornell_room(), (n, n, n)),
        ("furnace_box", procedural.furnace_box(albedo=0.5), (n, n, n)),
        ("two_rooms", procedural.two_rooms(), (2 * ((n + 1) // 2), n, n)),  # even along x: no wall probes
    ):
        if only is None or name in only:
            cases.append(Case(name, scene, [lattice_volume(scene.bounds, res)]))
    root = os.environ.get("PROBEBAKE_SCENES", "")
    wanted = [(k, rel) for k, rel in REAL_SCENES if only is None or k in only]
    if not wanted:
        return cases
    if not root or not Path(root).is_dir():
        print(f"real scenes skipped: PROBEBAKE_SCENES={root!r} is not a folder", file=sys.stderr)
        return cases
    from renderer.scene import load_scene

    for name, rel in wanted:
        path = Path(root) / rel
        if not path.exists():
            print(f"{name} skipped: {path} not found", file=sys.stderr)
            continue
        try:
            scene = load_scene(path)
        except Exception as exc:  # noqa: BLE001 - a broken loader must not stop the bench
            print(f"{name} skipped: load_scene failed: {exc}", file=sys.stderr)
            continue
        notes = []
        if name == "godot_occlusion_room":
            # The file has no light: one white point light under the ceiling, in the open.
            scene.lights.append(Light("point", color=np.ones(3), intensity=40.0,
                                      position=np.array([0.5, 4.0, 0.5]), name="bench_light"))
            notes.append("bench added a 40 cd white point light at (0.5, 4.0, 0.5)")
        cases.append(Case(name, scene, [lattice_volume(scene.bounds, (n, n, n))], notes))
    return cases


# --------------------------------------------------------------------------- probebake

def load_bake_api(warm: bool = True):
    """renderer.bake.bake_scene (imported only when probebake rows are wanted). warm: as a service
    worker bakes (service/worker.py): on one GpuContext kept across bakes (its compiled programs
    cached), after one untimed warm-up bake of a 12-triangle box in this process (imports, the GL
    driver's first context and its shader compiles), as the reference gets an untimed JIT warm-up.
    Every cost a warm worker pays per bake stays timed: the bake's ray-caster build, its cache, its
    GPU objects (made and released per bake), its files."""
    from renderer.bake import bake_scene

    if not warm:
        return bake_scene
    from renderer.gpu import GpuContext
    from tests.scenes import furnace_box

    gpu = GpuContext()
    box = furnace_box(albedo=0.5)
    with tempfile.TemporaryDirectory(prefix="probebake-bench-warmup-") as out:
        bake_scene(box, [lattice_volume(box.bounds, (2, 2, 2))], out, preset="draft", gpu=gpu)

    def warm_bake(*args, **kwargs):
        return bake_scene(*args, gpu=gpu, **kwargs)

    return warm_bake


def run_bake(bake_scene, case: Case, preset: str, settings: dict) -> dict:
    """Bake once into a temporary folder: {'seconds', 'sh', 'positions', 'valid', 'stats'}."""
    with tempfile.TemporaryDirectory(prefix="probebake-bench-") as out:
        t0 = time.perf_counter()
        bake_scene(case.scene, case.volumes, out, preset=preset, settings=dict(settings))
        seconds = time.perf_counter() - t0
        data = np.load(Path(out) / "probes.npz")
        sh = np.asarray(data["v0_sh"], np.float64)
        positions = np.asarray(data["v0_positions"], np.float64)
        state = np.asarray(data["v0_state"]) if "v0_state" in data else np.zeros(len(sh), np.uint8)
        stats = {}
        stats_path = Path(out) / "stats.json"
        if stats_path.exists():
            stats = json.loads(stats_path.read_text())
        manifest = {}
        if (Path(out) / "manifest.json").exists():
            manifest = json.loads((Path(out) / "manifest.json").read_text())
    return {"seconds": seconds, "sh": sh, "positions": positions, "valid": state <= 1,
            "stats": stats, "manifest": manifest}


def _includes_punctual_direct(bake: dict, settings: dict) -> bool:
    conv = bake.get("manifest", {}).get("conventions", {})
    for key in ("include_punctual_direct", "punctual_direct_included"):
        if key in conv:
            return bool(conv[key])
    return bool(settings.get("include_punctual_direct", False))


def setting_label(preset: str, settings: dict) -> str:
    return preset + "".join(f"+{k}={v}" for k, v in settings.items())


# --------------------------------------------------------------------------- one scene

def score(sh: np.ndarray, gt: np.ndarray, e_true: np.ndarray, normals: np.ndarray) -> dict:
    return {"sh_rel_err": metrics.sh_rel_err(sh, gt), "irr_rel_rms": metrics.irr_rel_rms(sh, gt),
            "max_probe_err": metrics.max_probe_err(sh, gt),
            "irr_true_rms": metrics.irr_true_rms(sh, e_true, normals)}


def black_reference_probes(sh_ref: np.ndarray) -> np.ndarray:
    """Indices of probes whose reference SH is (almost) zero while others are lit."""
    norms = np.linalg.norm(sh_ref.reshape(len(sh_ref), -1), axis=1)
    return np.flatnonzero(norms <= 1e-6 * max(norms.mean(), 1e-300))


def emitters_facing_surfaces(case: Case) -> float:
    """Fraction of emitter area whose front face meets geometry within 1% of the scene
    diagonal (an emitter pointing into a wall: usually a winding mistake)."""
    from bench import reference as R

    s = case.scene
    em = R.triangle_emission(s).max(axis=1) > 0
    if not em.any():
        return 0.0
    mi = R.import_mitsuba()
    diag = float(np.linalg.norm(s.bounds[1] - s.bounds[0]))
    c = s.triangles[em].mean(axis=1)
    n = s.face_normals[em]
    ray = R.rays_from_numpy(mi, (c + 1e-4 * diag * n).T, n.T)
    ray.maxt = mi.Float(np.full(len(c), 0.01 * diag, np.float32))
    blocked = np.array(R.reference_scene(s).mi_scene.ray_test(ray), dtype=bool).reshape(-1)
    area = s.triangle_areas[em]
    return float(area[blocked].sum() / area.sum())


def bench_case(case: Case, mode: Mode, bake_scene, do_mitsuba: bool) -> tuple[list[dict], dict]:
    """All rows of one scene and its summary."""
    from bench import reference as R

    rows: list[dict] = []
    summary: dict = {"notes": list(case.notes), "volumes": case.volumes,
                     "triangles": case.scene.triangle_count}
    print(f"\n== {case.name} ({case.scene.triangle_count} triangles)", flush=True)
    R._SCENES.pop(case.scene.content_hash(), None)  # time a fresh build
    t0 = time.perf_counter()
    ref = R.reference_scene(case.scene)
    summary["reference_build_seconds"] = time.perf_counter() - t0
    summary["reference_warnings"] = list(ref.warnings)
    facing = emitters_facing_surfaces(case)
    if facing > 0:
        msg = f"{facing:.0%} of the emitter area faces a surface within 1% of the diagonal"
        summary["notes"].append(msg)
        print(f"   WARNING: {msg} (winding?)", flush=True)

    bakes = []
    if bake_scene is not None:
        big = case.scene.triangle_count > BIG_TRIANGLES
        for preset, settings in (mode.big_variations if big else mode.variations):
            label = setting_label(preset, settings)
            try:
                bake = run_bake(bake_scene, case, preset, settings)
                for _ in range(mode.repeats - 1):   # the same bake again (deterministic): its fastest time
                    bake["seconds"] = min(bake["seconds"], run_bake(bake_scene, case, preset, settings)["seconds"])
                bakes.append((label, settings, bake))
                print(f"   baked {label}: {bakes[-1][2]['seconds']:.2f} s", flush=True)
            except Exception as exc:  # noqa: BLE001 - one failing setting must not stop the bench
                print(f"   bake {label} FAILED: {exc}", flush=True)
                traceback.print_exc(limit=3)
                summary.setdefault("bake_failures", {})[label] = str(exc)
    if bakes:
        base = next((b for lbl, _, b in bakes if lbl == "default"), bakes[0][2])
        positions, valid = base["positions"], base["valid"]
    else:
        positions = np.concatenate([lattice_positions(v) for v in case.volumes])
        valid = np.ones(len(positions), bool)
    summary["probes"] = int(valid.sum())
    summary["probes_excluded"] = int((~valid).sum())
    pos = positions[valid]
    if not len(pos):
        print("   no valid probes: skipped", flush=True)
        return rows, summary

    normals = fibonacci_sphere(metrics.IRR_NORMALS)
    t0 = time.perf_counter()
    gt = R.ground_truth_sh(case.scene, pos, mode.gt_rays)
    e_true = R.ground_truth_irradiance(case.scene, pos, normals, mode.irr_rays)
    summary.update({
        "gt_rays_per_probe": gt.rays, "gt_rel_noise": gt.rel_noise,
        "gt_max_probe_noise": float(gt.noise.max()),
        "gt_seconds": time.perf_counter() - t0, "gt_probes_traced": gt.traced,
        "irr_true_rays_per_normal": mode.irr_rays,
        "l2_floor_irr_true_rms": metrics.irr_true_rms(gt.sh, e_true, normals),
    })
    print(f"   ground truth: {gt.rays} rays/probe, noise {gt.rel_noise:.2e} "
          f"({gt.traced} probes traced, {summary['gt_seconds']:.1f} s); "
          f"L2 floor irr_true_rms {summary['l2_floor_irr_true_rms']:.3f}", flush=True)

    direct_cache: dict[bytes, np.ndarray] = {}
    for label, settings, bake in bakes:
        bpos = bake["positions"][bake["valid"]]
        if len(bpos) != len(pos) or not np.array_equal(bpos, pos):
            # another preset relocated or classified probes differently: score it on its own
            # positions (the per-probe cache traces only the probes that are new)
            bgt = R.ground_truth_sh(case.scene, bpos, mode.gt_rays)
            be_true = R.ground_truth_irradiance(case.scene, bpos, normals, mode.irr_rays)
            ref_sh = bgt.sh
        else:
            ref_sh, be_true = gt.sh, e_true
        if _includes_punctual_direct(bake, settings):
            key = bpos.tobytes()
            if key not in direct_cache:
                direct_cache[key] = R.punctual_direct_sh(case.scene, bpos)
            ref_sh = ref_sh + direct_cache[key]
        row = {"scene": case.name, "method": "probebake", "setting": label, "seconds": bake["seconds"],
               **score(bake["sh"][bake["valid"]], ref_sh, be_true, normals), "probes": len(bpos)}
        black = black_reference_probes(ref_sh)
        if len(black):
            row["black_reference_probes"] = bpos[black].tolist()
            print(f"   {label}: {len(black)} valid probe(s) see no light in the reference (inside "
                  f"geometry?): {np.round(bpos[black], 3).tolist()}", flush=True)
        ladder = bake["stats"].get("target_error")
        if ladder:   # settings.target_error: what the ladder chose and estimated
            row["target_error_level"] = ladder["chosen_level"]
            row["target_error_estimate"] = ladder["estimated_error"]
        transport = bake["stats"].get("transport", {})
        for key in ("bounces", "last_relative_change", "converged"):
            if key in transport:
                row[f"transport_{key}"] = transport[key]
        rows.append(row)

    if do_mitsuba:
        # untimed warm-up at the full batch size (JIT kernels, drjit's allocation cache)
        R.incident_radiance_sh(case.scene, pos[:1], R.BATCH_RAYS, seed=12345)
        for rays in mode.sweep:
            # the fastest of `repeats` runs with the same seed (the same kernels: the first run of a
            # sweep point can pay JIT compiles that the warm-up's batch shape did not; issue 12 saw the
            # 1k-ray point take longer than the 4k-ray one), plus the scene build once
            times = []
            for _ in range(mode.repeats):
                t0 = time.perf_counter()
                sh = R.incident_radiance_sh(case.scene, pos, rays, seed=rays)
                times.append(time.perf_counter() - t0)
            seconds = min(times) + summary["reference_build_seconds"]
            rows.append({"scene": case.name, "method": "mitsuba", "setting": f"{rays // 1024}k rays",
                         "seconds": seconds, **score(sh, gt.sh, e_true, normals), "probes": len(pos),
                         "rays_per_probe": rays, "mrays_per_s": rays * len(pos) / seconds / 1e6})
    for row in rows:
        print("   " + format_row(row), flush=True)
    for target in TARGETS:
        summary.update(time_at_target(rows, target))
    for target in TARGETS:
        pct = f"{target * 100:g}"
        if f"time_ratio_at_{pct}pct" in summary:
            pb, mt = summary[f"probebake_seconds_at_{pct}pct"], summary[f"mitsuba_seconds_at_{pct}pct"]
            print(f"   at sh_rel_err {pct}%: probebake {pb:.2f} s ({summary[f'probebake_setting_at_{pct}pct']}), "
                  f"mitsuba {mt:.2f} s (interpolated): ratio {summary[f'time_ratio_at_{pct}pct']:.2f}", flush=True)
    return rows, summary


TARGETS = (0.01, 0.02)   # sh_rel_err levels the summaries compare the methods' times at (issue 12: <= 2%)


def time_at_target(rows: list[dict], target: float = 0.01) -> dict:
    """Seconds each method needs to reach sh_rel_err <= target: probebake's fastest setting that
    does, the reference's by log-log interpolation between the sweep points around it. Keys end
    in `_at_<target in %>pct` (`time_ratio_at_1pct`, `time_ratio_at_2pct`)."""
    out: dict = {}
    pct = f"{target * 100:g}"
    pb = [r for r in rows if r["method"] == "probebake" and r["sh_rel_err"] <= target]
    if pb:
        best = min(pb, key=lambda r: r["seconds"])
        out[f"probebake_seconds_at_{pct}pct"] = best["seconds"]
        out[f"probebake_setting_at_{pct}pct"] = best["setting"]
    # the sweep in the order of its rays (its seconds on a shared CPU need not grow with them); a
    # measured point that reaches the target bounds the interpolated time from above
    sweep = [r for r in rows if r["method"] == "mitsuba"]
    mt = [(r["seconds"], r["sh_rel_err"]) for r in sorted(sweep, key=lambda r: (r.get("rays_per_probe", 0),
                                                                                  r["seconds"]))]
    reached = [t for t, e in mt if e <= target]
    for (t0, e0), (t1, e1) in zip(mt[:-1], mt[1:], strict=True):
        if e0 > target >= e1 and e0 > 0 and e1 > 0:
            f = np.log(target / e0) / np.log(e1 / e0)
            out[f"mitsuba_seconds_at_{pct}pct"] = float(np.exp(np.log(t0) + f * np.log(t1 / t0)))
            break
    else:
        if mt and mt[0][1] <= target:
            out[f"mitsuba_seconds_at_{pct}pct"] = mt[0][0]  # an upper bound: its cheapest point already does
        elif len(mt) >= 2 and mt[-1][1] < mt[-2][1]:
            # beyond the sweep: extend the last segment's power law (marked as extrapolated)
            (t0, e0), (t1, e1) = mt[-2], mt[-1]
            f = np.log(target / e0) / np.log(e1 / e0)
            out[f"mitsuba_seconds_at_{pct}pct"] = float(np.exp(np.log(t0) + f * np.log(t1 / t0)))
            out[f"mitsuba_at_{pct}pct_extrapolated"] = True
    key = f"mitsuba_seconds_at_{pct}pct"
    if reached and (key not in out or min(reached) < out[key]):
        out[key] = min(reached)
        out.pop(f"mitsuba_at_{pct}pct_extrapolated", None)
    if f"probebake_seconds_at_{pct}pct" in out and f"mitsuba_seconds_at_{pct}pct" in out:
        out[f"time_ratio_at_{pct}pct"] = out[f"probebake_seconds_at_{pct}pct"] / out[f"mitsuba_seconds_at_{pct}pct"]
    return out


# --------------------------------------------------------------------------- output

COLUMNS = ("scene", "method", "setting", "seconds", "sh_rel_err", "irr_rel_rms", "max_probe_err",
           "irr_true_rms")


def format_row(row: dict) -> str:
    cells = []
    for col in COLUMNS:
        v = row.get(col, "")
        if isinstance(v, float):
            v = f"{v:.3f}" if col == "seconds" else f"{v:.2e}"
        cells.append(str(v))
    return " | ".join(cells)


def print_table(rows: list[dict]) -> str:
    """Markdown table of all rows (printed and returned)."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + format_row(r) + " |" for r in rows]
    text = "\n".join(lines)
    print("\n" + text)
    return text


def draw_charts(rows: list[dict], summaries: dict, mode: Mode) -> list[str]:
    """One log-log time vs sh_rel_err chart per scene, both methods. Returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for scene in dict.fromkeys(r["scene"] for r in rows):
        fig, ax = plt.subplots(figsize=(6.4, 4.4))
        for method, style in (("mitsuba", "o-"), ("probebake", "s--")):
            pts = sorted((r["seconds"], r["sh_rel_err"], r["setting"]) for r in rows
                         if r["scene"] == scene and r["method"] == method and r["sh_rel_err"] > 0)
            if not pts:
                continue
            xs, ys, labels = zip(*pts, strict=True)
            ax.plot(xs, ys, style, label=method)
            for x, y, lbl in pts:
                ax.annotate(lbl, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
        noise = summaries.get(scene, {}).get("gt_rel_noise")
        if noise:
            ax.axhline(noise, color="grey", lw=0.8, ls=":", label=f"ground-truth noise ({noise:.1e})")
        ax.axhline(0.01, color="tab:red", lw=0.8, ls="-.", label="1% target")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("seconds (whole bake / all probes)")
        ax.set_ylabel("sh_rel_err")
        ax.set_title(f"{scene} ({mode.label})")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        name = f"{mode.label}_{scene}.png"
        fig.savefig(RESULTS / name, dpi=110)
        plt.close(fig)
        files.append(name)
    return files


def machine_info() -> dict:
    info = {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count()}
    try:
        import drjit
        import mitsuba

        info.update(mitsuba=mitsuba.__version__, drjit=drjit.__version__,
                    libllvm=os.environ.get("DRJIT_LIBLLVM_PATH", ""))
    except ImportError:
        pass
    return info


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="3^3 probes, fewer rays: under 5 minutes")
    parser.add_argument("--scenes", default="", help="comma-separated subset of scene names")
    parser.add_argument("--no-probebake", action="store_true")
    parser.add_argument("--no-mitsuba", action="store_true", help="skip the reference's rays sweep")
    parser.add_argument("--gt-rays", type=int, default=0, help="ground-truth rays per probe (override)")
    parser.add_argument("--probes", type=int, default=0, help="probes per axis (override)")
    args = parser.parse_args(argv)
    mode = QUICK if args.quick else FULL
    if args.gt_rays or args.probes:
        mode = replace(mode, gt_rays=args.gt_rays or mode.gt_rays, resolution=args.probes or mode.resolution)
    only = set(filter(None, args.scenes.split(","))) or None

    from bench import reference as R

    try:
        R.import_mitsuba()
    except ImportError as exc:
        print(f"bench: {exc}", file=sys.stderr)
        return 2
    t_start = time.perf_counter()
    bake_scene = None if args.no_probebake else load_bake_api()
    cases = build_cases(mode, only)
    rows, summaries = [], {}
    for case in cases:
        case_rows, summaries[case.name] = bench_case(case, mode, bake_scene, not args.no_mitsuba)
        rows += case_rows
    RESULTS.mkdir(parents=True, exist_ok=True)
    table = print_table(rows)
    charts = draw_charts(rows, summaries, mode) if rows else []
    total = time.perf_counter() - t_start
    out = {
        "mode": mode.label, "total_seconds": total, "machine": machine_info(),
        "settings": {"probes_per_axis": mode.resolution, "gt_rays_per_probe": mode.gt_rays,
                     "irr_true_rays_per_normal": mode.irr_rays, "reference_sweep": list(mode.sweep),
                     "probebake": [setting_label(p, s) for p, s in mode.variations],
                     "probebake_available": bake_scene is not None,
                     "timing": f"each row's seconds: the fastest of {mode.repeats} warm runs (probebake: one "
                               f"GL context and compiled programs kept across bakes, after an untimed warm-up "
                               f"bake; the reference: after an untimed warm-up trace, plus its scene build)"},
        "columns": list(COLUMNS), "rows": rows, "scenes": summaries, "charts": charts,
        "reference_stats": R.trace_stats(), "table_markdown": table,
    }
    path = RESULTS / f"{mode.label}.json"
    path.write_text(json.dumps({**SOURCE, **out}, indent=1, default=_json_default))
    print("\nscene: default sh_rel_err, time ratio probebake / mitsuba at 1% and 2%, reference Mrays/s")
    for name, summ in summaries.items():
        default = next((r for r in rows if r["scene"] == name and r["setting"] == "default"), None)
        speeds = [r["mrays_per_s"] for r in rows if r["scene"] == name and r["method"] == "mitsuba"]
        print(f"  {name}: {default['sh_rel_err']:.2e}" if default else f"  {name}: -", end="")
        for pct in ("1", "2"):
            key = f"time_ratio_at_{pct}pct"
            print(f", ratio at {pct}% {summ[key]:.2f}" if key in summ else f", ratio at {pct}% -", end="")
        print(f", {max(speeds):.2f} Mrays/s" if speeds else "")
    print(f"\nwrote {path} and {len(charts)} charts in {total:.0f} s")
    return 0


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


if __name__ == "__main__":
    raise SystemExit(main())
