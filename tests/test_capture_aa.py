"""Edge anti-aliasing of the cube capture (renderer/capture_aa.py) against its numpy reference on
fresh random scenes: the refined atlas is the coarse capture with its edge texels replaced by the
solid-angle mean of the (n R)-capture's texels, for both captures and both ray backends."""

from __future__ import annotations

import numpy as np
import pytest

from renderer.capture import ProbeCapture
from renderer.capture_aa import (
    EdgeHits,
    EdgeRefiner,
    cube_neighbours,
    edge_texels,
    inverse_level,
    refine_numpy,
    sub_texels,
    texel_index,
)
from renderer.ray_capture import RayCapture
from renderer.raycast import EmbreeRayCaster, RayCaster
from renderer.sh import cube_directions, project_cube_numpy, texel_solid_angles
from tests.test_ray_capture import _cache_and_field, random_scene


def test_neighbours_and_sub_texels():
    """Each texel's 4 neighbours are distinct texels adjacent to it (on its face or across an edge),
    the relation is symmetric, sub-texel weights sum to 1 and their directions fall in their texel."""
    r = 8
    nb = cube_neighbours(r)
    dirs = cube_directions(r).reshape(-1, 3)
    assert (nb != np.arange(len(nb))[:, None]).all()
    angle = np.arccos(np.clip(np.einsum("ni,nki->nk", dirs, dirs[nb]), -1, 1))
    assert angle.max() < 2.0 * (2.0 / r)                       # one texel away, at most
    pairs = {(i, int(j)) for i in range(len(nb)) for j in nb[i]}
    assert sum((j, i) in pairs for i, j in pairs) / len(pairs) > 0.99
    sub_dirs, w = sub_texels(r, 3)
    np.testing.assert_allclose(w.sum(axis=-1), 1.0, rtol=1e-12)
    owner = texel_index(sub_dirs.reshape(-1, 3), r).reshape(6 * r * r, 9)
    assert (owner == np.arange(6 * r * r)[:, None]).all()
    # they are the (3 R)-cube's texel centres, weighted by its exact texel solid angles
    fine = cube_directions(3 * r).reshape(6, r, 3, r, 3, 3).transpose(0, 1, 3, 2, 4, 5).reshape(6, r, r, 9, 3)
    np.testing.assert_allclose(sub_dirs, fine, atol=1e-12)
    omega = texel_solid_angles(3 * r).reshape(r, 3, r, 3).transpose(0, 2, 1, 3).reshape(r, r, 9)
    np.testing.assert_allclose(w, np.broadcast_to(omega / omega.sum(axis=-1, keepdims=True), w.shape), rtol=1e-9)


def test_edge_texels_equal_the_gathered_second_differences():
    """edge_texels (faces padded with their neighbours' borders, sliced) against every texel's 4
    neighbours gathered through cube_neighbours: the same float32 second differences, so the same
    texels at any contrast (here at the differences' quartiles, where many texels sit near it)."""
    rng = np.random.default_rng(7)
    r = 8
    nb = cube_neighbours(r)
    rgb = (rng.random((3, 6, r, r, 3)) ** 4 * rng.uniform(0.5, 2.0, 3)).astype(np.float32)
    rgb[1, ..., 2] = 0.0   # a dark channel: never an edge
    flat = rgb.reshape(3, -1, 3)
    scale = inverse_level(rgb)
    second = [flat[:, nb[:, k]] + flat[:, nb[:, k + 1]] - 2.0 * flat for k in (0, 2)]
    diff = np.max([np.abs(d) * scale[:, None, :] for d in second], axis=(0, 3)).reshape(3, 6, r, r)
    for contrast in np.quantile(diff, [0.25, 0.5, 0.75]):
        np.testing.assert_array_equal(edge_texels(rgb, nb, float(contrast)), diff > contrast)
    assert scale[1, 2] == 0 and edge_texels(rgb, nb, 0.0).any()


@pytest.mark.parametrize("seed", [0, 1])
def test_refined_capture_equals_numpy_reference(gpu, seed):
    """Random scene and probes, a smooth random field: the refined R = 8 atlas equals
    refine_numpy(the R = 8 capture, the R = 24 capture), texel for texel, and its SH the numpy
    projection of that; on edges the refined SH is nearer the fine capture's than the coarse one's."""
    rng = np.random.default_rng(2000 + seed)
    scene = random_scene(rng)
    tris = scene.triangles - scene.bounds.mean(axis=0)
    cache, field, _ = _cache_and_field(scene, tris, rng)
    probes = rng.uniform([-1.4, -1.0, -1.1], [1.4, 1.0, 1.1], (5, 3))
    r, sub, contrast = 8, 3, 0.05
    for caster in (EmbreeRayCaster(tris), RayCaster(gpu, tris)):
        for kind in ("rays", "raster"):
            def make(res, caster=caster, kind=kind):
                if kind == "rays":
                    return RayCapture(gpu, tris, cache, res, len(probes), 8, 40.0, np.zeros(3), caster)
                return ProbeCapture(gpu, tris, cache, res, len(probes), 8, 40.0, np.zeros(3))
            coarse, fine = make(r), RayCapture(gpu, tris, cache, r * sub, len(probes), 8, 40.0, np.zeros(3), caster)
            for cap in (coarse, fine):
                cap.set_cache_radiance(field)
            sh_c, _, _ = coarse.capture(probes)
            atlas_c = coarse.atlas.read_cubes(len(probes))
            sh_f, _, _ = fine.capture(probes)
            atlas_f = fine.atlas.read_cubes(len(probes))
            coarse.edge_refiner = EdgeRefiner(gpu, coarse.surface, caster, r, sub, contrast, coarse.near, 40.0,
                                              np.zeros(3))
            sh_a, _, _ = coarse.capture(probes)
            got = coarse.atlas.read_cubes(len(probes))
            want = refine_numpy(atlas_c, atlas_f, sub, contrast)
            assert coarse.edge_refiner.texels_refined > 0.03 * got[..., 0].size
            close = np.abs(got[..., :3] - want[..., :3]).max(axis=-1) <= 1e-4 * (1.0 + np.abs(want[..., :3]).max())
            assert close.mean() > 0.995, (kind, type(caster).__name__, close.mean())
            np.testing.assert_array_equal(got[..., 3], atlas_c[..., 3])   # distances stay the centre's
            np.testing.assert_allclose(sh_a, project_cube_numpy(got[..., :3]), rtol=2e-4, atol=2e-5)
            err_a = np.linalg.norm(sh_a - sh_f) / np.linalg.norm(sh_f)
            err_c = np.linalg.norm(sh_c - sh_f) / np.linalg.norm(sh_f)
            assert err_a < 0.8 * err_c, (kind, err_a, err_c)


@pytest.mark.parametrize("kind", ["rays", "raster"])
def test_kept_sub_texel_hits_are_reshaded_to_the_same_atlas(gpu, kind):
    """A refine that keeps its sub-texel hits, then the same capture with another field given all
    of them, half of them, or none: the same refined atlas each time (bit for bit), the kept
    texels' rays not traced again, and the union kept for the next one."""
    rng = np.random.default_rng(2100)
    scene = random_scene(rng)
    tris = scene.triangles - scene.bounds.mean(axis=0)
    cache, field, _ = _cache_and_field(scene, tris, rng)
    probes = rng.uniform([-1.4, -1.0, -1.1], [1.4, 1.0, 1.1], (4, 3))
    r, sub = 8, 3
    caster = EmbreeRayCaster(tris)
    cap = RayCapture(gpu, tris, cache, r, len(probes), 8, 40.0, np.zeros(3), caster) if kind == "rays" else \
        ProbeCapture(gpu, tris, cache, r, len(probes), 8, 40.0, np.zeros(3))
    cap.edge_refiner = EdgeRefiner(gpu, cap.surface, caster, r, sub, 0.05, cap.near, 40.0, np.zeros(3))
    cap.edge_refiner.keep_hits = True
    cap.set_cache_radiance(field)
    cap.capture(probes)
    kept = cap.edge_refiner.last_hits
    assert kept is not None and len(kept.keys) == cap.edge_refiner.texels_refined > 0
    assert kept.records.shape == (len(kept.keys), sub * sub, 4)
    cap.set_cache_radiance(np.roll(field, len(field) // 3, axis=0)[:, ::-1])   # other light: other edges, partly
    cap.edge_refiner.rays_traced = 0
    sh_ref, _, _ = cap.capture(probes)
    want, traced_all = cap.atlas.read_cubes(len(probes)), cap.edge_refiner.rays_traced
    edges_now = cap.edge_refiner.last_hits
    half = EdgeHits(kept.keys[::2], kept.records[::2])
    for given in (kept, half, EdgeHits(kept.keys[:0], kept.records[:0])):
        cap.edge_refiner.rays_traced = cap.edge_refiner.texels_reused = 0
        sh, _, _ = cap.capture(probes, edge_hits=given)
        np.testing.assert_array_equal(cap.atlas.read_cubes(len(probes)), want)
        np.testing.assert_array_equal(sh, sh_ref)
        reused = int(np.isin(edges_now.keys, given.keys).sum())
        assert cap.edge_refiner.texels_reused == reused
        assert cap.edge_refiner.rays_traced == traced_all - reused * sub * sub
        union = cap.edge_refiner.last_hits
        assert set(union.keys.tolist()) == set(given.keys.tolist()) | set(edges_now.keys.tolist())
        np.testing.assert_array_equal(union.records[np.searchsorted(union.keys, edges_now.keys)], edges_now.records)
    assert 0 < int(np.isin(edges_now.keys, kept.keys).sum()) < len(edges_now.keys)   # the field moved edges


def test_edge_hits_select_and_concat():
    keys = np.array([3, 7, 12, 20, 31], np.int64)
    hits = EdgeHits(keys, np.arange(5 * 4 * 4, dtype=np.float32).reshape(5, 4, 4))
    part = hits.select(7, 21)
    np.testing.assert_array_equal(part.keys, [0, 5, 13])
    np.testing.assert_array_equal(part.records, hits.records[1:4])
    whole_keys, parts, lookups = EdgeHits.join([hits.select(0, 10), hits.select(10, 40)], [0, 10], 2)
    np.testing.assert_array_equal(whole_keys, keys)
    np.testing.assert_array_equal(np.concatenate(parts), hits.records)
    assert lookups is None   # the parts hold no cache lookups
    # with lookups (renderer/lookups.py) they travel with their records
    looked = EdgeHits(keys, hits.records, np.arange(5 * 4 * 6, dtype=np.float32).reshape(5, 4, 6))
    np.testing.assert_array_equal(looked.select(7, 21).lookups, looked.lookups[1:4])
    _, _, lookups = EdgeHits.join([looked.select(0, 10), looked.select(10, 40)], [0, 10], 2)
    np.testing.assert_array_equal(np.concatenate(lookups), looked.lookups)
    _, _, mixed = EdgeHits.join([looked.select(0, 10), hits.select(10, 40)], [0, 10], 2)
    assert mixed is None   # lookups only when every part holds them
    grown = EdgeHits(keys[:2], hits.records[:2], looked.lookups[:2]).union(looked)
    np.testing.assert_array_equal(grown.lookups, looked.lookups)
    assert EdgeHits(keys[:2], hits.records[:2]).union(looked).lookups is None
    none_keys, none_parts, none_lookups = EdgeHits.join([], [], 2)
    assert len(none_keys) == 0 and np.concatenate(none_parts).shape == (0, 4, 4)
    assert none_lookups is not None and np.concatenate(none_lookups).shape == (0, 4, 6)


def test_write_npz_joins_parts_on_disk(tmp_path):
    from renderer.formats import write_npz
    parts = [np.arange(24, dtype=np.float32).reshape(2, 3, 4), np.zeros((0, 3, 4), np.float32),
             np.ones((1, 3, 4), np.float32)]
    write_npz(tmp_path / "a.npz", {"x": parts, "y": np.arange(3)})
    with np.load(tmp_path / "a.npz") as z:
        np.testing.assert_array_equal(z["x"], np.concatenate(parts))
        np.testing.assert_array_equal(z["y"], np.arange(3))
    with pytest.raises(ValueError, match="trailing shape"):
        write_npz(tmp_path / "b.npz", {"x": [np.zeros((1, 3)), np.zeros((1, 4))]})


def test_edge_hits_union():
    a = EdgeHits(np.array([2, 5, 9], np.int64), np.arange(3 * 4 * 4, dtype=np.float32).reshape(3, 4, 4))
    b = EdgeHits(np.array([0, 5, 7, 12], np.int64), -np.arange(1, 4 * 4 * 4 + 1, dtype=np.float32).reshape(4, 4, 4))
    u = a.union(b)
    np.testing.assert_array_equal(u.keys, [0, 2, 5, 7, 9, 12])
    np.testing.assert_array_equal(u.records[[1, 2, 4]], a.records)          # a key in both: a's records
    np.testing.assert_array_equal(u.records[[0, 3, 5]], b.records[[0, 2, 3]])
    d = a.union(EdgeHits(b.keys[[0, 2, 3]], b.records[[0, 2, 3]]), disjoint=True)
    np.testing.assert_array_equal(d.keys, u.keys)
    np.testing.assert_array_equal(d.records, u.records)
    assert a.union(EdgeHits(a.keys[:0], a.records[:0])) is a


def _strip_before_wall(strip_height: float):
    """A dark wall 1 m before the origin (z = -1, facing +z) and, 5 cm in front of it, a 2 m long
    strip `strip_height` tall, rising 0.12 m along its length (it crosses the cube face's texel
    rows slowly). Returns the scene's triangles and their materials (1: the strip)."""
    from tests import scenes

    wall = scenes.quad_triangles(np.array([[-2, -2, -1], [2, -2, -1], [2, 2, -1], [-2, 2, -1]], float))
    y0, rise, z = 0.15, 0.12, -0.95
    strip = scenes.quad_triangles(np.array([[-1, y0, z], [1, y0 + rise, z], [1, y0 + rise + strip_height, z],
                                            [-1, y0 + strip_height, z]], float))
    return np.concatenate([wall, strip]), np.repeat([0, 1], [len(wall), len(strip)])


@pytest.mark.parametrize("strip_height", [0.035, 0.06])
def test_a_strip_thinner_than_a_texel_keeps_its_light(gpu, strip_height):
    """Issue 12: a bright strip a fraction of a texel tall (a sliver of lit floor seen at grazing
    angle past a step) steps in the texels whose centres hit it and in none of those between them;
    refining only the texels that step (and their neighbours, whose second difference they make)
    replaced the too-bright centre samples by their means and kept the dark ones between, so most
    of the strip's light was lost (Sponza's probe 23 cm above the floor: its direct light 16% too
    dark). With the refinement carried on along what the sub-texels show crossing into the next
    texel, the strip's light in the R = 16 capture matches the (4 R)-capture's."""
    from renderer.scene_types import Material
    from renderer.settings import BakeSettings
    from renderer.transport import build_surface_cache
    from tests import scenes

    tris, which = _strip_before_wall(strip_height)
    grey = Material("grey", base_color=np.full(3, 0.5))
    scene = scenes.make_scene([(tris[which == 0], grey), (tris[which == 1], grey)])
    diag = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    cache = build_surface_cache(scene, scene.triangles, BakeSettings.from_preset("draft", {"cache_density": 64.0}),
                                diagonal=diag)
    on_strip = scene.material_index[cache.triangle] == 1
    caster = EmbreeRayCaster(scene.triangles)
    probes = np.zeros((1, 3))
    r, sub = 16, 4
    strip_light = {}
    for name, res, refine in (("refined", r, True), ("fine", r * sub, False)):
        sh = []
        for strip_value in (10.0, 0.05):
            cap = RayCapture(gpu, scene.triangles, cache, res, 1, 8, 40.0, np.zeros(3), caster)
            if refine:
                cap.edge_refiner = EdgeRefiner(gpu, cap.surface, caster, res, sub, 0.5, cap.near, 40.0, np.zeros(3))
            cap.set_cache_radiance(np.where(on_strip, strip_value, 0.05)[:, None] * np.ones(3))
            sh.append(cap.capture(probes)[0][0, 0, 0])
        strip_light[name] = sh[0] - sh[1]
    ratio = strip_light["refined"] / strip_light["fine"]
    assert 0.9 < ratio < 1.1, (ratio, strip_light)
