"""`settings.target_error`: bake a ladder of accuracy levels until the estimated error is below it.

The levels are a coarse level below draft (COARSE, about half of draft's cost: it is there to
compare draft with) and the presets' accuracy settings (draft, default, high: capture resolution,
cache density, gather rays, shadow samples, bounce tolerance, sky strata); what decides the probes
themselves (classification rays, `auto` lattices, relocation) is the request's own preset at
every level, so every level captures the same probes at the same positions. After two levels,
the difference between their SH estimates the finer one's error:

    d = ||S_coarse - S_fine|| / ||S_fine||     (over captured probes, coefficients, channels)

If each level's error is a fraction r of the previous one's and the two errors are independent,
d^2 ~ e_coarse^2 + e_fine^2 = e_fine^2 (1 + 1 / r^2), so e_fine ~ d r / sqrt(1 + r^2). r per step
(LEVEL_ERROR_RATIO) is measured by bench/target_error.py and bench.run against the path tracer. Draft's
error and coarse's share their sign (both are mostly the sparse cache's bias): draft's estimate is
LEVEL_ESTIMATE_FACTOR x d, measured the same way. A target that draft reaches thus costs coarse +
draft (about 1.5x a draft bake), not draft + default (about 6x).
The ladder stops at the first level whose estimate is at or below the target (never before the
second level: one level alone has nothing to be compared with), or at the last level with a
warning naming the estimate. The chosen level's files become the bake; its concrete settings are
the manifest's `settings` (a relight reproduces that level), and stats.json's `target_error`
records every level's seconds, difference and estimate.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .formats import write_json_atomic
from .settings import BakeSettings

LEVELS = ("coarse", "draft", "default", "high")

# the ladder's first level, below the draft preset (not a preset of its own: the ladder bakes it to
# compare draft with): each of draft's error sources made worse by about the same factor (~2x: a 12-texel
# cube, 16 lattice points per diagonal, half the gather rays, no edge rays), so that draft's share of the
# difference is about the same whatever source dominates a scene (an 8-texel cube made the difference
# 7x draft's error where the cube dominates, tests/test_target_error.py's panel, and 1x where the cache
# does). About half of draft's cost (bench.run --quick scenes, 27 probes). Its shadow_ray_budget is
# draft's x (16/24)^2 x 4/8 or less, so that it never integrates an emitter draft would gather (the
# presets' rule, renderer/settings.py).
COARSE = dict(cube_resolution=12, cache_density=16.0, gather_rays=16, emitter_shadow_samples=4,
              probe_emitter_samples=8, shadow_ray_budget=100_000, bounce_tolerance=3e-3, max_bounces=100,
              sky_probe_strata=256, sky_cache_strata=32, sky_edge_rays=4, sky_guide_rays=8,
              capture_edge_samples=0)

# what a level sets: the accuracy of the light transport and the capture, not the probes' plan
ACCURACY_FIELDS = ("cube_resolution", "cache_density", "cache_max_level", "gather_rays", "emitter_shadow_samples",
                   "probe_emitter_samples", "shadow_ray_budget", "bounce_tolerance", "max_bounces",
                   "sky_probe_strata", "sky_cache_strata", "sky_edge_rays", "sky_guide_rays",
                   "capture_edge_samples", "capture_edge_contrast", "capture_edge_inner_contrast")

# e_level / e_previous level, measured (bench/results/quick.json, 6a74385: default / draft SH error over
# the six scenes above their reference noise is 0.38-0.56, median 0.46; bench/results/presets.json:
# high / default on cornellbox_vinc3r 0.73); bench/target_error.py reports how the estimate tracks
LEVEL_ERROR_RATIO = {"default": 0.46, "high": 0.73}

# draft over coarse: their errors are not independent (mostly the same-signed bias of a sparse cache and a
# small cube, which the finer level only shrinks), so d r / sqrt(1 + r^2) underestimates; e_draft / d
# measured on bench.run --quick's scenes above their reference noise (27 probes, draft at 32 gather rays,
# on 16ee732): cornellbox_vinc3r 0.30, godot_occlusion_room 0.37, two_rooms 0.53, bevy_pccm_room 0.62,
# cornell_room 0.75, bevy_cornell_box 0.93; the exact panel of tests/test_target_error.py 0.57. The
# largest with a margin (an estimate too high bakes the next level, one too low misses the target):
LEVEL_ESTIMATE_FACTOR = {"draft": 1.1}

BakeLevel = Callable[[dict, Path, float, float], dict]   # (settings, out_dir, progress from, to) -> stats


def level_settings(preset: str, overrides: dict, level: str) -> dict:
    """The settings dict of one ladder level: the request's overrides (target_error removed) with the
    level's accuracy values under them; the request's own accuracy values win."""
    level_values = _level_values(level)
    out = {k: v for k, v in overrides.items() if k != "target_error"}
    for name in ACCURACY_FIELDS:
        out.setdefault(name, level_values[name])
    return out


def _level_values(level: str) -> dict:
    """Every setting of one ladder level (the coarse level is draft with COARSE on top)."""
    if level == "coarse":
        return BakeSettings.from_preset("draft", COARSE).as_dict()
    return BakeSettings.from_preset(level).as_dict()


def finest_level(settings: BakeSettings) -> BakeSettings:
    """The most the ladder may bake, for memory estimates: with target_error set, `settings` with each
    accuracy value that costs memory raised to at least the last level's; else `settings` itself."""
    if settings.target_error is None:
        return settings
    values = settings.as_dict()
    finest = BakeSettings.from_preset(LEVELS[-1]).as_dict()
    for name in ("cube_resolution", "cache_density", "cache_max_level", "gather_rays", "capture_edge_samples"):
        values[name] = max(values[name], finest[name])
    return BakeSettings.model_validate(values)


def sh_difference(coarse_dir: Path, fine_dir: Path) -> float:
    """d: the relative SH difference of two bakes of the same probes, over the probes both
    captured at the same positions (every volume), 9 coefficients and RGB."""
    a, b = np.load(coarse_dir / "probes.npz"), np.load(fine_dir / "probes.npz")
    num = den = 0.0
    for i in range(int(b["volume_count"])):
        same = (a[f"v{i}_state"] <= 1) & (b[f"v{i}_state"] <= 1) & \
            np.all(a[f"v{i}_positions"] == b[f"v{i}_positions"], axis=1)
        sa, sb = a[f"v{i}_sh"][same].astype(np.float64), b[f"v{i}_sh"][same].astype(np.float64)
        num += float(np.sum((sa - sb) ** 2))
        den += float(np.sum(sb ** 2))
    return float(np.sqrt(num / den)) if den > 0 else 0.0


def estimated_error(difference: float, level: str) -> float:
    """The finer level's SH error from its difference to the level below (module docstring; draft:
    LEVEL_ESTIMATE_FACTOR x d)."""
    if level in LEVEL_ESTIMATE_FACTOR:
        return float(difference * LEVEL_ESTIMATE_FACTOR[level])
    r = LEVEL_ERROR_RATIO[level]
    return float(difference * r / np.sqrt(1.0 + r * r))


def bake_to_target(bake_level: BakeLevel, out_dir: Path, preset: str, overrides: dict, target: float) -> dict:
    """Bake levels into out_dir/.levels/<level> until the estimate reaches `target`; move the chosen
    level's files into out_dir and return its stats (with `target_error` and any warning added)."""
    out_dir = Path(out_dir)
    work = out_dir / ".levels"
    work.mkdir(parents=True, exist_ok=True)
    record: list[dict] = []
    chosen: tuple[str, dict] | None = None
    estimate: float | None = None
    try:
        for k, level in enumerate(LEVELS):
            folder = work / level
            folder.mkdir()
            span = (k / len(LEVELS), (k + 1) / len(LEVELS))
            stats = bake_level(level_settings(preset, overrides, level), folder, *span)
            row = {"level": level, "seconds": stats["timings"]["total"]}
            if chosen is not None:
                d = sh_difference(work / chosen[0], folder)
                estimate = estimated_error(d, level)
                row.update({"difference_to_previous": d, "estimated_error": estimate})
            record.append(row)
            chosen = (level, stats)
            if estimate is not None and estimate <= target:
                break
        assert chosen is not None   # LEVELS is not empty
        level, stats = chosen
        for item in (work / level).iterdir():
            shutil.move(str(item), out_dir / item.name)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    reached = estimate is not None and estimate <= target
    stats["target_error"] = {"target": target, "chosen_level": level, "estimated_error": estimate,
                             "reached": reached, "levels": record,
                             "seconds": round(sum(r["seconds"] for r in record), 4),
                             "level_error_ratio": LEVEL_ERROR_RATIO,
                             "level_estimate_factor": LEVEL_ESTIMATE_FACTOR}
    stats["error_estimate"] = {"sh_rel_err": estimate, "method": "difference to the previous accuracy level"}
    if not reached:
        stats.setdefault("warnings", []).append({
            "setting": "target_error", "value": target, "estimated": estimate,
            "message": f"target_error: the finest level ({level}) is estimated at {estimate:.3g} SH error, above "
                       f"the target {target:g}; denser probes do not lower it, a finer cache_density, "
                       f"gather_rays or cube_resolution may"})
    manifest_path = out_dir / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["target_error"] = {k: v for k, v in stats["target_error"].items() if k != "levels"}
    manifest["warnings"] = stats.get("warnings", [])
    write_json_atomic(manifest_path, manifest)
    write_json_atomic(out_dir / "stats.json", stats)
    return stats
