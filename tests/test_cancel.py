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
import json, resource, sys, tempfile
from renderer.bake import bake_scene
from tests import scenes
scene = scenes.cornell_room()
lo, hi = scene.bounds
pad = (hi - lo) * 0.05
vols = [{"min": (lo + pad).tolist(), "max": (hi - pad).tolist(), "resolution": [10, 8, 10]}]
with tempfile.TemporaryDirectory() as out:
    stats = bake_scene(scene, vols, out, preset="draft", settings=json.loads(sys.argv[1]))
print(json.dumps({"peak": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                  "estimate": stats["memory_estimate_bytes"]}))
"""


@pytest.mark.parametrize("settings", [{"gather_rays": 1024}, {"classify_rays": 1024, "depth_resolution": 64}])
def test_peak_rss_of_a_bake_stays_under_its_estimate(settings):
    """The bake runs in a fresh process, whose ru_maxrss is that bake's own peak."""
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
