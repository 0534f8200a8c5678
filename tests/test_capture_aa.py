"""Edge anti-aliasing of the cube capture (renderer/capture_aa.py) against its numpy reference on
fresh random scenes: the refined atlas is the coarse capture with its edge texels replaced by the
solid-angle mean of the (n R)-capture's texels, for both captures and both ray backends."""

from __future__ import annotations

import numpy as np
import pytest

from renderer.capture import ProbeCapture
from renderer.capture_aa import EdgeRefiner, cube_neighbours, refine_numpy, sub_texels, texel_index
from renderer.ray_capture import RayCapture
from renderer.raycast import EmbreeRayCaster, RayCaster
from renderer.sh import cube_directions, project_cube_numpy, texel_solid_angles
from tests.test_ray_capture import _cache_and_field, random_scene


def test_neighbours_and_sub_texels():
    """Each texel's 4 neighbours are distinct texels adjacent to it (on its face or across an edge),
    the relation is symmetric, sub-texel weights sum to 1 and their directions fall in their texel."""
    r = 8
    nb = cube_neighbours(r)
    dirs = cube_directions(r).reshape(-1, 3)
    assert (nb != np.arange(len(nb))[:, None]).all()
    angle = np.arccos(np.clip(np.einsum("ni,nki->nk", dirs, dirs[nb]), -1, 1))
    assert angle.max() < 2.0 * (2.0 / r)                       # one texel away, at most
    pairs = {(i, int(j)) for i in range(len(nb)) for j in nb[i]}
    assert sum((j, i) in pairs for i, j in pairs) / len(pairs) > 0.99
    sub_dirs, w = sub_texels(r, 3)
    np.testing.assert_allclose(w.sum(axis=-1), 1.0, rtol=1e-12)
    owner = texel_index(sub_dirs.reshape(-1, 3), r).reshape(6 * r * r, 9)
    assert (owner == np.arange(6 * r * r)[:, None]).all()
    # they are the (3 R)-cube's texel centres, weighted by its exact texel solid angles
    fine = cube_directions(3 * r).reshape(6, r, 3, r, 3, 3).transpose(0, 1, 3, 2, 4, 5).reshape(6, r, r, 9, 3)
    np.testing.assert_allclose(sub_dirs, fine, atol=1e-12)
    omega = texel_solid_angles(3 * r).reshape(r, 3, r, 3).transpose(0, 2, 1, 3).reshape(r, r, 9)
    np.testing.assert_allclose(w, np.broadcast_to(omega / omega.sum(axis=-1, keepdims=True), w.shape), rtol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_refined_capture_equals_numpy_reference(gpu, seed):
    """Random scene and probes, a smooth random field: the refined R = 8 atlas equals
    refine_numpy(the R = 8 capture, the R = 24 capture), texel for texel, and its SH the numpy
    projection of that; on edges the refined SH is nearer the fine capture's than the coarse one's."""
    rng = np.random.default_rng(2000 + seed)
    scene = random_scene(rng)
    tris = scene.triangles - scene.bounds.mean(axis=0)
    cache, field, _ = _cache_and_field(scene, tris, rng)
    probes = rng.uniform([-1.4, -1.0, -1.1], [1.4, 1.0, 1.1], (5, 3))
    r, sub, contrast = 8, 3, 0.05
    for caster in (EmbreeRayCaster(tris), RayCaster(gpu, tris)):
        for kind in ("rays", "raster"):
            def make(res, caster=caster, kind=kind):
                if kind == "rays":
                    return RayCapture(gpu, tris, cache, res, len(probes), 8, 40.0, np.zeros(3), caster)
                return ProbeCapture(gpu, tris, cache, res, len(probes), 8, 40.0, np.zeros(3))
            coarse, fine = make(r), RayCapture(gpu, tris, cache, r * sub, len(probes), 8, 40.0, np.zeros(3), caster)
            for cap in (coarse, fine):
                cap.set_cache_radiance(field)
            sh_c, _, _ = coarse.capture(probes)
            atlas_c = coarse.atlas.read_cubes(len(probes))
            sh_f, _, _ = fine.capture(probes)
            atlas_f = fine.atlas.read_cubes(len(probes))
            coarse.edge_refiner = EdgeRefiner(gpu, coarse.surface, caster, r, sub, contrast, coarse.near, 40.0,
                                              np.zeros(3))
            sh_a, _, _ = coarse.capture(probes)
            got = coarse.atlas.read_cubes(len(probes))
            want = refine_numpy(atlas_c, atlas_f, sub, contrast)
            assert coarse.edge_refiner.texels_refined > 0.03 * got[..., 0].size
            close = np.abs(got[..., :3] - want[..., :3]).max(axis=-1) <= 1e-4 * (1.0 + np.abs(want[..., :3]).max())
            assert close.mean() > 0.995, (kind, type(caster).__name__, close.mean())
            np.testing.assert_array_equal(got[..., 3], atlas_c[..., 3])   # distances stay the centre's
            np.testing.assert_allclose(sh_a, project_cube_numpy(got[..., :3]), rtol=2e-4, atol=2e-5)
            err_a = np.linalg.norm(sh_a - sh_f) / np.linalg.norm(sh_f)
            err_c = np.linalg.norm(sh_c - sh_f) / np.linalg.norm(sh_f)
            assert err_a < 0.8 * err_c, (kind, err_a, err_c)
