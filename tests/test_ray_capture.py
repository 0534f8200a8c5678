"""The ray-traced capture against the rasterised one: same atlas texels, same SH, same misses,
on fixed and fresh random scenes, with both ray backends; the automatic choice; bakes."""

from __future__ import annotations

import numpy as np
import pytest

from renderer.capture import ProbeCapture
from renderer.ray_capture import RayCapture, choose_capture_method
from renderer.raycast import EmbreeRayCaster, RayCaster
from renderer.scene_types import Material
from renderer.settings import BakeSettings
from renderer.sh import face_matrices
from renderer.transport import build_surface_cache
from tests import scenes

# SH of the ray-traced capture within this of the rasterised one (relative, all probes): the two
# differ only in texels whose centre ray grazes a triangle edge, where rasterisation's fill rule
# and the ray test may pick different neighbours (measured: 1e-4..2e-3 on these scenes).
SH_TOLERANCE = 5e-3


def random_scene(rng: np.random.Generator):
    """A closed room (inward walls, random albedo) holding 2..5 random boxes (random albedo,
    some double-sided, some overlapping or floating) and a random emissive quad on the ceiling."""
    parts = []
    room = scenes.box_triangles([-1.5, 0, -1.2], [1.5, 2.2, 1.2], inward=True)
    parts.append((room, Material("room", base_color=rng.uniform(0.2, 0.9, 3))))
    for k in range(int(rng.integers(2, 6))):
        lo = rng.uniform([-1.3, 0.0, -1.0], [0.8, 1.2, 0.5])
        hi = lo + rng.uniform(0.15, 0.7, 3)
        parts.append((scenes.box_triangles(lo, hi), Material(f"box{k}", base_color=rng.uniform(0.1, 0.9, 3),
                                                             double_sided=bool(rng.integers(2)))))
    s = rng.uniform(0.2, 0.5)
    quad = np.array([[-s, 2.19, -s], [s, 2.19, -s], [s, 2.19, s], [-s, 2.19, s]])
    parts.append((scenes.quad_triangles(quad), Material("panel", emissive=np.full(3, 3.0))))
    return scenes.make_scene(parts)


def _cache_and_field(scene, tris, rng):
    diag = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    cache = build_surface_cache(scene, tris, BakeSettings.from_preset("draft"), diagonal=diag)
    k = rng.normal(size=3)
    field = cache.albedo * (0.6 + 0.4 * np.cos(2 * np.pi * cache.position @ k / diag))[:, None]
    return cache, field, diag


def _both(gpu, tris, cache, field, probes, res, env, caster, valid=None):
    raster = ProbeCapture(gpu, tris, cache, res, len(probes), 8, 40.0, env)
    rays = RayCapture(gpu, tris, cache, res, len(probes), 8, 40.0, env, caster)
    out = []
    for cap in (raster, rays):
        cap.set_cache_radiance(field, valid)
        sh, dist_sh, moments = cap.capture(probes)
        out.append((sh, moments, cap.atlas.read_cubes(len(probes))))
    return out


def texel_directions(resolution: int) -> np.ndarray:
    """(6, R, R, 3) unit direction through each cube texel's centre (the atlas's face, row, column)."""
    c = (np.arange(resolution) + 0.5) / resolution * 2.0 - 1.0
    t, s = np.meshgrid(c, c, indexing="ij")
    d = np.einsum("fji,rcj->frci", face_matrices(), np.stack([s, t, np.ones_like(s)], axis=-1))
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def edge_grazing_angle(eye: np.ndarray, dirs: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(K,) the smallest angle (radians) between each ray eye + t dirs[k] (dirs (K, 3) unit) and any
    triangle edge of tris (T, 3, 3) in front of the eye: the angle to the plane through the eye and
    the edge, for the edges whose angular span holds the ray's projection onto that plane."""
    a = (tris - eye).reshape(-1, 3)
    b = (np.roll(tris, -1, axis=1) - eye).reshape(-1, 3)
    n = np.cross(a, b)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    out = np.full(len(dirs), np.pi)
    for k, d in enumerate(dirs):
        off = n @ d                                            # sin of the angle to each edge's plane
        q = d - off[:, None] * n                               # the ray projected onto that plane
        inside = (np.einsum("ij,ij->i", np.cross(a, q), n) >= 0) & (np.einsum("ij,ij->i", np.cross(q, b), n) >= 0)
        if inside.any():
            out[k] = float(np.arcsin(np.minimum(np.abs(off[inside]), 1.0)).min())
    return out


@pytest.mark.parametrize("backend", ["embree", "gl"])
def test_ray_capture_writes_the_rasterised_atlas(gpu, rng, backend):
    """Per texel: the same cache value (one random value per cache point) and the same radial
    distance as the rasteriser, except where a texel centre grazes a triangle edge: there the
    rasteriser's snapped vertices (llvmpipe: 1/256 pixel) and the exact ray test may see different
    triangles, and with a random field one such texel moves its probe's SH by ~1% (issue 12: on
    this seed four texels 0.35% of a texel from a box's corner edge, raster on the box's far face,
    rays past it on the wall behind). So: every texel that differs grazes an edge (within 2% of a
    texel's angle), and every probe without such a texel has the same SH and depth moments."""
    scene = scenes.cornell_room()
    tris = scene.triangles - np.array([0.0, 1.0, 0.0])
    cache, _, _ = _cache_and_field(scene, tris, rng)
    values = rng.uniform(0.5, 2.0, (cache.size, 3))
    caster = EmbreeRayCaster(tris) if backend == "embree" else RayCaster(gpu, tris)
    probes = rng.uniform(-0.9, 0.9, (6, 3))
    res = 16
    (sh_a, mom_a, cube_a), (sh_b, mom_b, cube_b) = _both(gpu, tris, cache, values, probes, res, np.zeros(3), caster)
    # values interpolate across the cache lattice: barycentrics that differ in float rounding
    # (interpolated varyings against the ray test) move them by ~1e-5
    same_rgb = np.abs(cube_a[..., :3] - cube_b[..., :3]).max(axis=-1) < 1e-3
    same_dist = np.abs(cube_a[..., 3] - cube_b[..., 3]) <= 1e-4 * np.maximum(np.abs(cube_a[..., 3]), 1.0)
    same = same_rgb & same_dist                                              # (P, 6, R, R)
    assert same.mean() > 0.998, same.mean()
    dirs = texel_directions(res)
    for p, f, r, c in np.argwhere(~same):
        angle = edge_grazing_angle(probes[p], dirs[f, r, c][None], tris)[0]
        assert angle < 0.02 * (2.0 / res), (p, f, r, c, angle)
    clean = same.reshape(len(probes), -1).all(axis=1)
    assert clean.sum() >= len(probes) - 2, clean
    err = np.linalg.norm((sh_b - sh_a)[clean]) / np.linalg.norm(sh_a[clean])
    assert err < 1e-4, err
    np.testing.assert_allclose(mom_b[clean], mom_a[clean], rtol=1e-3, atol=1e-5)


def test_the_grazing_angle_of_a_ray_along_an_edge_is_zero_and_grows_off_it():
    """edge_grazing_angle on one triangle: a ray through an edge's midpoint is at 0, one tilted
    by 0.01 rad off the edge's plane at ~0.01, one at the triangle's centroid at its distance to
    the nearest edge's plane."""
    tri = np.array([[[1.0, -1.0, -1.0], [1.0, 1.0, -1.0], [1.0, 0.0, 1.0]]])
    eye = np.zeros(3)
    d0 = np.array([1.0, 0.0, -1.0]) / np.sqrt(2.0)                 # through the midpoint of the z = -1 edge
    d1 = np.array([np.cos(-np.pi / 4 + 0.01), 0.0, np.sin(-np.pi / 4 + 0.01)])   # 0.01 rad inwards
    d2 = np.array([1.0, 0.0, 0.0])                                     # 1 m in front, 0.45 m from the sides
    angles = edge_grazing_angle(eye, np.stack([d0, d1, d2]), tri)
    assert angles[0] < 1e-9
    np.testing.assert_allclose(angles[1], 0.01, rtol=1e-6)
    side = np.cross(tri[0, 1] - eye, tri[0, 2] - eye)                  # the nearest edge's plane: (1,1,-1)-(1,0,1)
    np.testing.assert_allclose(angles[2], np.arcsin(abs(side @ d2) / np.linalg.norm(side)), rtol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ray_capture_sh_equal_rasterised_on_fresh_random_scenes(gpu, seed):
    """Fresh random scenes, random probes (some inside boxes: both see the same black back
    faces), a smooth field over the cache: SH within SH_TOLERANCE, both ray backends."""
    rng = np.random.default_rng(1000 + seed)
    scene = random_scene(rng)
    origin = scene.bounds.mean(axis=0)
    tris = scene.triangles - origin
    cache, field, _ = _cache_and_field(scene, tris, rng)
    probes = rng.uniform([-1.4, -1.0, -1.1], [1.4, 1.0, 1.1], (8, 3))
    valid = (rng.uniform(size=cache.size) > 0.05).astype(float)   # a few buried points
    for caster in (EmbreeRayCaster(tris), RayCaster(gpu, tris)):
        (sh_a, mom_a, _), (sh_b, mom_b, _) = _both(gpu, tris, cache, field, probes, 16, np.zeros(3), caster, valid)
        err = np.linalg.norm(sh_b - sh_a) / np.linalg.norm(sh_a)
        assert err < SH_TOLERANCE, (type(caster).__name__, err)
        assert np.isfinite(sh_b).all() and np.isfinite(mom_b).all()


def test_texels_that_see_nothing_get_the_environment_in_both(gpu, rng):
    """An open scene (one floor quad) under a constant environment: misses are the environment
    and the miss distance in both captures, so SH and depth moments agree."""
    floor = scenes.quad_triangles(np.array([[-1, 0, -1], [-1, 0, 1], [1, 0, 1], [1, 0, -1]], float))
    scene = scenes.make_scene([(floor, Material("floor"))], environment=(0.3, 0.5, 0.9))
    tris = scene.triangles
    cache, field, _ = _cache_and_field(scene, tris, rng)
    probes = np.array([[0.0, 0.5, 0.0], [0.3, 1.5, -0.2], [0.0, -0.5, 0.0]])
    env = np.array([0.3, 0.5, 0.9])
    (sh_a, mom_a, cube_a), (sh_b, mom_b, cube_b) = _both(gpu, tris, cache, field, probes, 16, env,
                                                         EmbreeRayCaster(tris))
    miss_a, miss_b = cube_a[..., 3] < 0, cube_b[..., 3] < 0
    assert miss_a.mean() > 0.4 and (miss_a == miss_b).mean() > 0.999
    np.testing.assert_allclose(cube_b[miss_b][:, :3], np.broadcast_to(env, (int(miss_b.sum()), 3)), rtol=1e-6)
    assert np.linalg.norm(sh_b - sh_a) / np.linalg.norm(sh_a) < SH_TOLERANCE
    np.testing.assert_allclose(mom_b, mom_a, rtol=1e-2)


def test_capture_method_choice(gpu):
    tris = scenes.cornell_room().triangles
    embree, gl = EmbreeRayCaster(tris), RayCaster(gpu, tris)
    assert choose_capture_method("raster", True, embree, 10**6, 32) == "raster"
    assert choose_capture_method("rays", False, gl, 10, 32) == "rays"
    # a GPU rasterises: auto keeps rasterisation there whatever the size
    assert choose_capture_method("auto", False, gl, 10**7, 32) == "raster"
    # a software rasteriser: small scenes rasterise, large ones cast texel rays (with Embree)
    assert choose_capture_method("auto", True, embree, 40, 32) == "raster"
    assert choose_capture_method("auto", True, embree, 262_000, 32) == "rays"
    assert choose_capture_method("auto", True, gl, 262_000, 32) == "raster"
    with pytest.raises(ValueError, match="capture_method"):
        choose_capture_method("bogus", True, embree, 10, 32)
    with pytest.raises(ValueError, match="capture_method"):
        BakeSettings.from_preset("draft", {"capture_method": "bogus"})


def test_bake_with_ray_capture_matches_rasterised_bake(tmp_path):
    from renderer.bake import bake_scene

    scene = scenes.cornell_room()
    vol = [{"min": [-0.8, 0.3, -0.8], "max": [0.8, 1.7, 0.8], "resolution": [3, 2, 3]}]
    sh = {}
    for method in ("raster", "rays"):
        stats = bake_scene(scene, vol, tmp_path / method, preset="draft", settings={"capture_method": method})
        assert stats["capture_method"] == method
        sh[method] = np.load(tmp_path / method / "probes.npz")["v0_sh"].astype(np.float64)
    assert np.linalg.norm(sh["rays"] - sh["raster"]) / np.linalg.norm(sh["raster"]) < SH_TOLERANCE
