"""Issue 12's per-bake fixed cost: the shortcuts of the direct light, the lookups and the capture
atlas give what the plain computation gives."""

from __future__ import annotations

import numpy as np

import renderer.bake as bake_module
from renderer.bake import bake_scene
from renderer.lattice import lattice_index, lattice_weights
from renderer.raycast import make_ray_caster
from renderer.settings import BakeSettings
from renderer.transport import build_surface_cache, direct_emitter_irradiance, emitter_visibility, select_emitters
from tests import scenes


def _cornell(gpu):
    scene = scenes.cornell_room(point_light=False)
    origin = scene.bounds.mean(axis=0)
    tris = scene.triangles - origin
    diagonal = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    eps = 2e-5 * diagonal
    caster = make_ray_caster(gpu, tris, "auto")
    cache = build_surface_cache(scene, tris, BakeSettings.from_preset("draft"), diagonal, caster, eps)
    return scene, tris, caster, cache, eps


def test_direct_light_does_not_depend_on_how_the_pairs_are_chunked(gpu):
    """All emitters' (point, emitter) pairs are traced together, `budget_rays` at a time: the
    irradiance is the same bit for bit whether one chunk holds a few pairs or all of them."""
    scene, tris, caster, cache, eps = _cornell(gpu)
    emitters = select_emitters(scene, tris, 64)
    assert emitters.count == 2
    whole, stats = direct_emitter_irradiance(cache, emitters, caster, 32, 7, eps)
    parts, _ = direct_emitter_irradiance(cache, emitters, caster, 32, 7, eps, budget_rays=32 * 4 * 37)
    assert stats["emitter_pairs"] > 1000 and whole.max() > 0
    np.testing.assert_array_equal(whole, parts)


def test_adaptive_visibility_is_the_ratio_estimator_of_its_samples(gpu):
    """samples = 32 traces a first quarter; where those agree the fraction is exactly 0 or 1, elsewhere
    it is the contribution-weighted mean over all 32 shadow rays (computed here ray by ray)."""
    scene, tris, caster, cache, eps = _cornell(gpu)
    emitters = select_emitters(scene, tris, 64)
    points = cache.position + cache.normal * eps
    rows = np.arange(cache.size)
    frac = emitter_visibility(caster, points, cache.normal, emitters, rows, np.zeros(cache.size, np.int64), 32, 7, eps)
    assert np.all((frac >= 0) & (frac <= 1))
    partial = np.flatnonzero((frac > 0) & (frac < 1))
    assert len(partial) > 10     # the blocks shadow part of the floor and walls
    # the plain estimator on those pairs: every sample traced, weights |cos_e| cos_p / d^2
    from renderer.transport import triangle_samples

    bary = triangle_samples(32, np.random.default_rng([7, 32]))
    tri = emitters.triangles[0]
    n_e = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    n_e /= np.linalg.norm(n_e)
    for p in partial[:20]:
        shift = (p * 2654435761 + 7) % 3
        b = np.roll(bary, -shift, axis=1)
        delta = b @ tri - points[p]
        dist = np.linalg.norm(delta, axis=1)
        d = delta / dist[:, None]
        w = np.abs(d @ n_e) / dist ** 2 * np.maximum(d @ cache.normal[p], 0.0)
        hits = caster.trace(np.repeat(points[p][None], 32, axis=0), d, t_min=eps, t_max=dist * (1 - 1e-4) - eps,
                            any_hit=True)
        assert np.isclose(frac[p], (w * ~hits.hit).sum() / w.sum(), rtol=1e-12, atol=1e-15)


def test_lattice_weights_match_the_cell_by_cell_rule(rng):
    """The vectorised weights against the rule written out per point: the lower sub-triangle
    (i,j) (i+1,j) (i,j+1), or the upper (i+1,j+1) (i,j+1) (i+1,j), weights from the fractions."""
    level = rng.integers(0, 9, 400)
    u = rng.uniform(0, 1, 400)
    v = rng.uniform(0, 1, 400) * (1 - u)
    idx, w = lattice_weights(level, u, v)
    for n in range(400):
        k = int(level[n])
        if k == 0:
            assert idx[n].tolist() == [0, 0, 0] and w[n].tolist() == [1.0, 0.0, 0.0]
            continue
        s, t = u[n] * k, v[n] * k
        j = min(int(np.floor(t)), k - 1)
        i = min(int(np.floor(s)), k - 1 - j)
        fs, ft = s - i, t - j
        if fs + ft > 1 and i + j <= k - 2:
            verts, ws = [(i + 1, j + 1), (i, j + 1), (i + 1, j)], [fs + ft - 1, 1 - fs, 1 - ft]
        else:
            verts, ws = [(i, j), (i + 1, j), (i, j + 1)], [1 - fs - ft, fs, ft]
        ws = np.clip(ws, 0, None)
        assert idx[n].tolist() == [lattice_index(k, a, b) for a, b in verts]
        np.testing.assert_allclose(w[n], ws / ws.sum(), rtol=1e-12, atol=1e-15)


def test_the_capture_atlas_holds_the_largest_batch_not_batch_probes(tmp_path, monkeypatch):
    """8 captured probes with batch_probes = 128: the atlas is made for 8 (a 128-probe atlas was
    cleared, read back and projected 16x the texels the bake needs)."""
    made = []
    real = bake_module.make_probe_capture

    def spy(gpu, method, tris, cache, resolution, batch, *args, **kwargs):
        made.append(batch)
        return real(gpu, method, tris, cache, resolution, batch, *args, **kwargs)

    monkeypatch.setattr(bake_module, "make_probe_capture", spy)
    scene = scenes.cornell_room()
    volume = {"name": "v", "min": [-0.6, 0.4, -0.6], "max": [0.6, 1.6, 0.6], "resolution": [2, 2, 2]}
    stats = bake_scene(scene, [volume], tmp_path / "a", preset="draft", settings={"batch_probes": 128})
    assert made == [stats["probe_states"]["valid"] + stats["probe_states"]["relocated"]] and 0 < made[0] <= 8
    small = bake_scene(scene, [volume], tmp_path / "b", preset="draft", settings={"batch_probes": 3})
    assert made[-1] == 3 and small["probe_states"] == stats["probe_states"]
    a, b = np.load(tmp_path / "a" / "probes.npz"), np.load(tmp_path / "b" / "probes.npz")
    # tiles rasterised at other places of the atlas: texel edges move by rounding (1e-4 of the largest SH)
    np.testing.assert_allclose(a["v0_sh"], b["v0_sh"], rtol=0, atol=5e-4 * np.abs(b["v0_sh"]).max())
