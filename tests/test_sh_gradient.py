"""Probe SH gradients (renderer/sh_gradient.py) and their use in sampling (GLSL and numpy twin)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from renderer import sampling
from renderer.bake import bake_scene
from renderer.sh import LAMBERT, cube_directions, sh_basis, triangle_sh
from renderer.sh_gradient import texel_gradients, texel_terms
from tests import scenes
from tests.test_light_where_seen import ROOM_HI, ROOM_LO, shell_receivers
from tests.test_sampling import _assert_close_f32, _random_bake, _random_points, assert_each_volume_matches_the_twin


def _with_gradients(bake, rng, scale=0.6):
    """Random gradients on the first two volumes (the third keeps none): about `scale` of the
    band-0 radiance per metre, so the extrapolation and its clamp both act."""
    for vol in bake.volumes[:2]:
        vol.sh_gradient = rng.normal(scale=scale, size=(len(vol.sh), 3, 9, 3)) * vol.sh[:, None, :1, :]
    return bake


@pytest.mark.parametrize("depth", ["none", "octahedral"])
def test_glsl_equals_numpy_with_gradients(gpu, rng, depth):
    bake = _with_gradients(_random_bake(rng), rng)
    plain = _random_bake(np.random.default_rng(12345))   # the same probes without gradients
    pts, normals, views = _random_points(rng, 3000)
    vols = sampling.ProbeVolumesGpu(gpu, bake, depth)
    try:
        assert_each_volume_matches_the_twin(gpu, vols, bake, pts, normals, views, depth)
    finally:
        vols.release()
    e_gpu = sampling.sample_irradiance(bake, pts, normals, depth=depth, gpu=gpu)
    e_np = sampling.sample_irradiance(bake, pts, normals, depth=depth, use_gpu=False)
    _assert_close_f32(e_gpu, e_np)
    assert (e_np >= 0).all() and (e_gpu >= 0).all()
    # the gradients change the answer, within the clamp's ratio of the probes' own irradiance
    e_plain = sampling.sample_irradiance(plain, pts, normals, depth=depth, use_gpu=False)
    assert np.abs(e_np - e_plain).mean() > 0.01 * np.abs(e_plain).mean()


def test_extrapolation_is_clamped_and_non_negative(rng):
    m = 4000
    e0 = rng.normal(1.0, 1.0, (m, 3))
    y_n = sh_basis(rng.normal(size=(m, 3))) * LAMBERT
    grad = rng.normal(scale=5.0, size=(m, 3, 9, 3))
    d = rng.normal(scale=0.3, size=(m, 3))
    e = sampling.gradient_irradiance(e0, y_n, grad, d, None)
    base = np.maximum(e0, 0.0)
    assert (e >= 0).all()
    assert (e <= base * sampling.GRADIENT_CLAMP + 1e-12).all() and (e >= base / sampling.GRADIENT_CLAMP - 1e-12).all()
    # at the probe (d = 0) the probe's own irradiance, clamped at 0
    np.testing.assert_allclose(sampling.gradient_irradiance(e0, y_n, grad, 0 * d, None), base)
    # without the clamp (GradientStep(clamp=None), bench/sh_gradients.py): the plain extrapolation
    plain = np.maximum(e0 + np.stack([sum(y_n[:, k] * (d * grad[:, :, k, c]).sum(axis=1) for k in range(9))
                                      for c in range(3)], axis=1), 0.0)
    np.testing.assert_allclose(sampling.gradient_irradiance(e0, y_n, grad, d, None, clamp=None), plain,
                               rtol=1e-10, atol=1e-10)
    assert np.array_equal(e, sampling.gradient_irradiance(e0, y_n, grad, d, None, sampling.GRADIENT_CLAMP))
    assert not np.allclose(e, plain)   # the clamp acts at these gradients


def _plane_capture(resolution: int, height: float, radiance, lit_face=True):
    """A probe `height` above the infinite plane y = 0 of uniform `radiance`: (1, T, 4), (1, T), normals."""
    w = cube_directions(resolution).reshape(-1, 3)
    down = w[:, 1] < 0
    r = np.where(down, height / np.where(down, -w[:, 1], 1.0), -1.0)
    color = np.zeros((1, len(w), 4), np.float32)
    color[0, down, :3] = radiance
    color[0, :, 3] = r
    code = np.where(down, 0 if lit_face else -2, -1)[None]
    return color, code, np.array([[0.0, 1.0, 0.0]])


@pytest.mark.parametrize("lit_face", [True, False])
def test_uniform_infinite_plane_has_no_gradient(lit_face):
    """The SH of an infinite uniform plane seen from above do not change as the probe moves: the
    three terms of the capture gradient cancel (up to the cube's discretisation)."""
    for height in (0.05, 0.5):
        color, code, normals = _plane_capture(32, height, [1.0, 0.5, 2.0], lit_face)
        g = texel_gradients(color, code, normals)[0]
        w, y, part = texel_terms(32)
        # the first term alone: its size, against which the sum must vanish
        hit = color[0, :, 3] > 0
        first = np.abs((hit / np.where(hit, color[0, :, 3], 1.0)) @ part).max() * 2.0
        assert np.abs(g).max() <= 0.02 * first, (height, np.abs(g).max(), first)


def test_texel_gradient_of_a_finite_patch_matches_moving_the_probe():
    """A uniform square patch below the probe (finite: a real gradient): the capture gradient
    against central differences of the patch's analytic SH (renderer.sh.triangle_sh)."""
    resolution, radiance = 64, 1.0
    quad = np.array([[-0.3, 0.0, -0.2], [0.4, 0.0, -0.2], [0.4, 0.0, 0.5], [-0.3, 0.0, 0.5]])
    tris = np.array([[quad[0], quad[2], quad[1]], [quad[0], quad[3], quad[2]]])
    p = np.array([0.1, 0.35, 0.05])
    w = cube_directions(resolution).reshape(-1, 3)
    t = (0.0 - p[1]) / np.where(w[:, 1] < 0, w[:, 1], -1.0)
    hitp = p + np.maximum(t, 0)[:, None] * w
    inside = (w[:, 1] < 0) & (hitp[:, 0] > -0.3) & (hitp[:, 0] < 0.4) & (hitp[:, 2] > -0.2) & (hitp[:, 2] < 0.5)
    color = np.zeros((1, len(w), 4), np.float32)
    color[0, inside, :3] = radiance
    color[0, :, 3] = np.where(inside, t, -1.0)
    code = np.where(inside, 0, -1)[None]
    g = texel_gradients(color, code, np.array([[0.0, 1.0, 0.0]]))[0, :, :, 0]   # (3, 9)
    step = 1e-4   # moving the probe by +e moves the patch by -e
    exact = np.stack([(triangle_sh(tris - p - e) - triangle_sh(tris - p + e)).sum(axis=0) / (2 * step)
                      for e in np.eye(3) * step]) * radiance                                        # (3, 9)
    # compared in irradiance along 26 directions (what sampling uses)
    dirs = cube_directions(2).reshape(-1, 3)
    y = sh_basis(dirs) * LAMBERT
    a, b = g @ y.T, exact @ y.T
    assert np.sqrt(np.mean((a - b) ** 2) / np.mean(b ** 2)) < 0.1


def test_bake_stores_gradients_that_match_shifted_captures(tmp_path):
    """Cornell room: the stored gradient against central differences of two bakes of the lattice
    shifted by +-h along x (probes that moved by h exactly, i.e. not relocated differently)."""
    scene = scenes.cornell_room(point_light=False)
    lo, hi, res = np.array([-1.0, 0.0, -1.0]), np.array([1.0, 2.0, 1.0]), [5, 4, 5]
    h = 0.04
    # default's 64 shadow rays per (probe, emitter): the emitters' gradient differences them at +-1 mm
    settings = {"probe_gradients": True, "probe_emitter_samples": 64}
    bakes = []
    for shift in (0.0, h, -h):
        out = tmp_path / f"b{shift}"
        e = np.array([shift, 0.0, 0.0])
        bake_scene(scene, [{"min": (lo + e).tolist(), "max": (hi + e).tolist(), "resolution": res}], out,
                   preset="draft", settings=settings)
        bakes.append(sampling.load_bake(out).volumes[0])
    v0, vp, vm = bakes
    assert v0.sh_gradient is not None and v0.sh_gradient.shape == (len(v0.sh), 3, 9, 3)
    manifest = sampling.load_bake(tmp_path / "b0.0").manifest
    assert manifest["conventions"]["sh_gradient"]["clamp_ratio"] == sampling.GRADIENT_CLAMP
    moved = (np.abs(vp.positions[:, 0] - v0.positions[:, 0] - h) < 1e-6) \
        & (np.abs(v0.positions[:, 0] - vm.positions[:, 0] - h) < 1e-6) & (v0.state <= 1)
    assert moved.sum() >= 20
    fd = (vp.sh[moved] - vm.sh[moved]) / (2 * h)                        # (M, 9, 3)
    dirs = cube_directions(2).reshape(-1, 3)
    y = sh_basis(dirs) * LAMBERT
    a = np.einsum("dk,mkc->mdc", y, v0.sh_gradient[moved, 0])
    b = np.einsum("dk,mkc->mdc", y, fd)
    corr = np.corrcoef(a.ravel(), b.ravel())[0, 1]
    rel = np.sqrt(np.mean((a - b) ** 2) / np.mean(b ** 2))
    assert corr > 0.9 and rel < 0.4, (corr, rel)   # measured: 0.97, 0.27 (58 probes)


def test_closed_lit_room_with_gradients_stays_dark_outside(gpu, tmp_path, rng):
    spec = [{"min": ROOM_LO.tolist(), "max": ROOM_HI.tolist(), "resolution": [4, 4, 4]}]
    bake_scene(scenes.cornell_room(), spec, tmp_path, preset="draft", settings={"probe_gradients": True})
    gpu.make_current()
    bake = sampling.load_bake(tmp_path)
    assert bake.volumes[0].sh_gradient is not None
    p_out, n_out = shell_receivers(ROOM_LO, ROOM_HI, 40, 0.01, rng)
    p_in, n_in = shell_receivers(ROOM_LO, ROOM_HI, 40, -0.01, rng)
    for kw in ({"use_gpu": False}, {"gpu": gpu}):
        outside = sampling.sample_irradiance(bake, p_out, n_out, **kw)
        inside = sampling.sample_irradiance(bake, p_in, -n_in, **kw)
        assert inside.mean() > 0.05 and (inside >= 0).all() and (outside >= 0).all()
        assert outside.mean() <= 0.01 * inside.mean()


def test_draft_stores_no_gradients_and_old_bakes_still_load(tmp_path):
    bake_scene(scenes.cornell_room(), [{"min": [-1, 0, -1], "max": [1, 2, 1], "resolution": [3, 3, 3]}], tmp_path,
               preset="draft")
    bake = sampling.load_bake(tmp_path)
    assert bake.volumes[0].sh_gradient is None
    assert bake.manifest["conventions"]["sh_gradient"] is None
    assert sampling.volume_headers(bake)[1 + 8, 0] == 0.0   # the header's gradient flag


@pytest.mark.parametrize("method", ["raster", "rays"])
@pytest.mark.parametrize("change", ["moved_light", "emission"])
def test_relight_carries_the_gradients_of_a_full_bake(tmp_path, method, change):
    """A relight reshades the kept hits and reads the gradient from its atlas (the emitters' part
    from their shadow rays again where it reuses their SH): equal to a full bake's."""
    from renderer.relight import relight_bake
    from tests.test_relight import VOLUME, _moved_light
    settings = {"capture_method": method, "probe_gradients": True}
    if change == "moved_light":
        first = scenes.cornell_room()
        relit_scene = _moved_light(first, [-0.5, 1.5, 0.4])
    else:
        first, relit_scene = scenes.cornell_room(panel_radiance=10.0), scenes.cornell_room(panel_radiance=3.0)
    bake_scene(first, VOLUME, tmp_path / "a", preset="draft", settings=settings)
    bake_scene(relit_scene, VOLUME, tmp_path / "full", preset="draft", settings=settings)
    stats = relight_bake(relit_scene, tmp_path / "a", tmp_path / "relit")
    assert stats["relight"]["reused_emitter_light"] == (change == "moved_light")
    assert stats["capture"]["reshaded_from_kept_hits"]
    g = {k: np.load(tmp_path / k / "probes.npz")["v0_sh_gradient"].astype(np.float64) for k in ("a", "full", "relit")}
    assert np.linalg.norm(g["full"] - g["a"]) > 0.05 * np.linalg.norm(g["full"])
    assert np.linalg.norm(g["relit"] - g["full"]) <= 1e-3 * np.linalg.norm(g["full"])


def test_exports_of_a_bake_with_gradients(tmp_path):
    """The engine exports ignore the gradients (three.js, Bevy: the SH alone, the same files as
    without); the glTF document carries every probes.bin accessor, the gradient's too."""
    from renderer.exports import EXPORT_FORMATS, export_bake
    vol = [{"min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [3, 3, 3]}]
    for pg in (False, True):
        bake_scene(scenes.cornell_room(), vol, tmp_path / f"b{pg}", preset="draft", settings={"probe_gradients": pg})
    for fmt in EXPORT_FORMATS:
        for pg in (False, True):
            export_bake(tmp_path / f"b{pg}", fmt, tmp_path / f"{fmt}{pg}")
        files = sorted(p.name for p in (tmp_path / f"{fmt}True").iterdir())
        assert files == sorted(p.name for p in (tmp_path / f"{fmt}False").iterdir())
        if fmt != "gltf":   # the textures are the SH's alone
            for name in files:
                if not name.endswith(".json"):
                    assert (tmp_path / f"{fmt}True" / name).read_bytes() == \
                        (tmp_path / f"{fmt}False" / name).read_bytes(), (fmt, name)
    doc = json.loads((tmp_path / "gltfTrue" / "probes.gltf").read_text())
    names = [a["name"] for a in doc["accessors"]]
    assert "v0_sh_gradient" in names
    acc = doc["accessors"][names.index("v0_sh_gradient")]
    assert acc["type"] == "VEC3" and acc["count"] == 27 * 27
