"""Issue 13.1-2: a bake checks cancellation in every stage (renderer/cancel.py), its long numpy
stages are vectorised or chunked without changing a bit, and its peak memory stays under the
estimate made before it starts."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from renderer import placement
from renderer.bake import BakeCanceled, bake_scene
from renderer.placement import dilate_from_captured
from renderer.settings import BakeSettings
from tests import scenes

STAGES = ("plan", "cache", "direct", "transport", "capture", "write", "preview")
CAMERA = {"eye": [0.0, 1.0, 1.8], "target": [0.0, 1.0, 0.0]}


def _room_volume(scene, resolution):
    lo, hi = scene.bounds
    pad = (hi - lo) * 0.05
    return [{"min": (lo + pad).tolist(), "max": (hi - pad).tolist(), "resolution": list(resolution)}]


@pytest.mark.parametrize("stage", STAGES)
def test_cancel_stops_the_bake_in_every_stage(tmp_path, stage):
    scene = scenes.cornell_room()
    seen: list[str] = []

    def progress(_fraction, name):
        if not seen or seen[-1] != name:
            seen.append(name)

    def should_cancel():
        return bool(seen) and seen[-1] == stage

    with pytest.raises(BakeCanceled):
        bake_scene(scene, _room_volume(scene, (4, 3, 4)), tmp_path, preset="draft", cameras=[CAMERA],
                   progress=progress, should_cancel=should_cancel)
    assert seen[-1] == stage, seen   # stopped inside that stage: no later stage began
    assert not (tmp_path / "stats.json").exists()


def test_cancellation_is_checked_inside_every_stage(tmp_path):
    """One bake with every stage doing real work: every stage checks for cancellation, and more
    than once (inside its loops, not only where it begins). The gaps in seconds are a speed
    figure, not a test's (bench/, not here)."""
    scene = scenes.cornell_room()
    stage = ["start"]
    calls: list[str] = []

    def progress(_fraction, name):
        stage[0] = name

    def should_cancel():
        calls.append(stage[0])
        return False

    bake_scene(scene, _room_volume(scene, (24, 18, 24)), tmp_path, preset="draft", cameras=[CAMERA],
               progress=progress, should_cancel=should_cancel)
    counts = {name: calls.count(name) for name in STAGES}
    for name in STAGES:
        assert counts[name] >= 2, f"stage {name} checked for cancellation {counts[name]} times ({counts})"


def _dilate_by_shifts(values, captured, resolution):
    """The reference: sum the 26 shifted grids of known values, divide by their count, repeat."""
    nx, ny, nz = (int(v) for v in resolution)
    grid = values.reshape((nz, ny, nx) + values.shape[1:]).astype(np.float64).copy()
    known = captured.reshape(nz, ny, nx).copy()
    grid[~known] = 0.0
    if not known.any():
        return grid.reshape(values.shape)
    extra = (1,) * (grid.ndim - 3)
    while not known.all():
        acc = np.zeros_like(grid)
        cnt = np.zeros(known.shape)
        for dz in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    if dx == dy == dz == 0:
                        continue
                    shape = zip((dz, dy, dx), known.shape, strict=True)
                    src, dst = zip(*[(slice(max(0, -d), s - max(0, d)), slice(max(0, d), s - max(0, -d)))
                                     for d, s in shape], strict=True)
                    k = known[src]
                    acc[dst] += np.where(k.reshape(k.shape + extra), grid[src], 0)
                    cnt[dst] += k
        fill = ~known & (cnt > 0)
        grid[fill] = acc[fill] / cnt[fill].reshape((-1,) + extra)
        known |= fill
    return grid.reshape(values.shape)


@pytest.mark.parametrize("resolution, share", [((7, 5, 6), 0.3), ((20, 10, 15), 0.01), ((4, 1, 2), 0.5),
                                               ((3, 3, 3), 0.0), ((9, 8, 7), 0.9)])
def test_vectorised_dilation_is_the_shift_loop_bit_for_bit(rng, resolution, share):
    n = int(np.prod(resolution))
    captured = rng.random(n) < share
    if share > 0 and not captured.any():
        captured[0] = True
    values = rng.normal(size=(n, 9, 3))
    got = dilate_from_captured(values, captured, np.array(resolution))
    assert np.array_equal(got, _dilate_by_shifts(values, captured, np.array(resolution)))


def test_dilation_checks_cancellation_between_waves(rng):
    captured = np.zeros(30 * 30 * 30, bool)
    captured[0] = True
    calls = []

    def check():
        calls.append(1)
        if len(calls) == 3:
            raise BakeCanceled("stop")

    with pytest.raises(BakeCanceled):
        dilate_from_captured(rng.normal(size=(len(captured), 4)), captured, np.array([30, 30, 30]), check=check)


def test_classification_in_chunks_gives_the_same_states(monkeypatch, rng):
    """Chunked rays draw the same rotations in the same order: states, positions and ratios equal."""
    from renderer.raycast import EmbreeRayCaster
    from renderer.volumes import parse_volumes

    pytest.importorskip("embreex")
    scene = scenes.cornell_room()
    origin = scene.bounds.mean(axis=0)
    tris = scene.triangles - origin
    vol = parse_volumes(_room_volume(scene, (6, 5, 6)), scene.bounds)[0]
    out = []
    for chunk in (1 << 20, 300):
        monkeypatch.setattr(placement, "CLASSIFY_CHUNK_RAYS", chunk)
        plan = placement.classify_probes(vol, scene.triangles, origin, EmbreeRayCaster(tris),
                                         BakeSettings(classify_rays=32), 1e-5, np.random.default_rng(7))
        out.append(plan)
    a, b = out
    assert np.array_equal(a.state, b.state) and np.array_equal(a.positions, b.positions)
    assert np.array_equal(a.backface_ratio, b.backface_ratio)


CHILD = r"""
import json, sys, tempfile
from renderer.bake import bake_scene
from renderer.memory import peak_rss_bytes
from tests import scenes
scene = scenes.cornell_room()
lo, hi = scene.bounds
pad = (hi - lo) * 0.05
vols = [{"min": (lo + pad).tolist(), "max": (hi - pad).tolist(), "resolution": [10, 8, 10]}]
with tempfile.TemporaryDirectory() as out:
    stats = bake_scene(scene, vols, out, preset="draft", settings=json.loads(sys.argv[1]))
print(json.dumps({"peak": peak_rss_bytes(),
                  "estimate": stats["memory_estimate_bytes"]}))
"""


@pytest.mark.parametrize("settings", [{"gather_rays": 1024}, {"classify_rays": 1024, "depth_resolution": 64}])
def test_peak_rss_of_a_bake_stays_under_its_estimate(settings):
    """The bake runs in a fresh process, whose VmHWM is that bake's own peak (its ru_maxrss would be
    pytest's, which Linux keeps across execve: this test failed whenever pytest had grown past the
    estimate)."""
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(settings)], capture_output=True, text=True,
                         check=True, timeout=600)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["peak"] <= got["estimate"], got


def test_a_bake_over_its_memory_budget_stops_before_the_gather(tmp_path):
    from renderer.memory import BakeTooLarge

    scene = scenes.cornell_room()
    with pytest.raises(BakeTooLarge, match="PROBEBAKE_MAX_BAKE_MEMORY"):
        bake_scene(scene, _room_volume(scene, (4, 3, 4)), tmp_path, preset="draft", settings={"gather_rays": 1024},
                   max_memory_bytes=300 * 2**20)


TRIM_CHILD = r"""
import json, os, tempfile
from renderer.bake import bake_scene
from service.worker import release_free_memory
from tests import scenes

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

scene = scenes.cornell_room()
lo, hi = scene.bounds
pad = (hi - lo) * 0.05
vols = [{"min": (lo + pad).tolist(), "max": (hi - pad).tolist(), "resolution": [4, 3, 4]}]
with tempfile.TemporaryDirectory() as out:
    bake_scene(scene, vols, out, preset="draft")
release_free_memory()
baseline = rss()
with tempfile.TemporaryDirectory() as out:
    bake_scene(scene, vols, out, preset="draft", settings={"gather_rays": 256, "cache_density": 48.0})
held = rss()
release_free_memory()
print(json.dumps({"baseline": baseline, "held": held, "after": rss()}))
"""


def test_worker_memory_returns_to_its_baseline_after_a_bake():
    """What a worker does after each bake (service.worker.release_free_memory) gives the large
    bake's freed heap back: resident memory ends near where it was before that bake."""
    out = subprocess.run([sys.executable, "-c", TRIM_CHILD], capture_output=True, text=True, check=True, timeout=600)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["after"] <= got["baseline"] + 64 * 2**20, got


# ---- uninterruptible work in timed units (renderer/cancel.py's timed_units) -------------------------------


def test_timed_units_cover_the_range_in_order_and_check_before_each(monkeypatch):
    from renderer import cancel

    checks = []
    with cancel.cancellation(lambda: checks.append(1)):
        units = list(cancel.timed_units(1000, 1e-12, most=64))
    assert units[0] == (0, 64) and units[-1][1] == 1000
    assert all(a[1] == b[0] for a, b in zip(units, units[1:], strict=False))
    assert all(0 < b - a <= 64 for a, b in units) and len(checks) == len(units)
    # the first unit from the cost model; a unit that ran 10x too long makes the next 10x shorter; a
    # fast one lets the next grow, by at most 4x
    clock = iter([0.0, 10.0, 10.0, 10.1, 10.1, 10.2])
    monkeypatch.setattr(cancel.time, "perf_counter", lambda: next(clock))
    sizes = []
    for a, b in cancel.timed_units(100_000, 1e-4, target=1.0):
        sizes.append(b - a)
        if len(sizes) == 3:
            break
    assert sizes == [10_000, 1_000, 4_000], sizes


def _cut_every(sizes):
    """A timed_units stand-in cutting [0, total) into the given unit sizes, cycled (no clock)."""
    def units(total, _seconds_per_item, most=None, target=None):
        start, k = 0, 0
        while start < total:
            stop = min(total, start + sizes[k % len(sizes)])
            yield start, stop
            start, k = stop, k + 1
    return units


@pytest.mark.parametrize("backend", ["embree", "gl"])
def test_a_capture_in_any_units_is_the_one_draw_bit_for_bit(gpu, rng, monkeypatch, backend):
    """The raster capture drawn in (tile, triangle) units that split tiles mid-triangle-list, and
    the ray capture traced and shaded in texel ranges, give the atlas, SH and moments of one draw."""
    from renderer import capture as capture_module
    from renderer import ray_capture
    from renderer.capture import ProbeCapture
    from renderer.ray_capture import RayCapture
    from renderer.raycast import EmbreeRayCaster, RayCaster
    from renderer.settings import BakeSettings
    from renderer.transport import build_surface_cache

    if backend == "embree":
        pytest.importorskip("embreex")
    scene = scenes.cornell_with_spheres(2, rings=8)
    origin = scene.bounds.mean(axis=0)
    tris = scene.triangles - origin
    diag = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    cache = build_surface_cache(scene, tris, BakeSettings.from_preset("draft"), diagonal=diag)
    field = cache.albedo * rng.uniform(0.2, 1.0, (cache.size, 1))
    probes = rng.uniform([-0.9, 0.1, -0.9], [0.9, 1.9, 0.9], (5, 3))
    caster = EmbreeRayCaster(tris) if backend == "embree" else RayCaster(gpu, tris)
    results = []
    for sizes in (None, [1, len(tris) - 1, 3 * len(tris) + 7, 5], [13]):
        for module in (capture_module, ray_capture):
            if sizes is None:
                monkeypatch.setattr(module, "timed_units", lambda total, *_a, **_k: iter([(0, total)]))
            else:
                monkeypatch.setattr(module, "timed_units", _cut_every(sizes))
        got = []
        for cap in (ProbeCapture(gpu, tris, cache, 12, 8, 6, 40.0, np.zeros(3)),
                    RayCapture(gpu, tris, cache, 12, 8, 6, 40.0, np.zeros(3), caster)):
            cap.set_cache_radiance(field, cache.valid)
            sh, dist_sh, moments = cap.capture(probes)
            got.append((sh, dist_sh, moments, cap.atlas.read_cubes(len(probes))))
        results.append(got)
    for other in results[1:]:
        for one, cut in zip(results[0], other, strict=True):
            for a, b in zip(one, cut, strict=True):
                assert np.array_equal(a, b)


@pytest.mark.parametrize("method", ["raster", "rays"])
def test_adaptive_units_give_the_fixed_batch_bake_bit_for_bit(tmp_path, monkeypatch, method):
    """A bake whose units are as short as the clock allows (every trace, draw and dispatch cut
    into many) writes the probes of a bake done in whole batches, bit for bit."""
    from renderer import cancel

    scene = scenes.cornell_room()
    out = {}
    for unit in (1e9, 2e-4):
        monkeypatch.setattr(cancel, "UNIT_SECONDS", unit)
        bake_scene(scene, _room_volume(scene, (3, 3, 3)), tmp_path / str(unit), preset="draft",
                   settings={"capture_method": method})
        with np.load(tmp_path / str(unit) / "probes.npz") as z:
            out[unit] = {k: z[k] for k in z.files}
    a, b = out.values()
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("method", ["raster", "rays"])
def test_cancel_inside_a_long_capture_batch_stops_after_a_few_probes(tmp_path, monkeypatch, method):
    """A 16k-triangle scene and one 128-probe batch: drawn in one go it could not stop before all
    128 probes were captured. The cancel is requested as soon as the capture has done any work;
    the bake stops having captured at most a few probes' worth (a count, not seconds)."""
    from renderer import bake as bake_module

    scene = scenes.cornell_with_spheres(8)
    made = []
    real = bake_module.make_probe_capture

    def spy(*args, **kwargs):
        made.append(real(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(bake_module, "make_probe_capture", spy)
    r = 32

    def probes_done() -> float:
        if not made:
            return 0.0
        cap = made[0]
        return cap.tiles_drawn / 6 if method == "raster" else cap.texels_traced / (6 * r * r)

    with pytest.raises(BakeCanceled):
        bake_scene(scene, _room_volume(scene, (8, 4, 8)), tmp_path, preset="draft",
                   settings={"capture_method": method, "batch_probes": 128, "cube_resolution": r},
                   should_cancel=lambda: probes_done() > 0)
    assert made and made[0].batch == 128
    assert 0 < probes_done() <= 8, probes_done()
    assert not (tmp_path / "stats.json").exists() and not list(tmp_path.glob("transport_*"))   # state and geometry
