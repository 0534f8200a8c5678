"""The relight's numpy reshade (renderer/reshade.py) and the kept cache lookups it reads
(renderer/lookups.py): the GL captures' lookups against the numpy twin of the lookup on fresh
random scenes, the numpy reshade against the GL one, and a numpy relight against a full bake of
the relit scene after a random light move."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.capture import ProbeCapture
from renderer.lookups import LOOKUP_WIDTH, gpu_lookups, lookup_matrix, pack_lookups
from renderer.ray_capture import RayCapture
from renderer.raycast import EmbreeRayCaster
from renderer.relight import load_transport_state, relight_bake
from renderer.reshade import CpuCacheShader, CpuReshadeCapture
from renderer.sh import cube_directions
from tests import scenes
from tests.test_ray_capture import _cache_and_field, random_scene

VOLUME = [{"min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [3, 3, 3]}]


def test_lookup_records_round_trip():
    rng = np.random.default_rng(7)
    index = rng.integers(0, 50, (20, 3))
    weight = rng.dirichlet(np.ones(3), 20).astype(np.float32)
    rec = pack_lookups(index, weight)
    assert rec.shape == (20, LOOKUP_WIDTH) and rec.dtype == np.float32
    np.testing.assert_array_equal(rec.view(np.int32)[:, :3], index)
    table = rng.normal(size=(50, 6)).astype(np.float32)
    np.testing.assert_allclose(lookup_matrix(rec, 50) @ table,
                               np.einsum("nk,nkc->nc", weight.astype(np.float64), table[index]), rtol=1e-5, atol=1e-6)
    # the GL buffer's layout: {ivec4 points, vec4 weights} per record
    raw = np.zeros((20, 8), np.int32)
    raw[:, :3] = index
    raw[:, 4:7] = weight.view(np.int32)
    np.testing.assert_array_equal(gpu_lookups(raw.tobytes(), 20), rec)
    with pytest.raises(ValueError, match="outside"):
        lookup_matrix(rec, 40)   # a point past the cache: refused, never read


@pytest.mark.parametrize("seed", [0, 1])
def test_gl_lookups_equal_the_numpy_lookup(gpu, seed):
    """Both captures write each texel's cache lookup beside its hit (the kept operator): applied to
    the cache's radiance it gives the atlas the GL shading wrote, and it is the numpy twin's lookup
    (SurfaceCache.lookup) of the same hit records, up to float32 rounding."""
    rng = np.random.default_rng(3000 + seed)
    scene = random_scene(rng)
    tris = scene.triangles - scene.bounds.mean(axis=0)
    cache, field, _ = _cache_and_field(scene, tris, rng)
    valid = (rng.uniform(size=cache.size) > 0.05).astype(np.float32)   # a few buried points left out
    probes = rng.uniform([-1.4, -1.0, -1.1], [1.4, 1.0, 1.1], (4, 3))
    r = 12
    for cap in (ProbeCapture(gpu, tris, cache, r, len(probes), 8, 40.0, np.zeros(3)),
                RayCapture(gpu, tris, cache, r, len(probes), 8, 40.0, np.zeros(3), EmbreeRayCaster(tris))):
        cap.keep_hits = True
        cap.set_cache_radiance(field, valid)
        cap.capture(probes)   # no texel light, no edge refiner: the atlas is the shading's
        hits, lookups = cap.last_hits, cap.last_lookups
        assert hits is not None and lookups is not None and lookups.shape == (len(hits), LOOKUP_WIDTH)
        hit = hits.view(np.int32)[:, 0] != -1
        assert hit.mean() > 0.9
        table = np.zeros((cache.size, 6), np.float32)
        table[:, :3], table[:, 3:] = field, cache.albedo
        kept = lookup_matrix(lookups, cache.size) @ table
        # the capture's own atlas: what its shader wrote with these very weights
        atlas = cap.atlas.read_cubes(len(probes)).reshape(-1, 4)
        np.testing.assert_allclose(kept[hit, :3], atlas[hit, :3], rtol=1e-5, atol=1e-6)
        shader = CpuCacheShader(cache, 40.0, np.zeros(3))
        shader.set_radiance(field, valid)
        dirs = np.tile(cube_directions(r).reshape(-1, 3), (len(probes), 1))
        twin = shader.lookup(np.repeat(probes, 6 * r * r, axis=0), dirs, hits)
        mine = lookup_matrix(twin, cache.size) @ table
        scale = np.abs(kept[hit]).max()
        close = np.abs(mine[hit] - kept[hit]).max(axis=1) <= 1e-5 * scale
        # a hit within float32 rounding of a cut plane may take the other side (a texel, rarely)
        assert close.mean() > 0.999, (type(cap).__name__, close.mean())
        np.testing.assert_array_equal(twin[~hit], 0.0)   # a miss looks nothing up


def _moved(scene, position):
    out = dataclasses.replace(scene, lights=[dataclasses.replace(scene.lights[0], position=np.asarray(position))])
    out.source_hash = ""
    return out


def _probes(folder):
    with np.load(folder / "probes.npz") as z:
        return {k: np.asarray(z[k], np.float64) for k in ("v0_sh", "v0_depth", "v0_sh_gradient") if k in z}


@pytest.mark.parametrize("method", ["raster", "rays"])
def test_numpy_relight_equals_a_full_bake_after_a_random_light_move(tmp_path, method):
    """A relight that reshades the kept hits in numpy (no primary ray, no raster, no GL shading)
    equals a full bake of the scene with its light at a fresh random place: SH within 1e-4, the
    kept distances' moments as the full bake's, the gradients too; and the GL reshade of the same
    state (its distances and lookups left out) gives the same SH."""
    first = scenes.cornell_room()
    settings = {"capture_method": method, "probe_gradients": True}   # draft stores none
    bake_scene(first, VOLUME, tmp_path / "a", preset="draft", settings=settings)
    state = load_transport_state(tmp_path / "a")
    assert state.capture_depth is not None and state.capture_lookups is not None
    assert state.edge_hits is not None and all(e.lookups is not None for e in state.edge_hits)
    position = np.random.default_rng(4242).uniform([-0.7, 0.5, -0.7], [0.7, 1.8, 0.7])
    moved = _moved(first, position)
    bake_scene(moved, VOLUME, tmp_path / "full", preset="draft", settings=settings)
    stats = relight_bake(moved, tmp_path / "a", tmp_path / "relit")
    c = stats["capture"]
    assert c["reshaded_on"] == "numpy" and c["primary_rays_traced"] == 0 and c["tiles_rasterised"] == 0
    assert c["kept_lookups_bytes"] > 0
    full, relit, before = _probes(tmp_path / "full"), _probes(tmp_path / "relit"), _probes(tmp_path / "a")
    assert np.linalg.norm(full["v0_sh"] - before["v0_sh"]) > 0.02 * np.linalg.norm(full["v0_sh"])   # it moved
    assert np.linalg.norm(relit["v0_sh"] - full["v0_sh"]) <= 1e-4 * np.linalg.norm(full["v0_sh"])
    np.testing.assert_allclose(relit["v0_depth"], full["v0_depth"], rtol=1e-6, atol=1e-6)
    g_full, g_relit = full["v0_sh_gradient"], relit["v0_sh_gradient"]
    assert np.linalg.norm(g_relit - g_full) <= 1e-4 * np.linalg.norm(g_full)
    # the same state without its distances and lookups: the GL reshade, which gives the same probes
    state.capture_depth = state.capture_lookups = None
    for e in state.edge_hits:
        e.lookups = None
    specs = [{k: v[k] for k in ("name", "center", "half_extents", "rotation", "resolution", "priority",
                                "blend_distance")}
             for v in json.loads((tmp_path / "a" / "manifest.json").read_text())["volumes"]]
    gl = bake_scene(moved, specs, tmp_path / "gl", preset="draft", settings=settings, reuse=state)
    assert gl["capture"]["reshaded_on"] == "gl"
    sh_gl = _probes(tmp_path / "gl")["v0_sh"]
    assert np.linalg.norm(relit["v0_sh"] - sh_gl) <= 1e-5 * np.linalg.norm(sh_gl)


def test_numpy_reshade_without_kept_lookups_looks_them_up(tmp_path):
    """A state whose hits were kept without their lookups (past the budget): the relight looks
    them up in numpy and still equals the full bake."""
    first = scenes.cornell_room()
    bake_scene(first, VOLUME, tmp_path / "a", preset="draft", settings={"capture_method": "rays"})
    state = load_transport_state(tmp_path / "a")
    state.capture_lookups = None
    moved = _moved(first, [0.3, 1.2, -0.4])
    specs = [{k: v[k] for k in ("name", "center", "half_extents", "rotation", "resolution", "priority",
                                "blend_distance")}
             for v in json.loads((tmp_path / "a" / "manifest.json").read_text())["volumes"]]
    stats = bake_scene(moved, specs, tmp_path / "relit", preset="draft", settings={"capture_method": "rays"},
                       reuse=state)
    assert stats["capture"]["reshaded_on"] == "numpy"
    bake_scene(moved, VOLUME, tmp_path / "full", preset="draft", settings={"capture_method": "rays"})
    full, relit = _probes(tmp_path / "full")["v0_sh"], _probes(tmp_path / "relit")["v0_sh"]
    assert np.linalg.norm(relit - full) <= 1e-4 * np.linalg.norm(full)


def test_cpu_reshade_capture_refuses_wrong_shapes():
    cache_scene = scenes.cornell_room()
    from renderer.settings import BakeSettings
    from renderer.transport import build_surface_cache
    tris = cache_scene.triangles - cache_scene.bounds.mean(axis=0)
    diag = float(np.linalg.norm(cache_scene.bounds[1] - cache_scene.bounds[0]))
    cache = build_surface_cache(cache_scene, tris, BakeSettings.from_preset("draft"), diagonal=diag)
    cap = CpuReshadeCapture(cache, 4, 2, 40.0, np.zeros(3))
    with pytest.raises(ValueError, match="hit records of shape"):
        cap.render(np.zeros((2, 3)), np.zeros((10, 4), np.float32))
    with pytest.raises(ValueError, match="probes in a batch"):
        cap.render(np.zeros((3, 3)), np.zeros((3 * 96, 4), np.float32))
    with pytest.raises(ValueError, match="kept distance"):
        cap.projector.project(2, 40.0)
