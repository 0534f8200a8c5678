"""renderer.sampling's gradient step (GradientStep, gradient_offset, nearest_hit): its defaults are
the renderer's extrapolation; the other steps (bench/sh_gradients.py's variants) are numpy-twin only."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from renderer import sampling
from renderer.sampling import GradientStep, SamplingParams
from tests.test_sampling import _random_bake, _random_points
from tests.test_sh_gradient import _with_gradients


def test_default_step_is_the_renderers(rng):
    step = GradientStep()
    assert (step.hermite, step.clamp, step.reach) == (True, sampling.GRADIENT_CLAMP, None)
    assert SamplingParams().gradient == step
    d, tri = rng.normal(size=(500, 3)), rng.random(500)
    assert np.array_equal(sampling.gradient_offset(d, tri, step, None), d * tri[:, None])
    assert np.array_equal(sampling.gradient_offset(d, tri, GradientStep(hermite=False), None), d)


def test_reach_caps_the_offset_at_reach_nearest_hits(rng):
    d, tri, nearest = rng.normal(size=(500, 3)), rng.random(500), rng.uniform(0.1, 2.0, 500)
    for reach in (0.5, 2.0):
        got = sampling.gradient_offset(d, tri, GradientStep(hermite=False, reach=reach), nearest)
        length = np.linalg.norm(d, axis=1)
        np.testing.assert_allclose(np.linalg.norm(got, axis=1), np.minimum(length, reach * nearest), rtol=1e-12)
        np.testing.assert_allclose(got / np.linalg.norm(got, axis=1, keepdims=True), d / length[:, None], rtol=1e-12)
        damped = sampling.gradient_offset(d, tri, GradientStep(reach=reach), nearest)
        np.testing.assert_allclose(damped, got * tri[:, None], rtol=1e-12)
    assert (np.linalg.norm(d, axis=1) > 0.5 * nearest).any()   # the cap acts on some


def test_nearest_hit_is_the_smallest_interior_mean_depth(rng):
    vol = _random_bake(rng).volumes[0]
    assert vol.depth is not None
    depth = vol.depth.copy()
    depth[:, 0, :, 0] = 1e-3                        # the border copies texels; here made smaller on purpose
    inner = depth[:, 1:-1, 1:-1, 0].reshape(len(depth), -1)
    np.testing.assert_array_equal(sampling.nearest_hit(dataclasses.replace(vol, depth=depth)), inner.min(axis=1))
    with pytest.raises(ValueError, match="depth"):
        sampling.nearest_hit(dataclasses.replace(vol, depth=None))


def test_sampler_takes_the_step_and_only_the_twin_takes_others(rng):
    bake = _with_gradients(_random_bake(rng), rng)
    pts, normals, views = _random_points(rng, 2000)

    def sample(step, b=bake):
        return sampling.sample_irradiance(b, pts, normals, use_gpu=False, params=SamplingParams(gradient=step))
    default = sample(GradientStep())
    # a reach that never binds: min(1, reach r / |d|) = 1, the default bit for bit
    assert np.array_equal(sample(GradientStep(reach=1e12)), default)
    # a reach that always binds (d ~ 0): the probes' own irradiance, as with zero gradients
    zero = dataclasses.replace(bake, volumes=[
        dataclasses.replace(v, sh_gradient=None if v.sh_gradient is None else np.zeros_like(v.sh_gradient))
        for v in bake.volumes])
    np.testing.assert_allclose(sample(GradientStep(reach=1e-12)), sample(GradientStep(), zero), atol=1e-9)
    for other in (GradientStep(clamp=None), GradientStep(hermite=False), GradientStep(reach=0.5)):
        assert not np.allclose(sample(other), default)
        params = SamplingParams(gradient=other)
        with pytest.raises(ValueError, match="gradient step"):
            sampling.sample_irradiance(bake, pts, normals, use_gpu=True, params=params)
        with pytest.raises(ValueError, match="gradient step"):
            sampling.ProbeVolumesGpu(None, bake, params=params)
