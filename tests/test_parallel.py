"""Row-parallel CPU work (renderer/parallel.py): the ranges cover the rows in order, a split run
returns the serial result bit for bit (the helper, the punctual lights' shadowed light, the
gather matrix's product, the edge refiner's rays), errors come back, parts never nest."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import scipy.sparse as sp

from renderer import parallel
from renderer.parallel import Background, map_rows, row_ranges
from renderer.raycast import EmbreeRayCaster
from renderer.scene_types import Light
from renderer.transport import punctual_irradiance, transfer_matvec
from tests import scenes


@pytest.fixture
def threads(monkeypatch):
    def use(n: int) -> None:
        monkeypatch.setenv("PROBEBAKE_CPU_THREADS", str(n))
    return use


def test_row_ranges_partition_in_order():
    for n, parts, least in ((0, 4, 10), (5, 4, 10), (100, 4, 10), (101, 3, 1), (1 << 20, 4, 1 << 14)):
        ranges = row_ranges(n, parts, least)
        assert ranges[0].start == 0 and ranges[-1].stop == n and len(ranges) <= parts
        assert all(a.stop == b.start for a, b in zip(ranges[:-1], ranges[1:], strict=True))
        sizes = [r.stop - r.start for r in ranges]
        assert max(sizes) - min(sizes) <= 1 and (len(ranges) == 1 or min(sizes) >= least)


def test_cpu_threads_setting(threads):
    threads(3)
    assert parallel.cpu_threads() == 3
    threads(0)
    assert parallel.cpu_threads() == 1
    threads("x")
    with pytest.raises(ValueError, match="PROBEBAKE_CPU_THREADS"):
        parallel.cpu_threads()


def test_map_rows_runs_ranges_in_threads_in_order(threads):
    threads(4)
    seen = set()

    def part(r: slice):
        seen.add(threading.get_ident())
        inner = map_rows(lambda q: (q.start, q.stop), 1000, 1)   # inside a part: serial, one range
        assert inner == [(0, 1000)]
        return np.arange(r.start, r.stop) ** 2

    out = map_rows(part, 100_000, 1000)
    assert len(out) == 4 and 2 <= len(seen) <= 4   # the caller's thread and the pool's
    np.testing.assert_array_equal(np.concatenate(out), np.arange(100_000) ** 2)
    threads(1)
    assert len(map_rows(part, 100_000, 1000)) == 1


def test_map_rows_raises_a_part_error_after_all_ranges_end(threads):
    threads(3)
    ended = []

    def part(r: slice):
        if r.start > 0:
            raise RuntimeError(f"range {r.start}")
        ended.append(r.start)
        return r.start

    with pytest.raises(RuntimeError, match="range"):
        map_rows(part, 30, 10)
    assert ended == [0]


def test_background_returns_or_raises():
    job = Background(lambda a, b: a + b, 2, 3)
    assert job.result() == 5
    def fail():
        raise OSError("disk full")
    job = Background(fail)
    job.join()
    with pytest.raises(OSError, match="disk full"):
        job.result()


def test_parallel_shadow_rays_and_products_are_bit_identical(threads):
    """punctual_irradiance over 200k points and the gather-matrix product over 20k rows: 4 threads
    give the 1-thread result bit for bit (each row alone, in its own range)."""
    scene = scenes.cornell_room()
    origin = scene.bounds.mean(axis=0)
    caster = EmbreeRayCaster(scene.triangles - origin)
    rng = np.random.default_rng(11)
    points = rng.uniform([-1.0, 0.05, -1.0], [1.0, 1.95, 1.0], (200_000, 3)) - origin
    normals = rng.normal(size=points.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    lights = [*scene.lights, Light(kind="spot", color=np.array([1.0, 0.5, 0.2]), intensity=3.0,
                                   position=np.array([0.3, 1.7, 0.2]), direction=np.array([0.0, -1.0, 0.0]),
                                   range=4.0, inner_cone=0.3, outer_cone=0.7)]
    t = sp.random(20_000, 20_000, density=5e-3, random_state=rng, format="csr", dtype=np.float32)
    x = rng.normal(size=(20_000, 3)).astype(np.float32)
    threads(1)
    e1 = punctual_irradiance(points, normals, lights, origin, caster, 1e-4)
    serial_rays = caster.rays_traced
    e1_plain = punctual_irradiance(points, None, lights, origin, caster, 1e-4)
    y1 = transfer_matvec(t, x)
    threads(4)
    before = caster.rays_traced
    e4 = punctual_irradiance(points, normals, lights, origin, caster, 1e-4)
    assert caster.rays_traced - before == serial_rays > 0   # every ray counted once, by whichever thread
    np.testing.assert_array_equal(e4, e1)
    np.testing.assert_array_equal(punctual_irradiance(points, None, lights, origin, caster, 1e-4), e1_plain)
    np.testing.assert_array_equal(transfer_matvec(t, x), y1)
    np.testing.assert_array_equal(y1, t @ x)
    assert (e1 > 0).any() and (e1 == 0).any()   # lit and shadowed (or facing away) points both


def test_parallel_sub_texel_rays_are_bit_identical(threads):
    from renderer.capture_aa import EdgeRefiner
    from renderer.reshade import CpuCacheShader
    from renderer.settings import BakeSettings
    from renderer.transport import build_surface_cache
    scene = scenes.cornell_room()
    tris = scene.triangles - scene.bounds.mean(axis=0)
    diag = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    cache = build_surface_cache(scene, tris, BakeSettings.from_preset("draft"), diagonal=diag)
    refiner = EdgeRefiner(None, CpuCacheShader(cache, 40.0, np.zeros(3)), EmbreeRayCaster(tris), 8, 2, 0.05,
                          1e-5, 40.0, np.zeros(3))
    rng = np.random.default_rng(5)
    positions = rng.uniform(-0.5, 0.5, (6, 3))
    probe = rng.integers(0, 6, 100_000)
    dirs = rng.normal(size=(100_000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    threads(1)
    one = refiner.trace(positions, probe, dirs)
    threads(4)
    np.testing.assert_array_equal(refiner.trace(positions, probe, dirs), one)
    assert refiner.rays_traced == 200_000 and (one.view(np.int32)[:, 0] != -1).mean() > 0.99   # a closed room
