"""The bake: scene + volumes in, probe files out (DESIGN.md data flow steps 2-6).

`bake_scene` is the one entry point the CLI and the service's worker call, with plain
arguments. It owns one GpuContext for the whole bake and releases it at the end.
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .auto_volumes import auto_volume_specs, retire_outdoor_probes
from .cancel import cancellation, checkpoint
from .capture_aa import EdgeHits, EdgeRefiner
from .emitters import emitter_sh_gradient, probe_emitter_sh, probe_punctual_sh
from .environment import CONVENTION as ENVIRONMENT_CONVENTION
from .environment import (
    cache_sky_extra_rays,
    cache_sky_irradiance,
    guide_cache_sky,
    probe_sky_sh,
    resolve_environment,
    save_bake_environment,
    sky_strata,
)
from .formats import CONVENTIONS, FORMAT_VERSION, sh_windowing_convention, write_json_atomic, write_probe_files
from .gpu import GpuContext
from .krylov import relight_tolerance, solve_bounces_gmres
from .lookups import LOOKUP_BYTES, LOOKUP_WIDTH
from .memory import (
    HIT_RECORD_BYTES,
    KEEP_HITS_MAX_BYTES,
    BakeTooLarge,
    check_bake_memory,
    estimate_bake_memory,
    peak_rss_bytes,
)
from .parallel import Background
from .placement import STATE_NAMES, ProbePlan, classify_probes, dilate_from_captured
from .preview import render_bake_previews, save_preview_scene, validate_camera
from .ray_capture import choose_capture_method, make_probe_capture
from .raycast import RayCaster, make_ray_caster
from .relight import (
    TransportState,
    begin_transport_state,
    discard_transport_state,
    emitter_key,
    finish_transport_state,
    geometry_key,
    state_from_bake,
)
from .reshade import CpuReshadeCapture
from .scene_types import Scene, SceneError
from .settings import BakeSettings
from .sh import dering_irradiance
from .sh_gradient import GRADIENT_PARTS, sh_gradient_convention
from .target_error import bake_to_target
from .texel_light import TexelPunctualLight
from .transport import (
    build_surface_cache,
    buried_dilation,
    cache_punctual_irradiance,
    direct_emitter_irradiance,
    gather_matrix,
    refresh_cache_emission,
    select_emitters,
    solve_bounces,
)
from .volumes import parse_volumes

RENDERER_VERSION = (f"{__version__}+transport6+capture8+sky2+place4+auto3+refine1+quick1+relight3+recv6+bias1"
                    "+relight4+grad1+spx1")
# capture2: ray-traced capture, preset budgets;
# transport2 + capture3: ties between coincident faces broken by facing, cut planes CUT_SNAP behind the
# surface, rasterised texel distances to the plane (issue 15); transport3 + capture4: punctual direct
# light per texel, buried points dilated, cut fallbacks (issue 16); transport4: triangles whose cut cells
# hold a piece with no vertex of its own get a finer lattice, cluster members weighted by openness (issue
# 16); sky2: an image sky's guided cache rays in open cells cut to a quarter (issue 11); place2:
# relocation faces ordered in cells, not metres (issue 9); capture5: the atlas sized to the largest batch
# (tiles rasterised elsewhere in it: SH differ by <= 3e-5 relative on cornell_room; issue 12); transport5: the
# cache spacing from the probes' focus region, not the whole scene (probe_focus_diagonal, issue 11);
# place3: up-facing exits preferred 2x, probes in slots under 0.09 cell invalid; auto3: enclosure samples
# by the bounds' volume, mostly-enclosed cells join (rooms with windows) (issue 9); capture6: the
# punctual texel light supersampled at shadow edges and silhouettes (renderer/texel_light.py; issue 12);
# capture7: edge texels anti-aliased by sub-texel rays (capture_edge_samples, renderer/capture_aa.py;
# issues 11, 12), which then also carry the punctual light's edges (the texel light's own split is off);
# place4: a push-off failing only the neighbour test retried against the neighbours' pushed points;
# no move in through another surface's front (issue 9); capture8: edge texels chosen per channel
# against that channel's mean (a sky of another colour refines the same texels: sky relight exact);
# transport6: the cut-piece refinement (transport4) off unless cache_refine_rounds asks for it;
# refine1: analytic emitters' light at lattice points near them is the mean over the point's cells, and
# cut cells' points gather from their supports (issue 16: vinc3r's lamp), the refinement on again (3 rounds);
# quick1: draft gathers 32 rays per cache point (64 before), target_error's ladder starts at a coarse level
# (issue 12); relight3: the texel light's own 2 x 2 split at shadow edges (capture6, only with capture_edge_samples
# < 2) removed, the edge refiner the one edge mechanism; the refiner's sub-texel hits kept for a relight
# recv6: probes within 0.25 cell of an emitter's front moved out to 0.25 cell (clear_emitters, issue 9)
# bias1: cache lookups read lattice points at their shrunk positions (renderer/lattice.py LATTICE_SHRINK; a
# denser cache read brighter, issue 12), draft's cache density 24 -> 28
# relight4: a relight's GMRES solves to the bake's tolerance (at most 1e-4), not a tenth of it (renderer/krylov.py);
# its state's geometry file linked from the earlier bake's (transport_geometry.npz)
# grad1: probes' translational SH gradients (probe_gradients, renderer/sh_gradient.py; issue 9)
# spx1: every lattice point gathers from its support (the lookups' whole weight, edges' margin included),
# its support points paired at random with the cosine set; the edge refiner follows what its sub-texels
# show crossing into a neighbour, pass after pass (Sponza 1 m: SH error 3.3% -> 1.5%, issue 12)

ProgressFn = Callable[[float, str], None]


__all__ = ["RENDERER_VERSION", "BakeCanceled", "BakeTooLarge", "bake_scene"]


class BakeCanceled(Exception):
    """should_cancel() turned true; nothing was written."""

    code = "canceled"


class _Stages:
    """Wall-clock seconds per stage and progress reporting."""

    def __init__(self, progress: ProgressFn | None, should_cancel: Callable[[], bool] | None) -> None:
        self.seconds: dict[str, float] = {}
        self.progress = progress
        self.should_cancel = should_cancel
        self._stage: str | None = None
        self._start = time.perf_counter()
        self.background: Background | None = None   # work beside the stages, joined when the bake ends

    def begin(self, stage: str, fraction: float) -> None:
        self.end()
        self._stage, self._start = stage, time.perf_counter()
        self.report(fraction, stage)

    def end(self) -> None:
        if self._stage is not None:
            self.seconds[self._stage] = self.seconds.get(self._stage, 0.0) + time.perf_counter() - self._start
            self._stage = None

    def check(self) -> None:
        """Raise BakeCanceled when the caller asked to stop (renderer.cancel.checkpoint calls this)."""
        if self.should_cancel is not None and self.should_cancel():
            raise BakeCanceled("bake canceled")

    def report(self, fraction: float, stage: str) -> None:
        self.check()
        if self.progress is not None:
            self.progress(float(min(max(fraction, 0.0), 1.0)), stage)


def octahedral_with_border(interior: np.ndarray) -> np.ndarray:
    """(N, D, D, C) interior texels [row, column] -> (N, D + 2, D + 2, C) with the octahedral
    wrap border (each border texel copies its mirrored neighbour across the fold)."""
    n, d = interior.shape[:2]
    out = np.zeros((n, d + 2, d + 2) + interior.shape[3:], interior.dtype)
    out[:, 1:-1, 1:-1] = interior
    out[:, 0, 1:-1] = interior[:, 0, ::-1]        # top row: first interior row, mirrored
    out[:, -1, 1:-1] = interior[:, -1, ::-1]      # bottom row
    out[:, 1:-1, 0] = interior[:, ::-1, 0]        # left column: first interior column, mirrored
    out[:, 1:-1, -1] = interior[:, ::-1, -1]      # right column
    out[:, 0, 0] = interior[:, -1, -1]
    out[:, 0, -1] = interior[:, -1, 0]
    out[:, -1, 0] = interior[:, 0, -1]
    out[:, -1, -1] = interior[:, 0, 0]
    return out


def analytic_emitter_cap(s: BakeSettings, cache_points: int, probes: int) -> int:
    """How many emitter triangles are analytic: each costs (cache points x emitter_shadow_samples
    + probes x probe_emitter_samples) shadow rays, within shadow_ray_budget (the rest are gathered)."""
    per_emitter = cache_points * s.emitter_shadow_samples + probes * s.probe_emitter_samples
    return int(min(s.analytic_emitters_max, max(1, s.shadow_ray_budget // max(per_emitter, 1))))


def bake_scene(scene: Scene, volumes: list[dict] | str, out_dir: Path | str, preset: str = "default",
               settings: dict | None = None, cameras: list[dict] | None = None,
               progress: ProgressFn | None = None, should_cancel: Callable[[], bool] | None = None,
               asset_dir: Path | str | None = None, reuse: TransportState | None = None,
               gpu: GpuContext | None = None, max_memory_bytes: int | None = None) -> dict:
    """Bake `scene` into out_dir (manifest.json, probes.bin, probes.npz, stats.json,
    preview-K.png per camera, transport_state.npz). Returns the stats dict. asset_dir: where
    settings.environment's image name resolves (default: the scene file's folder). `reuse`: an
    earlier bake's geometry-only state (renderer/relight.py), whose classification, surface cache
    and gather matrix are taken as they are. Raises SceneError (also when `reuse` belongs to other
    geometry), VolumeError, ValueError (bad settings), BakeTooLarge (its memory estimate passes
    `max_memory_bytes`) or BakeCanceled. `should_cancel` is polled at every checkpoint of every
    stage (renderer.cancel), so a cancel takes effect within about a second.

    gpu: a GpuContext to bake on (a worker's, kept across bakes: its program cache survives);
    everything the bake and its previews make on it is released when the bake ends, the
    context itself is not. None: the bake makes one and releases it."""
    stages = _Stages(progress, should_cancel)
    target = BakeSettings.from_preset(preset, settings).target_error
    args = (scene, volumes, out_dir, preset, settings, cameras, stages, asset_dir, reuse, max_memory_bytes)
    bake = _bake_on if target is None or reuse is not None else _bake_to_target
    with cancellation(stages.check):
        try:
            if gpu is not None:
                with gpu.scope():
                    return bake(gpu, *args)
            with GpuContext() as own:
                return bake(own, *args)
        except BaseException:
            if stages.background is not None:   # ends before the folder is cleaned up
                stages.background.join()
            discard_transport_state(out_dir)   # a relight state begun after the bounces
            raise


def _bake_to_target(gpu: GpuContext, scene: Scene, volumes: list[dict] | str, out_dir: Path | str, preset: str,
                    settings: dict | None, cameras: list[dict] | None, stages: _Stages,
                    asset_dir: Path | str | None, reuse: TransportState | None, max_memory_bytes: int | None) -> dict:
    """settings.target_error: the ladder of renderer/target_error.py, each level one `_bake_on`
    (progress mapped into its share), the previews once, for the chosen level."""
    overrides = dict(settings or {})
    target = float(overrides["target_error"])

    shared: dict = {}   # what depends on the geometry and the probes' plan alone: made by the first level

    def bake_level(level_settings: dict, folder: Path, start: float, stop: float) -> dict:
        def progress(fraction: float, stage: str) -> None:
            stages.report(start + (stop - start) * fraction, stage)
        level_stages = _Stages(progress, stages.should_cancel)
        try:
            with gpu.scope():
                return _bake_on(gpu, scene, volumes, folder, preset, level_settings, None, level_stages, asset_dir,
                                None, max_memory_bytes, shared)
        except BaseException:
            if level_stages.background is not None:   # the level's scene.npz write ends first
                level_stages.background.join()
            raise

    out_dir = Path(out_dir)
    stats = bake_to_target(bake_level, out_dir, preset, overrides, target)
    if cameras:
        stats["previews"] = render_bake_previews(out_dir, cameras, scene=scene, gpu=gpu)
        write_json_atomic(out_dir / "stats.json", stats)
    stages.report(1.0, "done")
    return stats


FOCUS_MARGIN = 0.5   # x the volumes' box's largest extent, added on each side: the region that sets the cache spacing


def probe_focus_diagonal(vols: list, bounds: np.ndarray) -> float:
    """The diagonal of the region the probes see up close: the world box around every volume,
    grown by FOCUS_MARGIN of its largest extent on each side and clipped to the scene's bounds (2, 3).
    The surface cache's spacing is this / cache_density (not the whole scene's diagonal), so a
    room with a window onto a 30 m ground gets the room's resolution, not the ground's."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for v in vols:
        reach = np.abs(v.rotation) @ v.half_extents
        lo, hi = np.minimum(lo, v.center - reach), np.maximum(hi, v.center + reach)
    grow = FOCUS_MARGIN * float((hi - lo).max())   # the same on every axis (a flat volume sees the room)
    lo = np.maximum(lo - grow, bounds[0])
    hi = np.minimum(hi + grow, bounds[1])
    return float(np.linalg.norm(np.maximum(hi - lo, 0.0)))


def emitter_triangles(scene: Scene) -> np.ndarray:
    """(E, 3, 3) world triangles of the emissive materials, wound the way they emit: a double-sided
    emitter's triangles twice, the second time flipped (placement moves probes off their fronts)."""
    emits = np.array([float(np.max(m.emissive)) > 0 for m in scene.materials], bool)
    both = np.array([bool(m.double_sided) for m in scene.materials], bool)
    if not len(emits):
        return np.zeros((0, 3, 3))
    tris = np.asarray(scene.triangles, np.float64)
    mask = emits[scene.material_index]
    flipped = tris[mask & both[scene.material_index]][:, ::-1]
    return np.concatenate([tris[mask], flipped])


def _bake_on(gpu: GpuContext, scene: Scene, volumes: list[dict] | str, out_dir: Path | str, preset: str,
             settings: dict | None, cameras: list[dict] | None, stages: _Stages,
             asset_dir: Path | str | None, reuse: TransportState | None, max_memory_bytes: int | None,
             shared: dict | None = None) -> dict:
    """bake_scene on the context `gpu` (its objects released by the caller's scope). shared: the
    target_error ladder's levels (same geometry, same plan settings): the first level stores its CPU
    ray caster (with its tie-break copies), volumes and classified probe plans there, the later ones
    take them instead of building them again (the GL caster's buffers live in one level's scope: not
    kept)."""
    out_dir = Path(out_dir)
    stages.begin("plan", 0.0)
    s = BakeSettings.from_preset(preset, settings)
    env = resolve_environment(s.environment, scene, asset_dir)   # the sky; a bad image fails here
    sky = not env.is_black
    if scene.triangle_count == 0:
        raise SceneError("the scene has no triangles to bake")
    bounds = scene.bounds
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    if not diagonal > 0:
        raise SceneError("the scene has no extent (all vertices coincide)")
    auto = isinstance(volumes, str) and volumes == "auto"
    vols = parse_volumes(volumes, bounds, s.auto_probes_per_axis)   # validates; "auto" is refined below
    if cameras:
        for cam in cameras:
            validate_camera(cam)
    # Geometry is processed in a local frame (world - the bounds' centre), in float64 here and
    # float32 in the ray casters and shaders: ~6e-8 of the scene's size however far the scene
    # sits from the world origin. Outputs are world coordinates again.
    origin = (bounds[0] + bounds[1]) / 2
    tris_local = scene.triangles - origin
    # ray offset (t_min, lifts off surfaces) relative to the scene's size: ~300 float32 steps of
    # the local frame's largest coordinate, far below any cell or cache spacing
    eps = 2e-5 * diagonal
    # one generator per stage, so that no stage's random numbers depend on another's count
    rng_classify, rng_gather = (np.random.default_rng(c) for c in np.random.SeedSequence(s.seed).spawn(2))
    stats: dict = {"renderer_version": RENDERER_VERSION, "preset": preset, "triangles": scene.triangle_count}

    with gpu.scope():
        stats["gl_renderer"] = gpu.renderer
        kept = shared.get("geometry") if shared is not None and reuse is None else None
        caster = kept["caster"] if kept is not None else make_ray_caster(gpu, tris_local, s.ray_backend)
        rays_before = int(caster.rays_traced)
        stats["ray_backend"] = type(caster).__name__
        if kept is not None:
            vols, stats["auto_volumes"] = kept["vols"], copy.deepcopy(kept["auto_volumes"])
            if stats["auto_volumes"] is None:
                del stats["auto_volumes"]
        elif auto:
            specs, stats["auto_volumes"] = auto_volume_specs(tris_local, bounds, origin, caster,
                                                             s.auto_probes_per_axis, s.backface_threshold,
                                                             detail=s.auto_detail)
            vols = parse_volumes(specs, bounds)
        key = geometry_key(scene, [v.spec() for v in vols], s)
        if reuse is not None and reuse.key != key:
            raise SceneError("relight: the scene's geometry, materials, volumes or settings differ from the "
                             "earlier bake's (only lights, emission strengths and the sky may change): bake again")
        plans: list[ProbePlan] = reuse.apply_plans(vols) if reuse is not None else []
        if kept is not None:
            plans = copy.deepcopy(kept["plans"])
        else:
            # "inside" is judged by winding whatever doubleSided says (DESIGN step 2), so that a probe
            # inside a closed double-sided box is found; bench.leak measured the relaxed variant
            # (double-sided back faces need 0.75) capturing 2-7 probes inside double-sided blocks.
            emitter_tris = emitter_triangles(scene) if reuse is None else None
            for vol in vols if reuse is None else []:
                plans.append(classify_probes(vol, scene.triangles, origin, caster, s, eps, rng_classify,
                                             emitters=emitter_tris))
            if auto and reuse is None:
                retire_outdoor_probes(plans)
            if shared is not None and reuse is None and not isinstance(caster, RayCaster):
                shared["geometry"] = {"caster": caster, "vols": vols, "plans": copy.deepcopy(plans),
                                      "auto_volumes": copy.deepcopy(stats.get("auto_volumes"))}
        stages.begin("cache", 0.05)
        if reuse is not None:
            cache = reuse.cache
            refresh_cache_emission(scene, tris_local, cache)   # emission strengths may have changed
        else:
            cache = build_surface_cache(scene, tris_local, s, diagonal, caster, eps,
                                        focus_diagonal=probe_focus_diagonal(vols, bounds))
        # the cache's real size is known now: estimate the peak before the gather allocates
        memory = estimate_bake_memory(scene.triangle_count, sum(len(p.grid_positions) for p in plans), s,
                                      len(cameras or []), cache.size)
        stats["memory_estimate_bytes"] = memory.bytes
        check_bake_memory(memory, max_memory_bytes)
        # analytic emitters cost (cache points + probes) x samples shadow rays each: keep to the budget
        n_probes = sum(int(p.captured.sum()) for p in plans)
        max_analytic = analytic_emitter_cap(s, cache.size, n_probes)
        emitters = select_emitters(scene, tris_local, max_analytic)
        warnings: list[dict[str, Any]] = [{"setting": None, "source": "scene", "message": f"scene: {w}"}
                                          for w in scene.warnings]
        warnings += cache.stats.get("warnings", [])
        if emitters.gathered.any():
            binding = "shadow_ray_budget" if max_analytic < s.analytic_emitters_max else "analytic_emitters_max"
            warnings.append({
                "setting": binding, "value": getattr(s, binding),
                "needed": emitters.count + int(emitters.gathered.sum()),
                "message": f"emitters: {int(emitters.gathered.sum())} emissive triangles "
                           f"({emitters.gathered_power:.1%} of the emitted power) are gathered (found by rays and "
                           f"rasterised, with aliasing and noise) instead of analytic: {binding}="
                           f"{getattr(s, binding)} allows {emitters.count}; raise {binding}"})
        stages.begin("direct", 0.10)
        e_key = emitter_key(emitters, s)
        same_emitters = reuse is not None and reuse.emitter_key == e_key and reuse.emitter_irradiance is not None
        if same_emitters:   # a relight that changed no emitter: their shadowed light is the earlier bake's
            assert reuse is not None and reuse.emitter_irradiance is not None  # = same_emitters
            e_emit, emit_stats = reuse.emitter_irradiance, dict(reuse.emitter_stats or {})
        else:
            e_emit, emit_stats = direct_emitter_irradiance(cache, emitters, caster, s.emitter_shadow_samples, s.seed,
                                                           eps)
        e_punct = np.zeros((cache.size, 3))
        lights_unused = []   # lights whose light reaches no surface (outside the scene, range, all shadowed)
        for k, light in enumerate(scene.lights):
            checkpoint()
            e = cache_punctual_irradiance(cache, light, origin, caster, eps)
            e_punct += e
            if not (e > 0).any():
                lights_unused.append(light.name or f"light{k}")
        e_sky = np.zeros((cache.size, 3))
        if sky and s.sky_cache == "strata":   # stratified visibility x the sky's exact stratum integrals
            stages.begin("sky", 0.15)
            e_sky = cache_sky_irradiance(env, sky_strata(env, s.sky_cache_strata), cache.position, cache.normal,
                                         caster, eps, s.sky_edge_rays, s.seed)
        stages.begin("transport", 0.20)
        gathered = emitters.gathered[cache.triangle][:, None]
        lit = bool(emitters.count or gathered.any() or (e_punct > 0).any() or sky)
        # sky_cache "gather": the gather's own cosine rays that escape see the sky (unbiased, no extra rays)
        by_gather = sky and s.sky_cache == "gather"
        sky_mean = np.zeros((cache.size, 3))
        escapes: list | None = [] if by_gather and s.sky_guide_rays else None   # the guide's input
        transfer = miss = None
        if lit and reuse is not None and reuse.transfer is not None:
            transfer, miss, gather_rays = reuse.transfer, reuse.miss, 0
            if by_gather:   # the kept matrix holds no escaping directions: fresh cosine sky rays instead
                sky_mean = cache_sky_extra_rays(env, cache.position, cache.normal, caster, s.gather_rays, eps, s.seed,
                                                escapes=escapes)
        elif lit:
            transfer, miss, gather_rays = gather_matrix(
                cache, caster, s.gather_rays, rng_gather, eps, sky=env.radiance if by_gather else None,
                sky_out=sky_mean, progress=lambda f: stages.report(0.20 + 0.08 * f, "transport: gather rays"),
                sky_escapes=escapes)
        if lit:
            stages.report(0.28, "transport: bounces")
            if by_gather and escapes is not None:   # guided sky rays towards the openings the neighbours found
                stages.begin("sky", 0.25)
                sky_mean, guided = guide_cache_sky(env, cache, escapes, caster, s.sky_guide_rays, eps, s.seed,
                                                   sky_mean)
                del escapes
                stages.begin("transport", 0.28)
            if by_gather:
                if s.sky_cache_rays:   # more sky samples than the gather's: any-hit cosine rays, pooled
                    stages.begin("sky", 0.25)
                    extra = cache_sky_extra_rays(env, cache.position, cache.normal, caster, s.sky_cache_rays, eps,
                                                 s.seed)
                    sky_mean = (s.gather_rays * sky_mean + s.sky_cache_rays * extra) / (s.gather_rays
                                                                                        + s.sky_cache_rays)
                    stages.begin("transport", 0.28)
                e_sky = np.pi * sky_mean
            source = (cache.emission * gathered + cache.albedo / np.pi * (e_emit + e_punct + e_sky))
            if reuse is not None:   # a relight: GMRES, fewer matvecs at the full bake's accuracy
                radiance, convergence = solve_bounces_gmres(source, cache.albedo, transfer,
                                                            relight_tolerance(s.bounce_tolerance),
                                                            s.max_bounces)
            else:
                radiance, convergence = solve_bounces(source, cache.albedo, transfer, s.bounce_tolerance,
                                                      s.max_bounces)
            del source
        else:  # nothing emits: every probe is black, skip the gather and the bounces
            gather_rays, radiance = 0, np.zeros((cache.size, 3))
            convergence = {"bounces": 0, "last_relative_change": 0.0, "convergence_ratio": 0.0,
                           "tail_added": False, "converged": True,
                           "skipped": "no light: no emissive material, punctual light or environment"}
        state_file = None
        new_state = state_from_bake(key, plans, cache, transfer, miss, e_key, e_emit, emit_stats) \
            if s.keep_transport_state else None
        if new_state is not None and reuse is None:   # relight's state, written now: the gather matrix (the
            #   transport's largest allocation) is freed before the capture; the probes' emitter SH are added
            #   at the end. A relight's (its matrix is the earlier bake's, held anyway) is written at the end,
            #   its geometry linked from the earlier bake's when the capture reused that bake's hits
            state_file = begin_transport_state(out_dir, new_state)
            new_state = None
        transfer = None
        if lit and not convergence.get("converged", True):
            warnings.append({
                "setting": "max_bounces", "value": s.max_bounces,
                "message": f"transport: stopped at max_bounces={s.max_bounces} with a relative change of "
                           f"{convergence['last_relative_change']:.2g} (tolerance {s.bounce_tolerance:g}); "
                           f"the missing bounces are estimated by the geometric tail only: raise max_bounces"})
        cache.radiance = radiance
        # what the capture shows: X plus the texture detail of analytic emitters (their mean is exact),
        # less the punctual lights' direct term, which the capture adds per texel (renderer/texel_light.py)
        analytic_index = np.full(scene.triangle_count, -1)
        analytic_index[emitters.ids] = np.arange(emitters.count)
        ai = analytic_index[cache.triangle]
        texel = np.maximum(radiance - cache.albedo / np.pi * e_punct, 0.0) if lit else radiance.copy()
        if lit:   # buried points show their visible neighbours' light (the gather reads them so too)
            texel = (cache.dilation if cache.dilation is not None else buried_dilation(cache)) @ texel
        has = ai >= 0
        texel[has] += cache.emission[has] - emitters.radiance[ai[has]]

        stages.begin("capture", 0.30)
        probe_far = max(float(np.abs(p.positions - origin).max()) for p in plans)
        depth_far = 4.0 * (diagonal + probe_far)
        capture_method = choose_capture_method(s.capture_method, gpu.software, caster, scene.triangle_count,
                                               s.cube_resolution)
        stats["capture_method"] = capture_method
        # a relight reshades the earlier capture's hit records (geometry only) instead of tracing or
        # rasterising again, when that capture used the same method
        kept_hits = reuse.capture_hits if reuse is not None and reuse.capture_method == capture_method else None
        if kept_hits is not None and [len(h) for h in kept_hits] != [int(p.captured.sum()) for p in plans]:
            kept_hits = None
        # ... with their distances kept too, in numpy (renderer/reshade.py): no GL draw, upload or read-back;
        # from their kept cache lookups (renderer/lookups.py) when the earlier bake kept those
        kept_depth = reuse.capture_depth if reuse is not None and kept_hits is not None else None
        kept_lookups = reuse.capture_lookups if reuse is not None and kept_depth is not None else None
        # texels that see no geometry stay black: the sky a probe sees is added by probe_sky_sh.
        # The atlas holds the largest batch the loop below draws, not batch_probes when fewer probes
        # are captured (27 probes in a 128-probe atlas cleared, read back and projected 4.7x the texels)
        atlas_batch = max(1, min(s.batch_probes, max(int(p.captured.sum()) for p in plans)))
        capture: Any
        if kept_depth is not None:
            capture = CpuReshadeCapture(cache, s.cube_resolution, atlas_batch, depth_far, np.zeros(3))
        else:
            capture = make_probe_capture(gpu, capture_method, tris_local, cache, s.cube_resolution, atlas_batch,
                                         s.depth_resolution, depth_far, np.zeros(3), caster,
                                         reshade=kept_hits is not None)
        cpu_reshade = isinstance(capture, CpuReshadeCapture)
        # the GPU's in-shader trace leaves no hit records on the CPU: its relight traces again
        texels = 6 * s.cube_resolution ** 2
        n_captured = sum(int(p.captured.sum()) for p in plans)
        hit_bytes = n_captured * texels * HIT_RECORD_BYTES
        keep_hits = bool(s.keep_transport_state) and not getattr(capture, "trace_in_shader", False) \
            and (kept_hits is not None or hit_bytes <= KEEP_HITS_MAX_BYTES)
        capture.keep_hits = keep_hits and kept_hits is None
        capture_hits: list[np.ndarray] | None = [] if keep_hits else None
        # the hits' cache lookups too, when they fit beside them (else a relight looks them up itself)
        lookup_bytes = n_captured * texels * LOOKUP_BYTES
        capture_lookups: list[np.ndarray] | None = [] if keep_hits and (
            kept_lookups is not None if kept_hits is not None else hit_bytes + lookup_bytes <= KEEP_HITS_MAX_BYTES) \
            else None
        # the captured probes' distance SH and moments, kept with the hits (a relight's CPU reshade)
        capture_depth: list[tuple[np.ndarray, np.ndarray]] | None = [] if keep_hits else None
        # the edge refiner's sub-texel hits (geometry only) are kept with them, within the same byte
        # budget (beyond it a batch's are not kept and a relight traces them); a relight reshades
        # the kept ones and traces only the edge texels they lack (a moved shadow's border)
        kept_edges = reuse.edge_hits if reuse is not None and reuse.edge_sub == s.capture_edge_samples \
            and kept_hits is not None else None
        edge_hits: list[tuple[np.ndarray, list[np.ndarray], list[np.ndarray] | None]] | None = \
            [] if keep_hits and s.capture_edge_samples >= 2 else None   # per volume: EdgeHits.join
        edge_budget = KEEP_HITS_MAX_BYTES - hit_bytes - (lookup_bytes if capture_lookups is not None else 0)
        probe_strata = sky_strata(env, s.sky_probe_strata) if sky else None
        capture.set_cache_radiance(texel, cache.valid)
        # probe_gradients: the capture's texel gradient is read from each batch's final atlas
        capture.gradient_normals = np.asarray(scene.face_normals, np.float64) if s.probe_gradients else None
        if lit and scene.lights:
            # with the edge refiner on, its sub-texel rays carry the punctual light's edges too: the
            # texel light's own edge split would count them twice
            capture.texel_light = TexelPunctualLight(scene.lights, origin, caster, eps, scene.face_normals,
                                                     s.cube_resolution)
        if s.capture_edge_samples >= 2:   # anti-aliasing: sub-texel rays at the atlas's edges
            capture.edge_refiner = EdgeRefiner(None if cpu_reshade else gpu, capture.surface, caster, s.cube_resolution,
                                               s.capture_edge_samples, s.capture_edge_contrast, capture.near,
                                               depth_far, np.zeros(3))
            capture.edge_refiner.keep_hits = edge_hits is not None
        total_captured = max(1, sum(int(p.captured.sum()) for p in plans))
        done = 0
        results = []
        probe_emitter = []   # per volume (N, 9, 3): the analytic emitters' part of each probe's SH
        probe_emitter_grad: list[np.ndarray] | None = [] if s.probe_gradients else None   # ... of the gradient
        for vi, plan in enumerate(plans):
            rows = np.nonzero(plan.captured)[0]
            n = len(plan.grid_positions)
            sky_sh = np.zeros((n, 9, 3))
            sky_vis = np.zeros((n, 9))
            sh = np.zeros((n, 9, 3))
            dist_sh = np.zeros((n, 9, 2))
            moments = np.zeros((n, s.depth_resolution, s.depth_resolution, 2))
            e_sh = np.zeros((n, 9, 3))
            grad = np.zeros((n, 3, 9, 3)) if s.probe_gradients else None
            reuse_sh = reuse.probe_emitter_sh[vi] if same_emitters and reuse is not None \
                and reuse.probe_emitter_sh is not None else None
            e_grad = np.zeros((n, 3, 9, 3)) if grad is not None else None
            reuse_grad = reuse.probe_emitter_grad[vi] if same_emitters and reuse is not None \
                and reuse.probe_emitter_grad is not None and len(reuse.probe_emitter_grad[vi]) == n else None
            vol_dist_sh = np.empty((len(rows), 9, 2), np.float32) if capture_depth is not None else None
            vol_moments = np.empty((len(rows), s.depth_resolution, s.depth_resolution, 2), np.float32) \
                if capture_depth is not None else None
            vol_hits = kept_hits[vi] if kept_hits is not None else \
                np.empty((len(rows), texels, 4), np.float32) if keep_hits else None
            vol_lookups = kept_lookups[vi] if kept_lookups is not None else \
                np.empty((len(rows), texels, LOOKUP_WIDTH), np.float32) if capture_lookups is not None else None
            vol_edges: list[EdgeHits] = []
            edge_offsets: list[int] = []
            for start in range(0, len(rows), s.batch_probes):
                batch = rows[start:start + s.batch_probes]
                local = plan.positions[batch] - origin
                b_hits = kept_hits[vi][start:start + len(batch)].reshape(-1, 4) if kept_hits is not None else None
                b_edges = kept_edges[vi].select(start * texels, (start + len(batch)) * texels) \
                    if kept_edges is not None else None
                stop = start + len(batch)
                if cpu_reshade:
                    assert kept_depth is not None and b_hits is not None   # cpu_reshade needs both
                    b_lookups = kept_lookups[vi][start:stop].reshape(-1, LOOKUP_WIDTH) \
                        if kept_lookups is not None else None
                    b_sh, b_dsh, b_mom = capture.capture(local, b_hits, b_edges,
                                                         (kept_depth[vi][0][start:stop], kept_depth[vi][1][start:stop]),
                                                         b_lookups)
                else:
                    b_sh, b_dsh, b_mom = capture.capture(local, b_hits, b_edges)
                if vol_dist_sh is not None and vol_moments is not None:
                    vol_dist_sh[start:stop], vol_moments[start:stop] = b_dsh, b_mom
                if edge_hits is not None:
                    assert capture.edge_refiner is not None   # edge_hits is made only with one
                    kept_b = capture.edge_refiner.last_hits
                    size = kept_b.records.nbytes + kept_b.keys.nbytes if kept_b is not None else 0
                    if kept_b is not None and kept_b.lookups is not None and size + kept_b.lookups.nbytes > edge_budget:
                        kept_b = EdgeHits(kept_b.keys, kept_b.records)   # the records fit, not their lookups
                    if kept_b is not None and size <= edge_budget:
                        edge_budget -= size + (kept_b.lookups.nbytes if kept_b.lookups is not None else 0)
                        vol_edges.append(kept_b)
                        edge_offsets.append(start * texels)
                if kept_hits is None and vol_hits is not None:
                    assert capture.last_hits is not None   # keep_hits was set
                    vol_hits[start:start + len(batch)] = capture.last_hits.reshape(len(batch), texels, 4)
                if kept_lookups is None and vol_lookups is not None:
                    if capture.last_lookups is None:   # a capture that made none: none kept
                        capture_lookups = vol_lookups = None
                    else:
                        vol_lookups[start:stop] = capture.last_lookups.reshape(len(batch), texels, LOOKUP_WIDTH)
                if grad is not None:   # the capture's texels (light_refine_project) and the analytic emitters
                    assert capture.last_gradients is not None and e_grad is not None   # made with grad
                    e_grad[batch] = reuse_grad[batch] if reuse_grad is not None else emitter_sh_gradient(
                        local, emitters, caster, s.probe_emitter_samples, s.seed, eps)
                    grad[batch] = capture.last_gradients + e_grad[batch]
                e_sh[batch] = reuse_sh[batch] if reuse_sh is not None else \
                    probe_emitter_sh(local, emitters, caster, s.probe_emitter_samples, s.seed, eps)
                b_sh += e_sh[batch]
                if s.include_punctual_direct:
                    b_sh += probe_punctual_sh(local, scene.lights, origin, caster, eps)
                if probe_strata is not None:   # = sky
                    keys = np.int64(vi) * np.int64(1 << 32) + batch.astype(np.int64)
                    sky_sh[batch], sky_vis[batch] = probe_sky_sh(env, probe_strata, local, keys, caster, eps,
                                                                 s.sky_edge_rays, s.seed)
                    b_sh += sky_sh[batch]
                sh[batch], dist_sh[batch], moments[batch] = b_sh, b_dsh, b_mom
                done += len(batch)
                stages.report(0.30 + 0.65 * done / total_captured, "capture")
            results.append((plan, sh, dist_sh, moments, sky_sh, sky_vis, grad))
            probe_emitter.append(e_sh)
            if probe_emitter_grad is not None and e_grad is not None:
                probe_emitter_grad.append(e_grad)
            if capture_depth is not None:
                assert vol_dist_sh is not None and vol_moments is not None   # made with capture_depth
                capture_depth.append((vol_dist_sh, vol_moments))
            if capture_hits is not None:
                assert vol_hits is not None   # made when capture_hits is
                capture_hits.append(vol_hits)
            if capture_lookups is not None and vol_lookups is not None:
                capture_lookups.append(vol_lookups)
            if edge_hits is not None:
                edge_hits.append(EdgeHits.join(vol_edges, edge_offsets, s.capture_edge_samples))
        stats["rays_traced"] = int(caster.rays_traced) - rays_before
        kept_lookup_bytes = sum(int(h.nbytes) for h in capture_lookups or []) + sum(
            int(r.nbytes) for _, _, lk in edge_hits or [] for r in lk or [])
        # primary visibility: traced / rasterised in a bake, reshaded from the kept hits in a relight
        stats["capture"] = {"method": capture_method, "reshaded_from_kept_hits": kept_hits is not None,
                            # where kept hits were reshaded: in numpy (renderer/reshade.py) or on GL
                            "reshaded_on": ("numpy" if cpu_reshade else "gl") if kept_hits is not None else None,
                            "primary_rays_traced": int(capture.texels_traced),
                            "tiles_rasterised": float(getattr(capture, "tiles_drawn", 0.0)),
                            "texels_reshaded": int(getattr(capture, "texels_reshaded", 0)),
                            "kept_hits_bytes": int(sum(h.nbytes for h in capture_hits)) if capture_hits else 0,
                            # their cache lookups (renderer/lookups.py), primary and sub-texel
                            "kept_lookups_bytes": kept_lookup_bytes,
                            "kept_hits_limit_bytes": KEEP_HITS_MAX_BYTES,
                            "edge_texels_refined": int(capture.edge_refiner.texels_refined)
                            if capture.edge_refiner is not None else 0,
                            "edge_rays_traced": int(capture.edge_refiner.rays_traced)
                            if capture.edge_refiner is not None else 0,
                            # a relight: edge texels reshaded from the kept sub-texel hits, no rays
                            "edge_texels_reused": int(capture.edge_refiner.texels_reused)
                            if capture.edge_refiner is not None else 0,
                            "kept_edge_hits_bytes": int(sum(keys.nbytes + sum(r.nbytes for r in parts)
                                                            for keys, parts, _ in edge_hits)) if edge_hits else 0}
        # punctual lights' direct light: added per capture texel, not interpolated from the cache
        stats["texel_direct_light"] = {"lights": len(scene.lights), "texels_lit": int(
            capture.texel_light.texels_lit) if capture.texel_light is not None else 0}

    stages.begin("write", 0.95)
    # scene.npz depends on the scene alone: deflated in a thread (zlib releases the GIL) beside the
    # writes below; bake_scene joins it whichever way the bake ends
    stages.background = Background(save_preview_scene, out_dir, scene)
    # a relight whose capture reshaded the earlier bake's hits: its geometry file is that bake's, linked
    geometry_source = reuse.geometry_file() if new_state is not None and reuse is not None \
        and kept_hits is not None else None
    linked = geometry_source is not None
    arrays: dict[str, np.ndarray] = {"volume_count": np.array(len(plans), dtype=np.int64),
                                     # deringed, so that a sharp sky's irradiance stays >= 0 in sampling
                                     "environment_sh": dering_irradiance(env.sh()[None])[0][0].astype(np.float32)}
    volume_meta = []
    windowed_probes = 0
    for i, (plan, sh, dist_sh, moments, sky_sh, sky_vis, grad) in enumerate(results):
        checkpoint()
        captured = plan.captured
        res = plan.volume.resolution
        window = np.zeros(len(sh))   # the SH stay as projected: sampling applies the window
        if s.sh_windowing == "adaptive" and captured.any():
            _, window[captured] = dering_irradiance(sh[captured])
        windowed_probes += int((window > 0).sum())
        sh = dilate_from_captured(sh, captured, res)
        if sky:   # sky occlusion (the SH of the sky's visibility) and the directly seen sky inside v{i}_sh
            arrays[f"v{i}_sky_visibility"] = dilate_from_captured(sky_vis, captured, res).astype(np.float32)
            arrays[f"v{i}_sky_sh"] = dilate_from_captured(sky_sh, captured, res).astype(np.float32)
        dist_sh = dilate_from_captured(dist_sh, captured, res)
        moments = dilate_from_captured(moments, captured, res)
        checkpoint()
        if not captured.any():
            moments[..., 0] = depth_far
            moments[..., 1] = depth_far**2
        arrays[f"v{i}_resolution"] = res.astype(np.int64)
        # world positions: float64 in probes.npz (float32 is 8 mm at 1e5 m from the origin), float32 in
        # probes.bin (glTF accessors have no float64)
        arrays[f"v{i}_grid_positions"] = plan.grid_positions.astype(np.float64)
        arrays[f"v{i}_positions"] = plan.positions.astype(np.float64)
        arrays[f"v{i}_sh"] = sh.astype(np.float32)
        arrays[f"v{i}_sh_window"] = window.astype(np.float32)
        if grad is not None:   # dSH/dx (N, 3, 9, 3); dilated like the SH (a copied probe's own gradient)
            arrays[f"v{i}_sh_gradient"] = dilate_from_captured(grad, captured, res).astype(np.float32)
        arrays[f"v{i}_state"] = plan.state.astype(np.uint8)
        arrays[f"v{i}_depth"] = octahedral_with_border(moments).astype(np.float32)
        if s.depth == "sh":
            arrays[f"v{i}_depth_sh"] = dist_sh.astype(np.float32)
        arrays[f"v{i}_center"] = plan.volume.center.astype(np.float64)
        arrays[f"v{i}_half_extents"] = plan.volume.half_extents.astype(np.float64)
        arrays[f"v{i}_rotation"] = np.asarray(plan.volume.quaternion, np.float32)
        arrays[f"v{i}_priority"] = np.array(plan.volume.priority, np.float32)
        arrays[f"v{i}_blend_distance"] = np.array(plan.volume.blend_distance, np.float32)
        volume_meta.append({**plan.volume.spec(), "probe_count": int(len(plan.state)),
                            "states": plan.counts(), "reasons": dict(plan.reasons), "skipped": plan.skipped_reason})

    # the sky is the bake's only light: every probe is linear in its colour (relight_constant_sky)
    sky_only = bool(sky and not emitters.count and not emitters.gathered.any() and not scene.lights)
    stats.update({
        "volumes": volume_meta,
        "probe_states": {name: sum(v["states"][name] for v in volume_meta) for name in STATE_NAMES.values()},
        "skipped_volumes": [{"name": v["name"], "reason": v["skipped"]} for v in volume_meta if v["skipped"]],
        "surface_cache": {"points": cache.size, "spacing": cache.spacing,
                          **{k: v for k, v in cache.stats.items() if k != "warnings"},
                          "buried_points": int(cache.size - cache.valid.sum()) if cache.valid is not None else 0,
                          "triangles_by_level": {str(int(k)): int(c) for k, c in
                                                 zip(*np.unique(cache.tri_level, return_counts=True), strict=True)}},
        "emitters": {"analytic_triangles": emitters.count,
                     "gathered_triangles": int(emitters.gathered.sum()), **emit_stats},
        "lights": {"count": len(scene.lights), "reach_nothing": lights_unused},
        "transport": {**convergence, "gather_rays_per_point": s.gather_rays, "gather_rays": int(gather_rays),
                      "tolerance": s.bounce_tolerance},
        "include_punctual_direct": s.include_punctual_direct,
        "environment": {**env.describe(), "sky_only_light": sky_only,
                        "probe_strata": s.sky_probe_strata if sky else 0,
                        "cache_strata": s.sky_cache_strata if sky else 0},
        "relight": {"reused_geometry": reuse is not None, "geometry_key": key, "reused_emitter_light": same_emitters,
                    "state_written": bool(s.keep_transport_state),
                    "geometry_linked": linked},
        "sh_windowing": {"mode": s.sh_windowing, "windowed_probes": windowed_probes},
        "probe_gradients": {"stored": bool(s.probe_gradients), "parts": list(GRADIENT_PARTS) if s.probe_gradients
                            else []},
        "warnings": warnings,
    })
    manifest = {
        "asset": {"generator": f"probebake {RENDERER_VERSION}", "format_version": FORMAT_VERSION},
        "conventions": {**CONVENTIONS, "punctual_direct_included": s.include_punctual_direct,
                        "environment": ENVIRONMENT_CONVENTION,
                        "sh_windowing": sh_windowing_convention(s.sh_windowing),
                        "sh_gradient": sh_gradient_convention(s.probe_gradients)},
        "settings": s.as_dict(), "preset": preset, "volumes": volume_meta, "warnings": warnings,
        "environment": {**env.describe(), "sh": env.sh().tolist(), "sky_only_light": sky_only,
                        "sky_occlusion": sky},
        "depth_map_size": s.depth_resolution + 2, "depth_far": depth_far,
        "scene": {"triangles": scene.triangle_count, "bounds": bounds.tolist(), "hash": scene.source_hash
                  or scene.content_hash()},
    }
    checkpoint()
    write_probe_files(out_dir, arrays, manifest)
    save_bake_environment(out_dir, env)
    if new_state is not None:   # a relight: its geometry is the earlier bake's, hits included when reused
        state_file = begin_transport_state(out_dir, new_state, geometry_from=geometry_source)
    if state_file is not None:
        finish_transport_state(state_file, probe_emitter, capture_method, capture_hits,
                               s.capture_edge_samples if edge_hits is not None else 0, edge_hits,
                               geometry_linked=linked, capture_depth=capture_depth,
                               probe_emitter_grad=probe_emitter_grad, capture_lookups=capture_lookups,
                               edge_base=reuse.edge_base if reuse is not None and kept_edges is not None else None)
    checkpoint()
    stages.background.result()   # scene.npz written (its error raised)
    checkpoint()
    if cameras:
        stages.begin("preview", 0.97)
        stats["previews"] = render_bake_previews(out_dir, cameras, scene=scene, gpu=gpu)   # every view, PNG and EXR
    stages.end()
    stats["timings"] = {k: round(v, 4) for k, v in stages.seconds.items()}
    stats["timings"]["total"] = round(sum(stages.seconds.values()), 4)
    # the process's own high-water mark (VmHWM; a worker that baked before reports the larger of both)
    stats["peak_rss_bytes"] = peak_rss_bytes()
    written = json.loads((out_dir / "manifest.json").read_text())
    write_json_atomic(out_dir / "manifest.json", {**written, "timings": stats["timings"]})
    write_json_atomic(out_dir / "stats.json", stats)
    stages.report(1.0, "done")
    return stats
