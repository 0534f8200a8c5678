"""SH basis, cube projection and polygon formulas against analytic results (no GPU)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from renderer import sh


def test_texel_solid_angles_sum_to_sphere():
    for res in (1, 4, 17, 64):
        assert sh.texel_solid_angles(res).sum() * 6 == pytest.approx(4 * np.pi, rel=1e-12)


def test_basis_is_orthonormal_under_cube_projection():
    res = 64
    basis = sh.sh_basis(sh.cube_directions(res))          # (6, R, R, 9)
    gram = sh.project_cube_numpy(basis[None])[0]           # (9, 9)
    np.testing.assert_allclose(gram, np.eye(9), atol=2e-4)


def test_basis_matches_documented_axes():
    y = sh.sh_basis(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]))
    c1 = np.sqrt(3 / (4 * np.pi))
    assert y[0, 1] == pytest.approx(c1) and y[1, 2] == pytest.approx(c1) and y[2, 3] == pytest.approx(c1)


def test_cube_directions_follow_opengl_table():
    d = sh.cube_directions(2)
    # +X face, row 0 (t < 0), column 0 (s < 0): (1, -t, -s) -> y > 0, z > 0
    assert d[0, 0, 0, 0] > 0 and d[0, 0, 0, 1] > 0 and d[0, 0, 0, 2] > 0
    # +Y face: (s, 1, t); -Z face: (-s, -t, -1)
    assert d[2, 0, 1, 0] > 0 and d[2, 0, 1, 2] < 0
    assert d[5, 1, 1, 0] < 0 and d[5, 1, 1, 1] < 0
    np.testing.assert_allclose(np.einsum("fij,fj->fi", sh.face_matrices(), [[1, 0, 0], [-1, 0, 0], [0, 1, 0],
                                                                              [0, -1, 0], [0, 0, 1], [0, 0, -1]])[:, 2],
                               np.ones(6))


def test_constant_radiance_gives_analytic_coefficients():
    cubes = np.full((1, 6, 16, 16, 1), 2.5)
    coeffs = sh.project_cube_numpy(cubes)[0, :, 0]
    assert coeffs[0] == pytest.approx(2 * np.sqrt(np.pi) * 2.5, rel=1e-12)
    assert np.abs(coeffs[1:]).max() < 1e-12
    e = sh.sh_irradiance(coeffs[None, :, None], sh.fibonacci_sphere(32))[0, :, 0]
    np.testing.assert_allclose(e, np.pi * 2.5, rtol=1e-12)


def test_linear_radiance_gives_exact_band1():
    res = 32
    d = sh.cube_directions(res)
    a = np.array([0.3, -0.7, 0.2])
    coeffs = sh.project_cube_numpy((d @ a)[None, ..., None])[0, :, 0]
    # integral of (a . w) * sqrt(3 / 4pi) w_k over the sphere = sqrt(3 / 4pi) * 4pi / 3 * a_k
    c1 = np.sqrt(3 / (4 * np.pi))
    expected = np.array([a[1], a[2], a[0]]) * c1 * 4 * np.pi / 3
    np.testing.assert_allclose(coeffs[1:4], expected, rtol=1e-3)
    assert abs(coeffs[0]) < 1e-9 and np.abs(coeffs[4:]).max() < 1e-4 * c1


def test_sh_rotation_rotates_the_field(rng):
    rot = Rotation.random(random_state=7).as_matrix()
    c = rng.normal(size=9)
    m = sh.sh_rotation(rot)
    dirs = sh.fibonacci_sphere(50)
    np.testing.assert_allclose(sh.sh_basis(dirs) @ (m @ c), sh.sh_basis(dirs @ rot) @ c, atol=1e-12)


def _brute_triangle_sh(tri, count=2_000_000):
    dirs = sh.fibonacci_sphere(count)
    v0, e1, e2 = tri[0], tri[1] - tri[0], tri[2] - tri[0]
    p = np.cross(dirs, e2)
    det = p @ e1
    s = -v0
    u = (p @ s) / det
    q = np.cross(s, e1)
    v = (dirs @ q) / det
    t = (q @ e2) / det
    inside = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return sh.sh_basis(dirs[inside]).sum(axis=0) * 4 * np.pi / count, dirs[inside]


def test_triangle_sh_matches_brute_force(rng):
    tri = np.array([[0.3, 1.0, -0.2], [-0.5, 0.8, 0.4], [0.6, 0.5, 0.7]])
    ref, _ = _brute_triangle_sh(tri)
    got = sh.triangle_sh(tri[None])[0]
    assert np.abs(got - ref).max() < 2e-4 * np.abs(ref).max()
    # scale invariance and a close, large triangle (subdivision)
    np.testing.assert_allclose(sh.triangle_sh(tri[None] * 1e-4)[0], got, rtol=1e-9, atol=1e-12)
    near = np.array([[-3.0, 0.05, -3.0], [3.0, 0.05, -3.0], [0.0, 0.05, 3.0]])
    ref, _ = _brute_triangle_sh(near)
    got = sh.triangle_sh(near[None])[0]
    assert np.abs(got - ref).max() < 1e-3 * np.abs(ref).max()


def test_lambert_polygon_matches_brute_force():
    tri = np.array([[0.3, 1.0, -0.2], [-0.5, 0.8, 0.4], [0.6, 0.5, 0.7]])
    _, dirs = _brute_triangle_sh(tri)
    for n in ([0, 1, 0], [1, 0.2, 0], [0, -1, 0]):
        n = np.asarray(n, float) / np.linalg.norm(n)
        brute = np.maximum(dirs @ n, 0).sum() * 4 * np.pi / 2_000_000
        got = sh.lambert_polygon_irradiance(tri[None], n[None])[0]
        assert got == pytest.approx(brute, rel=2e-3, abs=1e-6)
