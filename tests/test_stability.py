"""Numerical stress tests: scale, translation, extreme values, degenerate geometry."""

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.scene_types import Material
from tests import scenes


def _sh(scene, volumes, out, preset="draft", **settings):
    bake_scene(scene, volumes, out, preset=preset, settings=settings)
    data = np.load(out / "probes.npz")
    for key in data.files:
        if data[key].dtype.kind == "f":
            assert np.isfinite(data[key]).all(), key
    return data


def _emissive_room():
    """A closed room whose walls are black except an emissive ceiling panel and a glowing block."""
    black = Material("black", base_color=np.zeros(3))
    glow = Material("glow", base_color=np.zeros(3), emissive=np.array([2.0, 1.0, 0.5]))
    panel = scenes.emissive_quad(center=(0, 1.99, 0), size=0.8, radiance=5.0)
    return scenes.make_scene([
        (scenes.box_triangles([-1, 0, -1], [1, 2, 1], inward=True), black),
        (panel.triangles, panel.materials[0]),
        (scenes.box_triangles([0.3, 0, 0.3], [0.7, 0.5, 0.7]), glow),
    ])


@pytest.mark.parametrize("scale", [1e-4, 1e5])
def test_radiance_does_not_depend_on_scale(tmp_path, scale):
    base = _emissive_room()
    vol = {"min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [3, 3, 3]}
    ref = _sh(base, [vol], tmp_path / "ref")
    scaled = scenes.transform_scene(base, scale=scale)
    vol_s = {"min": [v * scale for v in vol["min"]], "max": [v * scale for v in vol["max"]],
             "resolution": [3, 3, 3]}
    got = _sh(scaled, [vol_s], tmp_path / "scaled")
    assert (got["v0_state"] == ref["v0_state"]).all()
    err = np.abs(got["v0_sh"] - ref["v0_sh"]).max() / np.abs(ref["v0_sh"]).max()
    assert err < 1e-4, err


def test_translation_by_1e5_metres(tmp_path):
    base = scenes.cornell_room()
    vol = {"min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [3, 3, 3]}
    ref = _sh(base, [vol], tmp_path / "ref")
    shift = np.array([1e5, -3e4, 7e4])
    moved = scenes.transform_scene(base, translation=shift)
    vol_t = {"min": (np.array(vol["min"]) + shift).tolist(), "max": (np.array(vol["max"]) + shift).tolist(),
             "resolution": [3, 3, 3]}
    got = _sh(moved, [vol_t], tmp_path / "moved")
    err = np.linalg.norm(got["v0_sh"] - ref["v0_sh"]) / np.linalg.norm(ref["v0_sh"])
    assert err < 1e-3, err


@pytest.mark.parametrize("albedo", [0.0, 0.99])
def test_extreme_albedo_and_emission(tmp_path, albedo):
    scene = scenes.furnace_box(emission=1e6, albedo=albedo)
    data = _sh(scene, [{"min": [-0.5] * 3, "max": [0.5] * 3, "resolution": [2, 2, 2]}], tmp_path / "o",
               max_bounces=2000, bounce_tolerance=1e-6)
    expect = 1e6 / (1 - albedo)
    np.testing.assert_allclose(data["v0_sh"][:, 0] / (2 * np.sqrt(np.pi)), expect, rtol=5e-3)


def test_degenerate_and_duplicate_triangles(tmp_path):
    base = scenes.cornell_room()
    tris = base.triangles
    zero_area = np.array([[[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]],
                          [[0.0, 1.0, 0.0], [0.5, 1.0, 0.0], [1.0, 1.0, 0.0]]])   # a point, a line
    dup = tris[6:8]                                                            # floor again, coplanar
    scene = scenes.make_scene([(tris, base.materials[0]), (zero_area, base.materials[0]), (dup, base.materials[0])],
                              lights=base.lights)
    scene.material_index[: len(tris)] = base.material_index
    scene.materials[: len(base.materials)] = base.materials
    data = _sh(scene, "auto", tmp_path / "o")
    assert data["v0_sh"].max() > 0


def test_probes_on_a_surface_and_on_an_edge(tmp_path):
    scene = scenes.cornell_room()
    # a lattice whose corners lie exactly on the floor, the walls and their edges
    data = _sh(scene, [{"min": [-1, 0, -1], "max": [1, 2, 1], "resolution": [3, 3, 3]}], tmp_path / "o")
    state = data["v0_state"]
    assert len(state) == 27
    assert (data["v0_sh"][state <= 1][:, 0] >= 0).all()
