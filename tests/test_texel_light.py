"""Punctual lights' direct light per capture texel (issue 16): the GPU's second target holds the
albedo numpy's lookup interpolates and the hit's code, in both captures; the texel light is the
analytic point-light term at the texel's hit point with its shadow, whatever the cache spacing;
raster and ray capture agree with it."""

from __future__ import annotations

import numpy as np
import pytest

from renderer.capture import ProbeCapture
from renderer.capture_aa import EdgeRefiner
from renderer.ray_capture import RayCapture
from renderer.raycast import EmbreeRayCaster, RayCaster
from renderer.scene_types import Light, Material
from renderer.settings import BakeSettings
from renderer.sh import cube_directions
from renderer.texel_light import TexelPunctualLight
from renderer.transport import build_surface_cache
from tests import scenes


def _captures(gpu, tris, cache, res, probes, caster):
    return (ProbeCapture(gpu, tris, cache, res, len(probes), 8, 40.0, np.zeros(3)),
            RayCapture(gpu, tris, cache, res, len(probes), 8, 40.0, np.zeros(3), caster))


@pytest.mark.parametrize("backend", ["embree", "gl"])
def test_aux_target_holds_the_lookups_albedo_and_hit_code(gpu, rng, backend):
    """Random per-point albedo: each texel's aux rgb is what its radiance lookup gives for the same
    field (the same weights), and numpy's lookup of it for the surface the texel-centre ray hits
    except where that ray and the texel's own hit fall on the two sides of a cut plane; aux alpha
    names the hit triangle and side, in both captures."""
    scene = scenes.cornell_room()
    tris = scene.triangles - np.array([0.0, 1.0, 0.0])
    diag = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    caster = EmbreeRayCaster(tris) if backend == "embree" else RayCaster(gpu, tris)
    cache = build_surface_cache(scene, tris, BakeSettings.from_preset("draft"), diag, caster, 1e-5)
    cache.albedo = rng.uniform(0.1, 0.9, (cache.size, 3))
    # in the air: a probe inside a block sees its bottom's back face where the floor coincides,
    # which the rasteriser resolves to the floor (capture.frag's back-face depth bias) and a ray need not
    probes = rng.uniform([-0.9, 0.3, -0.9], [0.9, 0.9, 0.9], (4, 3))
    res = 16
    dirs = cube_directions(res).reshape(-1, 3)
    for cap in _captures(gpu, tris, cache, res, probes, caster):
        cap.set_cache_radiance(cache.albedo)
        cap.render(probes)
        aux = cap.atlas.read_cubes(len(probes), cap.atlas.aux).reshape(len(probes), -1, 4)
        color = cap.atlas.read_cubes(len(probes)).reshape(len(probes), -1, 4)
        agree, code_ok = [], []
        for p, a, c in zip(probes, aux, color, strict=True):
            hits = caster.trace(np.repeat(p[None], len(dirs), axis=0), dirs, t_min=1e-6)
            where = p[None] + dirs * hits.t[:, None]
            idx, w = cache.lookup(hits.triangle, hits.back, hits.u, hits.v, where)
            expect = (cache.albedo[idx] * w[..., None]).sum(axis=1)
            interior = hits.hit & (np.minimum(np.minimum(hits.u, hits.v), 1 - hits.u - hits.v) > 0.02)
            agree.append((np.abs(a[:, :3] - expect).max(axis=1) < 1e-3)[interior])
            seen = c[:, 3] >= 0
            np.testing.assert_allclose(a[seen, :3], c[seen, :3], rtol=1e-6, atol=1e-7)
            code = np.rint(a[:, 3]).astype(np.int64)
            want = np.where(hits.back, -2 - hits.triangle, hits.triangle)
            code_ok.append((code == want)[interior & (c[:, 3] >= 0)])
        assert np.concatenate(agree).mean() > 0.98, (cap.method, np.concatenate(agree).mean())
        assert np.concatenate(code_ok).mean() > 0.99, cap.method


@pytest.fixture
def floor_and_block():
    """A factory: a 4 m floor of two triangles and a block on it (corners lo, hi), albedo 0.5, a
    point light of intensity 2 at (0, light_height, 0) -> (scene, light, diagonal, Embree caster)."""
    def make(lo, hi, light_height: float):
        floor = scenes.quad_triangles(np.array([[-2, 0, -2], [-2, 0, 2], [2, 0, 2], [2, 0, -2]], float))
        light = Light("point", color=np.ones(3), intensity=2.0, position=np.array([0.0, light_height, 0.0]))
        scene = scenes.make_scene([(floor, Material("floor", base_color=np.full(3, 0.5))),
                                   (scenes.box_triangles(lo, hi), Material("block", base_color=np.full(3, 0.5)))],
                                  lights=[light])
        diag = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
        return scene, light, diag, EmbreeRayCaster(scene.triangles)
    return make


def test_texel_light_is_the_point_light_at_the_hit_point_with_its_shadow(gpu, floor_and_block):
    """A floor of two large triangles (one cache lattice cell per spacing of 1 m), a point light
    0.5 m above it and a small block casting a shadow: each lit texel's added radiance is
    albedo / pi x I cos / r^2 at its own hit point (the cache could only interpolate it over 1 m),
    zero in the block's shadow; raster and rays give the same."""
    scene, light, diag, caster = floor_and_block([0.4, 0.0, -0.1], [0.6, 0.2, 0.1], 0.5)
    tris = scene.triangles
    s = BakeSettings.from_preset("draft", {"cache_density": diag / 1.0})
    cache = build_surface_cache(scene, tris, s, diag, caster, 1e-5)
    probes = np.array([[1.3, 0.5, 0.6], [-0.5, 0.8, 0.4]])
    res = 32
    dirs = cube_directions(res).reshape(-1, 3)
    lit_all, shadowed = [], []
    for cap in _captures(gpu, tris, cache, res, probes, caster):
        cap.set_cache_radiance(np.zeros((cache.size, 3)))
        cap.texel_light = TexelPunctualLight(scene.lights, np.zeros(3), caster, 1e-5, scene.face_normals, res)
        cap.render(probes)
        cap.texel_light.apply(cap.atlas, probes)
        lit = cap.atlas.read_cubes(len(probes)).reshape(len(probes), -1, 4)
        lit_all.append(lit[..., :3])
        for p, got in zip(probes, lit, strict=True):
            hits = caster.trace(np.repeat(p[None], len(dirs), axis=0), dirs, t_min=1e-6)
            on_floor = hits.hit & (hits.triangle < 2) & ~hits.back
            x = p[None] + dirs * hits.t[:, None].astype(np.float64)
            d = light.position - x
            r = np.linalg.norm(d, axis=1)
            expect = 0.5 / np.pi * 2.0 * (d[:, 1] / r) / r**2
            # the block's shadow on the floor: the segment to the light crosses the block
            s_t = (0.2 - x[:, 1]) / (0.5 - x[:, 1])
            q = x + (light.position - x) * s_t[:, None]
            shadow = (np.abs(q[:, 0] - 0.5) < 0.1) & (np.abs(q[:, 2]) < 0.1) | (
                (x[:, 0] > 0.4) & (x[:, 0] < 0.6) & (np.abs(x[:, 2]) < 0.1))
            expect = np.where(shadow, 0.0, expect)
            # away from shadow edges and from the lattice cells the block's cut planes leave black (no
            # cell vertex on the texel's side of every plane, transport.SurfaceCache._apply_cuts)
            idx, w = cache.lookup(hits.triangle, hits.back, hits.u, hits.v, x)
            sure = on_floor & (w.sum(axis=1) > 0) & (np.abs(np.abs(q[:, 0] - 0.5) - 0.1) > 0.01) & (
                np.abs(np.abs(q[:, 2]) - 0.1) > 0.01)
            rel = np.abs(got[:, 0] - expect) / np.maximum(expect, 1e-3)
            assert sure.sum() > 500
            assert (rel[sure] < 1e-3).mean() > 0.995, (cap.method, (rel[sure] < 1e-3).mean())
            assert np.all(got[shadow & sure, 0] == 0.0), (cap.method, got[shadow & sure, 0].max())
            shadowed.append(int((shadow & sure).sum()))
    assert min(shadowed[0::2]) > 5, shadowed        # the first probe, beside the block, sees its shadow
    same = np.abs(lit_all[0] - lit_all[1]).max(axis=-1) < 1e-3 * max(float(lit_all[0].max()), 1.0)
    assert same.mean() > 0.995


def test_punctual_shadow_edges_are_refined_by_the_edge_refiner(gpu, floor_and_block):
    """The block's shadow on the floor and its lit and unlit sides seen from beside it, direct light
    only: at R = 16 the edge refiner (3 x 3 sub-texel rays, each lit by the texel light: the one
    edge mechanism) brings the probes' SH most of the way to the capture at R = 48 (whose texels
    those sub-texels are), from several percent away; it refines only a fraction of the texels.
    (Measured: 4.6% -> 0.50%; the texel light's own 3 x 3 split, removed, came to 1.9%.)"""
    scene, _, diag, caster = floor_and_block([0.3, 0.0, -0.3], [0.7, 0.3, 0.3], 0.6)
    tris = scene.triangles
    cache = build_surface_cache(scene, tris, BakeSettings.from_preset("draft"), diag, caster, 1e-5)
    probes = np.array([[1.2, 0.4, 0.5], [1.5, 0.25, -0.4]])

    def direct_sh(res: int, sub: int) -> tuple[np.ndarray, int]:
        cap = RayCapture(gpu, tris, cache, res, len(probes), 8, 40.0, np.zeros(3), caster)
        cap.set_cache_radiance(np.zeros((cache.size, 3)))
        cap.texel_light = TexelPunctualLight(scene.lights, np.zeros(3), caster, 1e-5, scene.face_normals, res)
        if sub >= 2:
            cap.edge_refiner = EdgeRefiner(gpu, cap.surface, caster, res, sub, 0.5, cap.near, 40.0, np.zeros(3))
        sh, _, _ = cap.capture(probes)
        return np.asarray(sh, np.float64), cap.edge_refiner.texels_refined if cap.edge_refiner else 0

    fine, _ = direct_sh(48, 1)
    centres, _ = direct_sh(16, 1)
    refined, some = direct_sh(16, 3)
    err_centres = np.linalg.norm(centres - fine) / np.linalg.norm(fine)
    err_refined = np.linalg.norm(refined - fine) / np.linalg.norm(fine)
    assert 0 < some < 0.2 * len(probes) * 6 * 16 * 16, some
    assert err_centres > 0.03 and err_refined < 0.2 * err_centres, (err_refined, err_centres)


def _punctual_loop(points, normals, lights, origin, caster, eps):
    """The reference: each point and light alone, the glTF falloff, range and cone windows, one shadow ray."""
    out = np.zeros((len(points), 3))
    for i, p in enumerate(points):
        for light in lights:
            if light.kind == "directional":
                to = -np.asarray(light.direction, float)
                w, t_max = (1.0 if normals is None else max(float(normals[i] @ to), 0.0)), 3e38
            else:
                d = np.asarray(light.position, float) - origin - p
                r = float(np.linalg.norm(d))
                to = d / r
                w = (1.0 if normals is None else max(float(normals[i] @ to), 0.0)) / r**2
                if np.isfinite(light.range) and light.range > 0:
                    w *= min(max(1.0 - (r / light.range) ** 4, 0.0), 1.0) ** 2
                if light.kind == "spot":
                    cd = float(-to @ np.asarray(light.direction, float))
                    s = 1.0 / max(np.cos(light.inner_cone) - np.cos(light.outer_cone), 1e-4)
                    w *= min(max((cd - np.cos(light.outer_cone)) * s, 0.0), 1.0) ** 2
                t_max = r * (1 - 1e-6) - eps
            if w <= 0:
                continue
            start = p if normals is None else p + normals[i] * eps
            hit = caster.trace(start[None], to[None], t_min=eps, t_max=t_max, any_hit=True).hit[0]
            out[i] += 0.0 if hit else w * np.asarray(light.color, float) * light.intensity
    return out


@pytest.mark.parametrize("facing", ["all", "some"])
def test_punctual_irradiance_against_a_per_point_loop(floor_and_block, rng, facing):
    """The vectorised light (no gathers when a light reaches every point, subsets otherwise)
    against the per-point reference, with a block's shadow, a spot's cone, a range and a sun."""
    from renderer.transport import punctual_irradiance
    scene, light, _, caster = floor_and_block([0.4, 0.0, -0.1], [0.6, 0.2, 0.1], 0.5)
    n = 400
    points = np.column_stack([rng.uniform(-0.9, 1.9, n), np.zeros(n), rng.uniform(-0.9, 0.9, n)])
    normals = np.tile([0.0, 1.0, 0.0], (n, 1))
    if facing == "some":
        normals[rng.uniform(size=n) < 0.4] *= -1.0
    lights = [light,
              Light("point", np.array([1.0, 0.9, 0.8]), 3.0, np.array([-0.5, 0.7, 0.2]), np.zeros(3), 1.2),
              Light("spot", np.ones(3), 5.0, np.array([1.0, 1.0, 0.0]), np.array([0.0, -1.0, 0.0]), np.inf,
                    inner_cone=0.3, outer_cone=0.6),
              Light("directional", np.array([0.5, 0.5, 1.0]), 2.0, np.zeros(3), np.array([0.3, -1.0, 0.1]) / 1.05)]
    for some in (lights[:1], lights):
        for nrm in (normals, None):
            got = punctual_irradiance(points, nrm, some, np.zeros(3), caster, 1e-5)
            ref = _punctual_loop(points, nrm, some, np.zeros(3), caster, 1e-5)
            np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)
            assert (got[:, 0] > 0).any() and (facing == "all" or nrm is None or (got[:, 0] == 0).any())
