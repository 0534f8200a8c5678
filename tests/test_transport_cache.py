"""The surface cache's layout (issue 16): points spent by area, small triangles sharing cluster
points without leaking across sides or layers, and budgets that bind reported as warnings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.raycast import make_ray_caster
from renderer.scene_types import Light, Material
from renderer.settings import BakeSettings
from renderer.transport import (
    build_surface_cache,
    gather_matrix,
    normal_buckets,
    punctual_irradiance,
    solve_bounces,
)
from tests import scenes

WHITE = Material("white", base_color=np.full(3, 0.6))


def tessellated_quad(origin, u_axis, v_axis, n: int) -> np.ndarray:
    """(2 n^2, 3, 3) triangles of the parallelogram origin + [0,1] u + [0,1] v, n x n cells,
    CCW seen from the side u x v points to."""
    o, u, v = (np.asarray(a, float) for a in (origin, u_axis, v_axis))
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    p00 = o + (i.ravel()[:, None] * u + j.ravel()[:, None] * v) / n
    du, dv = u / n, v / n
    a = np.stack([p00, p00 + du, p00 + du + dv], axis=1)
    b = np.stack([p00, p00 + du + dv, p00 + dv], axis=1)
    return np.concatenate([a, b])


def tessellated_box(lo, hi, n: int) -> np.ndarray:
    """An outward-facing box, each face n x n cells (12 n^2 triangles)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    e = hi - lo
    x, y, z = np.diag(e)
    faces = [(lo + x, y, z), (lo, z, y), (lo + y, z, x), (lo, x, z), (lo + z, x, y), (lo, y, x)]
    return np.concatenate([tessellated_quad(o, u, v, n) for o, u, v in faces])


def _room(with_small: bool):
    """A closed 3 m room (12 large inward triangles first), a point light under the ceiling,
    and optionally a finely tessellated 0.4 m block in a floor corner (4,800 tiny triangles)."""
    room = scenes.box_triangles([-1.5, 0, -1.5], [1.5, 3, 1.5], inward=True)
    parts = [(room, WHITE)]
    if with_small:
        parts.append((tessellated_box([1.0, 0.0, 1.0], [1.4, 0.4, 1.4], 20), WHITE))
    light = Light("point", color=np.ones(3), intensity=10.0, position=np.array([0.0, 2.7, 0.0]))
    return scenes.make_scene(parts, lights=[light])


def _transport(scene, settings: BakeSettings, gpu):
    """Cache radiance (direct point light + bounces), the way bake.py computes it."""
    bounds = scene.bounds
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    eps = 2e-5 * diagonal
    cache = build_surface_cache(scene, scene.triangles, settings, diagonal)
    caster = make_ray_caster(gpu, scene.triangles, settings.ray_backend)
    e = punctual_irradiance(cache.position, cache.normal, scene.lights, np.zeros(3), caster, eps)
    transfer, miss, _ = gather_matrix(cache, caster, settings.gather_rays, np.random.default_rng(3), eps)
    source = cache.albedo / np.pi * e
    cache.radiance, _ = solve_bounces(source, cache.albedo, transfer, settings.bounce_tolerance, 200)
    return cache


def _values_on(cache, tri, u, v):
    idx, w = cache.lookup(tri, np.zeros(len(tri), bool), u, v)
    return (cache.radiance[idx] * w[..., None]).sum(axis=1)


def test_many_tiny_triangles_do_not_coarsen_the_large_ones(gpu):
    """4,800 tiny triangles against a 1,000-point cap: they share a few cluster points, the
    large walls keep the spacing asked for, and their cache values stay within tolerance of the
    same room without the block (compared away from the block, whose shadow and bounce differ)."""
    s = BakeSettings.from_preset("draft", {"cache_density": 12.0, "cache_max_points": 1000})
    with_small, without = _room(True), _room(False)
    assert with_small.triangle_count > s.cache_max_points
    a = _transport(with_small, s, gpu)
    b = _transport(without, s, gpu)
    assert not a.stats["warnings"] and a.size <= s.cache_max_points
    assert a.stats["cluster_points"] < 60 and a.stats["clustered_sides"] == 4800
    # the large triangles' lattices are the same as without the block
    np.testing.assert_array_equal(a.tri_level[:12], b.tri_level[:12])
    assert a.spacing == pytest.approx(b.spacing) and a.tri_level[:12].min() >= 5
    rng = np.random.default_rng(0)
    tri = rng.integers(0, 12, 4000)
    r1, r2 = rng.uniform(size=(2, 4000))
    u, v = np.where(r1 + r2 > 1, 1 - r1, r1), np.where(r1 + r2 > 1, 1 - r2, r2)
    p = np.einsum("nk,nkj->nj", np.stack([1 - u - v, u, v], axis=1), with_small.triangles[tri])
    far = np.linalg.norm(p - np.array([1.2, 0.2, 1.2]), axis=1) > 1.2
    va, vb = _values_on(a, tri[far], u[far], v[far]), _values_on(b, tri[far], u[far], v[far])
    rel = np.abs(va - vb).mean(axis=1) / vb.mean()
    assert far.sum() > 2000
    assert rel.mean() < 0.01 and np.percentile(rel, 95) < 0.03, (rel.mean(), np.percentile(rel, 95))


def test_clusters_never_join_two_sides_or_opposite_or_separate_layers():
    """A double-sided tessellated sheet: its two sides never share a point. Two sheets 2 mm apart
    facing each other, and two same-facing sheets 10 cm apart, get separate points."""
    sheet = tessellated_quad([0, 0, 0], [1, 0, 0], [0, 0, -1], 16)           # faces +Y
    facing = tessellated_quad([0, 0.002, 0], [0, 0, -1], [1, 0, 0], 16)      # faces -Y, 2 mm above
    below = tessellated_quad([0, -0.1, 0], [1, 0, 0], [0, 0, -1], 16)        # faces +Y, 10 cm below
    two = Material("two", base_color=np.full(3, 0.5), double_sided=True)
    scene = scenes.make_scene([(sheet, two), (facing, WHITE), (below, WHITE)])
    s = BakeSettings.from_preset("default", {"cache_density": 4.0})          # spacing ~0.4 m
    diagonal = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    cache = build_surface_cache(scene, scene.triangles, s, diagonal)
    n = len(sheet)
    assert (cache.tri_level == 0).all() and cache.stats["cluster_points"] < len(scene.triangles)
    front, back = set(cache.tri_base[:n, 0]), set(cache.tri_base[:n, 1])
    other = set(cache.tri_base[n:2 * n, 0])
    layer = set(cache.tri_base[2 * n:, 0])
    assert min(front | back | other | layer) >= 0
    assert not front & back and not front & other and not back & layer and not front & layer
    # each point's normal is its members' side: +Y for the sheet's front and the lower layer
    assert (cache.normal[list(front | layer), 1] > 0.99).all()
    assert (cache.normal[list(back | other), 1] < -0.99).all()


def test_normal_buckets_separate_opposite_normals(rng):
    n = rng.normal(size=(5000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert (normal_buckets(n) != normal_buckets(-n)).all()


def _capture_cubes(gpu, tris, cache, values, probes, res=16):
    """Render the capture of `probes` with cache values (M,) and return the cubes' first channel
    per probe, flattened (P, 6 res^2), with the texel directions (6 res^2, 3)."""
    from renderer.capture import ProbeCapture
    from renderer.sh import cube_directions

    capture = ProbeCapture(gpu, tris, cache, res, len(probes), 8, 20.0, np.zeros(3))
    capture.set_cache_radiance(np.repeat(values[:, None], 3, axis=1))
    capture.render(probes)
    cubes = capture.atlas.read_cubes(len(probes))
    return cubes[..., 0].reshape(len(probes), -1), cube_directions(res).reshape(-1, 3)


def test_clustered_lookups_on_the_gpu_match_numpy(gpu, rng):
    """Capture texels of a scene with clustered triangles show the value numpy's lookup gives
    for the surface a ray through the texel centre hits (the GLSL twin of SurfaceCache.lookup)."""
    from renderer.raycast import RayCaster

    room = scenes.box_triangles([-1.5, 0, -1.5], [1.5, 3, 1.5], inward=True)
    block = tessellated_box([-0.3, 0.0, -0.3], [0.3, 0.6, 0.3], 12)
    scene = scenes.make_scene([(room, WHITE), (block, WHITE)])
    tris = scene.triangles
    s = BakeSettings.from_preset("draft", {"cache_density": 16.0})
    cache = build_surface_cache(scene, tris, s, diagonal=float(np.linalg.norm(scene.bounds[1] - scene.bounds[0])))
    assert cache.stats["clustered_sides"] == len(block)
    values = rng.uniform(1.0, 2.0, cache.size)
    probes = np.array([[0.9, 1.0, 0.8], [-1.0, 0.4, 0.2]])
    cubes, dirs = _capture_cubes(gpu, tris, cache, values, probes)
    caster = RayCaster(gpu, tris)
    agree = []
    for p, got in zip(probes, cubes, strict=True):
        hits = caster.trace(np.repeat(p[None], len(dirs), axis=0), dirs, t_min=1e-6)
        idx, w = cache.lookup(hits.triangle, hits.back, hits.u, hits.v)
        expect = np.where(hits.hit, (values[idx] * w).sum(axis=1), 0.0)
        interior = hits.hit & (np.minimum(np.minimum(hits.u, hits.v), 1 - hits.u - hits.v) > 0.02)
        agree.append((np.abs(got - expect) < 1e-3)[interior | ~hits.hit])
    agree = np.concatenate(agree)
    assert agree.mean() > 0.99, agree.mean()


def _bake(tmp_path, scene, settings, name="out"):
    out = tmp_path / name
    stats = bake_scene(scene, [{"min": [-0.8, 0.3, -0.8], "max": [0.8, 1.7, 0.8], "resolution": [2, 2, 2]}],
                       out, preset="draft", settings=settings)
    return stats, json.loads((out / "stats.json").read_text()), json.loads((out / "manifest.json").read_text())


def test_a_binding_budget_is_a_warning_in_stats_and_manifest(tmp_path):
    """cache_max_points too small for the density asked: stats.json, the manifest and the CLI's
    lines say so, naming the setting; a bake whose budgets do not bind has no warnings."""
    from service.cli import warning_lines

    scene = scenes.cornell_room()
    stats, on_disk, manifest = _bake(tmp_path, scene, {"cache_density": 200.0, "cache_max_points": 1000})
    names = [w["setting"] for w in on_disk["warnings"]]
    assert "cache_max_points" in names
    w = on_disk["warnings"][names.index("cache_max_points")]
    assert w["needed"] > 1000 and "raise cache_max_points" in w["message"]
    assert on_disk["surface_cache"]["points"] <= 1000
    assert on_disk["surface_cache"]["spacing"] > on_disk["surface_cache"]["spacing_requested"]
    assert manifest["warnings"] == on_disk["warnings"]
    assert any("cache_max_points" in line for line in warning_lines(on_disk))
    assert on_disk["peak_rss_bytes"] > 0
    _, quiet, manifest = _bake(tmp_path, scene, {}, "quiet")
    assert quiet["warnings"] == [] and manifest["warnings"] == []


def test_bounce_and_emitter_budgets_warn(tmp_path):
    """max_bounces reached before the tolerance, and emitters beyond analytic_emitters_max."""
    scene = scenes.furnace_box(albedo=0.9)
    _, stats, _ = _bake(tmp_path, scene, {"max_bounces": 2})
    assert "max_bounces" in [w["setting"] for w in stats["warnings"]]
    _, stats, _ = _bake(tmp_path, scenes.cornell_room(point_light=False), {"analytic_emitters_max": 1}, "em")
    em = [w for w in stats["warnings"] if w["setting"] == "analytic_emitters_max"]
    assert em and "gathered" in em[0]["message"]


def test_new_settings_have_bounds():
    for key, bad in (("cache_max_points", 10), ("cache_max_level", 0), ("cache_density", -1.0),
                     ("analytic_emitters_max", 0), ("shadow_ray_budget", 5)):
        with pytest.raises(ValueError, match=key):
            BakeSettings.from_preset("default", {key: bad})


def test_cut_lookups_on_the_gpu_match_numpy(gpu, rng, monkeypatch):
    """With lattice cuts (blocks on the floor and against a wall cut the floor's and the wall's
    cells), capture texels show what numpy's position-aware lookup gives for the surface a ray
    through the texel centre hits. (Without the refinement of cut triangles, whose finer
    lattices leave fewer texels to the cuts' fallbacks: this checks the lookups, not the layout.)"""
    from renderer.raycast import RayCaster

    room = scenes.box_triangles([-1.5, 0, -1.5], [1.5, 3, 1.5], inward=True)
    blocks = [scenes.box_triangles([-0.3, 0.0, -0.3], [0.3, 0.6, 0.3]),
              scenes.box_triangles([0.9, 0.0, -0.5], [1.5, 1.2, 0.4])]
    scene = scenes.make_scene([(room, WHITE)] + [(b, WHITE) for b in blocks])
    tris = scene.triangles
    caster = RayCaster(gpu, tris)
    s = BakeSettings.from_preset("draft", {"cache_density": 16.0, "cache_refine_rounds": 0})
    cache = build_surface_cache(scene, tris, s, float(np.linalg.norm(scene.bounds[1] - scene.bounds[0])),
                                caster, 1e-5)
    assert cache.stats["cut_cells"] > 0
    values = rng.uniform(1.0, 2.0, cache.size)
    probes = np.array([[0.6, 0.3, 0.8], [-1.0, 0.4, 0.2]])
    cubes, dirs = _capture_cubes(gpu, tris, cache, values, probes)
    agree, moved = [], []
    for p, got in zip(probes, cubes, strict=True):
        hits = caster.trace(np.repeat(p[None], len(dirs), axis=0), dirs, t_min=1e-6)
        where = p[None] + dirs * hits.t[:, None]
        idx, w = cache.lookup(hits.triangle, hits.back, hits.u, hits.v, where)
        idx0, w0 = cache.lookup(hits.triangle, hits.back, hits.u, hits.v)
        expect = np.where(hits.hit, (values[idx] * w).sum(axis=1), 0.0)
        plain = np.where(hits.hit, (values[idx0] * w0).sum(axis=1), 0.0)
        interior = hits.hit & (np.minimum(np.minimum(hits.u, hits.v), 1 - hits.u - hits.v) > 0.02)
        agree.append((np.abs(got - expect) < 1e-3)[interior | ~hits.hit])
        moved.append(np.abs(expect - plain)[interior] > 1e-3)
    agree = np.concatenate(agree)
    assert agree.mean() > 0.99, agree.mean()
    assert np.concatenate(moved).mean() > 0.01     # the cuts changed what some texels show


def test_two_pass_gather_keeps_visible_rows_and_stops_early_on_buried_points(gpu, monkeypatch):
    """A block sunk into a floor buries the floor's lattice points under it. The two-pass gather
    (every 4th ray first, buried points stop there) gives the visible points the same rows as one
    pass over all rays, marks the buried ones invalid in both, and traces fewer rays."""
    import renderer.transport as T

    room = scenes.box_triangles([-1.5, 0, -1.5], [1.5, 3, 1.5], inward=True)
    block = scenes.box_triangles([-1.0, -0.5, -1.0], [0.6, 0.8, 0.6])     # its bottom half under the floor
    light = Light("point", color=np.ones(3), intensity=10.0, position=np.array([0.0, 2.7, 0.0]))
    scene = scenes.make_scene([(room, WHITE), (block, WHITE)], lights=[light])
    s = BakeSettings.from_preset("draft", {"cache_density": 16.0})
    diagonal = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    caster = make_ray_caster(gpu, scene.triangles, "embree")
    two = build_surface_cache(scene, scene.triangles, s, diagonal)
    one = build_surface_cache(scene, scene.triangles, s, diagonal)
    t2, miss2, rays2 = gather_matrix(two, caster, 64, np.random.default_rng(5), 1e-4)
    monkeypatch.setattr(T, "_EARLY_STRIDE", 1)                           # every ray in the first pass
    t1, miss1, rays1 = gather_matrix(one, caster, 64, np.random.default_rng(5), 1e-4)
    assert rays1 == 64 * one.size and rays2 < rays1
    buried = one.valid == 0
    assert buried.sum() > 20 and (two.valid[~buried] == 1).mean() > 0.99
    visible = np.nonzero(~buried & (two.valid == 1))[0]
    diff = abs(t2[visible] - t1[visible]).max()
    assert diff < 1e-6, diff
    np.testing.assert_allclose(miss2[visible], miss1[visible])
    # the buried points the first pass found keep that pass's rays only (rows of 16 rays' weights)
    assert (two.valid[buried] == 0).all()


def test_buried_points_take_their_visible_neighbours_light(gpu):
    """A block sunk into a floor buries the floor's lattice points under it. `buried_dilation` is
    the identity on visible points and gives each buried one a mean of visible points of its own
    lattice (rows sum to 1, only visible columns); the gather's columns of buried points are
    replaced so (no gathered light reads a point inside geometry), and a lookup whose three
    points are buried reads its neighbours' value, not the dark one."""
    from renderer.transport import buried_dilation

    room = scenes.box_triangles([-1.5, 0, -1.5], [1.5, 3, 1.5], inward=True)
    block = scenes.box_triangles([-1.0, -0.5, -1.0], [0.6, 0.8, 0.6])
    light = Light("point", color=np.ones(3), intensity=10.0, position=np.array([0.0, 2.7, 0.0]))
    scene = scenes.make_scene([(room, WHITE), (block, WHITE)], lights=[light])
    s = BakeSettings.from_preset("draft", {"cache_density": 16.0})
    diagonal = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    caster = make_ray_caster(gpu, scene.triangles, "embree")
    cache = build_surface_cache(scene, scene.triangles, s, diagonal)
    transfer, _, _ = gather_matrix(cache, caster, 64, np.random.default_rng(5), 1e-4)
    p = buried_dilation(cache)
    assert (p != cache.dilation).nnz == 0
    valid = cache.valid > 0
    buried = np.flatnonzero(~valid)
    assert len(buried) > 20
    np.testing.assert_array_equal(p[valid][:, valid].toarray(), np.eye(int(valid.sum())))
    taken = np.asarray(p[buried][:, valid].sum(axis=1)).ravel()
    kept = np.asarray(p[buried][:, ~valid].sum(axis=1)).ravel()
    # each buried point either has visible lattice neighbours somewhere on its side (row over them)
    # or none (an all-buried side, e.g. the block's bottom inside the floor slab: its own row)
    assert np.all(np.isclose(taken, 1.0) & np.isclose(kept, 0.0) | np.isclose(taken, 0.0) & np.isclose(kept, 1.0))
    floor_tris = np.flatnonzero(np.all(np.abs(scene.triangles[:, :, 1]) < 1e-9, axis=1)
                                & (scene.face_normals[:, 1] > 0.5))
    on_floor = np.isin(cache.triangle[buried], floor_tris)
    assert on_floor.sum() > 10 and np.isclose(taken[on_floor], 1.0).all()   # the floor under the block
    # rows of visible points read no buried point: light they gather comes from visible surfaces
    visible_rows = transfer[np.flatnonzero(valid)]
    assert abs(visible_rows[:, taken_cols := buried[np.isclose(taken, 1.0)]]).sum() == 0, taken_cols.size
    # a lookup into an all-buried floor cell reads the visible floor's value (here 1 everywhere visible)
    values = np.where(valid, 1.0, 0.0)[:, None]
    dilated = p @ values
    rng = np.random.default_rng(1)
    tri = rng.choice(floor_tris, 4000)
    u, v = rng.uniform(size=(2, 4000))
    u, v = np.where(u + v > 1, 1 - u, u), np.where(u + v > 1, 1 - v, v)
    idx, w = cache.lookup(tri, np.zeros(len(tri), bool), u, v)
    sealed = (cache.valid[idx] == 0).all(axis=1)
    assert sealed.sum() > 20
    np.testing.assert_allclose((dilated[idx[sealed], 0] * w[sealed]).sum(axis=1), 1.0)


def _corridor_cache(gpu, rounds: int, monkeypatch):
    """A 3 m room whose floor (two large triangles, lattice step ~0.43 m) runs under the two walls
    of a corridor 0.3 m wide: the floor's cells across the corridor have vertices on both sides of
    it and none inside."""
    import renderer.transport as T
    room = scenes.box_triangles([-1.5, 0, -1.5], [1.5, 3, 1.5], inward=True)
    walls = []
    for x, facing in ((-0.15, 1.0), (0.15, -1.0)):      # one-sided walls facing into the corridor
        quad = scenes.quad_triangles(np.array([[x, 0, -1.5], [x, 1.5, -1.5], [x, 1.5, 1.5], [x, 0, 1.5]]))
        n = np.cross(quad[0, 1] - quad[0, 0], quad[0, 2] - quad[0, 0])
        walls.append(quad if n[0] * facing > 0 else quad[:, ::-1])
    scene = scenes.make_scene([(room, WHITE)] + [(w, WHITE) for w in walls])
    caster = make_ray_caster(gpu, scene.triangles, "auto")
    s = BakeSettings.from_preset("draft", {"cache_density": 8.0, "cache_refine_rounds": rounds})
    diagonal = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    return T, scene, build_surface_cache(scene, scene.triangles, s, diagonal, caster, 1e-5)


def test_cut_pieces_without_a_vertex_get_a_finer_lattice(gpu, monkeypatch):
    """Sponza's sealed gallery read the courtyard's light through vault triangles whose lattice
    had no vertex between the gallery's wall and the ceiling they pierce (the lookup's fallback
    took the vertices across the wall). In a floor cell across a corridor narrower than the
    lattice step, every vertex lies behind one of its walls: the triangle is found
    (`orphan_cut_triangles`) and refined until lookups in the corridor read corridor vertices only."""
    floor_rows = slice(0, 12)
    T, scene, coarse = _corridor_cache(gpu, 0, monkeypatch)
    floor = np.nonzero(np.isclose(scene.triangles[:12, :, 1], 0.0).all(axis=1))[0]
    assert len(floor) == 2 and T.orphan_cut_triangles(coarse)[floor].any()
    T, _, fine = _corridor_cache(gpu, 3, monkeypatch)
    assert fine.stats["refined_triangles"] >= 1 and fine.stats["orphan_triangles"] == 0
    assert (fine.tri_level[floor_rows][floor] > coarse.tri_level[floor_rows][floor]).all()
    rng = np.random.default_rng(4)
    x, z = rng.uniform(-0.12, 0.12, 400), rng.uniform(-1.4, 1.4, 400)
    points = np.stack([x, np.zeros(400), z], axis=1)

    def corridor_share(cache):
        shares = []
        for t in floor:
            a, b, c = scene.triangles[t]
            m = np.linalg.lstsq(np.stack([b - a, c - a], axis=1)[[0, 2]], (points - a)[:, [0, 2]].T, rcond=None)[0]
            u, v = m
            inside = (u >= 0) & (v >= 0) & (u + v <= 1)
            idx, w = cache.lookup(np.full(inside.sum(), t), np.zeros(inside.sum(), bool), u[inside], v[inside],
                                  points[inside])
            between = np.abs(cache.position[idx][..., 0]) < 0.15
            shares.append((w * between).sum(axis=1))
        return np.concatenate(shares)
    assert corridor_share(coarse).min() < 0.5          # the coarse lattice read vertices behind the walls
    assert corridor_share(fine).min() > 0.999, corridor_share(fine).min()


def test_cluster_members_count_by_how_open_they_are(gpu):
    """A finely tessellated platform (clustered) half under a slab 1 cm above it: the members in
    that crevice, which no probe sees, weigh far less in their clusters than the open ones (Sponza's
    clusters of mouldings averaged their crevices at full area and were 5% too dark)."""
    room = scenes.box_triangles([-1.5, 0, -1.5], [1.5, 3, 1.5], inward=True)
    platform = tessellated_quad([-0.5, 0.2, 0.5], [1, 0, 0], [0, 0, -1], 16)          # faces +Y
    edge = 0.15   # the slab's edge, inside a cluster cell (cells are counted from the scene's centre)
    slab = scenes.quad_triangles(np.array([[-0.5, 0.21, -0.5], [edge, 0.21, -0.5], [edge, 0.21, 0.5],
                                           [-0.5, 0.21, 0.5]]))
    if np.cross(slab[0, 1] - slab[0, 0], slab[0, 2] - slab[0, 0])[1] > 0:
        slab = slab[:, ::-1]                                                               # faces -Y
    scene = scenes.make_scene([(room, WHITE), (platform, WHITE), (slab, WHITE)])
    caster = make_ray_caster(gpu, scene.triangles, "auto")
    s = BakeSettings.from_preset("draft", {"cache_density": 16.0})
    diagonal = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    cache = build_surface_cache(scene, scene.triangles, s, diagonal, caster, 1e-5)
    mem = cache.members
    assert mem is not None
    on_platform = (mem.triangle >= 12) & (mem.triangle < 12 + len(platform))
    weight = mem.area / scene.triangle_areas[mem.triangle]
    under = on_platform & (mem.position[:, 0] < edge - 0.02)
    open_ = on_platform & (mem.position[:, 0] > edge + 0.02)
    assert under.sum() > 100 and open_.sum() > 100
    assert weight[under].mean() < 0.3 * weight[open_].mean(), (weight[under].mean(), weight[open_].mean())
    # clusters straddling the slab's edge hold both kinds
    both = np.intersect1d(mem.point[under], mem.point[open_])
    assert len(both) > 0


def test_cache_spacing_follows_the_probes_region_not_a_far_ground(tmp_path):
    """The window room's 30 m ground made the cache spacing 42 m / 64 = 0.66 m, six points
    across the room the probes see (bench.sky: 1.7% bounced probe error under a constant sky,
    0.97% at the room's spacing). The spacing comes from the volumes' box grown by half its largest
    extent, clipped to the scene: the room, 0.15 m; a volume over the whole scene keeps the
    scene's spacing; the ground's capped lattice is no coarser than the scene spacing: no warning."""
    from renderer.bake import probe_focus_diagonal
    from renderer.volumes import parse_volumes

    scene = scenes.window_room(ground=True)
    bounds = scene.bounds
    diagonal = float(np.linalg.norm(bounds[1] - bounds[0]))
    room = [{"min": [0.35, 0.35, 0.35], "max": [3.65, 2.65, 3.65], "resolution": [2, 2, 2]}]
    focus = probe_focus_diagonal(parse_volumes(room, bounds), bounds)
    lo, hi = np.array([-1.3, -0.02, -1.3]), np.array([5.3, 3.0, 5.3])
    assert focus == pytest.approx(float(np.linalg.norm(hi - lo)))
    whole = [{"min": bounds[0].tolist(), "max": bounds[1].tolist(), "resolution": [2, 2, 2]}]
    assert probe_focus_diagonal(parse_volumes(whole, bounds), bounds) == pytest.approx(diagonal)
    flat = [{"min": [0.35, 0.5, 0.35], "max": [3.65, 0.5001, 3.65], "resolution": [2, 2, 2]}]   # a floor-level sheet
    flat_hi = np.array([5.3, 0.5001 + 1.65, 5.3])   # grown by half its largest extent on every axis
    flat_diagonal = probe_focus_diagonal(parse_volumes(flat, bounds), bounds)
    assert flat_diagonal == pytest.approx(float(np.linalg.norm(flat_hi - lo)))
    stats = bake_scene(scene, room, tmp_path / "a", preset="draft",
                       settings={"environment": {"color": [1.0, 1.0, 1.0]}})
    assert stats["surface_cache"]["spacing"] == pytest.approx(focus / BakeSettings.from_preset("draft").cache_density)
    assert not [w for w in stats["warnings"] if w.get("setting") == "cache_max_level"]
    s = BakeSettings.from_preset("draft")
    tris = scene.triangles - (bounds[0] + bounds[1]) / 2
    old = build_surface_cache(scene, tris, s, diagonal)
    new = build_surface_cache(scene, tris, s, diagonal, focus_diagonal=focus)
    assert new.spacing == pytest.approx(old.spacing * focus / diagonal)
    room_points = lambda c: int((np.abs(c.position[:, 1] + (bounds[0][1] + bounds[1][1]) / 2) > 0.01).sum())  # noqa: E731
    assert room_points(new) > 5 * room_points(old)   # the room (0.15 m vs 0.66 m at default); the ground capped


def _lamp_room():
    """A 4 x 3 x 4 m room, a 0.75 m square lamp 1 cm thick under the ceiling's centre (open at
    the top, as cornellbox_vinc3r's): its sides' edges lie on the ceiling's lattice lines at
    levels that are multiples of 32 (0.375 = -2 + 13/32 x 4)."""
    room = scenes.box_triangles([-2, 0, -2], [2, 3, 2], inward=True)
    lamp = scenes.box_triangles([-0.375, 2.99, -0.375], [0.375, 3.0, 0.375])
    lamp = lamp[np.cross(lamp[:, 1] - lamp[:, 0], lamp[:, 2] - lamp[:, 0])[:, 1] < 1e-9]   # no top face
    scene = scenes.make_scene([(room, WHITE), (lamp, Material("lamp", base_color=np.ones(3), emissive=np.ones(3)))])
    ceiling = np.nonzero((scene.face_normals[:, 1] < -0.99) & (scene.triangles[:, :, 1].min(axis=1) > 2.999)
                         & (scene.material_index == 0))[0]
    return scene, ceiling


def test_a_lattice_point_beside_a_thin_lamp_keeps_its_cells_mean(gpu):
    """Issue 16: at lattice levels 32 and 64 the ceiling's points lay 1.5 mm beside the lamp's
    1 cm sides, where the irradiance is ~100x its cells' mean; as a point sample it made the
    ceiling's direct light 5.6x the truth at level 32 (0.14x at level 31: no point near the
    sides), and cornellbox_vinc3r's probes 7% too bright once the refinement doubled its
    ceiling's level. The interpolated direct light integrated over the ceiling must match the
    exact integral (Lambert polygon terms at 200k points: nothing shadows a convex lamp's light
    on the ceiling) at any level."""
    from renderer.sh import lambert_polygon_irradiance
    from renderer.transport import direct_emitter_irradiance, select_emitters

    scene, ceiling = _lamp_room()
    diagonal = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    eps = 2e-5 * diagonal
    caster = make_ray_caster(gpu, scene.triangles, "auto")
    rng = np.random.default_rng(0)
    tri = np.repeat(ceiling, 100_000)
    r1, r2 = rng.uniform(size=(2, len(tri)))
    u, v = np.where(r1 + r2 > 1, 1 - r1, r1), np.where(r1 + r2 > 1, 1 - r2, r2)
    p = np.einsum("nk,nkj->nj", np.stack([1 - u - v, u, v], axis=1), scene.triangles[tri])
    emitters = select_emitters(scene, scene.triangles, 64)
    truth = np.zeros(len(p))
    for t in emitters.triangles:
        front = (p - t[0]) @ np.cross(t[1] - t[0], t[2] - t[0]) > 0
        down = np.tile([0.0, -1.0, 0.0], (int(front.sum()), 1))
        truth[front] += lambert_polygon_irradiance(t[None] - p[front, None], down)
    means = {}
    for level in (31, 32, 64):
        s = BakeSettings.from_preset("draft", {"cache_density": 128.0, "cache_max_level": level})
        cache = build_surface_cache(scene, scene.triangles, s, diagonal, caster, eps)
        assert (cache.tri_level[ceiling] == level).all()
        e, stats = direct_emitter_irradiance(cache, emitters, caster, s.emitter_shadow_samples, s.seed, eps)
        assert stats["emitter_footprint_pairs"] > 0
        idx, w = cache.lookup_plain(tri, np.zeros(len(tri), bool), u, v, p + [0.0, -1e-4, 0.0])
        means[level] = float((e[idx, 0] * w).sum(axis=1).mean() / truth.mean())
    assert all(0.9 < r < 1.1 for r in means.values()), means
    assert max(means.values()) - min(means.values()) < 0.05, means


def _strip_by_floor(height: float = 0.03):
    """A 2 m square floor (two triangles, facing up) and a 2 m long strip `height` tall standing
    1 mm past the floor's z = 0 edge, facing it: issue 12's Sponza wall under a lit 2 cm chamfer,
    made small. Returns the scene and the strip's triangle indices."""
    floor = scenes.quad_triangles(np.array([[0, 0, 0], [0, 0, 2], [2, 0, 2], [2, 0, 0]], float))
    z = -1e-3
    strip = scenes.quad_triangles(np.array([[0, 0, z], [2, 0, z], [2, height, z], [0, height, z]], float))
    scene = scenes.make_scene([(floor, WHITE), (strip, WHITE)])
    return scene, np.flatnonzero(scene.material_index == 1)


@pytest.mark.parametrize("height", [0.03, 0.1])
def test_gathered_light_keeps_its_integral_beside_a_thin_lit_strip(gpu, height):
    """Issue 12: a lattice point on a triangle's edge, a few mm from a thin bright strip, sees the
    strip over half its hemisphere while its cells see it over a few percent; as a point sample
    its gathered light stood for its cells (Sponza's brightest probe, 5 cm from such a wall: its
    second bounce 10% too bright; here 2.1x at 3 cm, 1.14x at 10 cm); footprint rays paired in
    order with the cosine set (the grazing ones from next to the point) still erred by 5-10% (here
    0.90x at 3 cm), and a support of the shrunk cells alone left out the edges' margin. The
    gathered light of a strip of radiance 1, interpolated over the floor, must keep the exact
    integral (Lambert polygon terms at 40k floor points; nothing else is lit or in the way)."""
    from renderer.sh import lambert_polygon_irradiance

    scene, strip = _strip_by_floor(height)
    s = BakeSettings.from_preset("draft", {"cache_density": 16.0})
    diagonal = float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    eps = 2e-5 * diagonal
    caster = make_ray_caster(gpu, scene.triangles, "embree")
    cache = build_surface_cache(scene, scene.triangles, s, diagonal, caster, eps)
    floor = np.flatnonzero(scene.material_index == 0)
    assert (cache.tri_level[floor] >= 8).all()
    transfer, _, _ = gather_matrix(cache, caster, 256, np.random.default_rng(7), eps)
    gathered = np.asarray(transfer @ np.isin(cache.triangle, strip).astype(np.float32)[:, None], np.float64)[:, 0]
    rng = np.random.default_rng(11)
    n = 40_000
    tri = rng.choice(floor, n)
    r1, r2 = rng.uniform(size=(2, n))
    u, v = np.where(r1 + r2 > 1, 1 - r1, r1), np.where(r1 + r2 > 1, 1 - r2, r2)
    p = np.einsum("nk,nkj->nj", np.stack([1 - u - v, u, v], axis=1), scene.triangles[tri])
    idx, w = cache.lookup(tri, np.zeros(n, bool), u, v, p)
    ours = (gathered[idx] * w).sum(axis=1)
    up = np.tile([0.0, 1.0, 0.0], (n, 1))
    truth = sum(lambert_polygon_irradiance(scene.triangles[t][None] - p[:, None], up) for t in strip) / np.pi
    ratio = float(ours.mean() / truth.mean())
    assert 0.92 < ratio < 1.08, ratio
