"""More effort is never worse (issue 12): on a small scene with an exact answer, each denser
preset, and each denser capture or cache setting alone, bakes probe SH at most as far from the
exact SH as the sparser one."""

from __future__ import annotations

import numpy as np
import pytest

from bench.analytic import polygon_vector_irradiance
from bench.sh import sh_basis
from renderer.bake import bake_scene
from renderer.scene_types import Material
from tests import scenes

PANEL_RADIANCE = 5.0
FLOOR_ALBEDO = 0.7
PANEL = np.array([[-0.5, 2, -0.5], [0.5, 2, -0.5], [0.5, 2, 0.5], [-0.5, 2, 0.5]], float)   # faces down
FLOOR_HALF = 2.0
VOLUME = [{"min": [-1, 0.4, -1], "max": [1, 1.6, 1], "resolution": [2, 2, 2]}]
# a denser setting may be this much worse (relative) before the test calls it a regression:
# the bakes are deterministic, this only absorbs the reference's quadrature error (~1e-5)
SLACK = 0.02
# ... plus this much absolute SH error: with the capture anti-aliased (renderer/capture_aa.py) the
# default bakes ~0.10% here, below this scene's converged error of 0.114-0.118% (cube_resolution
# 128-256, or R 32-64 with 8 x 8 sub-texel rays at contrast 0.1: the cache and transport's part),
# because its remaining capture error happens to cancel some of it; the denser presets, converged,
# then read ~0.02 points "worse". The regressions this test is for were 0.1-5 points.
ABS_SLACK = 3e-4


def panel_over_floor():
    """A black emitting panel (radiance 5, 1 x 1 m, facing down at y = 2) over a 4 x 4 m grey
    floor, nothing else (no environment): the exact probe radiance is the panel plus the floor's
    single bounce, L_floor(x) = albedo / pi * E_panel(x)."""
    floor = scenes.quad_triangles(np.array([[-FLOOR_HALF, 0, -FLOOR_HALF], [-FLOOR_HALF, 0, FLOOR_HALF],
                                            [FLOOR_HALF, 0, FLOOR_HALF], [FLOOR_HALF, 0, -FLOOR_HALF]]))
    return scenes.make_scene([
        (floor, Material("floor", base_color=np.full(3, FLOOR_ALBEDO))),
        (scenes.quad_triangles(PANEL), Material("panel", base_color=np.zeros(3), emissive=np.full(3, PANEL_RADIANCE))),
    ])


def _gauss_square(lo: float, hi: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n*n, 2) Gauss-Legendre points over [lo, hi]^2 and (n*n,) weights."""
    x, w = np.polynomial.legendre.leggauss(n)
    a, wa = lo + (x + 1) / 2 * (hi - lo), w * (hi - lo) / 2
    xx, zz = np.meshgrid(a, a, indexing="ij")
    return np.stack([xx.ravel(), zz.ravel()], 1), np.outer(wa, wa).ravel()


def panel_irradiance_on_floor(points: np.ndarray) -> np.ndarray:
    """(N,) irradiance from the panel on the floor (normal +y): Lambert's formula
    E = L n . 1/2 sum_i gamma_i u_i, vectorised here and checked against bench.analytic."""
    v = PANEL[None] - points[:, None]                          # (N, 4, 3)
    a, b = v, np.roll(v, -1, axis=1)
    cross = np.cross(a, b)
    cos = np.einsum("nik,nik->ni", a, b) / (np.linalg.norm(a, axis=2) * np.linalg.norm(b, axis=2))
    gamma = np.arccos(np.clip(cos, -1, 1))
    u = cross / np.linalg.norm(cross, axis=2, keepdims=True)
    phi_y = 0.5 * (gamma * u[..., 1]).sum(axis=1)
    return PANEL_RADIANCE * np.abs(phi_y)


def exact_sh(p: np.ndarray) -> np.ndarray:
    """(9,) exact radiance SH at p: the panel and the floor's bounce, each integrated over its
    area (cos / r^2 dA) by Gauss-Legendre."""
    out = np.zeros(9)
    for lo, hi, y, n, radiance in (
        (-0.5, 0.5, 2.0, 48, None),
        (-FLOOR_HALF, FLOOR_HALF, 0.0, 200, "floor"),
    ):
        xz, w = _gauss_square(lo, hi, n)
        pts = np.stack([xz[:, 0], np.full(len(xz), y), xz[:, 1]], 1)
        d = pts - p
        r = np.linalg.norm(d, axis=1)
        omega = d / r[:, None]
        value = np.full(len(pts), PANEL_RADIANCE) if radiance is None else \
            FLOOR_ALBEDO / np.pi * panel_irradiance_on_floor(pts)
        out += (sh_basis(omega) * (value * w * np.abs(omega[:, 1]) / r**2)[:, None]).sum(axis=0)
    return out


def test_the_exact_reference_agrees_with_bench_analytic():
    pts = np.array([[0.0, 0.0, 0.0], [1.3, 0.0, -0.7], [-1.9, 0.0, 1.9]])
    ours = panel_irradiance_on_floor(pts)
    theirs = [PANEL_RADIANCE * polygon_vector_irradiance(p, PANEL)[1] for p in pts]
    np.testing.assert_allclose(ours, theirs, rtol=1e-10)
    # the panel alone from below its centre: band 0 = L * solid angle / sqrt(4 pi)
    from bench.analytic import polygon_solid_angle

    p = np.array([0.0, 1.0, 0.0])
    xz, w = _gauss_square(-0.5, 0.5, 48)
    d = np.stack([xz[:, 0], np.ones(len(xz)), xz[:, 1]], 1)
    r = np.linalg.norm(d, axis=1)
    omega_quadrature = (w * (d[:, 1] / r) / r**2).sum()
    np.testing.assert_allclose(omega_quadrature, polygon_solid_angle(p, PANEL), rtol=1e-9)


def _errors(tmp_path, variants: dict[str, tuple[str, dict]]) -> dict[str, float]:
    scene = panel_over_floor()
    errors = {}
    for label, (preset, settings) in variants.items():
        out = tmp_path / label
        bake_scene(scene, VOLUME, out, preset=preset,
                   settings={"capture_empty_probes": True, "sh_windowing": "none", **settings})
        data = np.load(out / "probes.npz")
        sh = data["v0_sh"].astype(np.float64)
        exact = np.repeat(np.stack([exact_sh(p) for p in data["v0_positions"]])[..., None], 3, axis=-1)
        errors[label] = float(np.linalg.norm(sh - exact) / np.linalg.norm(exact))
    return errors


def _assert_monotone(errors: dict[str, float], order: list[str]) -> None:
    for sparse, dense in zip(order, order[1:], strict=False):
        assert errors[dense] <= errors[sparse] * (1 + SLACK) + ABS_SLACK, (f"{dense} is worse than {sparse}", errors)


def test_denser_presets_are_never_worse(tmp_path):
    errors = _errors(tmp_path, {p: (p, {}) for p in ("draft", "default", "high")})
    _assert_monotone(errors, ["draft", "default", "high"])
    assert errors["high"] < 0.01, errors


@pytest.mark.parametrize("setting,values", [("cube_resolution", [16, 32, 64]),
                                            ("cache_density", [24.0, 64.0, 128.0]),
                                            ("capture_edge_samples", [0, 2, 4])])
def test_denser_capture_and_cache_alone_are_never_worse(tmp_path, setting, values):
    errors = _errors(tmp_path, {f"{setting}={v}": ("default", {setting: v}) for v in values})
    _assert_monotone(errors, [f"{setting}={v}" for v in values])


def test_denser_presets_never_treat_fewer_emitters_analytically():
    """A denser preset's shadow-ray budget covers its larger cost per emitter (more cache points,
    more samples), for any scene size up to the cache cap: no emitter triangle that a sparser
    preset integrates exactly is gathered (rasterised) by a denser one."""
    from renderer.bake import analytic_emitter_cap
    from renderer.settings import BakeSettings
    from renderer.target_error import COARSE

    # target_error's coarse level below draft (renderer/target_error.py) follows the same rule
    presets = [BakeSettings.from_preset("draft", COARSE)] + [BakeSettings.from_preset(p)
                                                             for p in ("draft", "default", "high")]
    for points_at_default in (500, 5_000, 25_000, 100_000, 400_000):
        for probes in (8, 512, 4096):
            caps = []
            for s in presets:
                points = min(points_at_default * (s.cache_density / 64.0) ** 2, s.cache_max_points)
                caps.append(analytic_emitter_cap(s, int(points), probes))
            assert caps == sorted(caps), (points_at_default, probes, caps)


def test_no_preset_caps_a_triangles_lattice():
    """No edge is longer than the scene's diagonal, so a lattice-level cap of at least the density
    (points per diagonal) never binds: every preset keeps its lattice at its spacing (capped at
    64, high's lattice went coarser than its spacing and high baked cornellbox_vinc3r at 5.2% SH
    error against default's 1.1%)."""
    from renderer.settings import BakeSettings

    for preset in ("draft", "default", "high"):
        s = BakeSettings.from_preset(preset)
        assert s.cache_max_level >= s.cache_density, preset
