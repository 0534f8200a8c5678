"""Probe sampling (shaders/include/probe_sampling.glsl and its numpy twin in renderer/sampling.py)
and probe placement (renderer/placement.py)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from renderer import sampling
from renderer.bake import bake_scene
from renderer.placement import INVALID, RELOCATED, VALID, classify_probes, dilate_from_captured
from renderer.raycast import RayCaster
from renderer.sampling import BakeData, SamplingParams, VolumeData
from renderer.scene_types import Material
from renderer.settings import BakeSettings
from renderer.sh import LAMBERT, sh_basis, sh_rotation
from renderer.volumes import parse_volume, quaternion_matrix
from tests import scenes

DEPTHS = ("none", "octahedral", "sh")


def _random_volume(rng, center, half, resolution, quat=(0, 0, 0, 1), priority=0.0, blend=0.0, side=10,
                   states=True) -> VolumeData:
    spec = {"center": list(center), "half_extents": list(half), "rotation": list(quat),
            "resolution": list(resolution), "priority": priority, "blend_distance": blend}
    vol = parse_volume(spec)
    grid = vol.grid_positions()
    n = len(grid)
    cell = vol.cell_size.min()
    positions = grid + rng.normal(scale=0.1 * cell, size=grid.shape)
    sh = rng.normal(scale=0.3, size=(n, 9, 3))
    sh[:, 0] = rng.uniform(1.0, 3.0, size=(n, 3))
    state = rng.choice([0, 1, 2, 3], p=[0.6, 0.2, 0.1, 0.1], size=n).astype(np.uint8) if states \
        else np.zeros(n, np.uint8)
    mean = rng.uniform(0.2, 2.5, size=(n, side, side)) * cell
    var = (rng.uniform(0.0, 0.3, size=(n, side, side)) * mean) ** 2
    depth = np.stack([mean, mean * mean + var], axis=-1)
    depth_sh = np.zeros((n, 9, 2))
    m0 = rng.uniform(0.3, 2.0, size=n) * cell
    depth_sh[:, 0, 0] = m0 * 2 * np.sqrt(np.pi)
    depth_sh[:, 0, 1] = (m0 * m0 * 1.05) * 2 * np.sqrt(np.pi)
    depth_sh[:, 1:, 0] = rng.normal(scale=0.1 * cell, size=(n, 8))
    return VolumeData("v", vol.center, vol.half_extents, vol.rotation, vol.resolution, grid, positions, sh,
                      state, depth, depth_sh, priority, blend, np.asarray(vol.quaternion))


def _random_bake(rng) -> BakeData:
    q = Rotation.from_euler("xyz", [25, -40, 70], degrees=True).as_quat()
    return BakeData([
        _random_volume(rng, [0, 0, 0], [1.0, 0.8, 1.2], [4, 3, 5], blend=0.5),
        _random_volume(rng, [0.6, 0.3, -0.2], [0.7, 0.6, 0.5], [3, 4, 3], quat=q, priority=1.0, blend=0.3),
        _random_volume(rng, [-0.9, 0.2, 0.4], [0.5, 0.5, 0.5], [2, 2, 2], priority=-1.0, blend=0.0),
    ], depth_mode="octahedral")


def _random_points(rng, n, lo=-1.6, hi=1.6):
    pts = rng.uniform(lo, hi, size=(n, 3))
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    views = rng.normal(size=(n, 3))
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    return pts, normals, views


def _scale(a):
    return float(np.abs(a).max())


def _assert_close_f32(got, expect, typical=1e-5, worst=3e-4):
    """GLSL runs in float32: the 99th percentile of the error within `typical`, every point
    within `worst` (both relative to the largest value; the cubed Chebyshev term magnifies
    float32 rounding of mean^2 - mean * mean at a few points)."""
    err = np.abs(np.asarray(got, np.float64) - expect) / max(_scale(expect), 1e-30)
    assert np.isfinite(err).all()
    assert np.percentile(err, 99) <= typical, np.percentile(err, 99)
    assert err.max() <= worst, err.max()


def assert_each_volume_matches_the_twin(gpu, vols, bake, pts, normals, views, depth) -> None:
    """Each volume alone (mode 1): the shader's irradiance (N, 3) and weight sum (N,) against the
    numpy twin's, finite."""
    for v in range(len(bake.volumes)):
        cand = np.full((len(pts), 3), -1)
        cand[:, 0] = v
        got = sampling.run_sampling_shader(gpu, vols, pts, normals, views, cand, mode=1)
        e, wsum = sampling.sample_volume_irradiance(bake, v, pts, normals, views, depth)
        assert np.isfinite(got).all()
        # octahedral visibility runs 4 cubed Chebyshev tests per probe on float32 moments
        worst = 1e-3 if depth == "octahedral" else 3e-4
        _assert_close_f32(got[:, :3], e, worst=worst)
        _assert_close_f32(got[:, 3], wsum, worst=worst)


@pytest.mark.parametrize("depth", DEPTHS)
def test_glsl_equals_numpy_twin_on_random_probes(gpu, rng, depth):
    bake = _random_bake(rng)
    pts, normals, views = _random_points(rng, 3000)
    vols = sampling.ProbeVolumesGpu(gpu, bake, depth)
    try:
        assert_each_volume_matches_the_twin(gpu, vols, bake, pts, normals, views, depth)
        for v in range(len(bake.volumes)):
            cand = np.full((len(pts), 3), -1)
            cand[:, 0] = v
            w = sampling.run_sampling_shader(gpu, vols, pts, normals, views, cand, mode=2)[:, 0]
            np.testing.assert_allclose(w, sampling.volume_weight(bake, v, pts, normals), atol=1e-5)
        # the blend, with candidates in every order and with gaps
        cand = np.stack([rng.permutation([0, 1, 2]) for _ in range(len(pts))])
        cand[rng.random(len(pts)) < 0.2, 2] = -1
        got = sampling.run_sampling_shader(gpu, vols, pts, normals, views, cand, mode=0)[:, :3]
        expect = sampling.sample_irradiance_blended(bake, pts, normals, views, cand, depth)
        _assert_close_f32(got, expect)
    finally:
        vols.release()
    # the public entry point: GPU and numpy paths agree
    e_gpu = sampling.sample_irradiance(bake, pts, normals, depth=depth, gpu=gpu)
    e_np = sampling.sample_irradiance(bake, pts, normals, depth=depth, use_gpu=False)
    _assert_close_f32(e_gpu, e_np)


def test_many_volumes_pick_three_candidates(gpu, rng):
    bake = _random_bake(rng)
    q = Rotation.from_euler("y", 33, degrees=True).as_quat()
    bake.volumes += [_random_volume(rng, [0.3, -0.4, 0.6], [0.6, 0.4, 0.7], [3, 2, 3], quat=q, priority=1.0,
                                    blend=0.4),
                     _random_volume(rng, [-0.2, 0.1, 0.0], [0.4, 0.4, 0.4], [2, 3, 2], priority=2.0, blend=0.2)]
    pts, normals, _ = _random_points(rng, 2000)
    cand = sampling.select_candidates(bake, pts, normals)
    assert cand.shape == (len(pts), 3) and (cand >= 0).all() and (cand < 5).all()
    assert (cand[:, 0] != cand[:, 1]).all() and (cand[:, 1] != cand[:, 2]).all()
    # the top candidate is never a zero-weight volume while another has weight
    w = np.stack([sampling.volume_weight(bake, v, pts, normals) for v in range(5)], axis=1)
    top = w[np.arange(len(pts)), cand[:, 0]]
    assert ((top > 0) | (w.max(axis=1) == 0)).all()
    e_gpu = sampling.sample_irradiance(bake, pts, normals, gpu=gpu)
    e_np = sampling.sample_irradiance(bake, pts, normals, use_gpu=False)
    _assert_close_f32(e_gpu, e_np, worst=1e-3)   # 4 cubed Chebyshev tests per probe on float32 moments


def test_bad_input_raises_value_error(rng):
    bake = _random_bake(rng)
    pts, normals, _ = _random_points(rng, 4)
    for p, n in ((pts, normals[:3]), (pts, normals * 0), (pts * np.nan, normals)):
        with pytest.raises(ValueError):
            sampling.sample_irradiance(bake, p, n, use_gpu=False)
    with pytest.raises(ValueError):
        sampling.sample_irradiance(BakeData(bake.volumes[:1]), pts, normals, use_gpu=False, depth="bogus")
    bake.volumes[0].depth_sh = None
    with pytest.raises(ValueError, match="SH depth"):
        sampling.sample_irradiance(bake, pts, normals, use_gpu=False, depth="sh")
    # normals need not be unit length
    np.testing.assert_allclose(sampling.sample_irradiance(bake, pts, 3 * normals, use_gpu=False),
                               sampling.sample_irradiance(bake, pts, normals, use_gpu=False))


def test_visibility_and_blend_change_the_answer(rng):
    """Guards against a twin that ignores its inputs: each stage moves the result."""
    bake = _random_bake(rng)
    pts, normals, views = _random_points(rng, 500, -0.8, 0.8)
    e = {d: sampling.sample_volume_irradiance(bake, 0, pts, normals, views, d)[0] for d in DEPTHS}
    assert np.abs(e["octahedral"] - e["none"]).max() > 1e-2 * _scale(e["none"])
    assert np.abs(e["sh"] - e["none"]).max() > 1e-2 * _scale(e["none"])
    w = sampling.volume_weight(bake, 1, pts, normals)
    assert (w == 1).any() and (w < 1).any()


def test_chebyshev_weight():
    mean, mean2 = 2.0, 2.0**2 + 0.01
    d = np.linspace(0.0, 4.0, 81)
    w = sampling.chebyshev_visibility(mean, mean2, d)
    assert (w[d <= mean] == 1.0).all()
    behind = w[d > mean]
    assert (np.diff(behind) < 0).all() and behind[-1] < 1e-6
    assert sampling.chebyshev_visibility(mean, mean2, mean + 1e-4) > 0.99  # continuous at the mean
    # zero variance: a step, never NaN (also with a zero floor and a distance a hair behind)
    for dist in (2.0, 2.0 + 1e-30, 2.0 + 1e-12, 3.0, np.inf):
        v = sampling.chebyshev_visibility(2.0, 4.0, dist, variance_floor=0.0)
        assert np.isfinite(v) and 0.0 <= v <= 1.0
    assert sampling.chebyshev_visibility(2.0, 4.0, 2.0) == 1.0
    assert sampling.chebyshev_visibility(2.0, 4.0, 2.5) == 0.0
    assert sampling.chebyshev_visibility(2.0, 4.0, 2.5, min_weight=0.01) == 0.01
    # mean^2 below mean^2 (float noise): variance clamped at the floor
    assert sampling.chebyshev_visibility(2.0, 3.99, 2.5, variance_floor=1e-4) < 1e-3


def test_zero_variance_depth_is_finite_on_the_gpu(gpu, rng):
    bake = _random_bake(rng)
    for vol in bake.volumes:
        vol.depth[..., 1] = vol.depth[..., 0] ** 2
        vol.depth_sh[:, :, 1] = 0.0
    params = SamplingParams(variance_floor=0.0, chebyshev_min=0.0)
    pts, normals, _ = _random_points(rng, 2000)
    for depth in ("octahedral", "sh"):
        e = sampling.sample_irradiance(bake, pts, normals, depth=depth, params=params, gpu=gpu)
        assert np.isfinite(e).all()
        _assert_close_f32(e, sampling.sample_irradiance(bake, pts, normals, use_gpu=False, depth=depth,
                                                        params=params), worst=1e-2)


def _one_volume(rng, state=None):
    vol = _random_volume(rng, [0, 0, 0], [1, 1, 1], [3, 3, 3], states=False)
    if state is not None:
        vol.state[:] = state
    return BakeData([vol])


def test_inactive_and_invalid_probes_do_not_contribute(gpu, rng):
    bake = _one_volume(rng)
    vol = bake.volumes[0]
    pts = rng.uniform(-0.9, -0.1, size=(200, 3))  # the cell of probes (0..1)^3 in lattice units
    normals = np.tile([0.0, 1.0, 0.0], (len(pts), 1))
    corner = [0, 1, 3, 4, 9, 10, 12, 13]  # the 8 probes of that cell (x fastest)
    for depth in DEPTHS:
        for dead_state in (2, 3):
            vol.state[:] = 0
            vol.state[[corner[0], corner[5]]] = dead_state
            before, w_before = sampling.sample_volume_irradiance(bake, 0, pts, normals, depth=depth)
            old = vol.sh[[corner[0], corner[5]]].copy()
            vol.sh[[corner[0], corner[5]]] = 1e6   # an engine's dilated value: must not show
            after, w_after = sampling.sample_volume_irradiance(bake, 0, pts, normals, depth=depth)
            gpu_after = sampling.sample_irradiance(bake, pts, normals, depth=depth, gpu=gpu)
            vol.sh[[corner[0], corner[5]]] = old
            np.testing.assert_allclose(after, before, rtol=1e-12)
            np.testing.assert_allclose(w_after, w_before, rtol=1e-12)
            np.testing.assert_allclose(gpu_after, before, rtol=1e-4)
            assert (after < 1e3).all()
    # and the weight is the sum over the live probes only: all dead -> zero weight
    vol.state[corner] = 3
    _, w = sampling.sample_volume_irradiance(bake, 0, pts, normals)
    assert (w == 0).all()


def _trilinear(vol, pts, normals, use):
    """Reference: plain trilinear over the probes where `use` (per probe) holds."""
    e_probe = np.einsum("nk,pkc->npc", sh_basis(normals) * LAMBERT, vol.sh)
    g = (vol.to_local(pts) + vol.half_extents) / vol.cell_size
    base = np.clip(np.floor(g).astype(int), 0, vol.resolution - 2)
    a = g - base
    out = np.zeros((len(pts), 3))
    wsum = np.zeros(len(pts))
    for i in range(8):
        off = np.array([i & 1, (i >> 1) & 1, (i >> 2) & 1])
        idx = base + off
        t = np.prod(np.where(off == 1, a, 1 - a), axis=1)
        p = idx[:, 0] + vol.resolution[0] * (idx[:, 1] + vol.resolution[1] * idx[:, 2])
        t = np.where(use[p], t, 0.0)
        out += t[:, None] * e_probe[np.arange(len(pts)), p]
        wsum += t
    with np.errstate(invalid="ignore", divide="ignore"):
        return out / wsum[:, None]


def test_no_light_where_no_probe_sees(gpu, rng):
    """Sampling never invents light: no visible probe, no captured probe, or a point beyond
    every volume's reach gives black (DESIGN.md step 7), in numpy and GLSL alike."""
    bake = _one_volume(rng)
    vol = bake.volumes[0]
    pts = rng.uniform(-0.9, 0.9, size=(300, 3))
    normals = rng.normal(size=pts.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    # 1. every visibility weight vanishes (probes see a wall at 1 mm; no floor, no min clamp)
    vol.state[rng.random(len(vol.state)) < 0.3] = 3
    vol.state[0] = 0
    vol.depth[..., 0] = 1e-3
    vol.depth[..., 1] = 1e-6
    params = SamplingParams(normal_bias=0.0, view_bias=0.0, variance_floor=0.0, chebyshev_min=0.0)
    e, w, c = sampling.sample_volume_irradiance(bake, 0, pts, normals, depth="octahedral", params=params,
                                                with_confidence=True)
    assert (w < sampling.WEIGHT_EPS).all() and (c < 1e-6).all() and (e == 0).all()
    g = sampling.sample_irradiance(bake, pts, normals, depth="octahedral", params=params, gpu=gpu)
    assert (g == 0).all()
    # the same points with visibility off are lit: the darkness above is visibility's doing
    lit = sampling.sample_irradiance(bake, pts, normals, depth="none", use_gpu=False)
    assert (lit.max(axis=1) > 0).mean() > 0.5
    # 2. none of the 8 probes captured: black (their dilated SH is for engines that sample blindly)
    vol.state[:] = 0
    vol.state[[0, 1, 3, 4, 9, 10, 12, 13]] = 3   # the cell (0..1)^3 in lattice units
    pts = rng.uniform(-0.95, -0.05, size=(300, 3))
    normals = normals[:len(pts)]
    e, w = sampling.sample_volume_irradiance(bake, 0, pts, normals)
    assert (w == 0).all() and (e == 0).all()
    assert (sampling.sample_irradiance(bake, pts, normals, gpu=gpu) == 0).all()
    # 3. outside the box: full reach within one cell, fading to black at two, continuous
    vol.state[:] = 0
    cell = float(vol.cell_size.max())
    xs = float(vol.half_extents[0]) + np.linspace(0.0, 2.5, 51) * cell
    line = np.stack([xs, np.full_like(xs, 0.1), np.full_like(xs, 0.05)], axis=1)
    up = np.tile([0.0, 1.0, 0.0], (len(xs), 1))
    got = sampling.sample_irradiance(bake, line, up, use_gpu=False, depth="none")[:, 0]
    inside, _ = sampling.sample_volume_irradiance(bake, 0, line, up, depth="none")
    near = xs <= vol.half_extents[0] + cell
    np.testing.assert_allclose(got[near], np.maximum(inside[near, 0], 0), rtol=1e-12)
    assert (got[xs >= vol.half_extents[0] + 2 * cell] == 0).all()
    assert np.abs(np.diff(got)).max() < 0.1 * np.abs(got).max()
    _assert_close_f32(sampling.sample_irradiance(bake, line, up, gpu=gpu, depth="none")[:, 0], got)


def test_volume_weight_and_priority(rng):
    big = _random_volume(rng, [0, 0, 0], [2, 2, 2], [3, 3, 3], states=False)
    small = _random_volume(rng, [0, 0, 0], [0.5, 0.5, 0.5], [2, 2, 2], priority=1.0, blend=0.5, states=False)
    small.sh[:] = 0.0
    small.sh[:, 0, :] = 1.0
    big.sh[:] = 0.0
    big.sh[:, 0, :] = 3.0
    bake = BakeData([big, small])
    up = np.array([[0.0, 1.0, 0.0]])
    # inside the high-priority volume: it alone
    e = sampling.sample_irradiance(bake, np.zeros((1, 3)), up, use_gpu=False, depth="none")
    np.testing.assert_allclose(e, np.pi * 1.0 * sh_basis(up)[0, 0] * 1.0, rtol=1e-9)
    # past its blend distance: the low-priority one alone; in between: a mix, continuous
    xs = np.linspace(0.0, 1.2, 61)
    pts = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], axis=1)
    n = np.tile([-1.0, 0.0, 0.0], (len(xs), 1))   # facing the small volume
    e = sampling.sample_irradiance(bake, pts, n, use_gpu=False, depth="none")[:, 0]
    lo, hi = np.pi * sh_basis(up)[0, 0], 3 * np.pi * sh_basis(up)[0, 0]
    skin = sampling.SKIN_CELLS * float(small.cell_size.min())   # full weight a little past the box
    assert np.allclose(e[xs <= 0.5 + skin], lo) and np.allclose(e[xs >= 1.0 + skin], hi)
    assert (np.diff(e) >= -1e-12).all() and np.abs(np.diff(e)).max() < 0.2 * (hi - lo)
    # occlusion: a surface facing away from the small volume gets less of it
    w_toward = sampling.volume_weight(bake, 1, pts[40:41], n[40:41])
    w_away = sampling.volume_weight(bake, 1, pts[40:41], -n[40:41])
    assert 0 < w_away[0] < w_toward[0] < 1


def test_skipped_volume_takes_no_part(gpu, rng):
    live = _random_volume(rng, [0, 0, 0], [1, 1, 1], [3, 3, 3], states=False)
    skipped = _random_volume(rng, [0.5, 0, 0], [1, 1, 1], [2, 2, 2], priority=5.0, states=False)
    skipped.state[:] = 2      # the bake skipped it: no geometry within reach
    skipped.sh[:] = 0.0
    pts, normals, _ = _random_points(rng, 500, -3, 3)
    alone = sampling.sample_irradiance(BakeData([live]), pts, normals, use_gpu=False)
    for vols in ([live, skipped], [skipped, live]):
        bake = BakeData(vols)
        assert (sampling.volume_weight(bake, 0 if vols[0] is skipped else 1, pts, normals) == 0).all()
        np.testing.assert_allclose(sampling.sample_irradiance(bake, pts, normals, use_gpu=False), alone)
        _assert_close_f32(sampling.sample_irradiance(bake, pts, normals, gpu=gpu), alone)
    assert (sampling.sample_irradiance(BakeData([skipped]), pts, normals, use_gpu=False) == 0).all()


def test_rotated_volume_samples_exactly_like_the_unrotated_one(gpu, rng):
    """Rotating the probes' data with the volume (SH by the exact L2 rotation, SH depth too)
    rotates the sampled field: E'(R p, R n) = E(p, n)."""
    rot = Rotation.from_euler("xyz", [30, -20, 50], degrees=True)
    r = rot.as_matrix()
    a = _random_volume(rng, [0.2, 0.5, -0.1], [1.0, 0.7, 0.8], [4, 3, 3], blend=0.4)
    m = sh_rotation(r)
    b = VolumeData("b", r @ a.center, a.half_extents, r @ a.rotation, a.resolution, a.grid_positions @ r.T,
                   a.positions @ r.T, np.einsum("ij,pjc->pic", m, a.sh), a.state, None,
                   np.einsum("ij,pjc->pic", m, a.depth_sh), a.priority, a.blend_distance, rot.as_quat())
    bake_a, bake_b = BakeData([a], "sh"), BakeData([b], "sh")
    np.testing.assert_allclose(quaternion_matrix(rot.as_quat()), r, atol=1e-12)
    pts, normals, _ = _random_points(rng, 1000, -1.5, 1.5)
    for depth in ("none", "sh"):
        ea = sampling.sample_irradiance(bake_a, pts, normals, use_gpu=False, depth=depth)
        eb = sampling.sample_irradiance(bake_b, pts @ r.T, normals @ r.T, use_gpu=False, depth=depth)
        np.testing.assert_allclose(eb, ea, atol=1e-9 * _scale(ea))
        eg = sampling.sample_irradiance(bake_b, pts @ r.T, normals @ r.T, depth=depth, gpu=gpu)
        np.testing.assert_allclose(eg, ea, atol=3e-5 * _scale(ea))


def _room_points(rng, n):
    """Points in the free space of tests/scenes.cornell_room (away from the blocks)."""
    pts = rng.uniform([-0.8, 0.2, -0.8], [0.8, 1.8, 0.8], size=(4 * n, 3))
    blocks = [([-0.7, -0.1, -0.6], [0.0, 1.3, 0.1]), ([0.05, -0.1, 0.0], [0.75, 0.7, 0.7])]
    free = np.ones(len(pts), bool)
    for lo, hi in blocks:
        free &= ~((pts > lo) & (pts < hi)).all(axis=1)
    return pts[free][:n]


def test_oriented_volume_rotated_with_its_scene_samples_the_same(tmp_path, rng):
    rot = Rotation.from_euler("xyz", [20, 35, -10], degrees=True)
    r = rot.as_matrix()
    base = scenes.cornell_room()
    vol = {"center": [0, 1, 0], "half_extents": [0.8, 0.8, 0.8], "resolution": [4, 4, 4]}
    vol_rot = {**vol, "center": (r @ np.array([0, 1.0, 0])).tolist(), "rotation": rot.as_quat().tolist()}
    bake_scene(base, [vol], tmp_path / "a", preset="draft")
    bake_scene(scenes.transform_scene(base, r), [vol_rot], tmp_path / "b", preset="draft")
    a, b = sampling.load_bake(tmp_path / "a"), sampling.load_bake(tmp_path / "b")
    np.testing.assert_allclose(b.volumes[0].rotation, r, atol=1e-6)
    pts = _room_points(rng, 400)
    normals = rng.normal(size=pts.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    for depth in ("none", "octahedral"):
        ea = sampling.sample_irradiance(a, pts, normals, depth=depth)
        eb = sampling.sample_irradiance(b, pts @ r.T, normals @ r.T, depth=depth)
        err = np.linalg.norm(eb - ea) / np.linalg.norm(ea)
        print(f"rotated scene, depth {depth}: relative difference {err:.4f}")
        assert err < 0.03, (depth, err)
    # and the GPU path of a real bake equals its numpy twin
    e_np = sampling.sample_irradiance(b, pts @ r.T, normals @ r.T, use_gpu=False)
    e_gl = sampling.sample_irradiance(b, pts @ r.T, normals @ r.T)
    _assert_close_f32(e_gl, e_np)


def test_real_bake_glsl_equals_numpy(tmp_path, rng):
    scene = scenes.two_rooms(0.02)
    bake_scene(scene, [{"center": [0, 1, 0], "half_extents": [1.5, 0.75, 0.75], "spacing": 0.5}],
               tmp_path / "b", preset="draft", settings={"depth": "sh"})
    bake = sampling.load_bake(tmp_path / "b")
    assert bake.depth_mode == "sh" and bake.volumes[0].depth_sh is not None
    assert (bake.volumes[0].state == RELOCATED).sum() > 0  # the probe plane inside the wall
    pts = rng.uniform([-2, 0, -1], [2, 2, 1], size=(1000, 3))
    normals = rng.normal(size=pts.shape)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    for depth in DEPTHS:
        e_np = sampling.sample_irradiance(bake, pts, normals, use_gpu=False, depth=depth)
        e_gl = sampling.sample_irradiance(bake, pts, normals, depth=depth)
        _assert_close_f32(e_gl, e_np)
    # the bake's own setting is the default
    np.testing.assert_allclose(sampling.sample_irradiance(bake, pts, normals, use_gpu=False),
                               sampling.sample_irradiance(bake, pts, normals, use_gpu=False, depth="sh"))
    with pytest.raises(ValueError):
        sampling.sample_irradiance(bake, pts, normals, depth="bogus")


def _double_sided_blocks():
    """A closed room with two closed double-sided blocks standing on its floor."""
    white = Material("white", base_color=np.full(3, 0.7))
    two = Material("block", base_color=np.full(3, 0.7), double_sided=True)
    light = Material("light", base_color=np.zeros(3), emissive=np.full(3, 5.0))
    s = 0.3
    panel = scenes.quad_triangles(np.array([[-s, 1.999, -s], [s, 1.999, -s], [s, 1.999, s], [-s, 1.999, s]]))
    return scenes.make_scene([
        (scenes.box_triangles([-1.5, 0, -1.5], [1.5, 2, 1.5], inward=True), white),
        (scenes.box_triangles([0.9, 0, 0.9], [1.3, 0.6, 1.3]), two),      # holds (1, 0.5, 1) 0.1 deep
        (scenes.box_triangles([-1.4, 0, -1.4], [-0.6, 1.4, -0.6]), two),  # holds (-1, {0.5, 1}, -1) 0.4 deep
        (panel, light),
    ])


def _inside(points, lo, hi):
    return ((points > np.asarray(lo)) & (points < np.asarray(hi))).all(axis=1)


def test_probe_inside_double_sided_box_relocated_or_invalid_and_dilated(tmp_path):
    scene = _double_sided_blocks()
    vol = {"min": [-1, 0.5, -1], "max": [1, 1.5, 1], "resolution": [3, 3, 3]}
    # half a cell: the big block's probes (0.4 m deep, cell 0.5 m) cannot leave it
    stats = bake_scene(scene, [vol], tmp_path / "b", preset="draft", settings={"relocation_max_fraction": 0.5})
    data = np.load(tmp_path / "b" / "probes.npz")
    grid, pos, state = data["v0_grid_positions"], data["v0_positions"], data["v0_state"]
    sh = data["v0_sh"].astype(np.float64)
    small, big = ([0.9, 0, 0.9], [1.3, 0.6, 1.3]), ([-1.4, 0, -1.4], [-0.6, 1.4, -0.6])
    in_small, in_big = _inside(grid, *small), _inside(grid, *big)
    assert in_small.sum() == 1 and in_big.sum() == 2
    assert (state[in_small] == RELOCATED).all()
    assert not _inside(pos[in_small], *small).any()
    assert np.linalg.norm(pos[in_small] - grid[in_small]) <= 0.5 * 0.5 + 1e-6  # within the allowed offset
    assert (state[in_big] == INVALID).all()
    assert (state[~(in_small | in_big)] == VALID).all()
    captured = state <= RELOCATED
    for lo, hi in (small, big):
        assert not _inside(pos[captured], lo, hi).any()  # no valid probe is captured inside geometry
    # the invalid probes' SH: filled from captured neighbours (never black)
    expect = dilate_from_captured(sh * captured[:, None, None], captured, data["v0_resolution"])
    np.testing.assert_allclose(sh[in_big], expect[in_big], rtol=1e-5, atol=1e-6)
    assert (sh[in_big][:, 0] > 0.1 * sh[captured][:, 0].mean(axis=0)).all()
    assert stats["probe_states"] == {"valid": 24, "relocated": 1, "inactive": 0, "invalid": 2}


def test_classification_by_winding_and_probes_on_surfaces(gpu, rng):
    """Direct calls: "inside" is judged by winding whatever doubleSided says (DESIGN step 2): a
    probe behind an open double-sided wall's back face looks inside, one in a closed double-sided
    box is inside; a probe on a zero-thickness wall is pushed off it."""
    white = Material("white", base_color=np.full(3, 0.7))
    two = Material("wall", base_color=np.full(3, 0.7), double_sided=True)
    wall = scenes.quad_triangles(np.array([[0, 0, -1], [0, 2, -1], [0, 2, 1], [0, 0, 1]], float))  # faces +X
    scene = scenes.make_scene([
        (scenes.box_triangles([-2, 0, -1], [2, 2, 1], inward=True), white),
        (wall, two),
        (scenes.box_triangles([1.2, 0.2, -0.8], [1.9, 0.8, 0.8]), two),  # holds (1.5, 0.5, +-0.5) 0.3 deep
    ])
    origin = np.zeros(3)
    caster = RayCaster(gpu, scene.triangles)
    # x = -0.2 (0.2 m behind the wall's back face), 0.225, 0.65, 1.075 (free), 1.5 (in the box at y = 0.5)
    vol = parse_volume({"min": [-0.2, 0.5, -0.5], "max": [1.5, 1.5, 0.5], "resolution": [5, 2, 2]})
    settings = BakeSettings(classify_rays=64, backface_threshold=0.25, relocation_max_fraction=0.5, reach_cells=2.0)
    plan = classify_probes(vol, scene.triangles, origin, caster, settings, 1e-5, np.random.default_rng(1))
    x = plan.grid_positions[:, 0]
    behind = np.isclose(x, -0.2)  # 0.2 m behind the wall's back face
    assert (plan.state[behind] != VALID).all()  # winding only: looks "inside"
    in_box = np.isclose(x, 1.5) & (plan.grid_positions[:, 1] < 0.8)
    assert in_box.sum() == 2
    assert (plan.state[in_box] == INVALID).all()
    assert (plan.state[~behind & ~in_box] == VALID).all()
    # a lattice with a probe plane on the zero-thickness wall (x = 0)
    on_wall = parse_volume({"min": [0.0, 0.5, -0.5], "max": [1.0, 1.5, 0.5], "resolution": [3, 2, 2]})
    plan = classify_probes(on_wall, scene.triangles, origin, caster, settings, 1e-5, np.random.default_rng(2))
    at_wall = np.isclose(plan.grid_positions[:, 0], 0.0)
    assert at_wall.sum() == 4
    assert (plan.state[at_wall] == RELOCATED).all()
    moved = plan.positions[at_wall, 0]
    assert (moved > 1e-3).all() and (moved < 0.5 * 0.5).all()  # to the front (+X) side, within the cell
    assert plan.reasons["on_surface_relocated"] == 4


def test_probe_on_a_blocks_top_goes_up_not_out_of_its_side(gpu):
    """A lattice point lying on a block's top looks inside (its rays miss the plane it sits on),
    and its nearest reported back face is the block's side: with relocation up to a whole cell it
    must still go to the top's free side, above the top, not beside the block below it."""
    white = Material("white", base_color=np.full(3, 0.7))
    scene = scenes.make_scene([
        (scenes.box_triangles([-1, 0, -1], [1, 2, 1], inward=True), white),
        (scenes.box_triangles([-0.6, 0, -0.3], [0.0, 1.2, 0.3]), white),   # top at y = 1.2, side at x = 0
    ])
    caster = RayCaster(gpu, scene.triangles)
    # x = -0.1 (0.1 m inside the side), y = 1.2 (on the top); cell 0.4 m
    vol = parse_volume({"min": [-0.5, 0.8, -0.2], "max": [-0.1, 1.6, 0.2], "resolution": [2, 3, 2]})
    settings = BakeSettings(classify_rays=64, backface_threshold=0.25, relocation_max_fraction=1.0, reach_cells=2.0)
    plan = classify_probes(vol, scene.triangles, np.zeros(3), caster, settings, 1e-5, np.random.default_rng(3))
    on_top = np.isclose(plan.grid_positions[:, 1], 1.2)
    assert on_top.sum() == 4
    assert (plan.state[on_top] == RELOCATED).all()
    assert (plan.positions[on_top, 1] > 1.2).all() and (plan.positions[on_top, 1] < 1.25).all()
    np.testing.assert_allclose(plan.positions[on_top][:, [0, 2]], plan.grid_positions[on_top][:, [0, 2]])


def test_probes_near_an_emitters_front_move_out_to_the_clearance(gpu):
    """A lattice plane on a ceiling with a panel: the probes pushed 1 cm off it under and beside the
    panel (their foot within EMITTER_CLEARANCE cells of it) go on down to that clearance; those
    farther along the ceiling, and one whose way down a small shelf blocks, stay where the push-off
    left them."""
    from renderer.bake import emitter_triangles
    from renderer.placement import EMITTER_CLEARANCE

    white = Material("white", base_color=np.full(3, 0.7))
    light = Material("light", base_color=np.full(3, 0.8), emissive=np.full(3, 5.0))
    s = 0.35
    panel = scenes.quad_triangles(np.array([[-s, 1.999, -s], [s, 1.999, -s], [s, 1.999, s], [-s, 1.999, s]]))
    shelf = scenes.box_triangles([0.35, 1.94, 0.35], [0.45, 1.95, 0.45])   # under the point (0.4, 2, 0.4)
    scene = scenes.make_scene([(scenes.box_triangles([-1, 0, -1], [1, 2, 1], inward=True), white),
                               (shelf, white), (panel, light)])
    caster = RayCaster(gpu, scene.triangles)
    # cell 0.4 m; the ceiling plane y = 2 holds the points x, z in {-0.8, -0.4, 0, 0.4, 0.8}
    vol = parse_volume({"min": [-0.8, 1.2, -0.8], "max": [0.8, 2.0, 0.8], "resolution": [5, 3, 5]})
    settings = BakeSettings(classify_rays=64, backface_threshold=0.25, relocation_max_fraction=1.0, reach_cells=2.0)
    emitters = emitter_triangles(scene)
    facing = np.cross(emitters[:, 1] - emitters[:, 0], emitters[:, 2] - emitters[:, 0])
    assert len(emitters) == 2 and (facing[:, 1] < 0).all()   # wound the way the panel emits (down)
    plan = classify_probes(vol, scene.triangles, np.zeros(3), caster, settings, 1e-5, np.random.default_rng(4),
                           emitters=emitters)
    base = classify_probes(vol, scene.triangles, np.zeros(3), caster, settings, 1e-5, np.random.default_rng(4))
    g = plan.grid_positions
    ceiling = np.isclose(g[:, 1], 2.0)
    clear = EMITTER_CLEARANCE * 0.4
    # feet within `clear` (0.1 m) of the panel: |x|, |z| <= 0.4 (0.05 m from its edges, 0.07 from its corners)
    near = ceiling & (np.abs(g[:, 0]) < 0.5) & (np.abs(g[:, 2]) < 0.5)
    blocked = ceiling & np.isclose(g[:, 0], 0.4) & np.isclose(g[:, 2], 0.4)
    assert near.sum() == 9 and blocked.sum() == 1
    assert (plan.state[ceiling] == RELOCATED).all()
    moved = near & ~blocked
    np.testing.assert_allclose(plan.positions[moved, 1], 1.999 - clear, atol=1e-9)
    np.testing.assert_allclose(plan.positions[moved][:, [0, 2]], g[moved][:, [0, 2]])
    np.testing.assert_allclose(plan.positions[~moved], base.positions[~moved])   # only the push-off
    assert plan.reasons["near_emitter_moved"] == 8 and "near_emitter_moved" not in base.reasons

def test_relocation_leaves_by_the_face_nearest_in_cells(gpu):
    """In a lattice of tall cells (0.2 m wide, 0.5 m high) a probe 0.1 m inside a block's side and
    0.12 m under its top is nearer the side in metres but nearer the top in cells: it must leave
    through the top, beside the top's receivers that its cells serve (out of the side, the block's
    top had only the probes a cell above it: bench.receivers Cornell 16x12x16 4.7% -> 4.5%)."""
    white = Material("white", base_color=np.full(3, 0.7))
    scene = scenes.make_scene([
        (scenes.box_triangles([-1, 0, -1], [1, 2, 1], inward=True), white),
        (scenes.box_triangles([-0.6, 0, -0.3], [0.0, 1.2, 0.3]), white),   # top at y = 1.2, side at x = 0
    ])
    caster = RayCaster(gpu, scene.triangles)
    # the lattice goes on past the side (x = 0.1), so an exit through it would see a neighbour
    vol = parse_volume({"min": [-0.5, 0.58, -0.1], "max": [0.1, 1.58, 0.1], "resolution": [4, 3, 2]})
    settings = BakeSettings(classify_rays=64, backface_threshold=0.25, relocation_max_fraction=1.0, reach_cells=2.0)
    plan = classify_probes(vol, scene.triangles, np.zeros(3), caster, settings, 1e-5, np.random.default_rng(3))
    under_top = np.isclose(plan.grid_positions[:, 1], 1.08) & (plan.grid_positions[:, 0] < 0)
    assert under_top.sum() == 6
    assert (plan.state[under_top] == RELOCATED).all()
    assert (plan.positions[under_top, 1] > 1.2).all() and (plan.positions[under_top, 1] < 1.25).all()
    # along the ray nearest the top's normal in cells: beside its lattice point, over the block
    drift = np.abs(plan.positions[under_top][:, [0, 2]] - plan.grid_positions[under_top][:, [0, 2]])
    assert (drift < 0.05).all() and (plan.positions[under_top, 0] < 0).all()


def test_relocation_factor_favours_a_probe_moved_towards_the_point():
    """The factor on a probe's trilinear weight: 1 for a probe at its lattice point, larger when
    its capture point is nearer the sampled point than its lattice point, smaller when farther,
    bounded, and continuous in the distances."""
    cell = 0.5
    d_grid = np.array([0.3, 0.3, 0.3, 0.3, 0.0, 0.3])
    d_cap = np.array([0.3, 0.1, 0.6, 0.0, 0.3, 0.1 + 1e-9])
    f = sampling.relocation_factor(d_grid, d_cap, cell)
    assert f[0] == 1.0
    assert f[1] > 1.0 > f[2]
    assert f[3] == sampling.OFFSET_FACTOR_MAX ** 2 and f[4] == sampling.OFFSET_FACTOR_MAX ** -2
    assert abs(f[5] - f[1]) < 1e-6


def test_probes_on_a_rooms_edges_and_corners_are_captured(gpu):
    """A lattice whose box is the room's inner box puts probes on the lines where two walls meet
    and on the corners. Rays from such a probe start on both planes and miss them, and the far
    walls lie beyond the reach, so it once looked as if no geometry were near and stayed
    inactive: receivers where a wall meets the ceiling had no probe on their side (bench.receivers:
    Cornell 12 x 9 x 12, side receivers 8.7% -> 2.4%). Every one must be pushed into the room."""
    white = Material("white", base_color=np.full(3, 0.7))
    scene = scenes.make_scene([(scenes.box_triangles([-1, 0, -1], [1, 2, 1], inward=True), white)])
    caster = RayCaster(gpu, scene.triangles)
    vol = parse_volume({"min": [-1, 0, -1], "max": [1, 2, 1], "resolution": [12, 9, 12]})
    plan = classify_probes(vol, scene.triangles, np.zeros(3), caster, BakeSettings(classify_rays=64), 1e-5,
                           np.random.default_rng(3))
    g = plan.grid_positions
    on_bounds = np.isclose(g, [-1, 0, -1]) | np.isclose(g, [1, 2, 1])
    edges = on_bounds.sum(axis=1) >= 2
    assert edges.sum() == 4 * (12 - 2) + 4 * (12 - 2) + 4 * (9 - 2) + 8   # 12 edge lines + 8 corners
    assert (plan.state[edges] == RELOCATED).all()
    # pushed inside the room, off every wall it sat on, by less than a cell
    cell = vol.cell_size.min()
    pos = plan.positions[edges]
    clearance = np.minimum(pos - [-1, 0, -1], [1, 2, 1] - pos)
    assert (clearance > 1e-3).all()
    assert (np.abs(pos - g[edges]).max(axis=1) < 0.5 * cell).all()
    assert plan.reasons["no_geometry_within_reach"] == int((plan.state == 2).sum())
    centre = (np.abs(g - [0, 1, 0]) < 0.3).all(axis=1)   # over 0.72 m (the reach) from every wall
    assert centre.any() and (plan.state[centre] == 2).all()
