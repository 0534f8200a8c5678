"""Whole bakes of procedural scenes against analytic answers."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from renderer.bake import bake_scene
from renderer.formats import read_accessor
from renderer.scene_types import Material, SceneError
from renderer.sh import fibonacci_sphere, sh_irradiance, sh_rotation
from renderer.volumes import VolumeError
from tests import scenes

C1 = np.sqrt(3 / (4 * np.pi))


def _bake(scene, volumes, tmp_path, name="out", preset="draft", **settings):
    out = tmp_path / name
    stats = bake_scene(scene, volumes, out, preset=preset, settings=settings)
    return np.load(out / "probes.npz"), stats, out


def test_constant_environment(tmp_path):
    # one tiny black triangle far away, so that the probes see the sky almost everywhere
    tri = np.array([[[50.0, 10.0, 0.0], [50.001, 10.0, 0.0], [50.0, 10.001, 0.0]]])
    scene = scenes.make_scene([(tri, Material("speck", base_color=np.zeros(3)))], environment=(0.7, 0.7, 0.7))
    data, stats, _ = _bake(scene, [{"min": [-1, -1, -1], "max": [1, 1, 1], "resolution": [2, 2, 2]}], tmp_path,
                           capture_empty_probes=True)
    sh = data["v0_sh"]
    np.testing.assert_allclose(sh[:, 0], 2 * np.sqrt(np.pi) * 0.7, rtol=1e-5)
    assert np.abs(sh[:, 1:]).max() < 1e-5
    e = sh_irradiance(sh.astype(np.float64), fibonacci_sphere(64))
    np.testing.assert_allclose(e, np.pi * 0.7, rtol=1e-5)


def _square_irradiance(half_side, height, radiance):
    """Closed form: point at `height` below the centre of a square, normal towards it
    (four corner rectangles, the parallel-rectangle form factor)."""
    x = y = half_side / height
    f = (x / np.sqrt(1 + x * x) * np.arctan(y / np.sqrt(1 + x * x))
         + y / np.sqrt(1 + y * y) * np.arctan(x / np.sqrt(1 + y * y))) / (2 * np.pi)
    return 4 * np.pi * radiance * f


def test_emissive_quad_matches_closed_form_irradiance(tmp_path):
    scene = scenes.emissive_quad(center=(0, 1, 0), size=1.0, radiance=3.0)
    data, _, _ = _bake(scene, [{"center": [0, 0, 0], "half_extents": [0.05, 0.05, 0.05],
                                "resolution": [3, 2, 3]}], tmp_path, capture_empty_probes=True,
                      sh_windowing="none")
    sh = data["v0_sh"].astype(np.float64)
    pos = data["v0_positions"].astype(np.float64)
    centre = (np.abs(pos[:, 0]) < 1e-6) & (np.abs(pos[:, 2]) < 1e-6)
    assert centre.sum() == 2
    for p, coeffs in zip(pos[centre], sh[centre], strict=True):
        # band 1 holds the vector irradiance exactly: E(up) = L_1,-1 / C1 (the quad is fully above)
        assert coeffs[1, 0] / C1 == pytest.approx(_square_irradiance(0.5, 1.0 - p[1], 3.0), rel=5e-3)
    # every probe: the polygon formula, by brute force over a fine direction set
    dirs = fibonacci_sphere(400_000)
    for p, coeffs in zip(pos, sh, strict=True):
        t = (1.0 - p[1]) / np.where(dirs[:, 1] > 0, dirs[:, 1], np.inf)
        hit = dirs[:, 1] > 0
        x, z = p[0] + dirs[:, 0] * t, p[2] + dirs[:, 2] * t
        inside = hit & (np.abs(x) <= 0.5) & (np.abs(z) <= 0.5)
        e_brute = 3.0 * dirs[inside, 1].sum() * 4 * np.pi / len(dirs)
        assert coeffs[1, 0] / C1 == pytest.approx(e_brute, rel=5e-3)


@pytest.mark.parametrize("albedo", [0.75, (0.25, 0.5, 0.75)])
def test_furnace(tmp_path, albedo):
    scene = scenes.furnace_box(size=2.0, emission=1.5, albedo=albedo)
    data, stats, _ = _bake(scene, [{"min": [-0.7] * 3, "max": [0.7] * 3, "resolution": [3, 3, 3]}], tmp_path,
                           bounce_tolerance=1e-5)
    a = np.broadcast_to(np.asarray(albedo, float), 3)
    expect = 1.5 / (1 - a)
    sh = data["v0_sh"].astype(np.float64)
    np.testing.assert_allclose(sh[:, 0] / (2 * np.sqrt(np.pi)), np.broadcast_to(expect, (len(sh), 3)), rtol=5e-3)
    assert np.abs(sh[:, 1:]).max() < 5e-3 * expect.max()
    assert stats["transport"]["bounces"] > 10 and stats["transport"]["converged"]


def test_rotating_the_scene_rotates_the_sh(tmp_path):
    rot = Rotation.from_euler("xyz", [20, 35, -10], degrees=True)
    base = scenes.cornell_room(point_light=True)
    rotated = scenes.transform_scene(base, rot.as_matrix())
    vol = {"center": [0, 1, 0], "half_extents": [0.7, 0.7, 0.7], "resolution": [3, 3, 3]}
    q = rot.as_quat()  # x y z w
    vol_rot = {"center": (rot.as_matrix() @ np.array([0, 1, 0.0])).tolist(), "half_extents": [0.7] * 3,
               "rotation": q.tolist(), "resolution": [3, 3, 3]}
    a, _, _ = _bake(base, [vol], tmp_path, "a", preset="default")
    b, _, _ = _bake(rotated, [vol_rot], tmp_path, "b", preset="default")
    np.testing.assert_allclose(b["v0_grid_positions"], a["v0_grid_positions"] @ rot.as_matrix().T, atol=1e-5)
    m = sh_rotation(rot.as_matrix())
    expect = np.einsum("ij,pjc->pic", m, a["v0_sh"].astype(np.float64))
    got = b["v0_sh"].astype(np.float64)
    assert (a["v0_state"] == b["v0_state"]).all()
    err = np.linalg.norm(got - expect) / np.linalg.norm(expect)
    assert err < 0.01, err


def test_same_input_same_output_bit_for_bit(tmp_path):
    scene = scenes.cornell_room()
    a, _, out_a = _bake(scene, "auto", tmp_path, "a")
    b, _, out_b = _bake(scene, "auto", tmp_path, "b")
    for key in a.files:
        assert np.array_equal(a[key], b[key]), key
    assert (out_a / "probes.bin").read_bytes() == (out_b / "probes.bin").read_bytes()


def test_outputs_follow_the_contract(tmp_path):
    data, stats, out = _bake(scenes.cornell_room(), "auto", tmp_path)
    n = int(np.prod(data["v0_resolution"]))
    assert int(data["volume_count"]) == 1
    assert data["v0_sh"].shape == (n, 9, 3) and data["v0_sh"].dtype == np.float32
    assert data["v0_grid_positions"].shape == (n, 3) and data["v0_state"].dtype == np.uint8
    assert data["v0_depth"].shape[1:] == (18, 18, 2)
    for key in data.files:
        if data[key].dtype.kind == "f":
            assert np.isfinite(data[key]).all(), key
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["conventions"]["punctual_direct_included"] is False
    np.testing.assert_array_equal(read_accessor(out, manifest, "v0_sh"), data["v0_sh"])
    file_stats = json.loads((out / "stats.json").read_text())
    assert file_stats["transport"]["bounces"] >= 1 and "capture" in file_stats["timings"]
    assert sum(file_stats["probe_states"].values()) == n
    # the two blocks hold lattice points: they are relocated or invalid, never valid inside
    assert file_stats["probe_states"]["invalid"] + file_stats["probe_states"]["relocated"] > 0


def test_probes_inside_blocks_are_never_captured_inside(tmp_path):
    data, _, _ = _bake(scenes.cornell_room(), [{"min": [-0.9, 0.05, -0.9], "max": [0.9, 1.9, 0.9],
                                                "resolution": [7, 7, 7]}], tmp_path)
    pos, state = data["v0_positions"], data["v0_state"]
    blocks = [((-0.6, 0, -0.5), (-0.1, 1.2, 0.0)), ((0.15, 0, 0.1), (0.65, 0.6, 0.6))]
    grid = data["v0_grid_positions"]
    for lo, hi in blocks:
        inside_grid = ((grid > lo) & (grid < hi)).all(axis=1)
        assert inside_grid.any()
        assert set(np.unique(state[inside_grid])) <= {1, 3}
        captured = state <= 1
        inside_now = ((pos > np.array(lo) + 1e-4) & (pos < np.array(hi) - 1e-4)).all(axis=1)
        assert not (inside_now & captured).any()


def test_bad_volumes_and_settings_are_rejected(tmp_path):
    scene = scenes.cornell_room()
    with pytest.raises(VolumeError, match="resolution"):
        bake_scene(scene, [{"min": [0, 0, 0], "max": [1, 1, 1], "resolution": [1, 2, 2]}], tmp_path / "x")
    with pytest.raises(VolumeError, match="min must be smaller"):
        bake_scene(scene, [{"min": [0, 0, 0], "max": [0, 1, 1], "resolution": [2, 2, 2]}], tmp_path / "x")
    with pytest.raises(ValueError, match="unknown setting"):
        bake_scene(scene, "auto", tmp_path / "x", settings={"bogus": 1})
    with pytest.raises(ValueError, match="unknown preset"):
        bake_scene(scene, "auto", tmp_path / "x", preset="ultra")
    empty = scenes.make_scene([])
    with pytest.raises(SceneError):
        bake_scene(empty, "auto", tmp_path / "x")


def test_buried_cache_points_are_left_out_of_interpolation(gpu):
    """Floor points under a box (no bottom face) see only its inside, by winding: they are
    marked invalid and lookups renormalise over the valid neighbours."""
    from renderer.raycast import make_ray_caster
    from renderer.settings import BakeSettings
    from renderer.transport import build_surface_cache, gather_matrix

    white = Material("white", base_color=np.full(3, 0.5))
    floor = scenes.quad_triangles(np.array([[-2, 0, -2], [-2, 0, 2], [2, 0, 2], [2, 0, -2]], float))
    box = scenes.box_triangles([-0.5, 0, -0.5], [0.5, 1, 0.5])
    box = np.delete(box, [6, 7], axis=0)            # no bottom face (-Y quad)
    scene = scenes.make_scene([(floor, white), (box, white)])
    s = BakeSettings.from_preset("draft")
    cache = build_surface_cache(scene, scene.triangles, s, diagonal=6.0)
    caster = make_ray_caster(gpu, scene.triangles)
    gather_matrix(cache, caster, 64, np.random.default_rng(0), eps=1e-4)
    on_floor = cache.triangle < 2
    under = on_floor & (np.abs(cache.position[:, 0]) < 0.45) & (np.abs(cache.position[:, 2]) < 0.45)
    outside = on_floor & ((np.abs(cache.position[:, 0]) > 0.6) | (np.abs(cache.position[:, 2]) > 0.6))
    assert under.any() and outside.any()
    assert (cache.valid[under] == 0).all() and (cache.valid[outside] == 1).all()
    # a lookup next to the box's edge gives no weight to buried points
    idx, w = cache.lookup(np.array([0]), np.array([False]), np.array([0.3]), np.array([0.3]))
    assert w.sum() == pytest.approx(1.0) and (w[cache.valid[idx] == 0] == 0).all()
