"""The relight's state on disk (issue 12): read_npz against np.load, the geometry file a relight
hard-links instead of writing again, the state's emission kept apart from the linked geometry."""

from __future__ import annotations

import os
import zipfile

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.formats import read_npz, write_npz
from renderer.relight import GEOMETRY_FILE, STATE_FILE, load_transport_state, relight_bake
from renderer.scene_types import SceneError
from tests import scenes
from tests.test_relight import VOLUME, _moved_light, _sh


def test_read_npz_equals_np_load(tmp_path):
    rng = np.random.default_rng(3)
    arrays = {"f": rng.random((5, 7, 3)).astype(np.float32), "i": np.arange(11, dtype=np.int64),
              "u": np.array([1, 2, 250], np.uint8), "s": np.array(4.5), "e": np.zeros((0, 4), np.float32),
              "parts": [np.ones((2, 3)), np.full((4, 3), 2.0)], "nan": np.array([np.nan, 1.0])}
    write_npz(tmp_path / "a.npz", arrays)
    np.savez_compressed(tmp_path / "c.npz", **{k: v for k, v in arrays.items() if k != "parts"})
    np.save(tmp_path / "fortran.npy", np.asfortranarray(rng.random((3, 4))))
    for name in ("a.npz", "c.npz"):   # stored entries by offset, deflated ones through np.load
        got = read_npz(tmp_path / name)
        with np.load(tmp_path / name, allow_pickle=False) as z:
            assert sorted(got) == sorted(z.files)
            for k in z.files:
                assert got[k].dtype == z[k].dtype and got[k].shape == z[k].shape
                np.testing.assert_array_equal(got[k], z[k])
    with zipfile.ZipFile(tmp_path / "fo.npz", "w") as z:   # a Fortran-ordered entry (np.savez writes them)
        z.write(tmp_path / "fortran.npy", "x.npy")
    np.testing.assert_array_equal(read_npz(tmp_path / "fo.npz")["x"], np.load(tmp_path / "fortran.npy"))


def test_read_npz_refuses_objects_and_truncation(tmp_path):
    np.savez(tmp_path / "obj.npz", x=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="objects"):
        read_npz(tmp_path / "obj.npz")
    write_npz(tmp_path / "a.npz", {"x": np.arange(1000, dtype=np.float64)})
    data = (tmp_path / "a.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[:4000])   # the data and the central directory cut off
    with pytest.raises((ValueError, OSError, zipfile.BadZipFile)):
        read_npz(tmp_path / "cut.npz")


def test_relight_links_the_earlier_geometry(tmp_path):
    """A relight that reshaded the earlier bake's hits writes no geometry: its transport_geometry.npz
    is the earlier bake's file (one inode), its own state holds the light part; a relight of the
    relight reads both and equals the first relight; a garbled state is refused with a message."""
    first = scenes.cornell_room()
    bake_scene(first, VOLUME, tmp_path / "a", preset="draft")
    geo_a = tmp_path / "a" / GEOMETRY_FILE
    assert geo_a.is_file() and (tmp_path / "a" / STATE_FILE).is_file()
    assert geo_a.stat().st_size > 3 * (tmp_path / "a" / STATE_FILE).stat().st_size   # most bytes (edge hits: state)
    moved = _moved_light(first, [-0.5, 1.5, 0.4])
    stats = relight_bake(moved, tmp_path / "a", tmp_path / "relit")
    assert stats["relight"]["geometry_linked"] and stats["capture"]["reshaded_from_kept_hits"]
    geo_r = tmp_path / "relit" / GEOMETRY_FILE
    assert os.path.samefile(geo_a, geo_r) or geo_r.read_bytes() == geo_a.read_bytes()   # a link (a copy elsewhere)
    bake_scene(moved, VOLUME, tmp_path / "full", preset="draft")
    full, relit = _sh(tmp_path / "full"), _sh(tmp_path / "relit")
    assert np.linalg.norm(relit - full) <= 1e-4 * np.linalg.norm(full)
    a, r = load_transport_state(tmp_path / "a"), load_transport_state(tmp_path / "relit")
    assert r.source == tmp_path / "relit" and a.key == r.key
    np.testing.assert_array_equal(a.transfer.toarray(), r.transfer.toarray())
    np.testing.assert_array_equal(a.capture_hits[0], r.capture_hits[0])
    again = relight_bake(moved, tmp_path / "relit", tmp_path / "again")
    assert again["relight"]["geometry_linked"] and again["capture"]["edge_rays_traced"] == 0
    np.testing.assert_array_equal(_sh(tmp_path / "again"), relit)
    # rebaking the earlier folder replaces its files (new inodes): the relit folder's link keeps its bytes
    before = geo_r.read_bytes()
    bake_scene(first, VOLUME, tmp_path / "a", preset="draft", settings={"seed": 5})
    assert geo_r.read_bytes() == before and not os.path.samefile(geo_a, geo_r)
    # a geometry file of another bake beside the state is refused, not mixed in
    os.replace(tmp_path / "a" / GEOMETRY_FILE, tmp_path / "relit" / GEOMETRY_FILE)
    with pytest.raises(SceneError, match="another bake"):
        load_transport_state(tmp_path / "relit")
    (tmp_path / "relit" / STATE_FILE).write_bytes(b"not a zip file")
    with pytest.raises(SceneError, match="not a readable transport state"):
        load_transport_state(tmp_path / "relit")


def test_relight_of_changed_emission_keeps_the_geometry_file(tmp_path):
    """Emission is light: it lives in the state file, so a relight that changed it still links the
    geometry and the next relight reads the new emission."""
    bake_scene(scenes.cornell_room(panel_radiance=10.0), VOLUME, tmp_path / "a", preset="draft")
    dim = scenes.cornell_room(panel_radiance=3.0)
    stats = relight_bake(dim, tmp_path / "a", tmp_path / "relit")
    assert stats["relight"]["geometry_linked"]
    e_a = load_transport_state(tmp_path / "a").cache.emission
    e_r = load_transport_state(tmp_path / "relit").cache.emission
    assert e_a.max() > 0 and np.allclose(e_r, e_a * 0.3)
    bake_scene(dim, VOLUME, tmp_path / "full", preset="draft")
    full = _sh(tmp_path / "full")
    again = relight_bake(dim, tmp_path / "relit", tmp_path / "again")
    assert again["relight"]["geometry_linked"]
    assert np.linalg.norm(_sh(tmp_path / "again") - full) <= 1e-4 * np.linalg.norm(full)


def test_hashes_of_buffers_equal_hashes_of_bytes():
    """geometry_key / content_hash hash the arrays' buffers (no tobytes copy): a scene made from a
    strided view of its triangles hashes as one made from a copy, and differs when one vertex moves;
    the digest is sha256 over the same bytes tobytes() gives."""
    import dataclasses
    import hashlib

    from renderer.relight import geometry_key
    from renderer.settings import BakeSettings
    scene = scenes.cornell_room()
    wide = np.zeros(scene.triangles.shape[:-1] + (6,))
    wide[..., ::2] = scene.triangles
    strided = dataclasses.replace(scene, triangles=wide[..., ::2])
    s = BakeSettings.from_preset("draft")
    assert strided.content_hash() == scene.content_hash()
    assert geometry_key(strided, [], s) == geometry_key(scene, [], s)
    moved = scene.triangles.copy()
    moved[0, 0, 0] += 1e-6
    other = dataclasses.replace(scene, triangles=moved)
    a = np.asfortranarray(scene.triangles)
    assert hashlib.sha256(np.ascontiguousarray(a).data).hexdigest() == hashlib.sha256(a.tobytes()).hexdigest()
    assert other.content_hash() != scene.content_hash() and geometry_key(other, [], s) != geometry_key(scene, [], s)


def test_relight_state_holds_only_the_sub_texel_hits_it_added(tmp_path):
    """The first bake's sub-texel hits (and their cache lookups) live in its geometry file; a relight
    that links that file writes to its own state only the edge texels it traced ("edge_more"), and
    reading that state gives the union again, its base the linked file's."""
    first = scenes.cornell_room()
    bake_scene(first, VOLUME, tmp_path / "a", preset="draft", settings={"capture_method": "rays"})
    geo = read_npz(tmp_path / "a" / GEOMETRY_FILE)
    assert "plan0_edge_keys" in geo and "plan0_edge_lookups" in geo and "plan0_capture_lookups" in geo
    assert "plan0_edge_keys" not in read_npz(tmp_path / "a" / STATE_FILE)
    a = load_transport_state(tmp_path / "a")
    np.testing.assert_array_equal(a.edge_base[0], a.edge_hits[0].keys)
    stats = relight_bake(_moved_light(first, [-0.5, 1.5, 0.4]), tmp_path / "a", tmp_path / "relit")
    assert stats["relight"]["geometry_linked"] and stats["capture"]["edge_rays_traced"] > 0
    state = read_npz(tmp_path / "relit" / STATE_FILE)
    more = state["plan0_edge_more_keys"]
    assert 0 < len(more) and not np.isin(more, geo["plan0_edge_keys"]).any()
    assert state["plan0_edge_more_lookups"].shape == state["plan0_edge_more_hits"].shape[:2] + (6,)
    r = load_transport_state(tmp_path / "relit")
    np.testing.assert_array_equal(r.edge_hits[0].keys, np.union1d(a.edge_hits[0].keys, more))
    np.testing.assert_array_equal(r.edge_base[0], a.edge_hits[0].keys)
    at = np.searchsorted(r.edge_hits[0].keys, a.edge_hits[0].keys)
    np.testing.assert_array_equal(r.edge_hits[0].records[at], a.edge_hits[0].records)
    np.testing.assert_array_equal(r.edge_hits[0].lookups[at], a.edge_hits[0].lookups)
