"""A denser surface cache must not get brighter or worse (issue 12): the cache's lookups read each
point's value where the point was computed (its barycentrics shrunk towards the centroid,
renderer/lattice.py), and a single-bounce scene with an exact answer converges as the cache
refines instead of settling on a bias."""

from __future__ import annotations

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.lattice import lattice_uv, shrunk_uv
from renderer.scene_types import Material
from renderer.settings import BakeSettings
from renderer.sh import lambert_polygon_irradiance, triangle_solid_angle
from renderer.transport import build_surface_cache
from tests import scenes

Y00 = 0.5 / np.sqrt(np.pi)
FLOOR_ALBEDO = 0.5


def lit_floor():
    """A 2 x 2 m floor (y = 0, facing up, albedo 0.5) under a 0.6 m emissive panel at y = 1 (facing
    down, radiance 1, black): one bounce, nothing else, so the floor's radiance is rho / pi E(x)
    with E the panel's exact (Lambert polygon) irradiance."""
    floor = scenes.quad_triangles(np.array([[-1, 0, 1], [1, 0, 1], [1, 0, -1], [-1, 0, -1]], float))
    s = 0.3
    panel = scenes.quad_triangles(np.array([[-s, 1, -s], [s, 1, -s], [s, 1, s], [-s, 1, s]], float))
    return scenes.make_scene([(floor, Material("floor", base_color=np.full(3, FLOOR_ALBEDO))),
                              (panel, Material("panel", base_color=np.zeros(3), emissive=np.ones(3)))])


def exact_band0(scene, p: np.ndarray, n: int = 400) -> float:
    """SH band 0 (one channel) of the radiance arriving at p (3,): the panel's radiance x its solid
    angle plus the floor's rho / pi E(x) cos / r^2 by the midpoint rule on an n x n grid."""
    g = (np.arange(n) + 0.5) / n * 2.0 - 1.0
    x, z = np.meshgrid(g, g)
    pts = np.stack([x.ravel(), np.zeros(n * n), z.ravel()], axis=1)
    up = np.tile([0.0, 1.0, 0.0], (len(pts), 1))
    panel = scene.triangles[scene.material_index == 1]
    e = sum(lambert_polygon_irradiance(t[None] - pts[:, None], up) for t in panel)
    d = pts - p
    r2 = (d * d).sum(axis=1)
    floor = float((FLOOR_ALBEDO / np.pi * e * p[1] / r2 ** 1.5).sum()) * (2.0 / n) ** 2
    panel_omega = float(sum(triangle_solid_angle(*((t[i] - p)[None] for i in range(3)))[0] for t in panel))
    return Y00 * (floor + panel_omega)


def test_shrunk_and_lattice_uv_are_inverse(rng):
    u, v = rng.uniform(0, 1, 100), rng.uniform(0, 1, 100)
    su, sv = shrunk_uv(u, v)
    assert (np.abs(su - 1 / 3) < np.abs(u - 1 / 3) + 1e-15).all()
    lu, lv = lattice_uv(su, sv)
    np.testing.assert_allclose(np.stack([lu, lv]), np.stack([u, v]), atol=1e-14)


def test_lookup_reads_each_point_where_it_lies(rng):
    """A field linear in space stored at the cache points comes back exactly at any surface point
    inside the points' (shrunk) lattice: the lookup does not move the light across the triangle
    (before issue 12's fix it read the points at the unshrunk barycentrics: off by 0.5% of the
    triangle's size times the gradient)."""
    scene = lit_floor()
    settings = BakeSettings.from_preset("default", {"cache_density": 16.0})
    diagonal = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    cache = build_surface_cache(scene, scene.triangles, settings, diagonal=diagonal)
    coeff = np.array([0.3, -0.2, 0.7])
    field = 1.0 + cache.position @ coeff                         # (M,) linear in space
    tri = rng.integers(0, 2, 2000)                               # the floor's two triangles
    a, b = rng.uniform(0, 1, 2000), rng.uniform(0, 1, 2000)
    fold = a + b > 1
    u, v = shrunk_uv(np.where(fold, 1 - a, a), np.where(fold, 1 - b, b))   # inside the points' lattice
    corners = scene.triangles[tri]
    x = corners[:, 0] * (1 - u - v)[:, None] + corners[:, 1] * u[:, None] + corners[:, 2] * v[:, None]
    idx, w = cache.lookup(tri, np.zeros(len(tri), bool), u, v, x)
    got = (field[idx] * w).sum(axis=1)
    np.testing.assert_allclose(got, 1.0 + x @ coeff, rtol=0, atol=1e-9)


@pytest.mark.parametrize("densities", [(24.0, 64.0)])
def test_denser_cache_converges_on_the_exact_single_bounce(tmp_path, densities):
    """Band 0 at 8 probes over the lit floor against the exact answer: the denser cache is no
    worse than the coarser one and within 2.5e-4 (capture at 96^2 texels, so that the cube's own
    error, ~1e-3 at 32^2, does not hide the cache's; before the fix the denser cache read up to
    8e-4 too bright, and brighter than the coarser one)."""
    scene = lit_floor()
    vol = {"min": [-0.4, 0.3, -0.4], "max": [0.4, 0.7, 0.4], "resolution": [2, 2, 2]}
    errors = []
    for d in densities:
        out = tmp_path / f"d{int(d)}"
        bake_scene(scene, [vol], out, preset="default", settings={"cache_density": d, "cube_resolution": 96})
        data = np.load(out / "probes.npz")
        assert (data["v0_state"] <= 1).all()
        sh = data["v0_sh"].astype(np.float64)
        exact = np.array([exact_band0(scene, p) for p in data["v0_positions"].astype(np.float64)])
        ratio = sh[:, 0, :] / exact[:, None]                    # (8, 3): grey scene, every channel
        errors.append(float(np.abs(ratio - 1.0).max()))
    coarse, fine = errors
    assert fine <= coarse + 2e-5, errors
    assert fine < 2.5e-4, errors
