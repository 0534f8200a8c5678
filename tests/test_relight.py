"""Relight without re-bake (issue 12): an earlier bake's geometry-only state reused when only lights
or emission strengths change, equal to a full bake of the relit scene; refused when geometry changes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.relight import STATE_FILE, load_transport_state, relight_bake
from renderer.scene_types import SceneError
from renderer.settings import BakeSettings
from tests import scenes

VOLUME = [{"min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [3, 3, 3]}]


def _moved_light(scene, position):
    out = dataclasses.replace(scene, lights=[dataclasses.replace(scene.lights[0], position=np.asarray(position))])
    out.source_hash = ""
    return out


def _sh(folder):
    return np.load(folder / "probes.npz")["v0_sh"].astype(np.float64)


def test_relight_after_moving_a_light_equals_a_full_bake(tmp_path):
    first = scenes.cornell_room()
    stats_a = bake_scene(first, VOLUME, tmp_path / "a", preset="draft")
    assert (tmp_path / "a" / STATE_FILE).is_file() and not stats_a["relight"]["reused_geometry"]
    moved = _moved_light(first, [-0.5, 1.5, 0.4])
    bake_scene(moved, VOLUME, tmp_path / "full", preset="draft")
    stats = relight_bake(moved, tmp_path / "a", tmp_path / "relit")
    assert stats["relight"]["reused_geometry"] and stats["transport"]["gather_rays"] == 0
    assert stats["relight"]["reused_emitter_light"]          # the panel did not change: its shadow rays are reused
    assert stats["relight"]["geometry_key"] == stats_a["relight"]["geometry_key"]
    full, relit, before = _sh(tmp_path / "full"), _sh(tmp_path / "relit"), _sh(tmp_path / "a")
    # the light moved: the probes changed a lot, and the relight follows the full bake
    assert np.linalg.norm(full - before) > 0.05 * np.linalg.norm(full)
    assert np.linalg.norm(relit - full) <= 1e-4 * np.linalg.norm(full)
    a, b = json.loads((tmp_path / "full" / "manifest.json").read_text()), \
        json.loads((tmp_path / "relit" / "manifest.json").read_text())
    assert a["volumes"] == b["volumes"] and a["settings"] == b["settings"]


def test_relight_after_changing_emission_equals_a_full_bake(tmp_path):
    first = scenes.cornell_room(point_light=False, panel_radiance=10.0)
    bake_scene(first, VOLUME, tmp_path / "a", preset="draft")
    brighter = scenes.cornell_room(point_light=False, panel_radiance=3.0)
    bake_scene(brighter, VOLUME, tmp_path / "full", preset="draft")
    assert not relight_bake(brighter, tmp_path / "a", tmp_path / "relit")["relight"]["reused_emitter_light"]
    full, relit = _sh(tmp_path / "full"), _sh(tmp_path / "relit")
    assert np.linalg.norm(relit - full) <= 1e-4 * np.linalg.norm(full)
    # linear in emission, to the first bake's bounce tolerance (draft: 1e-3; the relight's GMRES solves
    # tighter): per coefficient within 1e-3 relative or 1e-4 of the largest coefficient (draft's 32 gather
    # rays left one small coefficient of 729 2e-5 off: within the Jacobi stop's reach)
    scaled = _sh(tmp_path / "a") * 0.3
    assert np.linalg.norm(relit - scaled) <= 1e-3 * np.linalg.norm(scaled)
    np.testing.assert_allclose(relit, scaled, rtol=1e-3, atol=1e-4 * np.abs(scaled).max())


def test_relight_of_an_unlit_bake_gathers_then(tmp_path):
    dark = _moved_light(scenes.cornell_room(point_light=True, panel_radiance=0.0), [0.5, 1.6, -0.5])
    dark.lights = []
    bake_scene(dark, VOLUME, tmp_path / "a", preset="draft")
    assert load_transport_state(tmp_path / "a").transfer is None
    lit = scenes.cornell_room(point_light=True, panel_radiance=0.0)
    bake_scene(lit, VOLUME, tmp_path / "full", preset="draft")
    stats = relight_bake(lit, tmp_path / "a", tmp_path / "relit")
    assert stats["transport"]["gather_rays"] > 0
    full, relit = _sh(tmp_path / "full"), _sh(tmp_path / "relit")   # the relight's GMRES against Jacobi
    assert np.linalg.norm(relit - full) <= 1e-4 * np.linalg.norm(full)


def test_relight_refuses_other_geometry_or_geometric_settings(tmp_path):
    first = scenes.cornell_room()
    bake_scene(first, VOLUME, tmp_path / "a", preset="draft")
    moved_block = dataclasses.replace(first, triangles=first.triangles + np.array([0.0, 0.0, 1e-3]))
    with pytest.raises(SceneError, match="bake again"):
        relight_bake(moved_block, tmp_path / "a", tmp_path / "b")
    with pytest.raises(ValueError, match="geometry-derived"):
        relight_bake(first, tmp_path / "a", tmp_path / "c", settings={"gather_rays": 16})
    bake_scene(first, VOLUME, tmp_path / "none", preset="draft", settings={"keep_transport_state": False})
    with pytest.raises(SceneError, match="no transport_state"):
        relight_bake(first, tmp_path / "none", tmp_path / "d")


def test_cli_relight(tmp_path, capsys):
    from service.cli import main
    from tests.test_service_support import room_glb

    (tmp_path / "room.glb").write_bytes(room_glb(panel_radiance=4.0))
    (tmp_path / "dim.glb").write_bytes(room_glb(panel_radiance=1.0))
    (tmp_path / "other.glb").write_bytes(room_glb(size=2.5))
    volumes = tmp_path / "volumes.json"
    volumes.write_text(json.dumps([{"min": [-0.6, 0.4, -0.6], "max": [0.6, 1.6, 0.6], "resolution": [2, 2, 2]}]))
    assert main(["bake", str(tmp_path / "room.glb"), "--volumes", str(volumes), "--preset", "draft",
                 "--out", str(tmp_path / "a")]) == 0
    assert main(["relight", str(tmp_path / "a"), "--scene", str(tmp_path / "dim.glb"),
                 "--out", str(tmp_path / "b")]) == 0
    assert "relit" in capsys.readouterr().out
    # rtol: the solvers' tolerance; atol: which texels the edge refiner refines is a threshold decision
    # on the solved light, and one texel can flip between the bake's Jacobi and the relight's GMRES
    # solution (issue 12's refiner follows edges on: one texel of one probe, 5e-4 of its largest value)
    want = _sh(tmp_path / "a") / 4.0
    np.testing.assert_allclose(_sh(tmp_path / "b"), want, rtol=1e-3, atol=1e-3 * np.abs(want).max())
    assert main(["relight", str(tmp_path / "a"), "--scene", str(tmp_path / "other.glb"),
                 "--out", str(tmp_path / "c")]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]   # after the progress lines
    assert last.startswith("probebake: error: relight:") and "bake again" in last
    assert main(["relight", str(tmp_path / "nowhere"), "--scene", str(tmp_path / "dim.glb"),
                 "--out", str(tmp_path / "d")]) == 2


def test_http_relight_reuses_the_earlier_bake(tmp_path):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings
    from service.worker import Worker
    from tests.test_service_support import room_glb

    settings = Settings(data=tmp_path / "data", workers=0, bake_callable="renderer.bake:bake_scene",
                        poll_interval_s=0.02, progress_interval_s=0.0, heartbeat_interval_s=0.2)
    with TestClient(create_app(settings)) as client:
        ctx = client.app.state.ctx

        def upload(data):
            r = client.post("/v1/scenes", content=data, headers={"content-type": "model/gltf-binary"})
            assert r.status_code in (200, 201), r.text
            return r.json()["id"]

        bright, dim, other = upload(room_glb(panel_radiance=4.0)), upload(room_glb(panel_radiance=1.0)), \
            upload(room_glb(size=2.5))
        volume = {"min": [-0.6, 0.4, -0.6], "max": [0.6, 1.6, 0.6], "resolution": [2, 2, 2]}
        first = client.post("/v1/bakes", json={"scene_id": bright, "volumes": [volume], "preset": "draft"}).json()
        assert client.post(f"/v1/bakes/{first['id']}/relight", json={"scene_id": dim}).status_code == 409
        assert Worker(ctx.settings, store=ctx.store).run_once()
        r = client.post(f"/v1/bakes/{first['id']}/relight", json={"scene_id": dim})
        assert r.status_code == 202, r.text
        assert client.post(f"/v1/bakes/{first['id']}/relight",
                           json={"scene_id": dim, "settings": {"gather_rays": 8}}).status_code == 422
        assert Worker(ctx.settings, store=ctx.store).run_once()
        relit = client.get(f"/v1/bakes/{r.json()['id']}").json()
        assert relit["status"] == "succeeded", relit
        assert relit["stats"]["relight"]["reused_geometry"]
        a = np.load(tmp_path / "data" / "bakes" / first["id"] / "probes.npz")["v0_sh"]
        b = np.load(tmp_path / "data" / "bakes" / r.json()["id"] / "probes.npz")["v0_sh"]
        # atol: an edge-refiner texel can flip between the two solutions (test_cli_relight)
        np.testing.assert_allclose(b, a / 4.0, rtol=1e-3, atol=1e-3 * np.abs(a / 4.0).max())
        # the same relit request again is a cache hit; other geometry fails with a message
        assert client.post(f"/v1/bakes/{first['id']}/relight", json={"scene_id": dim}).status_code == 200
        r = client.post(f"/v1/bakes/{first['id']}/relight", json={"scene_id": other})
        assert Worker(ctx.settings, store=ctx.store).run_once()
        failed = client.get(f"/v1/bakes/{r.json()['id']}").json()
        assert failed["status"] == "failed" and "bake again" in failed["error"]["message"]


@pytest.mark.parametrize("method", ["raster", "rays"])
@pytest.mark.parametrize("change", ["moved_light", "emission"])
def test_relight_reshades_the_kept_capture_hits(tmp_path, method, change):
    """The relight traces and rasterises no primary visibility: it reshades the first bake's texel
    hits (both capture methods) and still equals a full bake of the relit scene within 1e-4."""
    settings = {"capture_method": method}
    if change == "moved_light":
        first = scenes.cornell_room()
        relit_scene = _moved_light(first, [-0.5, 1.5, 0.4])
    else:
        first = scenes.cornell_room(panel_radiance=10.0)
        relit_scene = scenes.cornell_room(panel_radiance=3.0)
    stats_a = bake_scene(first, VOLUME, tmp_path / "a", preset="draft", settings=settings)
    r = json.loads((tmp_path / "a" / "manifest.json").read_text())["settings"]["cube_resolution"]
    assert stats_a["capture"]["method"] == method and not stats_a["capture"]["reshaded_from_kept_hits"]
    assert stats_a["capture"]["kept_hits_bytes"] == 27 * 6 * r * r * 16
    state = load_transport_state(tmp_path / "a")
    assert state.capture_method == method and state.capture_hits is not None
    assert state.capture_hits[0].shape == (27, 6 * r * r, 4)
    # the edge refiner's sub-texel hits of every refined texel are kept too
    n = json.loads((tmp_path / "a" / "manifest.json").read_text())["settings"]["capture_edge_samples"]
    assert state.edge_sub == n >= 2 and state.edge_hits is not None
    edges = state.edge_hits[0]
    assert len(edges.keys) == stats_a["capture"]["edge_texels_refined"] > 0
    assert edges.records.shape == (len(edges.keys), n * n, 4) and np.all(np.diff(edges.keys) > 0)
    assert stats_a["capture"]["kept_edge_hits_bytes"] == edges.records.nbytes + edges.keys.nbytes
    full_stats = bake_scene(relit_scene, VOLUME, tmp_path / "full", preset="draft", settings=settings)
    stats = relight_bake(relit_scene, tmp_path / "a", tmp_path / "relit")
    c = stats["capture"]
    assert c["reshaded_from_kept_hits"] and c["primary_rays_traced"] == 0 and c["tiles_rasterised"] == 0
    assert c["texels_reshaded"] == 27 * 6 * r * r
    # the relight refines the texels the full bake does, tracing only those the kept hits lack
    assert c["edge_texels_refined"] == full_stats["capture"]["edge_texels_refined"]
    assert c["edge_texels_reused"] > 0
    assert c["edge_rays_traced"] == (c["edge_texels_refined"] - c["edge_texels_reused"]) * n * n
    # a moved shadow's border, the panel's light against the point light's: a few new ones
    assert c["edge_rays_traced"] < 0.5 * full_stats["capture"]["edge_rays_traced"]
    assert stats["transport"]["solver"] == "gmres"
    full, relit, before = _sh(tmp_path / "full"), _sh(tmp_path / "relit"), _sh(tmp_path / "a")
    assert np.linalg.norm(full - before) > 0.05 * np.linalg.norm(full)
    assert np.linalg.norm(relit - full) <= 1e-4 * np.linalg.norm(full)
    # a relight of the relight reshades the same hits again
    again = relight_bake(relit_scene, tmp_path / "relit", tmp_path / "again")
    assert again["capture"]["reshaded_from_kept_hits"] and again["capture"]["primary_rays_traced"] == 0
    np.testing.assert_array_equal(load_transport_state(tmp_path / "relit").capture_hits[0], state.capture_hits[0])
    assert again["capture"]["edge_rays_traced"] == 0   # the relit state holds the union of both edge sets
    grown = load_transport_state(tmp_path / "relit").edge_hits[0]
    assert np.isin(edges.keys, grown.keys).all() and len(grown.keys) >= c["edge_texels_refined"]
    np.testing.assert_array_equal(grown.records[np.searchsorted(grown.keys, edges.keys)], edges.records)
    np.testing.assert_array_equal(_sh(tmp_path / "again"), relit)


def test_relight_with_another_capture_method_captures_again(tmp_path):
    first = scenes.cornell_room()
    bake_scene(first, VOLUME, tmp_path / "a", preset="draft", settings={"capture_method": "raster"})
    state = load_transport_state(tmp_path / "a")
    state.capture_method = "rays"   # as if the earlier bake had ray-traced its capture
    moved = _moved_light(first, [-0.5, 1.5, 0.4])
    stats = bake_scene(moved, [{"name": v["name"], "center": v["center"], "half_extents": v["half_extents"],
                                "rotation": v["rotation"], "resolution": v["resolution"], "priority": v["priority"],
                                "blend_distance": v["blend_distance"]}
                               for v in json.loads((tmp_path / "a" / "manifest.json").read_text())["volumes"]],
                       tmp_path / "b", preset="draft", settings={"capture_method": "raster"}, reuse=state)
    assert not stats["capture"]["reshaded_from_kept_hits"] and stats["capture"]["tiles_rasterised"] == 27 * 6


def test_edge_hits_past_the_budget_are_not_kept(tmp_path, monkeypatch):
    """The primary hits fit, the sub-texel hits do not: the relight reshades the first and traces
    every edge texel's sub-texel rays, still equal to the full bake."""
    import renderer.bake as bake_module
    first = scenes.cornell_room()
    r = BakeSettings.from_preset("draft").cube_resolution
    monkeypatch.setattr(bake_module, "KEEP_HITS_MAX_BYTES", 27 * 6 * r * r * 16 + 1000)
    stats_a = bake_scene(first, VOLUME, tmp_path / "a", preset="draft", settings={"capture_method": "rays"})
    assert stats_a["capture"]["kept_hits_bytes"] > 0 and stats_a["capture"]["kept_edge_hits_bytes"] == 0
    assert len(load_transport_state(tmp_path / "a").edge_hits[0].keys) == 0
    moved = _moved_light(first, [-0.5, 1.5, 0.4])
    bake_scene(moved, VOLUME, tmp_path / "full", preset="draft", settings={"capture_method": "rays"})
    stats = relight_bake(moved, tmp_path / "a", tmp_path / "relit")
    c = stats["capture"]
    assert c["primary_rays_traced"] == 0 and c["edge_texels_reused"] == 0 and c["edge_rays_traced"] > 0
    full, relit = _sh(tmp_path / "full"), _sh(tmp_path / "relit")
    assert np.linalg.norm(relit - full) <= 1e-4 * np.linalg.norm(full)


def test_capture_hits_past_their_budget_are_not_kept(tmp_path, monkeypatch):
    import renderer.bake as bake_module
    monkeypatch.setattr(bake_module, "KEEP_HITS_MAX_BYTES", 1000)
    first = scenes.cornell_room()
    stats_a = bake_scene(first, VOLUME, tmp_path / "a", preset="draft", settings={"capture_method": "rays"})
    assert stats_a["capture"]["kept_hits_bytes"] == 0 and load_transport_state(tmp_path / "a").capture_hits is None
    moved = _moved_light(first, [-0.5, 1.5, 0.4])
    bake_scene(moved, VOLUME, tmp_path / "full", preset="draft", settings={"capture_method": "rays"})
    stats = relight_bake(moved, tmp_path / "a", tmp_path / "relit")
    assert not stats["capture"]["reshaded_from_kept_hits"] and stats["capture"]["primary_rays_traced"] > 0
    full, relit = _sh(tmp_path / "full"), _sh(tmp_path / "relit")
    assert np.linalg.norm(relit - full) <= 1e-4 * np.linalg.norm(full)


def test_relight_with_other_edge_samples_traces_its_own(tmp_path):
    """Kept sub-texel hits of another capture_edge_samples are not used: the relight at n = 3 traces
    every edge texel's rays, equals a full bake at n = 3 and keeps its own for the next relight."""
    first = scenes.cornell_room()
    bake_scene(first, VOLUME, tmp_path / "a", preset="draft", settings={"capture_method": "rays"})
    assert load_transport_state(tmp_path / "a").edge_sub == 2
    moved = _moved_light(first, [-0.5, 1.5, 0.4])
    bake_scene(moved, VOLUME, tmp_path / "full", preset="draft",
               settings={"capture_method": "rays", "capture_edge_samples": 3})
    stats = relight_bake(moved, tmp_path / "a", tmp_path / "relit", settings={"capture_edge_samples": 3})
    c = stats["capture"]
    assert c["primary_rays_traced"] == 0 and c["edge_texels_reused"] == 0
    assert c["edge_rays_traced"] == c["edge_texels_refined"] * 9 > 0
    full, relit = _sh(tmp_path / "full"), _sh(tmp_path / "relit")
    assert np.linalg.norm(relit - full) <= 1e-4 * np.linalg.norm(full)
    state = load_transport_state(tmp_path / "relit")
    assert state.edge_sub == 3 and state.edge_hits[0].records.shape[1:] == (9, 4)
