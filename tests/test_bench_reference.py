"""Fast checks of the benchmark's metrics (pure numpy) and, when mitsuba is installed
(`make bench-deps`), of the reference renderer on a closed emitting box. The full
validation of the reference is bench/test_reference.py."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from bench import metrics
from bench.analytic import polygon_solid_angle, polygon_vector_irradiance
from bench.sh import fibonacci_sphere, sh_basis, sh_basis_rows, sh_irradiance


def _sphere_quadrature(n_theta: int = 64, n_phi: int = 128):
    """Gauss-Legendre in cos(theta) x uniform phi: exact for the L2 products used here."""
    z, wz = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    r = np.sqrt(1 - zz ** 2)
    d = np.stack([r * np.cos(pp), r * np.sin(pp), zz], -1).reshape(-1, 3)
    w = (wz[:, None] * np.full(n_phi, 2 * np.pi / n_phi)[None, :]).reshape(-1)
    return d, w


def test_sh_basis_is_orthonormal_in_design_order():
    d, w = _sphere_quadrature()
    y = sh_basis(d)
    gram = (y * w[:, None]).T @ y
    assert np.allclose(gram, np.eye(9), atol=1e-12)
    # Y1-1 ~ y, Y10 ~ z, Y11 ~ x, and the published constants
    c = sh_basis(np.array([[0.6, 0.0, 0.8]]))[0]
    assert np.allclose(c[[1, 2, 3]], [0.0, 0.488603 * 0.8, 0.488603 * 0.6], atol=1e-6)
    assert np.allclose(c[[0, 6, 7, 8]], [0.282095, 0.315392 * (3 * 0.64 - 1), 1.092548 * 0.48,
                                         0.546274 * 0.36], atol=1e-6)
    assert np.allclose(sh_basis_rows(d[:50].T).T, y[:50])


def test_sh_irradiance_of_a_clamped_cosine_lobe():
    """Radiance 1 from the upper hemisphere (z > 0). Band 2 of a hemisphere vanishes at the
    pole, so the L2 irradiance is exact there: E(+z) = pi, E(-z) = 0, and E(+x) = pi / 2."""
    d, w = _sphere_quadrature()
    radiance = (d[:, 2] > 0).astype(float)
    sh = (sh_basis(d) * (w * radiance)[:, None]).sum(axis=0)[None, :, None]  # (1, 9, 1)
    e = sh_irradiance(sh, np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0]]))[0, :, 0]
    assert np.allclose(e, [np.pi, 0.0, np.pi / 2], atol=1e-3)
    const = np.zeros((2, 9, 3))
    const[:, 0] = 2 * np.sqrt(np.pi)  # radiance 1 everywhere
    assert np.allclose(sh_irradiance(const, fibonacci_sphere(16)), np.pi)


def test_metrics():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(5, 9, 3))
    ref[:, 0] += 5.0
    assert metrics.sh_rel_err(ref, ref) == 0 and metrics.max_probe_err(ref, ref) == 0
    assert np.isclose(metrics.sh_rel_err(1.02 * ref, ref), 0.02)
    bumped = ref.copy()
    bumped[2] *= 1.1
    per = metrics.per_probe_err(bumped, ref)
    assert np.isclose(metrics.max_probe_err(bumped, ref), 0.1) and np.isclose(per[[0, 1, 3, 4]], 0).all()
    dark = ref.copy()
    dark[1] = 0.0  # a probe inside geometry: black in the reference
    assert np.isfinite(metrics.max_probe_err(ref, dark)) and metrics.max_probe_err(ref, dark) > 10
    const = np.zeros((4, 9, 3))
    const[:, 0] = 1.0
    assert np.isclose(metrics.irr_rel_rms(1.03 * const, const), 0.03)
    e_true = sh_irradiance(const, fibonacci_sphere(64))
    assert np.isclose(metrics.irr_true_rms(const, e_true, fibonacci_sphere(64)), 0, atol=1e-15)


def test_polygon_formulas_against_quadrature():
    """Vector irradiance and solid angle of a quad, against brute-force sphere quadrature."""
    quad = np.array([[-0.5, 1.0, -0.5], [0.5, 1.0, -0.5], [0.5, 1.0, 0.5], [-0.5, 1.0, 0.5]])
    p = np.array([0.3, 0.2, -0.15])
    d, w = _sphere_quadrature(800, 1600)
    t = (1.0 - p[1]) / np.where(d[:, 1] > 0, d[:, 1], np.inf)
    hit = p + t[:, None] * d
    inside = (d[:, 1] > 0) & (np.abs(hit[:, 0]) < 0.5) & (np.abs(hit[:, 2]) < 0.5)
    assert np.isclose(polygon_solid_angle(p, quad), np.sum(w[inside]), rtol=2e-3)
    assert np.allclose(polygon_vector_irradiance(p, quad), (w[inside, None] * d[inside]).sum(0), rtol=2e-3)


def _reference_or_skip():
    if importlib.util.find_spec("mitsuba") is None:
        pytest.skip("mitsuba not installed (make bench-deps): reference renderer not checked")
    from bench import reference as R

    try:
        R.import_mitsuba()
    except ImportError as exc:
        pytest.skip(f"reference renderer unavailable: {exc}")
    return R


def test_reference_closed_emitting_box():
    from tests.scenes import furnace_box

    R = _reference_or_skip()
    sh = R.incident_radiance_sh(furnace_box(emission=1.0, albedo=0.0), np.zeros((1, 3)), 1 << 12)
    assert np.isclose(sh[0, 0, 0], 2 * np.sqrt(np.pi), rtol=1e-6)
    assert np.abs(sh[0, 1:]).max() < 0.01


def test_time_at_target_interpolates_the_reference_sweep():
    from bench.run import time_at_target

    rows = [{"method": "mitsuba", "seconds": 1.0, "sh_rel_err": 0.04},
            {"method": "mitsuba", "seconds": 4.0, "sh_rel_err": 0.02},
            {"method": "probebake", "seconds": 3.0, "sh_rel_err": 0.008, "setting": "default"},
            {"method": "probebake", "seconds": 1.0, "sh_rel_err": 0.02, "setting": "draft"}]
    out = time_at_target(rows)  # error ~ t^-1/2: 1% needs 16 s, beyond the sweep
    assert np.isclose(out["mitsuba_seconds_at_1pct"], 16.0) and out["mitsuba_at_1pct_extrapolated"]
    assert out["probebake_setting_at_1pct"] == "default" and np.isclose(out["time_ratio_at_1pct"], 3 / 16)
    rows[1]["sh_rel_err"] = 0.005
    assert np.isclose(time_at_target(rows)["mitsuba_seconds_at_1pct"], 4.0 ** (2 / 3))


def test_time_at_target_follows_the_rays_and_never_exceeds_a_point_that_reaches_it():
    from bench.run import time_at_target

    # a shared CPU: the 1k point took longer than the 4k one, which already reaches 2%
    rows = [{"method": "mitsuba", "seconds": 0.48, "sh_rel_err": 0.021, "rays_per_probe": 1024},
            {"method": "mitsuba", "seconds": 0.22, "sh_rel_err": 0.0096, "rays_per_probe": 4096},
            {"method": "mitsuba", "seconds": 1.1, "sh_rel_err": 0.0045, "rays_per_probe": 16384},
            {"method": "probebake", "seconds": 0.11, "sh_rel_err": 0.001, "setting": "draft"}]
    out = time_at_target(rows, 0.02)
    assert np.isclose(out["mitsuba_seconds_at_2pct"], 0.22) and np.isclose(out["time_ratio_at_2pct"], 0.5)
    assert "mitsuba_seconds_at_1pct" not in out and "time_ratio_at_2pct" in out
    out = time_at_target(rows, 0.005)   # between 4k and 16k, in the order of the rays
    assert 0.22 < out["mitsuba_seconds_at_0.5pct"] < 1.1
