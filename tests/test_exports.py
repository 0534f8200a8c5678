"""The exports (renderer/exports/, `probebake export`), each checked against its consumer:
glTF against the Khronos glTF-Validator, Bevy's KTX2 against a KTX2 reader (ktx-parse) and
Bevy's own example file, the three.js atlas against three.js's LightProbeGrid in Chromium."""

from __future__ import annotations

import base64
import json
import subprocess
import sys

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.exports import export_bake
from renderer.exports.common import trilinear_irradiance
from renderer.formats import read_accessor
from renderer.sampling import load_bake, sample_volume_irradiance
from renderer.sh import LAMBERT, laplacian_window, sh_basis
from tests import scenes
from tests.js_tools import need_chromium, need_node_package, run_node

VOLUMES = [
    {"name": "room", "min": [-0.9, 0.1, -0.9], "max": [0.9, 1.9, 0.9], "resolution": [4, 3, 5]},
    {"name": "tilted", "center": [0.2, 1.0, 0.1], "half_extents": [0.5, 0.4, 0.5],
     "rotation": [0, 0.3826834, 0, 0.9238795], "resolution": [3, 2, 3]},
]
SIZES = {5126: 4, 5121: 1, 5125: 4}
COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


@pytest.fixture(scope="module")
def bake_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("exports") / "bake"
    bake_scene(scenes.cornell_room(), VOLUMES, out, preset="draft")
    return out


def _windowed(vol):
    sh = vol.sh.copy()
    if vol.sh_window is not None:
        sh = sh * laplacian_window(vol.sh_window)[:, :, None]
    return sh


# ---- glTF ----------------------------------------------------------------------------------------


def _check_accessor(acc, view, array):
    array = np.asarray(array).astype({5126: np.float32, 5121: np.uint8, 5125: np.uint32}[acc["componentType"]])
    comps = COMPONENTS[acc["type"]]
    assert acc["count"] * comps == array.size, acc["name"]
    assert acc["count"] * comps * SIZES[acc["componentType"]] == view["byteLength"], acc["name"]
    if array.ndim >= 2 and array.shape[-1] in (2, 3, 4):
        assert comps == array.shape[-1], acc["name"]
    if "min" in acc:
        flat = array.reshape(acc["count"], comps)
        assert len(acc["min"]) == len(acc["max"]) == comps
        np.testing.assert_array_equal(np.asarray(acc["min"], flat.dtype), flat.min(axis=0))
        np.testing.assert_array_equal(np.asarray(acc["max"], flat.dtype), flat.max(axis=0))


def test_manifest_accessors_are_valid_gltf_accessors(bake_dir):
    manifest = json.loads((bake_dir / "manifest.json").read_text())
    data = np.load(bake_dir / "probes.npz")
    sh = next(a for a in manifest["accessors"] if a["name"] == "v0_sh")
    n = int(np.prod(data["v0_resolution"]))
    assert (sh["type"], sh["count"], len(sh["min"])) == ("VEC3", n * 9, 3)
    for acc in manifest["accessors"]:
        _check_accessor(acc, manifest["bufferViews"][acc["bufferView"]], data[acc["name"]])
        np.testing.assert_array_equal(read_accessor(bake_dir, manifest, acc["name"]),
                                      data[acc["name"]].astype(read_accessor(bake_dir, manifest, acc["name"]).dtype))


def test_gltf_export_passes_the_khronos_validator_and_reads_back(bake_dir, tmp_path):
    need_node_package("gltf-validator")
    export_bake(bake_dir, "gltf", tmp_path)
    report = run_node("validate_gltf.mjs", tmp_path / "probes.gltf")
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"]
    doc = json.loads((tmp_path / "probes.gltf").read_text())
    blob = (tmp_path / "probes.bin").read_bytes()
    data = np.load(bake_dir / "probes.npz")
    dtypes = {5126: "<f4", 5121: "u1", 5125: "<u4"}
    for acc in doc["accessors"]:
        view = doc["bufferViews"][acc["bufferView"]]
        comps = COMPONENTS[acc["type"]]
        values = np.frombuffer(blob, dtypes[acc["componentType"]], acc["count"] * comps, view["byteOffset"])
        want = data[acc["name"]]
        _check_accessor(acc, view, want)
        np.testing.assert_array_equal(values.reshape(want.shape), want.astype(values.dtype))


# ---- Bevy ----------------------------------------------------------------------------------------


def _decode_e5b9g9r9(words):
    """An independent RGB9E5 decode (EXT_texture_shared_exponent: m * 2^(e - 15 - 9))."""
    w = words.astype(np.int64)
    e = (w >> 27) - 24
    return np.stack([w & 511, (w >> 9) & 511, (w >> 18) & 511], axis=-1) * np.exp2(e)[..., None]


def _read_ktx2(path):
    doc = run_node("read_ktx2.mjs", path)
    words = np.frombuffer(base64.b64decode(doc["levels"][0]["data"]), "<u4")
    return doc, words


def test_bevy_ktx2_reads_back_as_the_ambient_cubes(bake_dir, tmp_path):
    need_node_package("ktx-parse")
    result = export_bake(bake_dir, "bevy", tmp_path)
    meta = json.loads((tmp_path / "bevy.json").read_text())
    bake = load_bake(bake_dir)
    assert [v["volume"] for v in meta["volumes"]] == [0, 1] and result.skipped == []
    axes = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    for entry in meta["volumes"]:
        vol = bake.volumes[entry["volume"]]
        nx, ny, nz = (int(v) for v in vol.resolution)
        doc, words = _read_ktx2(tmp_path / entry["file"])
        assert (doc["vkFormat"], doc["typeSize"], doc["levelCount"], doc["supercompressionScheme"]) == (123, 4, 1, 0)
        assert (doc["pixelWidth"], doc["pixelHeight"], doc["pixelDepth"]) == (nx, 2 * ny, 3 * nz)
        assert doc["keyValue"].get("KTXwriter", "").startswith("probebake")
        texels = _decode_e5b9g9r9(words).reshape(3 * nz, 2 * ny, nx, 3)
        # E(axis) / pi per probe, straight from the SH
        e = np.einsum("ak,pkc->pac", sh_basis(axes) * LAMBERT, _windowed(vol)) / np.pi
        e = np.maximum(e, 0).reshape(nz, ny, nx, 6, 3)
        for axis in range(3):
            for sign in range(2):
                got = texels[axis * nz:(axis + 1) * nz, sign * ny:(sign + 1) * ny]
                want = e[:, :, :, 2 * axis + sign]
                tol = np.maximum(want.max(axis=-1, keepdims=True), 1e-30) * 2.0 ** -8
                assert (np.abs(got - want) <= tol).all(), (entry["volume"], axis, sign)
        # the Transform puts Bevy's voxel centres on our probes
        t = entry["transform"]
        x, y, z, w = t["rotation"]
        rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        idx = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
        unit = (idx + 0.5) / np.array([nx, ny, nz]) - 0.5
        world = (unit * t["scale"]) @ rot.T + t["translation"]
        probe = idx[:, 0] + nx * (idx[:, 1] + ny * idx[:, 2])
        np.testing.assert_allclose(world, vol.grid_positions[probe], atol=1e-5)


def test_bevy_example_file_reads_with_the_same_reader(scenes_dir, bake_dir, tmp_path):
    need_node_package("ktx-parse")
    doc, words = _read_ktx2(scenes_dir / "bevy_irradiance_volume_example" / "Example.vxgi.ktx2")
    assert (doc["vkFormat"], doc["pixelWidth"], doc["pixelHeight"], doc["pixelDepth"]) == (123, 8, 16, 9)
    assert doc["pixelHeight"] % 2 == 0 and doc["pixelDepth"] % 3 == 0
    texels = _decode_e5b9g9r9(words)
    assert texels.shape == (8 * 16 * 9, 3) and np.isfinite(texels).all() and texels.max() > 0
    export_bake(bake_dir, "bevy", tmp_path)
    ours, _ = _read_ktx2(tmp_path / "v0.ktx2")
    assert ours["dataFormatDescriptor"] == doc["dataFormatDescriptor"]


# ---- three.js ------------------------------------------------------------------------------------


def _texture3d(atlas, uvw):
    """Hardware trilinear filtering of an RGBA (D, H, W, 4) texture, clamp-to-edge, texel centres
    at (i + 0.5) / size: what WebGL's LINEAR filter computes."""
    size = np.array(atlas.shape[2::-1][:3], float)          # (W, H, D)
    x = uvw * size - 0.5
    i0 = np.floor(x).astype(int)
    f = x - i0
    out = np.zeros((len(uvw), 4))
    for corner in range(8):
        off = np.array([corner & 1, (corner >> 1) & 1, (corner >> 2) & 1])
        idx = np.clip(i0 + off, 0, size.astype(int) - 1)
        w = np.prod(np.where(off == 1, f, 1 - f), axis=1)
        out += w[:, None] * atlas[idx[:, 2], idx[:, 1], idx[:, 0]]
    return out


def _three_irradiance_numpy(atlas, lo, hi, res, points, normals):
    """lightprobes_pars_fragment's getLightProbeGridIrradiance, line by line, in numpy."""
    res = np.asarray(res, float)
    spacing = (hi - lo) / res
    uvw = np.clip((points + normals * spacing * 0.5 - lo) / (hi - lo), 0.5 / res, 1 - 0.5 / res)
    padded = res[2] + 2
    depth = 7 * padded
    s = [_texture3d(atlas, np.column_stack([uvw[:, :2], (uvw[:, 2] * res[2] + 1 + t * padded) / depth]))
         for t in range(7)]
    c = np.concatenate(s, axis=1)[:, :27].reshape(-1, 9, 3)
    return np.maximum(np.einsum("nk,nkc->nc", sh_basis(normals) * LAMBERT, c), 0)


def _random_queries(vol, rng, count):
    lo, hi = vol.center - vol.half_extents * 1.25, vol.center + vol.half_extents * 1.25
    points = rng.uniform(lo, hi, (count, 3))
    normals = rng.normal(size=(count, 3))
    return points, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def _rel(a, b, level):
    return np.abs(a - b).max(axis=1) / level


def test_threejs_atlas_follows_three_js_layout(bake_dir, tmp_path, rng):
    export_bake(bake_dir, "threejs", tmp_path)
    doc = json.loads((tmp_path / "lightprobegrid.json").read_text())
    assert [v["volume"] for v in doc["volumes"]] == [0] and doc["skipped"][0]["volume"] == 1
    entry = doc["volumes"][0]
    nx, ny, nz = entry["resolution"]
    blob = (tmp_path / "lightprobegrid.bin").read_bytes()
    atlas = np.frombuffer(blob, "<f4", entry["atlas"]["byteLength"] // 4, entry["atlas"]["byteOffset"])
    atlas = atlas.reshape(7 * (nz + 2), ny, nx, 4)
    vol = load_bake(bake_dir).volumes[0]
    lo, hi = np.array(entry["boundsMin"]), np.array(entry["boundsMax"])
    # three.js's getProbePosition: min + (i + 0.5) size / n is our lattice point
    np.testing.assert_allclose(lo + (np.array([0, 0, 0]) + 0.5) * (hi - lo) / [nx, ny, nz],
                               vol.grid_positions[0], atol=1e-6)
    np.testing.assert_allclose(lo + (np.array([nx, ny, nz]) - 0.5) * (hi - lo) / [nx, ny, nz],
                               vol.grid_positions[-1], atol=1e-6)
    points, normals = _random_queries(vol, rng, 500)
    got = _three_irradiance_numpy(atlas.astype(np.float64), lo, hi, (nx, ny, nz), points, normals)
    want = trilinear_irradiance(vol, points + normals * vol.cell_size * 0.5, normals)
    assert _rel(got, want, want.mean()).max() < 1e-5


def test_threejs_lightprobegrid_in_chromium_equals_plain_trilinear(bake_dir, tmp_path, rng):
    need_chromium()
    export_bake(bake_dir, "threejs", tmp_path)
    bake = load_bake(bake_dir)
    vol = bake.volumes[0]
    points, normals = _random_queries(vol, rng, 1000)
    query = tmp_path / "query.json"
    query.write_text(json.dumps({"volume": 0, "points": points.tolist(), "normals": normals.tolist()}))
    result = run_node("threejs_grid_sample.mjs", tmp_path, query)
    assert result["console_errors"] == [] and result["error"] == 0
    got = np.array(result["irradiance"])
    want = trilinear_irradiance(vol, points + normals * vol.cell_size * 0.5, normals)
    level = want.mean()
    assert _rel(got, want, np.maximum(want.max(axis=1), 0.05 * level)).max() < 1e-3
    # what our own weights (backface, visibility, confidence) change, for the record
    ours, _ = sample_volume_irradiance(bake, 0, points, normals)
    print(f"threejs vs plain trilinear: max rel {_rel(got, want, level).max():.2e}; "
          f"our full weights vs plain: mean rel {_rel(ours, want, level).mean():.3f}")


# ---- CLI -----------------------------------------------------------------------------------------


def test_export_cli(bake_dir, tmp_path):
    run = [sys.executable, "-m", "service.cli", "export", str(bake_dir)]
    proc = subprocess.run([*run, "--format", "threejs", "--out", str(tmp_path / "t")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "volume 1 not exported: rotated" in proc.stdout
    assert (tmp_path / "t" / "lightprobegrid.json").is_file()
    proc = subprocess.run([*run, "--format", "unity"], capture_output=True, text=True)
    assert proc.returncode == 2 and "invalid choice" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "service.cli", "export", str(tmp_path), "--format", "gltf"],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "not a bake output folder" in proc.stderr


def test_rgb9e5_encoding_against_an_independent_decode(rng):
    from renderer.exports.bevy import RGB9E5_MAX, encode_rgb9e5

    values = np.abs(rng.normal(size=(5000, 3))) * np.exp(rng.uniform(-20, 12, (5000, 1)))
    values[:10] = 0.0
    values[10] = [1e9, 0.5, np.inf]
    values[11] = [np.nan, 1.0, 2.0]
    got = _decode_e5b9g9r9(encode_rgb9e5(values))
    assert np.isfinite(got).all() and (got >= 0).all()
    np.testing.assert_array_equal(got[:10], 0.0)
    assert got[10].max() <= RGB9E5_MAX and got[10, 0] == pytest.approx(RGB9E5_MAX)
    ok = np.isfinite(values).all(axis=1) & (values.max(axis=1) < RGB9E5_MAX)
    ok[:12] = False
    err = np.abs(got[ok] - values[ok]).max(axis=1)
    # shared exponent, 9-bit mantissas rounded: half a step, the step 2^(e - 24) of the largest
    # channel's exponent (at most 2^-8 of it), never below 2^-24 (the smallest exponent)
    bound = np.maximum(values[ok].max(axis=1) * 2.0 ** -9, 2.0 ** -25)
    assert (err <= bound * (1 + 1e-9)).all()
