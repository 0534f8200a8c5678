"""Sampling never invents light (issue: what a player sees): the outside of a closed, lit room
stays dark, a receiver right behind a zero-thickness wall stays dark, sampled irradiance is never
negative; numpy twin and GLSL alike, on real bakes of procedural scenes."""

from __future__ import annotations

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.sampling import load_bake, sample_irradiance
from tests import scenes

ROOM_LO, ROOM_HI = np.array([-1.0, 0.0, -1.0]), np.array([1.0, 2.0, 1.0])


def shell_receivers(lo, hi, per_face: int, offset: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Points `offset` metres off the 6 faces of the box lo..hi (positive: outside), with the
    faces' outward normals; (6 per_face, 3) each."""
    pts, nrm = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = rng.uniform(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo), (per_face, 3))
            p[:, axis] = hi[axis] if sign > 0 else lo[axis]
            n = np.zeros((per_face, 3))
            n[:, axis] = sign
            pts.append(p + offset * n)
            nrm.append(n)
    return np.concatenate(pts), np.concatenate(nrm)


@pytest.mark.parametrize("volumes", ["room", "auto"])
def test_closed_lit_room_is_dark_outside(gpu, tmp_path, rng, volumes):
    spec = [{"min": ROOM_LO.tolist(), "max": ROOM_HI.tolist(), "resolution": [4, 4, 4]}] if volumes == "room" \
        else "auto"
    bake_scene(scenes.cornell_room(), spec, tmp_path, preset="draft")
    gpu.make_current()
    bake = load_bake(tmp_path)
    p_out, n_out = shell_receivers(ROOM_LO, ROOM_HI, 40, 0.01, rng)
    p_in, n_in = shell_receivers(ROOM_LO, ROOM_HI, 40, -0.01, rng)
    for use_gpu in (False, True):
        kw = {"gpu": gpu} if use_gpu else {"use_gpu": False}
        outside = sample_irradiance(bake, p_out, n_out, **kw)
        inside = sample_irradiance(bake, p_in, -n_in, **kw)
        assert inside.mean() > 0.05 and (inside >= 0).all() and (outside >= 0).all()
        assert outside.mean() <= 0.01 * inside.mean(), (use_gpu, outside.mean() / inside.mean())


def test_receiver_behind_zero_thickness_wall_is_dark(gpu, tmp_path, rng):
    bake_scene(scenes.two_rooms(wall_thickness=0.0), [{"min": [-2, 0, -1], "max": [2, 2, 1],
                                                      "resolution": [5, 3, 3]}], tmp_path, preset="draft")
    gpu.make_current()
    bake = load_bake(tmp_path)
    yz = rng.uniform([0.2, -0.8], [1.8, 0.8], (100, 2))
    for eps in (0.002, 0.0):
        dark = np.column_stack([np.full(100, eps), yz])           # on the unlit room's side
        lit = np.column_stack([np.full(100, -max(eps, 0.002)), yz])
        east, west = np.tile([1.0, 0, 0], (100, 1)), np.tile([-1.0, 0, 0], (100, 1))
        for kw in ({"use_gpu": False}, {"gpu": gpu}):
            e_dark = sample_irradiance(bake, dark, east, **kw)
            e_lit = sample_irradiance(bake, lit, west, **kw)
            assert e_lit.mean() > 0.05
            assert e_dark.mean() <= 0.01 * e_lit.mean(), (eps, kw.keys(), e_dark.mean() / e_lit.mean())


def test_sampled_irradiance_is_never_negative(gpu, rng):
    from tests.test_sampling import _random_bake, _random_points

    for _ in range(3):
        bake = _random_bake(rng)
        for v in bake.volumes:   # strong ringing: band 2 larger than band 0
            v.sh[:, 4:] = rng.normal(scale=3.0, size=v.sh[:, 4:].shape)
        pts, normals, views = _random_points(rng, 3000)
        for kw in ({"use_gpu": False}, {"gpu": gpu}):
            e = sample_irradiance(bake, pts, normals, view_dirs=views, **kw)
            assert np.isfinite(e).all() and (e >= 0).all() and (e > 0).any()
