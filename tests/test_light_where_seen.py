"""Sampling never invents light (issue: what a player sees): the outside of a closed, lit room
stays dark, a receiver right behind a zero-thickness wall stays dark, sampled irradiance is never
negative; numpy twin and GLSL alike, on real bakes of procedural scenes."""

from __future__ import annotations

import json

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


def test_dering_window_makes_irradiance_non_negative(rng):
    from renderer.sh import LAMBERT, dering_irradiance, fibonacci_sphere, laplacian_window, sh_basis

    sh = rng.normal(size=(500, 9, 3))
    sh[:, 0] = np.abs(sh[:, 0]) + 0.3
    sh[:50, 1:] *= 0.01                      # barely directional: already non-negative, left alone
    windowed, lam = dering_irradiance(sh)
    y = sh_basis(fibonacci_sphere(8192)) * LAMBERT
    before = np.einsum("dk,pkc->pdc", y, sh).min(axis=(1, 2))
    after = np.einsum("dk,pkc->pdc", y, windowed).min(axis=(1, 2))
    assert (before < 0).mean() > 0.5
    scale = sh[:, 0].max(axis=1)
    assert (after >= -5e-3 * scale).all()                 # between the 1024 checked directions
    fine = before >= 0
    assert fine[:50].all() and (lam[fine] == 0).all() and np.array_equal(windowed[fine], sh[fine])
    np.testing.assert_allclose(windowed, sh * laplacian_window(lam)[:, :, None])
    # the smallest window: 10% less lambda leaves some probe negative
    ringing = lam > 0
    less = np.einsum("dk,pkc->pdc", y[::8], sh[ringing] * laplacian_window(0.5 * lam[ringing])[:, :, None])
    assert (less.min(axis=(1, 2)) < 0).mean() > 0.5
    assert (windowed[:, 0] == sh[:, 0]).all()             # band 0 (the mean) is never changed


def test_bake_records_its_windowing_and_sampling_applies_it(tmp_path, rng):
    """A lone bright quad above the probes rings (its L2 irradiance goes negative facing away):
    the bake keeps the raw SH, records each probe's window, and the sampler's per-volume
    irradiance (before the final clamp) is non-negative in every direction."""
    import json

    from renderer.sampling import sample_volume_irradiance

    scene = scenes.emissive_quad(center=(0, 1, 0), size=0.5, radiance=20.0)
    vol = [{"min": [-0.4, 0.2, -0.4], "max": [0.4, 0.6, 0.4], "resolution": [3, 3, 3]}]
    settings = {"capture_empty_probes": True}
    bake_scene(scene, vol, tmp_path / "a", preset="draft", settings=settings)
    bake_scene(scene, vol, tmp_path / "b", preset="draft", settings={**settings, "sh_windowing": "none"})
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert manifest["conventions"]["sh_windowing"]["method"].startswith("laplacian")
    assert json.loads((tmp_path / "b" / "manifest.json").read_text())["conventions"]["sh_windowing"] is None
    a, b = load_bake(tmp_path / "a").volumes[0], load_bake(tmp_path / "b").volumes[0]
    np.testing.assert_array_equal(a.sh, b.sh)                   # stored SH are the raw projection
    assert (a.sh_window > 0).any() and (b.sh_window == 0).all()
    pts = np.repeat(a.positions, 200, axis=0)
    dirs = rng.normal(size=pts.shape)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    bake_a, bake_b = load_bake(tmp_path / "a"), load_bake(tmp_path / "b")
    raw, _ = sample_volume_irradiance(bake_b, 0, pts, dirs, depth="none")
    windowed, _ = sample_volume_irradiance(bake_a, 0, pts, dirs, depth="none")
    scale = raw.max()
    assert raw.min() < -1e-3 * scale                            # the raw L2 rings below zero
    assert windowed.min() >= -5e-3 * scale, windowed.min() / scale


def test_sun_over_a_closed_roof_adds_nothing_inside(gpu, tmp_path, rng):
    """A sunlit roof slab that overhangs the room's walls and a sunlit ground: auto volumes and
    the surface cache (whose slab-bottom lattice spans the walls) must keep the sun out."""
    receivers = shell_receivers(ROOM_LO, ROOM_HI, 30, -0.01, rng)
    got = {}
    for sun in (True, False):
        out = tmp_path / f"sun{sun}"
        bake_scene(scenes.sun_over_closed_room(sun=sun), "auto", out, preset="draft")
        gpu.make_current()
        got[sun] = sample_irradiance(load_bake(out), receivers[0], -receivers[1], gpu=gpu)
    assert got[False].mean() > 0.05
    added = (got[True] - got[False]).mean() / got[False].mean()
    assert abs(added) <= 0.01, added


def test_lattice_cut_keeps_each_side_of_a_wall_apart():
    """One large floor triangle running under a wall: a lookup on either side of the wall
    interpolates only the floor's cache points on its own side."""
    from renderer.raycast import EmbreeRayCaster
    from renderer.settings import BakeSettings
    from renderer.transport import build_surface_cache

    floor = np.array([[[-2.0, 0, -2], [6.0, 0, -2], [-2.0, 0, 6]]])[:, ::-1]       # faces up
    wall = scenes.quad_triangles(np.array([[1.0, 0, -3], [1.0, 1, -3], [1.0, 1, 7], [1.0, 0, 7]]))
    scene = scenes.make_scene([(floor, scenes.Material("floor")), (wall, scenes.Material("wall", double_sided=True))])
    tris = scene.triangles
    cache = build_surface_cache(scene, tris, BakeSettings.from_preset("draft"), 8.0, EmbreeRayCaster(tris), 1e-4)
    assert cache.stats["cut_cells"] > 0
    rng = np.random.default_rng(3)
    u, v = rng.random((2, 4000))
    keep = u + v < 1
    u, v = u[keep], v[keep]
    p = tris[0, 0] + u[:, None] * (tris[0, 1] - tris[0, 0]) + v[:, None] * (tris[0, 2] - tris[0, 0])
    idx, w = cache.lookup_plain(np.zeros(len(u), np.int64), np.zeros(len(u), bool), u, v, p)
    side_of_point = p[:, 0] > 1.0
    side_of_vertex = cache.position[idx][..., 0] > 1.0
    used = w > 0
    assert (side_of_vertex[used] == np.broadcast_to(side_of_point[:, None], used.shape)[used]).all()
    plain_idx, plain_w = cache.lookup_plain(np.zeros(len(u), np.int64), np.zeros(len(u), bool), u, v)
    crossing = ((cache.position[plain_idx][..., 0] > 1.0) != side_of_point[:, None]) & (plain_w > 0)
    assert crossing.any()           # without positions the lattice does interpolate across the wall


def test_auto_puts_no_captured_probe_in_the_foundation_walls_or_furniture(tmp_path):
    """The furnished house (thick walls, a 1 m foundation, furniture, a yard): `auto` gives the
    room its own lattice and captures no probe inside solid geometry."""
    from renderer.placement import INVALID

    scene = scenes.furnished_house()
    # 8 outdoor probes on the longest axis (the default preset's): some of its lattice points fall in the room
    stats = bake_scene(scene, "auto", tmp_path, preset="draft", settings={"auto_probes_per_axis": 8})
    enclosures = stats["auto_volumes"]["enclosures"]
    assert len(enclosures) == 1
    lo, hi = np.array(enclosures[0]["min"]), np.array(enclosures[0]["max"])
    assert (np.abs(lo - [0, 0, 0]) < 0.05).all() and (np.abs(hi - [6, 3, 5]) < 0.05).all()
    with np.load(tmp_path / "probes.npz") as z:
        count = int(z["volume_count"])
        pos = np.concatenate([z[f"v{i}_positions"] for i in range(count)]).astype(np.float64)
        state = np.concatenate([z[f"v{i}_state"] for i in range(count)])
    captured = pos[state < INVALID]
    in_shell = (((captured > [-0.2, -1.0, -0.2]) & (captured < [6.2, 3.2, 5.2])).all(axis=1)
                & ~((captured > [0, 0, 0]) & (captured < [6, 3, 5])).all(axis=1))
    furniture = [([1.0, 0.0, 0.05], [3.0, 0.8, 0.95]), ([5.6, 0.0, 1.0], [5.98, 2.0, 3.0]),
                 ([2.3, 0.70, 2.2], [3.7, 0.75, 3.0]), ([0.0, 0.0, 4.2], [0.8, 1.0, 5.0])]
    in_furniture = np.zeros(len(captured), bool)
    for f_lo, f_hi in furniture:
        in_furniture |= ((captured > f_lo) & (captured < f_hi)).all(axis=1)
    assert not in_shell.any(), captured[in_shell][:5]
    assert not in_furniture.any(), captured[in_furniture][:5]
    inside_room = ((captured > [0, 0, 0]) & (captured < [6, 3, 5])).all(axis=1)
    assert inside_room.sum() >= 0.5 * 4 ** 3     # the room holds most of its enclosure's budget
    # the outdoor lattice captures nothing inside the enclosure's box (its probes there, a cell of
    # metres away, lit the gap behind the sofa that no room probe sees)
    names = [v["name"] for v in json.loads((tmp_path / "manifest.json").read_text())["volumes"]]
    outdoor = names.index("auto")
    with np.load(tmp_path / "probes.npz") as z:
        o_grid, o_state = z[f"v{outdoor}_grid_positions"], z[f"v{outdoor}_state"]
    in_box = ((o_grid > lo) & (o_grid < hi)).all(axis=1)
    assert in_box.any() and (o_state[in_box] == 2).all()
    assert (o_state[~in_box] <= 1).any()
    reasons = next(v for v in stats["volumes"] if v["name"] == "auto")["reasons"]
    assert 1 <= reasons["inside_enclosure"] <= int(in_box.sum())


def test_auto_adds_finer_lattices_around_furniture(gpu):
    """Adaptive density: inside the furnished room, `auto` adds a lattice at half the room's
    spacing around each piece of furniture (grown by one room cell, within the room's box,
    priority above the room's), none without auto_detail, and none for the Cornell room, whose
    two blocks together fill over half of it."""
    from renderer.auto_volumes import auto_volume_specs
    from renderer.raycast import RayCaster

    def specs_of(scene, detail=True):
        tris = scene.triangles
        bounds = np.stack([tris.reshape(-1, 3).min(axis=0), tris.reshape(-1, 3).max(axis=0)])
        origin = bounds.mean(axis=0)
        caster = RayCaster(gpu, tris - origin)
        return auto_volume_specs(tris - origin, bounds, origin, caster, 8, detail=detail)

    specs, report = specs_of(scenes.furnished_house())
    room = next(s for s in specs if s["name"].startswith("auto_enclosure"))
    details = [s for s in specs if s["name"].startswith("auto_detail")]
    assert report["detail"]["volumes"] == len(details) == 4 and report["detail"]["left_out"] == 0
    room_lo, room_hi = np.array(room["min"]), np.array(room["max"])
    room_spacing = ((room_hi - room_lo) / (np.array(room["resolution"]) - 1)).max()
    furniture = [([1.0, 0.0, 0.05], [3.0, 0.8, 0.95]), ([5.6, 0.0, 1.0], [5.98, 2.0, 3.0]),
                 ([2.3, 0.0, 2.2], [3.7, 0.75, 3.0]), ([0.0, 0.0, 4.2], [0.8, 1.0, 5.0])]
    for f_lo, f_hi in furniture:
        f_lo, f_hi = np.clip(f_lo, room_lo, room_hi), np.clip(f_hi, room_lo, room_hi)
        holding = [d for d in details if (np.array(d["min"]) <= f_lo + 1e-9).all()
                   and (np.array(d["max"]) >= f_hi - 1e-9).all()]
        assert len(holding) == 1, (f_lo, f_hi)
    for d in details:
        lo, hi, res = np.array(d["min"]), np.array(d["max"]), np.array(d["resolution"])
        assert (lo >= room_lo - 1e-9).all() and (hi <= room_hi + 1e-9).all()
        assert d["priority"] > room["priority"]
        step = (hi - lo) / (res - 1)
        assert (step <= 0.55 * room_spacing).all() and (step >= 0.3 * room_spacing).all()
        assert np.prod(hi - lo) < 0.5 * np.prod(room_hi - room_lo)
    plain, plain_report = specs_of(scenes.furnished_house(), detail=False)
    assert not any(s["name"].startswith("auto_detail") for s in plain) and "detail" not in plain_report
    cornell, _ = specs_of(scenes.cornell_room())
    assert not any(s["name"].startswith("auto_detail") for s in cornell)


def test_connected_groups_join_diagonal_neighbours_only():
    from renderer.auto_volumes import _connected_groups

    grid = np.zeros((4, 5, 6), bool)
    grid[0, 0, 0] = grid[1, 1, 1] = True          # diagonal neighbours: one group
    grid[3, 4, 5] = grid[3, 4, 4] = True          # a second group
    grid[0, 4, 5] = True                          # alone
    labels, count = _connected_groups(grid)
    assert count == 3
    assert labels[0, 0, 0] == labels[1, 1, 1] != labels[3, 4, 5] == labels[3, 4, 4] != labels[0, 4, 5]
    assert (labels[~grid] == -1).all()


@pytest.mark.parametrize("window", [(1.4, 2.6, 1.0, 2.0), (0.5, 3.5, 0.5, 2.5)])
def test_auto_finds_a_room_with_a_window_in_a_wide_yard(gpu, window):
    """A 4 x 3 x 4 m room with a window (1.2 x 1 m, or half its wall) on a 30 x 30 m ground
    (bench.sky's window room): `auto` gives the room its own lattice over the whole room, as
    fine as the budget over the room allows, not just the yard's 3.75 m cells (old code: the
    sample grid's 0.94 m cells gave the room 55 enclosed cells, under the minimum, and no
    enclosure; the wide window let a further 40% of its cells see the sky)."""
    from renderer.auto_volumes import auto_volume_specs
    from renderer.raycast import RayCaster

    scene = scenes.window_room(window=window, ground=True)
    tris = scene.triangles
    bounds = np.stack([tris.reshape(-1, 3).min(axis=0), tris.reshape(-1, 3).max(axis=0)])
    origin = bounds.mean(axis=0)
    specs, report = auto_volume_specs(tris - origin, bounds, origin, RayCaster(gpu, tris - origin), 8)
    rooms = [s for s in specs if s["name"].startswith("auto_enclosure")]
    assert len(rooms) == 1
    lo, hi = np.array(rooms[0]["min"]), np.array(rooms[0]["max"])
    assert np.allclose(lo, 0.0, atol=0.05) and np.allclose(hi, [4.0, 3.0, 4.0], atol=0.05)
    spacing = (hi - lo) / (np.array(rooms[0]["resolution"]) - 1)
    assert (spacing < 0.7).all()            # 8^3 probes over the room: ~0.5 m
    assert any(s["name"] == "auto" for s in specs)   # the ground outside keeps the outdoor lattice


def test_a_probe_in_the_slot_behind_a_shelf_is_not_captured():
    """A lattice point in the 4 cm slot between a closed room's wall and a shelf's back (cells
    0.5 m: the slot is under NARROW_GAP x 0.5 m = 4.5 cm) is invalid (reason in_narrow_gap);
    the same lattice's points in the open room stay captured (old code: valid)."""
    pytest.importorskip("embreex")
    from renderer import placement
    from renderer.raycast import EmbreeRayCaster
    from renderer.settings import BakeSettings
    from renderer.volumes import parse_volumes

    white = scenes.Material("white", base_color=np.array([0.7, 0.7, 0.7]))
    scene = scenes.make_scene([(scenes.box_triangles([-0.5, 0.0, -1.0], [2.0, 2.0, 2.0], inward=True), white),
                               (scenes.box_triangles([-0.46, 0.0, 0.0], [-0.1, 1.5, 1.0]), white)])
    origin = scene.bounds.mean(axis=0)
    vol = parse_volumes([{"min": [-0.48, 0.25, 0.25], "max": [1.02, 0.75, 0.75], "resolution": [4, 2, 2]}],
                        scene.bounds)[0]
    plan = placement.classify_probes(vol, scene.triangles, origin, EmbreeRayCaster(scene.triangles - origin),
                                     BakeSettings(classify_rays=32), 1e-5, np.random.default_rng(7))
    in_slot = np.isclose(plan.grid_positions[:, 0], -0.48)
    assert in_slot.sum() == 4
    assert (plan.state[in_slot] == placement.INVALID).all() and plan.reasons["in_narrow_gap"] == 4
    assert (plan.state[~in_slot] <= placement.RELOCATED).all()



def test_a_probe_buried_under_a_blocks_top_leaves_through_the_top():
    """A lattice point inside a block 0.1 m under its top and 0.07 m from its side (cubic 0.5 m
    cells): the top is under UP_EXIT_PREFERENCE x farther, so the probe leaves through the top,
    whose receivers have only the layer above them otherwise (old code: through the side)."""
    pytest.importorskip("embreex")
    from renderer import placement
    from renderer.raycast import EmbreeRayCaster
    from renderer.settings import BakeSettings
    from renderer.volumes import parse_volumes

    white = scenes.Material("white", base_color=np.array([0.7, 0.7, 0.7]))
    scene = scenes.make_scene([(scenes.box_triangles([-1.0, 0.0, -1.0], [2.0, 2.0, 2.0], inward=True), white),
                               (scenes.box_triangles([-0.3, 0.0, -0.3], [0.57, 0.6, 0.3]), white)])
    origin = scene.bounds.mean(axis=0)
    vol = parse_volumes([{"min": [-0.5, 0.0, -0.5], "max": [1.0, 1.5, 1.0], "resolution": [4, 4, 4]}],
                        scene.bounds)[0]
    plan = placement.classify_probes(vol, scene.triangles, origin, EmbreeRayCaster(scene.triangles - origin),
                                     BakeSettings(classify_rays=64), 1e-5, np.random.default_rng(7))
    k = int(np.nonzero(np.all(np.isclose(plan.grid_positions, [0.5, 0.5, 0.0]), axis=1))[0][0])
    assert plan.state[k] == placement.RELOCATED
    assert plan.positions[k, 1] > 0.6 and abs(plan.positions[k, 0] - 0.5) < 0.02


def test_a_lattice_face_just_behind_a_wall_is_pushed_in_beside_a_block():
    """A lattice whose -X face lies 1 cm behind a closed room's wall (0.5 m cells: inside the
    push-off's reach), with a floating block around the inward neighbour of one face point: every
    face point is pushed into the room, that one too, although its grid neighbours are all
    behind the wall or in the block until they are pushed themselves (old code: invalid; in the
    Cornell box the same probe went out through the floor's edge and was captured black)."""
    pytest.importorskip("embreex")
    from renderer import placement
    from renderer.raycast import EmbreeRayCaster
    from renderer.settings import BakeSettings
    from renderer.volumes import parse_volumes

    white = scenes.Material("white", base_color=np.array([0.7, 0.7, 0.7]))
    scene = scenes.make_scene([(scenes.box_triangles([-1.0, 0.0, -1.0], [2.0, 2.0, 2.0], inward=True), white),
                               (scenes.box_triangles([-0.7, 0.5, -0.2], [-0.3, 1.0, 0.2]), white)])
    origin = scene.bounds.mean(axis=0)
    vol = parse_volumes([{"min": [-1.01, 0.25, -0.5], "max": [0.49, 1.75, 1.0], "resolution": [4, 4, 4]}],
                        scene.bounds)[0]
    plan = placement.classify_probes(vol, scene.triangles, origin, EmbreeRayCaster(scene.triangles - origin),
                                     BakeSettings(classify_rays=32), 1e-5, np.random.default_rng(7))
    face = np.isclose(plan.grid_positions[:, 0], -1.01)
    assert face.sum() == 16
    assert (plan.state[face] == placement.RELOCATED).all()
    assert (plan.positions[face, 0] > -1.0).all()                      # in the room, in front of its wall
    k = int(np.nonzero(np.all(np.isclose(plan.grid_positions, [-1.01, 0.75, 0.0]), axis=1))[0][0])
    assert abs(plan.positions[k, 0] - (-1.0 + 0.05 * 0.5)) < 1e-6     # pushed off by the margin


def test_a_push_off_does_not_go_in_through_a_sheets_front():
    """Lattice points 2.5 mm above a floor (0.5 m cells: on it, pushed 2.5 cm up) under a 4 mm wide
    strip facing the floor 1.8 cm up: the push goes in through the strip's front and the point
    would sit behind it (the inside test misses a strip that narrow; old code: relocated onto the
    strip's unlit back); it is invalid instead, and the points beside the strip are pushed up."""
    pytest.importorskip("embreex")
    from renderer import placement
    from renderer.raycast import EmbreeRayCaster
    from renderer.settings import BakeSettings
    from renderer.volumes import parse_volumes

    white = scenes.Material("white", base_color=np.array([0.7, 0.7, 0.7]))
    strip = scenes.quad_triangles(np.array([[-0.002, 0.018, -0.5], [0.002, 0.018, -0.5], [0.002, 0.018, 0.5],
                                            [-0.002, 0.018, 0.5]]))               # facing down
    scene = scenes.make_scene([(scenes.box_triangles([-1.0, 0.0, -1.0], [1.0, 2.0, 1.0], inward=True), white),
                               (strip, white)])
    origin = scene.bounds.mean(axis=0)
    vol = parse_volumes([{"min": [-0.5, 0.0025, -0.5], "max": [0.5, 1.0025, 0.5], "resolution": [3, 3, 3]}],
                        scene.bounds)[0]
    plan = placement.classify_probes(vol, scene.triangles, origin, EmbreeRayCaster(scene.triangles - origin),
                                     BakeSettings(classify_rays=32), 1e-5, np.random.default_rng(7))
    low = np.isclose(plan.grid_positions[:, 1], 0.0025)
    under = low & np.isclose(plan.grid_positions[:, 0], 0.0)
    assert under.sum() == 3 and (plan.state[under] == placement.INVALID).all()
    assert (plan.state[low & ~under] == placement.RELOCATED).all()
    assert np.allclose(plan.positions[low & ~under, 1], 0.025)
    assert plan.reasons["on_surface_not_relocatable"] == 3
