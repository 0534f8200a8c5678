"""Edge anti-aliasing of the cube capture (renderer/capture_aa.py) against its numpy reference on
fresh random scenes: the refined atlas is the coarse capture with its edge texels replaced by the
solid-angle mean of the (n R)-capture's texels, for both captures and both ray backends."""

from __future__ import annotations

import numpy as np
import pytest

from renderer.capture import ProbeCapture
from renderer.capture_aa import (
    EdgeHits,
    EdgeRefiner,
    channel_scale,
    corner_index,
    cube_neighbours,
    edge_texels,
    quadrant_weights,
    refine_numpy,
    sub_texels,
    texel_index,
)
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


def test_edge_texels_equal_the_gathered_second_differences():
    """edge_texels (faces padded with their neighbours' borders, sliced) against every texel's 4
    neighbours gathered through cube_neighbours: the same float32 second differences, so the same
    texels at any contrast (here at the differences' quartiles, where half the texels sit near it)."""
    rng = np.random.default_rng(7)
    r = 8
    nb = cube_neighbours(r)
    rgb = (rng.random((3, 6, r, r, 3)) ** 4 * rng.uniform(0.5, 2.0, 3)).astype(np.float32)
    rgb[1, ..., 2] = 0.0   # a dark channel: never an edge
    flat = rgb.reshape(3, -1, 3)
    scale = channel_scale(rgb)
    second = [flat[:, nb[:, k]] + flat[:, nb[:, k + 1]] - 2.0 * flat for k in (0, 2)]
    diff = np.max([np.abs(d) * scale[:, None, :] for d in second], axis=(0, 3)).reshape(3, 6, r, r)
    for contrast in np.quantile(diff, [0.25, 0.5, 0.75]):
        np.testing.assert_array_equal(edge_texels(rgb, nb, float(contrast)), diff > contrast)
        np.testing.assert_array_equal(edge_texels(rgb, nb, float(contrast), scale), diff > contrast)
    assert scale[1, 2] == 0 and edge_texels(rgb, nb, 0.0).any()


def test_corners_and_quadrant_weights():
    """The adaptive pattern's 4 sub-texels are the n x n pattern's corners, and each one's weight is
    the exact solid angle of its quarter of the texel: at even n, the sum of the (n R)-cube's texels
    in that quarter."""
    r = 6
    for sub in (3, 4, 5):
        sub_dirs, _ = sub_texels(r, sub)
        fine = cube_directions(sub * r).reshape(6, r, sub, r, sub, 3)
        last = sub - 1
        for q, (a, b) in enumerate(((0, 0), (0, last), (last, 0), (last, last))):
            np.testing.assert_allclose(sub_dirs[:, :, :, corner_index(sub)[q]], fine[:, :, a, :, b], atol=1e-12)
    row, col = np.divmod(np.arange(r * r), r)
    wq = quadrant_weights(row, col, r).reshape(r, r, 4)
    np.testing.assert_allclose(wq.sum(axis=-1), 1.0, rtol=1e-12)
    _, w4 = sub_texels(r, 4)
    blocks = w4[0].reshape(r, r, 2, 2, 2, 2).sum(axis=(3, 5)).reshape(r, r, 4)   # [sub-row half, sub-col half]
    np.testing.assert_allclose(wq, blocks, rtol=1e-9)
    assert np.ptp(wq) > 1e-3   # not uniform: the quarters nearer the face's centre subtend more


def _edge_scene(seed: int, count: int):
    rng = np.random.default_rng(seed)
    scene = random_scene(rng)
    tris = scene.triangles - scene.bounds.mean(axis=0)
    cache, field, _ = _cache_and_field(scene, tris, rng)
    return tris, cache, field, rng.uniform([-1.4, -1.0, -1.1], [1.4, 1.0, 1.1], (count, 3))


@pytest.mark.parametrize("kind", ["rays", "raster"])
def test_adaptive_refine_against_reference_and_full_pattern(gpu, kind):
    """Adaptive refinement (n = 4, inner contrast 0.25) on an edge-rich random scene: 4 corner rays
    per edge texel and 12 more where they and the centre show a step; the atlas equals
    refine_numpy(..., inner_contrast) texel for texel; the texels that went on equal the full-pattern
    refinement (inner contrast 0) bit for bit, the others mostly lie within the threshold of it, and
    the SH keep most of the refinement's gain."""
    tris, cache, field, probes = _edge_scene(2200, 5)
    r, sub, contrast, inner = 8, 4, 0.05, 0.25
    caster = EmbreeRayCaster(tris)
    coarse = RayCapture(gpu, tris, cache, r, len(probes), 8, 40.0, np.zeros(3), caster) if kind == "rays" else \
        ProbeCapture(gpu, tris, cache, r, len(probes), 8, 40.0, np.zeros(3))
    fine = RayCapture(gpu, tris, cache, r * sub, len(probes), 8, 40.0, np.zeros(3), caster)
    for cap in (coarse, fine):
        cap.set_cache_radiance(field)
    sh_c, _, _ = coarse.capture(probes)
    atlas_c = coarse.atlas.read_cubes(len(probes))
    sh_f, _, _ = fine.capture(probes)
    atlas_f = fine.atlas.read_cubes(len(probes))
    out = {}
    for v in (0.0, inner):
        ref = coarse.edge_refiner = EdgeRefiner(gpu, coarse.surface, caster, r, sub, contrast, coarse.near, 40.0,
                                                np.zeros(3), inner_contrast=v)
        ref.keep_hits = True
        sh, _, _ = coarse.capture(probes)
        out[v] = (sh, coarse.atlas.read_cubes(len(probes)), ref)
    (sh_0, got_0, ref_0), (sh_a, got, ref) = out[0.0], out[inner]
    hits = ref.last_hits
    assert hits is not None and np.array_equal(hits.keys, ref_0.last_hits.keys)
    k = len(hits.keys)
    traced = hits.traced()
    full = traced.all(axis=1)
    assert traced[:, corner_index(sub)].all() and (traced.sum(axis=1)[~full] == 4).all()
    assert ref.texels_refined == k > 0.03 * got[..., 0].size and ref.texels_full == int(full.sum())
    assert 0.1 * k < full.sum() < 0.9 * k, (full.sum(), k)
    assert ref.rays_traced == 4 * k + (sub * sub - 4) * int(full.sum()) < 0.9 * ref_0.rays_traced
    assert ref_0.rays_traced == sub * sub * k and ref_0.texels_full == k and ref_0.last_hits.traced().all()
    # the refiner against its numpy reference
    want = refine_numpy(atlas_c, atlas_f, sub, contrast, inner_contrast=inner)
    close = np.abs(got[..., :3] - want[..., :3]).max(axis=-1) <= 1e-4 * (1.0 + np.abs(want[..., :3]).max())
    assert close.mean() > 0.995, close.mean()
    np.testing.assert_array_equal(got[..., 3], atlas_c[..., 3])   # distances stay the centre's
    # against the full pattern: the same where there was a step, mostly within the threshold elsewhere
    texel = np.unravel_index(hits.keys, got.shape[:4])
    a, b = got[texel][..., :3], got_0[texel][..., :3]
    np.testing.assert_array_equal(a[full], b[full])
    others = ~_mask(got, hits.keys)
    np.testing.assert_array_equal(got[others], got_0[others])   # texels that are no edge: untouched
    off = (np.abs(a - b) * channel_scale(atlas_c[..., :3])[texel[0]]).max(axis=-1)[~full]
    assert off.max() > 0 and np.mean(off <= inner) > 0.95, (np.mean(off <= inner), off.max())
    # most of the full pattern's gain kept (rays, at this low contrast: 0.25% -> 0.41% against 1.67% unrefined)
    err_a, err_0, err_c = (np.linalg.norm(x - sh_f) / np.linalg.norm(sh_f) for x in (sh_a, sh_0, sh_c))
    assert err_a < 2.0 * err_0 and err_a < 0.3 * err_c, (err_a, err_0, err_c)


def _mask(atlas: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """(B, 6, R, R) bool: the texels of `keys` (flat [probe, face, row, column])."""
    m = np.zeros(atlas.shape[:4], bool)
    m.reshape(-1)[keys] = True
    return m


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


@pytest.mark.parametrize("inner", [0.0, 0.25])
@pytest.mark.parametrize("kind", ["rays", "raster"])
def test_kept_sub_texel_hits_are_reshaded_to_the_same_atlas(gpu, kind, inner):
    """A refine that keeps its sub-texel hits, then the same capture with another field given all
    of them, half of them, or none: the same refined atlas each time (bit for bit), the kept
    sub-texels' rays not traced again, and the union kept for the next one. Adaptive (inner > 0):
    a kept texel that traced only its corners traces the rest of its pattern where the new light
    needs it, and the union holds it whole."""
    rng = np.random.default_rng(2100)
    scene = random_scene(rng)
    tris = scene.triangles - scene.bounds.mean(axis=0)
    cache, field, _ = _cache_and_field(scene, tris, rng)
    probes = rng.uniform([-1.4, -1.0, -1.1], [1.4, 1.0, 1.1], (4, 3))
    r, sub = 8, 3
    caster = EmbreeRayCaster(tris)
    cap = RayCapture(gpu, tris, cache, r, len(probes), 8, 40.0, np.zeros(3), caster) if kind == "rays" else \
        ProbeCapture(gpu, tris, cache, r, len(probes), 8, 40.0, np.zeros(3))
    cap.edge_refiner = EdgeRefiner(gpu, cap.surface, caster, r, sub, 0.05, cap.near, 40.0, np.zeros(3),
                                   inner_contrast=inner)
    cap.edge_refiner.keep_hits = True
    cap.set_cache_radiance(field)
    cap.capture(probes)
    kept = cap.edge_refiner.last_hits
    assert kept is not None and len(kept.keys) == cap.edge_refiner.texels_refined > 0
    assert kept.records.shape == (len(kept.keys), sub * sub, 4)
    assert kept.traced().all() == (inner == 0)
    cap.set_cache_radiance(np.roll(field, len(field) // 3, axis=0)[:, ::-1])   # other light: other edges, partly
    cap.edge_refiner.rays_traced = 0
    sh_ref, _, _ = cap.capture(probes)
    want, traced_all = cap.atlas.read_cubes(len(probes)), cap.edge_refiner.rays_traced
    edges_now = cap.edge_refiner.last_hits
    assert traced_all == int(edges_now.traced().sum())
    half = EdgeHits(kept.keys[::2], kept.records[::2])
    for given in (kept, half, EdgeHits(kept.keys[:0], kept.records[:0])):
        cap.edge_refiner.rays_traced = cap.edge_refiner.texels_reused = 0
        sh, _, _ = cap.capture(probes, edge_hits=given)
        np.testing.assert_array_equal(cap.atlas.read_cubes(len(probes)), want)
        np.testing.assert_array_equal(sh, sh_ref)
        found = np.isin(edges_now.keys, given.keys)
        assert cap.edge_refiner.texels_reused == int(found.sum())
        # traced now: the sub-texels this light needs that the given records lack
        had = np.zeros_like(edges_now.traced())
        had[found] = given.traced()[np.searchsorted(given.keys, edges_now.keys[found])]
        assert cap.edge_refiner.rays_traced == int((edges_now.traced() & ~had).sum())
        if inner > 0 and given is kept:   # corners kept, the rest traced now: the upgrade is exercised
            assert 0 < int((edges_now.traced() & ~had)[found].sum())
        union = cap.edge_refiner.last_hits
        assert set(union.keys.tolist()) == set(given.keys.tolist()) | set(edges_now.keys.tolist())
        mine = union.records[np.searchsorted(union.keys, edges_now.keys)]
        t = edges_now.traced()
        np.testing.assert_array_equal(mine[t], edges_now.records[t])          # what this light traced
        np.testing.assert_array_equal(EdgeHits(edges_now.keys, mine).traced(), t | had)   # ... and all it had
        rest = ~np.isin(given.keys, edges_now.keys)
        np.testing.assert_array_equal(union.records[np.searchsorted(union.keys, given.keys[rest])],
                                      given.records[rest])
    assert 0 < int(np.isin(edges_now.keys, kept.keys).sum()) < len(edges_now.keys)   # the field moved edges


def test_edge_hits_select_and_concat():
    keys = np.array([3, 7, 12, 20, 31], np.int64)
    hits = EdgeHits(keys, np.arange(5 * 4 * 4, dtype=np.float32).reshape(5, 4, 4))
    part = hits.select(7, 21)
    np.testing.assert_array_equal(part.keys, [0, 5, 13])
    np.testing.assert_array_equal(part.records, hits.records[1:4])
    whole_keys, parts = EdgeHits.join([hits.select(0, 10), hits.select(10, 40)], [0, 10], 2)
    np.testing.assert_array_equal(whole_keys, keys)
    np.testing.assert_array_equal(np.concatenate(parts), hits.records)
    none_keys, none_parts = EdgeHits.join([], [], 2)
    assert len(none_keys) == 0 and np.concatenate(none_parts).shape == (0, 4, 4)


def test_write_npz_joins_parts_on_disk(tmp_path):
    from renderer.formats import write_npz
    parts = [np.arange(24, dtype=np.float32).reshape(2, 3, 4), np.zeros((0, 3, 4), np.float32),
             np.ones((1, 3, 4), np.float32)]
    write_npz(tmp_path / "a.npz", {"x": parts, "y": np.arange(3)})
    with np.load(tmp_path / "a.npz") as z:
        np.testing.assert_array_equal(z["x"], np.concatenate(parts))
        np.testing.assert_array_equal(z["y"], np.arange(3))
    with pytest.raises(ValueError, match="trailing shape"):
        write_npz(tmp_path / "b.npz", {"x": [np.zeros((1, 3)), np.zeros((1, 4))]})


def test_edge_hits_union():
    a = EdgeHits(np.array([2, 5, 9], np.int64), np.arange(3 * 4 * 4, dtype=np.float32).reshape(3, 4, 4))
    b = EdgeHits(np.array([0, 5, 7, 12], np.int64), -np.arange(1, 4 * 4 * 4 + 1, dtype=np.float32).reshape(4, 4, 4))
    u = a.union(b)
    np.testing.assert_array_equal(u.keys, [0, 2, 5, 7, 9, 12])
    np.testing.assert_array_equal(u.records[[1, 2, 4]], a.records)          # a key in both: a's records
    np.testing.assert_array_equal(u.records[[0, 3, 5]], b.records[[0, 2, 3]])
    d = a.union(EdgeHits(b.keys[[0, 2, 3]], b.records[[0, 2, 3]]), disjoint=True)
    np.testing.assert_array_equal(d.keys, u.keys)
    np.testing.assert_array_equal(d.records, u.records)
    assert a.union(EdgeHits(a.keys[:0], a.records[:0])) is a
