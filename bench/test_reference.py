"""Validation of the path-traced reference on cases with closed-form answers.

Run with `.venv/bin/python -m pytest bench/test_reference.py` (needs mitsuba: make bench-deps).
Each check prints its error, so `-s` shows the reference's own accuracy.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench import reference as R
from bench.analytic import polygon_solid_angle, polygon_vector_irradiance
from bench.sh import sh_basis
from renderer.scene_types import Light, Material, Texture
from tests.scenes import furnace_box, make_scene, quad_triangles

try:
    R.import_mitsuba()
except ImportError as _exc:
    pytest.skip(f"reference renderer unavailable: {_exc}", allow_module_level=True)

C0 = 0.5 / np.sqrt(np.pi)
C1 = np.sqrt(3.0 / (4.0 * np.pi))
QUAD = np.array([[-0.5, 1.0, -0.5], [0.5, 1.0, -0.5], [0.5, 1.0, 0.5], [-0.5, 1.0, 0.5]])


def emissive_quad(radiance: float = 1.0, double_sided: bool = False):
    """The 1 m quad QUAD at y = 1 emitting `radiance` downwards (front face -Y), nothing else.
    Built here, with its orientation asserted, rather than taken from tests/scenes.py."""
    mat = Material("panel", base_color=np.zeros(3), emissive=np.full(3, radiance), double_sided=double_sided)
    scene = make_scene([(quad_triangles(QUAD), mat)])
    assert np.allclose(scene.face_normals, [0, -1, 0])
    return scene


def test_llvm_is_new_enough():
    lib = R.find_libllvm()
    assert lib is not None, "no libLLVM >= 16: run bench/install_deps.sh"


def test_closed_emitting_box_is_uniform():
    """Albedo 0, emission 1: radiance 1 from every direction -> c0 = 2 sqrt(pi), rest ~ 0."""
    scene = furnace_box(emission=1.0, albedo=0.0)
    sh = R.incident_radiance_sh(scene, np.array([[0.1, 0.2, -0.3], [0.7, -0.6, 0.5]]), 1 << 14)
    err0 = np.abs(sh[:, 0] / (2 * np.sqrt(np.pi)) - 1).max()
    rest = np.abs(sh[:, 1:]).max() / sh[:, 0].max()
    print(f"closed box: c0 error {err0:.2e}, bands 1-2 / c0 {rest:.2e}")
    assert err0 < 1e-6
    assert rest < 2e-3


@pytest.mark.parametrize("albedo, rays", [(0.5, 1 << 16), (0.8, 1 << 16), (0.95, 1 << 18)])
def test_furnace_matches_geometric_series(albedo, rays):
    """Closed box, emission 1, albedo a: radiance 1 / (1 - a) everywhere. Needs unbounded path
    length (max_depth -1, Russian roulette): a cap of 64 bounces loses a^64 (3.8% at 0.95)."""
    scene = furnace_box(emission=1.0, albedo=albedo)
    sh = R.incident_radiance_sh(scene, np.array([[0.1, 0.2, -0.3], [0.0, -0.5, 0.5]]), rays, seed=3)
    radiance = sh[:, 0] / (2 * np.sqrt(np.pi))
    err = np.abs(radiance * (1 - albedo) - 1).max()
    print(f"furnace a={albedo}: max relative error {err:.2e}")
    assert err < 0.01


def test_single_quad_matches_polygon_formulas():
    """One emissive quad seen from below: band 0 = L C0 Omega, band 1 = L C1 (Phi_y, Phi_z, Phi_x)."""
    scene = emissive_quad(radiance=2.0)
    p = np.array([0.3, 0.2, -0.15])
    sh = R.incident_radiance_sh(scene, p[None], 1 << 18, seed=1)[0, :, 0]
    omega = polygon_solid_angle(p, QUAD)
    phi = polygon_vector_irradiance(p, QUAD)
    band1 = 2.0 * C1 * phi[[1, 2, 0]]
    err0 = abs(sh[0] / (2.0 * C0 * omega) - 1)
    err1 = np.linalg.norm(sh[1:4] - band1) / np.linalg.norm(band1)
    print(f"quad: band-0 error {err0:.2e}, band-1 vector error {err1:.2e}")
    assert err0 < 5e-3
    assert err1 < 5e-3


def test_emitter_sidedness():
    """A single-sided quad emits only from its front; a double-sided one from both sides."""
    below, above = np.array([0.1, 0.4, 0.0]), np.array([0.1, 1.6, 0.0])
    one = R.incident_radiance_sh(emissive_quad(), np.stack([below, above]), 1 << 14)
    assert one[0, 0, 0] > 0 and np.abs(one[1]).max() == 0
    two = R.incident_radiance_sh(emissive_quad(double_sided=True), np.stack([below, above]), 1 << 16)
    expect = C0 * polygon_solid_angle(below, QUAD)  # same distance above and below
    err = np.abs(two[:, 0, 0] / expect - 1).max()
    print(f"double-sided quad: band-0 error both sides {err:.2e}")
    assert err < 5e-3


def test_irradiance_reference():
    """E(n) by cosine-weighted rays: pi L in a closed emitting box; L n . Phi under a quad."""
    box = R.irradiance_reference(furnace_box(albedo=0.0), np.zeros((1, 3)),
                                 np.array([[0, 1, 0], [0.6, 0, 0.8]]), 1 << 12)
    assert np.allclose(box, np.pi, rtol=1e-6)
    p = np.array([0.3, 0.2, -0.15])
    n = np.array([[0.0, 1.0, 0.0], [0.2, 0.9, 0.1]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    e = R.irradiance_reference(emissive_quad(radiance=2.0), p[None], n, 1 << 16, seed=2)[0, :, 0]
    expect = 2.0 * n @ polygon_vector_irradiance(p, QUAD)
    err = np.abs(e / expect - 1).max()
    print(f"quad irradiance: max relative error {err:.2e}")
    assert err < 5e-3


def _floor(albedo: float, half: float = 1.0):
    q = np.array([[-half, 0, -half], [-half, 0, half], [half, 0, half], [half, 0, -half]])  # CCW from +Y
    return q, Material("floor", base_color=np.full(3, albedo))


def test_point_light_bounce_follows_the_irradiance_convention():
    """Floor (albedo a) under a point light I: floor radiance a I cos / (pi r^2); the probe's
    c0 = C0 * integral of that over the floor's solid angle (midpoint rule), no direct term."""
    q, mat = _floor(0.5)
    light = Light("point", color=np.ones(3), intensity=3.0, position=np.array([0.2, 1.0, 0.1]))
    scene = make_scene([(quad_triangles(q), mat)], lights=[light])
    p = np.array([-0.3, 0.5, 0.2])
    sh = R.incident_radiance_sh(scene, p[None], 1 << 16, seed=4)[0, :, 0]
    g = (np.arange(2000) + 0.5) / 2000 * 2 - 1
    x, z = np.meshgrid(g, g, indexing="ij")
    pts = np.stack([x, np.zeros_like(x), z], -1).reshape(-1, 3)
    to_l = light.position - pts
    r2_l = (to_l ** 2).sum(1)
    radiance = 0.5 * 3.0 * (to_l[:, 1] / np.sqrt(r2_l)) / (np.pi * r2_l)
    to_p = p - pts
    r2_p = (to_p ** 2).sum(1)
    domega = (to_p[:, 1] / np.sqrt(r2_p)) / r2_p * (2.0 / 2000) ** 2
    expect = C0 * np.sum(radiance * domega)
    err = abs(sh[0] / expect - 1)
    print(f"point-light bounce: band-0 error {err:.2e}")
    assert err < 5e-3


def test_directional_light_is_not_seen_but_bounces():
    """Sun straight down (irradiance E0) on a floor: floor radiance a E0 / pi; sky black."""
    q, mat = _floor(0.6)
    sun = Light("directional", color=np.ones(3), intensity=2.0, direction=np.array([0.0, -1.0, 0.0]))
    scene = make_scene([(quad_triangles(q), mat)], lights=[sun])
    p = np.array([0.1, 0.7, -0.2])
    sh = R.incident_radiance_sh(scene, p[None], 1 << 16, seed=5)[0, :, 0]
    expect = C0 * 0.6 * 2.0 / np.pi * polygon_solid_angle(p, q)
    err = abs(sh[0] / expect - 1)
    print(f"directional bounce: band-0 error {err:.2e}")
    assert err < 5e-3


def test_constant_environment():
    """Sky of radiance Le over a floor of albedo a (which sees only sky): the floor shines a Le;
    c0 = C0 Le (4 pi - Omega_floor + a Omega_floor)."""
    q, mat = _floor(0.4)
    scene = make_scene([(quad_triangles(q), mat)], environment=(1.5, 1.5, 1.5))
    p = np.array([0.2, 0.5, 0.1])
    sh = R.incident_radiance_sh(scene, p[None], 1 << 16, seed=7)[0, :, 0]
    omega = polygon_solid_angle(p, q)
    expect = C0 * 1.5 * (4 * np.pi - omega + 0.4 * omega)
    err = abs(sh[0] / expect - 1)
    print(f"constant environment: band-0 error {err:.2e}")
    assert err < 5e-3


def test_base_color_texture_is_mapped():
    """A floor whose texture is dark (0.2) where x < 0 and bright (0.8) where x > 0, lit by a
    sun straight down (E0): c0 = C0 E0 / pi (0.2 Omega_left + 0.8 Omega_right). A
    per-triangle mean albedo would get this wrong (both triangles straddle x = 0)."""
    q, _ = _floor(1.0)
    img = np.ones((64, 64, 4), np.float32)
    img[:, :32, :3], img[:, 32:, :3] = 0.2, 0.8
    mat = Material("checker", base_color=np.ones(3), base_color_texture=Texture(img))
    tris = quad_triangles(q)
    uv = np.stack([(tris[..., 0] + 1) / 2, (tris[..., 2] + 1) / 2], axis=-1).astype(np.float32)
    sun = Light("directional", color=np.ones(3), intensity=2.0, direction=np.array([0.0, -1.0, 0.0]))
    scene = make_scene([(tris, mat)], lights=[sun])
    scene.uv_sets = [uv]
    p = np.array([0.3, 0.6, -0.2])
    sh = R.incident_radiance_sh(scene, p[None], 1 << 16, seed=6)[0, :, 0]
    left = np.array([[-1, 0, -1], [-1, 0, 1], [0, 0, 1], [0, 0, -1]], float)
    right = left + np.array([1.0, 0, 0])
    expect = C0 * 2.0 / np.pi * (0.2 * polygon_solid_angle(p, left) + 0.8 * polygon_solid_angle(p, right))
    err = abs(sh[0] / expect - 1)
    print(f"textured floor: band-0 error {err:.2e}")
    assert err < 5e-3


def test_punctual_direct_term():
    """Unoccluded point light: L_lm = I / r^2 Y_lm(w); a wall in between: 0."""
    light = Light("point", color=np.array([1.0, 0.5, 0.25]), intensity=4.0, position=np.array([0, 2.0, 0]))
    q, mat = _floor(0.5)
    wall = quad_triangles(q + np.array([0, 1.0, 0]))  # a floor-sized quad at y = 1
    scene = make_scene([(wall, mat)], lights=[light])
    pts = np.array([[0.5, 1.5, 0.0], [0.0, 0.5, 0.0]])
    sh = R.punctual_direct_sh(scene, pts)
    v = light.position - pts[0]
    expect = 4.0 / (v @ v) * sh_basis(v / np.linalg.norm(v))
    assert np.allclose(sh[0], expect[:, None] * light.color[None, :])
    assert np.abs(sh[1]).max() == 0


def test_ground_truth_cache_is_per_probe(tmp_path):
    scene = furnace_box(albedo=0.5)
    pos = np.array([[0.0, 0.0, 0.0], [0.2, 0.1, 0.0]])
    a = R.ground_truth_sh(scene, pos, 1 << 10, cache_dir=tmp_path)
    b = R.ground_truth_sh(scene, pos[::-1], 1 << 10, cache_dir=tmp_path)
    c = R.ground_truth_sh(scene, np.vstack([pos, [[0.3, 0.0, 0.0]]]), 1 << 10, cache_dir=tmp_path)
    assert (a.traced, b.traced, c.traced) == (2, 0, 1)
    assert np.array_equal(a.sh, b.sh[::-1]) and np.array_equal(a.sh, c.sh[:2])
    assert 0 < a.rel_noise < 0.05 and a.noise.shape == (2,)
