"""glTF ingest (renderer.scene) and material evaluation (renderer.materials).

Two kinds of tests:
- tiny glTF files built here in tmp_path (no external files needed);
- the public sample scenes in $PROBEBAKE_SCENES (skipped, with the reason shown,
  when the variable is unset or the folder is missing).
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import math
import os
import struct
import warnings
from pathlib import Path
from urllib.parse import quote_from_bytes, unquote

import numpy as np
import pytest

from renderer.materials import sample_texture, surface_albedo, surface_emission
from renderer.scene import load_scene, texture_transform_matrix, triangulate
from renderer.scene_types import Material, Scene, SceneError, Texture

# --------------------------------------------------------------------------- a tiny glTF writer

FLOAT, UBYTE, USHORT, UINT = 5126, 5121, 5123, 5125
_DTYPES = {FLOAT: "<f4", UBYTE: "<u1", USHORT: "<u2", UINT: "<u4", 5120: "<i1", 5122: "<i2"}
_TYPES = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4"}

TRIANGLE = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)  # CCW seen from +Z


class GltfBuilder:
    """Builds a glTF JSON plus one binary buffer in memory; writes .gltf+.bin or .glb."""

    def __init__(self) -> None:
        self.json: dict = {
            "asset": {"version": "2.0"},
            "scene": 0,
            "scenes": [{"nodes": []}],
            "nodes": [],
            "meshes": [],
            "accessors": [],
            "bufferViews": [],
            "buffers": [],
        }
        self.blob = bytearray()

    def view(self, data: bytes, stride: int | None = None) -> int:
        while len(self.blob) % 4:
            self.blob.append(0)
        view = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": len(data)}
        if stride:
            view["byteStride"] = stride
        self.blob.extend(data)
        self.json["bufferViews"].append(view)
        return len(self.json["bufferViews"]) - 1

    def accessor(self, values, component=FLOAT, **extra) -> int:
        arr = np.asarray(values)
        arr = arr.reshape(len(arr), -1)
        acc = {
            "bufferView": self.view(arr.astype(_DTYPES[component]).tobytes()),
            "componentType": component,
            "count": len(arr),
            "type": _TYPES[arr.shape[1]],
            **extra,
        }
        self.json["accessors"].append(acc)
        return len(self.json["accessors"]) - 1

    def mesh(self, positions, indices=None, mode=None, material=None, name="mesh", **attributes) -> int:
        attrs = {"POSITION": self.accessor(positions)}
        for key, values in attributes.items():
            attrs[key] = self.accessor(values)
        prim: dict = {"attributes": attrs}
        if indices is not None:
            prim["indices"] = self.accessor(np.asarray(indices).reshape(-1, 1), UINT)
        if mode is not None:
            prim["mode"] = mode
        if material is not None:
            prim["material"] = material
        self.json["meshes"].append({"name": name, "primitives": [prim]})
        return len(self.json["meshes"]) - 1

    def node(self, root: bool = True, **fields) -> int:
        self.json["nodes"].append(fields)
        index = len(self.json["nodes"]) - 1
        if root:
            self.json["scenes"][0]["nodes"].append(index)
        return index

    def material(self, **fields) -> int:
        self.json.setdefault("materials", []).append(fields)
        return len(self.json["materials"]) - 1

    def image_texture(self, rgba_u8: np.ndarray, sampler: dict | None = None) -> int:
        """A PNG in a data: URI -> texture index."""
        from PIL import Image

        png = io.BytesIO()
        Image.fromarray(np.asarray(rgba_u8, np.uint8)).save(png, format="PNG")
        self.json.setdefault("images", []).append(
            {"uri": "data:image/png;base64," + base64.b64encode(png.getvalue()).decode()}
        )
        texture = {"source": len(self.json["images"]) - 1}
        if sampler is not None:
            self.json.setdefault("samplers", []).append(sampler)
            texture["sampler"] = len(self.json["samplers"]) - 1
        self.json.setdefault("textures", []).append(texture)
        return len(self.json["textures"]) - 1

    def write(
        self, folder: Path, name: str = "scene.gltf", glb: bool = False, bin_uri: str | None = None
    ) -> Path:
        gltf = json.loads(json.dumps(self.json))
        data = bytes(self.blob) + b"\0" * (-len(self.blob) % 4)
        if glb:
            gltf["buffers"] = [{"byteLength": len(data)}]
            js = json.dumps(gltf).encode()
            js += b" " * (-len(js) % 4)
            body = (
                struct.pack("<II", len(js), 0x4E4F534A)
                + js
                + struct.pack("<II", len(data), 0x004E4942)
                + data
            )
            out = folder / name
            out.write_bytes(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body)
            return out
        bin_uri = bin_uri or Path(name).stem + ".bin"
        gltf["buffers"] = [{"byteLength": len(data), "uri": bin_uri}]
        if ":" not in bin_uri and "/" not in unquote(bin_uri):  # a plain file name beside the .gltf
            (folder / unquote(bin_uri)).write_bytes(data)
        out = folder / name
        out.write_text(json.dumps(gltf))
        return out


def one_triangle(**node_fields) -> GltfBuilder:
    b = GltfBuilder()
    b.node(mesh=b.mesh(TRIANGLE, indices=[0, 1, 2]), **node_fields)
    return b


# --------------------------------------------------------------------------- basics


def test_single_triangle_gltf_and_glb(tmp_path):
    b = one_triangle()
    scene_gltf = load_scene(b.write(tmp_path, "t.gltf"))
    glb_path = b.write(tmp_path, "t.glb", glb=True)
    scene_glb = load_scene(glb_path)
    for scene in (scene_gltf, scene_glb):
        assert scene.triangles.shape == (1, 3, 3) and scene.triangles.dtype == np.float64
        np.testing.assert_array_equal(scene.triangles[0], TRIANGLE)
        np.testing.assert_allclose(scene.face_normals[0], [0, 0, 1])
        assert scene.material_index.tolist() == [0]
        (mat,) = scene.materials
        assert mat.name == "default" and not mat.double_sided
        np.testing.assert_array_equal(mat.base_color, [0.8, 0.8, 0.8])
        assert len(scene.uv_sets) == 1 and scene.uv_sets[0].shape == (1, 3, 2)
        assert scene.uv_sets[0].dtype == np.float32 and not scene.uv_sets[0].any()
    assert scene_glb.source_hash == hashlib.sha256(glb_path.read_bytes()).hexdigest()
    expected = hashlib.sha256((tmp_path / "t.gltf").read_bytes() + (tmp_path / "t.bin").read_bytes())
    assert scene_gltf.source_hash == expected.hexdigest()


def test_source_hash_covers_external_buffer(tmp_path):
    path = one_triangle().write(tmp_path, "t.gltf")
    before = load_scene(path).source_hash
    data = bytearray((tmp_path / "t.bin").read_bytes())
    data[4:8] = struct.pack("<f", 0.5)  # move the first vertex's y
    (tmp_path / "t.bin").write_bytes(bytes(data))
    after = load_scene(path)
    assert after.source_hash != before
    assert after.triangles[0, 0, 1] == 0.5


def test_interleaved_buffer_view_with_byte_stride(tmp_path):
    b = GltfBuilder()
    uv = np.array([[0, 0], [1, 0], [0, 1]], np.float32)
    interleaved = np.concatenate([TRIANGLE.astype(np.float32), uv], axis=1)  # 20 bytes per vertex
    view = b.view(interleaved.tobytes(), stride=20)
    b.json["accessors"] += [
        {"bufferView": view, "byteOffset": 0, "componentType": FLOAT, "count": 3, "type": "VEC3"},
        {"bufferView": view, "byteOffset": 12, "componentType": FLOAT, "count": 3, "type": "VEC2"},
    ]
    b.json["meshes"].append({"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}}]})
    b.node(mesh=0)
    scene = load_scene(b.write(tmp_path))
    np.testing.assert_array_equal(scene.triangles[0], TRIANGLE)
    np.testing.assert_array_equal(scene.uv_sets[0][0], uv)


def test_trs_and_matrix_node_hierarchy(tmp_path):
    b = GltfBuilder()
    mesh = b.mesh(TRIANGLE, indices=[0, 1, 2])
    child = b.node(root=False, mesh=mesh, translation=[0, 0, 5])
    # parent: rotate 90 degrees about +Y, then translate (1, 2, 3); given as a column-major matrix
    m = np.array([[0, 0, 1, 1], [0, 1, 0, 2], [-1, 0, 0, 3], [0, 0, 0, 1]], float)
    b.node(children=[child], matrix=m.T.reshape(-1).tolist())
    scene = load_scene(b.write(tmp_path))
    local = TRIANGLE + [0, 0, 5]
    expected = local @ m[:3, :3].T + m[:3, 3]
    np.testing.assert_allclose(scene.triangles[0], expected, atol=1e-12)
    # the same rotation as a TRS quaternion gives the same triangle
    b2 = GltfBuilder()
    mesh = b2.mesh(TRIANGLE, indices=[0, 1, 2])
    child = b2.node(root=False, mesh=mesh, translation=[0, 0, 5])
    s = math.sqrt(0.5)
    b2.node(children=[child], translation=[1, 2, 3], rotation=[0, s, 0, s])
    np.testing.assert_allclose(load_scene(b2.write(tmp_path, "trs.gltf")).triangles[0], expected, atol=1e-12)


@pytest.mark.parametrize(
    "scale, flipped",
    [([-1, 1, 1], True), ([1, -2, 1], True), ([-1, -1, 1], False), ([-1, -1, -1], True), ([2, 3, 4], False)],
)
def test_negative_determinant_flips_winding(tmp_path, scale, flipped):
    scene = load_scene(one_triangle(scale=scale).write(tmp_path))
    mirrored = TRIANGLE * scale
    corners = [0, 2, 1] if flipped else [0, 1, 2]
    np.testing.assert_allclose(scene.triangles[0], mirrored[corners])
    # The geometric normal is the transformed surface normal (inverse transpose), never the back.
    normal_transformed = np.array([0, 0, 1.0]) / np.asarray(scale, float)
    assert scene.face_normals[0] @ normal_transformed > 0


def test_nested_negative_scales_cancel(tmp_path):
    b = GltfBuilder()
    child = b.node(root=False, mesh=b.mesh(TRIANGLE, indices=[0, 1, 2]), scale=[1, 1, -1])
    b.node(children=[child], scale=[-1, 1, 1])
    scene = load_scene(b.write(tmp_path))
    np.testing.assert_allclose(scene.triangles[0], TRIANGLE * [-1, 1, -1])  # det +1: winding kept


def test_uv_follow_the_winding_flip(tmp_path):
    b = GltfBuilder()
    uv = np.array([[0, 0], [1, 0], [0, 1]], float)
    b.node(mesh=b.mesh(TRIANGLE, indices=[0, 1, 2], TEXCOORD_0=uv), scale=[-1, 1, 1])
    scene = load_scene(b.write(tmp_path))
    np.testing.assert_array_equal(scene.uv_sets[0][0], uv[[0, 2, 1]])


def test_sparse_accessor_overrides_values(tmp_path):
    b = GltfBuilder()
    quad = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    pos = b.accessor(quad)
    idx_view = b.view(np.array([2, 3], np.uint16).tobytes())
    val_view = b.view(np.array([[1, 4, 0], [0, 4, 0]], np.float32).tobytes())
    b.json["accessors"][pos]["sparse"] = {
        "count": 2,
        "indices": {"bufferView": idx_view, "componentType": USHORT},
        "values": {"bufferView": val_view},
    }
    ind = b.accessor(np.array([0, 1, 2, 0, 2, 3]).reshape(-1, 1), UINT)
    b.json["meshes"].append({"primitives": [{"attributes": {"POSITION": pos}, "indices": ind}]})
    b.node(mesh=0)
    scene = load_scene(b.write(tmp_path))
    assert scene.bounds[1, 1] == 4.0
    np.testing.assert_allclose(scene.triangles[1], [[0, 0, 0], [1, 4, 0], [0, 4, 0]])


def test_sparse_accessor_without_buffer_view_starts_from_zeros(tmp_path):
    b = GltfBuilder()
    idx_view = b.view(np.array([1, 2], np.uint8).tobytes())
    val_view = b.view(np.array([[1, 0, 0], [0, 1, 0]], np.float32).tobytes())
    b.json["accessors"].append(
        {
            "componentType": FLOAT,
            "count": 3,
            "type": "VEC3",
            "sparse": {
                "count": 2,
                "indices": {"bufferView": idx_view, "componentType": UBYTE},
                "values": {"bufferView": val_view},
            },
        }
    )
    b.json["meshes"].append({"primitives": [{"attributes": {"POSITION": 0}}]})
    b.node(mesh=0)
    np.testing.assert_array_equal(load_scene(b.write(tmp_path)).triangles[0], TRIANGLE)


def test_sparse_index_out_of_range_rejected(tmp_path):
    b = GltfBuilder()
    pos = b.accessor(TRIANGLE)
    b.json["accessors"][pos]["sparse"] = {
        "count": 1,
        "indices": {"bufferView": b.view(np.array([7], np.uint8).tobytes()), "componentType": UBYTE},
        "values": {"bufferView": b.view(np.zeros(3, np.float32).tobytes())},
    }
    b.json["meshes"].append({"primitives": [{"attributes": {"POSITION": pos}}]})
    b.node(mesh=0)
    with pytest.raises(SceneError, match="sparse"):
        load_scene(b.write(tmp_path))


# A regular hexagon fan / strip around the origin in the XY plane, seen from +Z.
_HEX = np.array([[0, 0, 0]] + [[math.cos(a), math.sin(a), 0] for a in np.arange(7) * math.pi / 3], float)


def test_triangle_fan(tmp_path):
    b = GltfBuilder()
    b.node(mesh=b.mesh(_HEX, mode=6))  # no indices: 8 vertices -> 6 triangles
    scene = load_scene(b.write(tmp_path))
    assert scene.triangle_count == 6
    np.testing.assert_allclose(scene.face_normals, np.tile([0, 0, 1.0], (6, 1)), atol=1e-12)
    np.testing.assert_allclose(scene.triangle_areas.sum(), 3 * math.sqrt(3) / 2)
    np.testing.assert_array_equal(scene.triangles[:, 0], np.zeros((6, 3)))


def test_triangle_strip(tmp_path):
    b = GltfBuilder()
    # a ladder up +Y: bottom-right / top-left vertices alternate; every triangle is CCW from +Z
    strip = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 2, 0], [1, 2, 0]], float)
    b.node(mesh=b.mesh(strip, indices=range(6), mode=5))
    scene = load_scene(b.write(tmp_path))
    assert scene.triangle_count == 4
    np.testing.assert_allclose(scene.face_normals, np.tile([0, 0, 1.0], (4, 1)), atol=1e-12)
    np.testing.assert_allclose(scene.triangle_areas, 0.5)


def test_triangulate_rules():
    np.testing.assert_array_equal(triangulate(np.arange(7), 4), [[0, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(triangulate(np.arange(5), 5), [[0, 1, 2], [1, 3, 2], [2, 3, 4]])
    np.testing.assert_array_equal(triangulate(np.arange(5), 6), [[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    assert triangulate(np.arange(2), 5).shape == (0, 3)


def test_points_and_lines_are_dropped_with_a_warning(tmp_path):
    b = GltfBuilder()
    pos = b.accessor(TRIANGLE)
    b.json["meshes"].append(
        {
            "name": "mixed",
            "primitives": [
                {"attributes": {"POSITION": pos}, "mode": 0},
                {"attributes": {"POSITION": pos}, "mode": 1},
                {"attributes": {"POSITION": pos}, "mode": 4},
            ],
        }
    )
    b.node(mesh=0)
    scene = load_scene(b.write(tmp_path))
    assert scene.triangle_count == 1
    assert any("POINTS" in w for w in scene.warnings) and any("LINES" in w for w in scene.warnings)


def test_degenerate_triangles_are_kept_and_counted(tmp_path):
    b = GltfBuilder()
    pos = np.concatenate([TRIANGLE, [[0, 0, 0], [1, 1, 1], [2, 2, 2]]])
    b.node(mesh=b.mesh(pos, indices=[0, 1, 2, 3, 4, 5, 0, 0, 1]))
    scene = load_scene(b.write(tmp_path))
    assert scene.triangle_count == 3
    assert any("2 degenerate" in w for w in scene.warnings)


# --------------------------------------------------------------------------- instancing, scenes, limits


def test_gpu_instancing_expands_every_instance(tmp_path):
    b = GltfBuilder()
    mesh = b.mesh(TRIANGLE, indices=[0, 1, 2])
    t = b.accessor(np.array([[10, 0, 0], [0, 10, 0], [0, 0, 10]], float))
    s = math.sqrt(0.5)
    r = b.accessor(np.array([[0, 0, 0, 1], [0, 0, s, s], [0, 0, 0, 1]], float))  # 2nd: 90 deg about +Z
    sc = b.accessor(np.array([[1, 1, 1], [2, 2, 2], [-1, 1, 1]], float))  # 3rd: mirrored
    b.json["extensionsUsed"] = ["EXT_mesh_gpu_instancing"]
    b.node(
        mesh=mesh,
        translation=[0, 0, 1],
        extensions={
            "EXT_mesh_gpu_instancing": {"attributes": {"TRANSLATION": t, "ROTATION": r, "SCALE": sc}}
        },
    )
    scene = load_scene(b.write(tmp_path))
    assert scene.triangle_count == 3
    np.testing.assert_allclose(scene.triangles[0], TRIANGLE + [10, 0, 1])
    rot_z = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    np.testing.assert_allclose(scene.triangles[1], (2 * TRIANGLE) @ rot_z.T + [0, 10, 1], atol=1e-12)
    np.testing.assert_allclose(scene.triangles[2], (TRIANGLE * [-1, 1, 1])[[0, 2, 1]] + [0, 0, 11])
    np.testing.assert_allclose(scene.face_normals[:, 2], 1.0)  # every instance still faces +Z


def test_default_scene_index_is_used(tmp_path):
    b = GltfBuilder()
    first = b.node(root=False, mesh=b.mesh(TRIANGLE, indices=[0, 1, 2]))
    second = b.node(root=False, mesh=b.mesh(TRIANGLE + 5, indices=[0, 1, 2, 0, 2, 1]))
    b.json["scenes"] = [{"nodes": [first]}, {"nodes": [second]}]
    b.json["scene"] = 1
    scene = load_scene(b.write(tmp_path))
    assert scene.triangle_count == 2 and scene.bounds[0, 0] == 5


def test_max_triangles(tmp_path):
    b = GltfBuilder()
    b.node(mesh=b.mesh(_HEX, mode=6))
    path = b.write(tmp_path)
    assert load_scene(path, max_triangles=6).triangle_count == 6
    with pytest.raises(SceneError, match="more than 5 triangles"):
        load_scene(path, max_triangles=5)


def test_quantized_normalized_texcoords(tmp_path):
    b = GltfBuilder()
    mesh = b.mesh(TRIANGLE, indices=[0, 1, 2])
    b.json["meshes"][mesh]["primitives"][0]["attributes"]["TEXCOORD_0"] = b.accessor(
        np.array([[0, 0], [65535, 0], [0, 32768]]), USHORT, normalized=True
    )
    b.json["extensionsUsed"] = b.json["extensionsRequired"] = ["KHR_mesh_quantization"]
    b.node(mesh=mesh)
    uv = load_scene(b.write(tmp_path)).uv_sets[0][0]
    np.testing.assert_allclose(uv, [[0, 0], [1, 0], [0, 32768 / 65535]], rtol=1e-6)


def test_uv_sets_zero_where_missing(tmp_path):
    b = GltfBuilder()
    uv0 = np.array([[0, 0], [1, 0], [0, 1]], float)
    b.node(mesh=b.mesh(TRIANGLE, TEXCOORD_0=uv0, TEXCOORD_1=uv0 * 0.5))
    b.node(mesh=b.mesh(TRIANGLE + 2))
    scene = load_scene(b.write(tmp_path))
    assert len(scene.uv_sets) == 2
    np.testing.assert_array_equal(scene.uv_sets[1][0], uv0 * 0.5)
    assert not scene.uv_sets[0][1].any() and not scene.uv_sets[1][1].any()


# --------------------------------------------------------------------------- materials and textures


def test_material_factors_are_exact(tmp_path):
    b = one_triangle()
    b.material(
        name="m",
        doubleSided=True,
        pbrMetallicRoughness={"baseColorFactor": [0.123456, 0.5, 0.987654, 1]},
        emissiveFactor=[0.1, 0.5, 0.9],
        extensions={"KHR_materials_emissive_strength": {"emissiveStrength": 4}},
    )
    b.json["meshes"][0]["primitives"][0]["material"] = 0
    b.json["extensionsUsed"] = ["KHR_materials_emissive_strength"]
    scene = load_scene(b.write(tmp_path))
    (m,) = scene.materials
    assert m.name == "m" and m.double_sided
    np.testing.assert_array_equal(m.base_color, [0.123456, 0.5, 0.987654])  # not 8-bit quantised
    np.testing.assert_allclose(m.emissive, [0.4, 2.0, 3.6], rtol=1e-12)


def test_texture_transform_matrix_follows_the_extension():
    # The extension's example: offset (0, 1), rotation pi/2, scale 0.5 uses exactly the lower-left
    # quadrant of the image (u in [0, 0.5], v in [0.5, 1]; v grows downwards).
    m = texture_transform_matrix((0, 1), math.pi / 2, (0.5, 0.5))
    corners = np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float) @ m.T
    np.testing.assert_allclose(np.sort(corners[:, 0]), [0, 0, 0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(np.sort(corners[:, 1]), [0.5, 0.5, 1, 1], atol=1e-12)
    # The rotation turns the UVs: u axis -> (cos, -sin) (counter-clockwise in a v-down frame).
    r = texture_transform_matrix(rotation=0.3)
    np.testing.assert_allclose(r @ [1, 0, 1], [math.cos(0.3), -math.sin(0.3), 1])
    np.testing.assert_allclose(
        texture_transform_matrix((0.5, -1), 0, (2, 3)), [[2, 0, 0.5], [0, 3, -1], [0, 0, 1]]
    )


def test_texture_reference_reads_texcoord_transform_and_sampler(tmp_path):
    b = one_triangle()
    tex = b.image_texture(np.full((2, 2, 4), 255), sampler={"wrapS": 33071, "wrapT": 33648})
    b.material(
        pbrMetallicRoughness={
            "baseColorTexture": {
                "index": tex,
                "texCoord": 0,
                "extensions": {
                    "KHR_texture_transform": {
                        "offset": [0.25, 0.5],
                        "rotation": 0.1,
                        "scale": [2, 3],
                        "texCoord": 1,
                    }
                },
            }
        },
        emissiveTexture={"index": tex, "texCoord": 1},
    )
    b.json["meshes"][0]["primitives"][0]["material"] = 0
    b.json["extensionsUsed"] = b.json["extensionsRequired"] = ["KHR_texture_transform"]
    scene = load_scene(b.write(tmp_path))
    base, emissive = scene.materials[0].base_color_texture, scene.materials[0].emissive_texture
    assert base.texcoord == 1 and emissive.texcoord == 1  # the extension overrides texCoord
    assert (base.wrap_s, base.wrap_t) == (33071, 33648)
    np.testing.assert_allclose(base.uv_transform, texture_transform_matrix((0.25, 0.5), 0.1, (2, 3)))
    np.testing.assert_array_equal(emissive.uv_transform, np.eye(3))
    assert any("TEXCOORD_1" in w for w in scene.warnings)  # the primitive has no TEXCOORD_1


def test_colour_textures_are_decoded_from_srgb(tmp_path):
    b = one_triangle()
    img = np.zeros((1, 4, 4), np.uint8)
    img[0, :, 0] = [0, 10, 128, 255]
    img[0, :, 3] = 128
    tex = b.image_texture(img)
    b.material(pbrMetallicRoughness={"baseColorTexture": {"index": tex}})
    b.json["meshes"][0]["primitives"][0]["material"] = 0
    image = load_scene(b.write(tmp_path)).materials[0].base_color_texture.image
    assert image.shape == (1, 4, 4) and image.dtype == np.float32
    c = np.array([0, 10, 128, 255]) / 255.0
    srgb = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    np.testing.assert_allclose(image[0, :, 0], srgb, rtol=1e-5)
    np.testing.assert_allclose(image[0, :, 3], 128 / 255, rtol=1e-6)  # alpha stays linear
    assert abs(image[0, 2, 0] - 0.2158605) < 1e-5


def _texture(pixels, wrap=10497, transform=None) -> Texture:
    return Texture(
        image=np.asarray(pixels, np.float32),
        uv_transform=np.eye(3) if transform is None else transform,
        wrap_s=wrap,
        wrap_t=wrap,
    )


def test_sample_texture_bilinear_and_origin_top_left():
    img = np.zeros((2, 2, 4), np.float32)
    img[0, 0] = [1, 0, 0, 1]  # top-left
    img[0, 1] = [0, 1, 0, 1]  # top-right
    img[1, 0] = [0, 0, 1, 1]  # bottom-left
    img[1, 1] = [1, 1, 1, 1]  # bottom-right
    tex = _texture(img, wrap=33071)
    centres = np.array([[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]])
    np.testing.assert_allclose(sample_texture(tex, centres), img.reshape(4, 4))
    np.testing.assert_allclose(sample_texture(tex, [[0.5, 0.5]])[0], img.reshape(4, 4).mean(0))
    np.testing.assert_allclose(sample_texture(tex, [[0.5, 0.25]])[0], [0.5, 0.5, 0, 1])
    out = sample_texture(tex, np.zeros((0, 2)))
    assert out.shape == (0, 4) and out.dtype == np.float32


def test_sample_texture_wrap_modes():
    row = np.zeros((1, 4, 4), np.float32)
    row[0, :, 0] = [0, 1, 2, 3]
    u = np.array([1.125, -0.125, 1.375])  # texel centres past either edge
    uv = np.stack([u, np.full(3, 0.5)], axis=1)
    np.testing.assert_allclose(sample_texture(_texture(row, 10497), uv)[:, 0], [0, 3, 1])  # repeat
    np.testing.assert_allclose(sample_texture(_texture(row, 33071), uv)[:, 0], [3, 0, 3])  # clamp
    np.testing.assert_allclose(sample_texture(_texture(row, 33648), uv)[:, 0], [3, 0, 2])  # mirror
    for mode in (10497, 33071, 33648):
        huge = sample_texture(_texture(row, mode), [[1e300, 0.5], [np.nan, 0.5], [-np.inf, 1e20]])
        assert np.isfinite(huge).all()
    overflowing = _texture(row, 10497, np.array([[1e300, 0, 0], [0, 1, 0], [0, 0, 1]]))
    assert np.isfinite(sample_texture(overflowing, [[1e300, 0.5]])).all()


def test_sample_texture_applies_uv_transform():
    row = np.zeros((1, 4, 4), np.float32)
    row[0, :, 0] = [0, 1, 2, 3]
    tex = _texture(row, 33071, texture_transform_matrix(offset=(0.5, 0)))
    np.testing.assert_allclose(sample_texture(tex, [[0.125, 0.5]])[:, 0], [2])


def _textured_quad_scene(base_image, emissive_image=None, base=(1, 1, 1), emissive=(0, 0, 0)) -> Scene:
    quad = np.array([[[0, 0, 0], [1, 0, 0], [1, 1, 0]], [[0, 0, 0], [1, 1, 0], [0, 1, 0]]], float)
    uv = np.array([[[0, 1], [1, 1], [1, 0]], [[0, 1], [1, 0], [0, 0]]], np.float32)
    textured = Material(
        "tex",
        base_color=np.asarray(base, float),
        emissive=np.asarray(emissive, float),
        base_color_texture=_texture(base_image, 33071),
        emissive_texture=None if emissive_image is None else _texture(emissive_image, 33071),
    )
    plain = Material("plain", base_color=np.array([2.0, 0.5, -1.0]), emissive=np.array([0, 3.0, 0]))
    return Scene(
        triangles=np.concatenate([quad, quad + [0, 0, 1]]),
        material_index=np.array([0, 0, 1, 1]),
        materials=[textured, plain],
        uv_sets=[np.concatenate([uv, uv])],
    )


def test_surface_albedo_and_emission():
    img = np.zeros((2, 2, 4), np.float32)
    img[0, 0] = [1, 0, 0, 1]
    img[0, 1] = [0, 1, 0, 1]
    img[1, 0] = [0, 0, 1, 1]
    img[1, 1] = [1, 1, 1, 1]
    scene = _textured_quad_scene(img, emissive_image=img, base=(0.5, 1, 1), emissive=(10, 10, 10))
    # triangle 0 corner 0 is uv (0, 1): the bottom-left texel (blue); corner 1 (1, 1): bottom-right (white)
    tri = np.array([0, 0, 1, 2, 3])
    bary = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1 / 3, 1 / 3, 1 / 3], [0.2, 0.3, 0.5]])
    albedo = surface_albedo(scene, tri, bary)
    assert albedo.shape == (5, 3) and albedo.dtype == np.float64
    np.testing.assert_allclose(albedo[0], [0, 0, 1])
    np.testing.assert_allclose(albedo[1], [0.5, 1, 1])
    np.testing.assert_allclose(albedo[2], [0.5, 0, 0])  # uv (0, 0): top-left red x factor 0.5
    np.testing.assert_allclose(albedo[3:], [[1, 0.5, 0], [1, 0.5, 0]])  # factor (2, .5, -1) clipped
    emission = surface_emission(scene, tri, bary)
    np.testing.assert_allclose(emission[0], [0, 0, 10])
    np.testing.assert_allclose(emission[3:], [[0, 3, 0], [0, 3, 0]])
    assert surface_albedo(scene, np.zeros(0, int), np.zeros((0, 3))).shape == (0, 3)


def test_surface_albedo_without_uv_set_reads_uv_zero():
    img = np.zeros((2, 2, 4), np.float32)
    img[0, 0] = [1, 0, 0, 1]
    scene = _textured_quad_scene(img)
    scene.materials[0].base_color_texture.texcoord = 3  # no such set: uv (0, 0)
    np.testing.assert_allclose(surface_albedo(scene, [0], [[0.2, 0.3, 0.5]]), [[1, 0, 0]])


# --------------------------------------------------------------------------- lights and cameras


def test_spot_light_in_world_space(tmp_path):
    b = one_triangle()
    b.json["extensionsUsed"] = ["KHR_lights_punctual"]
    b.json["extensions"] = {
        "KHR_lights_punctual": {
            "lights": [
                {
                    "type": "spot",
                    "color": [1, 0.5, 0.25],
                    "intensity": 30,
                    "range": 12,
                    "spot": {"innerConeAngle": 0.2, "outerConeAngle": 0.6},
                    "name": "spot",
                },
                {"type": "point"},
                {"type": "directional", "intensity": 3},
            ]
        }
    }
    s = math.sqrt(0.5)
    child = b.node(
        root=False,
        translation=[0, 0, 2],
        rotation=[-s, 0, 0, s],  # -Z turned to -Y
        extensions={"KHR_lights_punctual": {"light": 0}},
    )
    b.node(children=[child], translation=[1, 2, 3], scale=[2, 2, 2])
    b.node(translation=[4, 5, 6], extensions={"KHR_lights_punctual": {"light": 1}})
    b.node(rotation=[0, s, 0, s], extensions={"KHR_lights_punctual": {"light": 2}})  # -Z turned to -X
    spot, point, sun = load_scene(b.write(tmp_path)).lights
    assert spot.kind == "spot" and spot.name == "spot"
    np.testing.assert_allclose(spot.position, [1, 2, 7])
    np.testing.assert_allclose(spot.direction, [0, -1, 0], atol=1e-12)
    assert spot.intensity == 30 and spot.range == 12  # range is not scaled by the node
    assert (spot.inner_cone, spot.outer_cone) == (0.2, 0.6)
    np.testing.assert_array_equal(spot.color, [1, 0.5, 0.25])
    assert point.kind == "point" and point.intensity == 1.0 and point.range == math.inf
    np.testing.assert_array_equal(point.color, [1, 1, 1])
    np.testing.assert_allclose(point.position, [4, 5, 6])
    assert sun.kind == "directional" and sun.intensity == 3
    np.testing.assert_allclose(sun.direction, [-1, 0, 0], atol=1e-12)


def test_spot_light_cone_order_is_checked(tmp_path):
    b = one_triangle()
    b.json["extensions"] = {
        "KHR_lights_punctual": {
            "lights": [{"type": "spot", "spot": {"innerConeAngle": 0.7, "outerConeAngle": 0.6}}]
        }
    }
    b.node(extensions={"KHR_lights_punctual": {"light": 0}})
    with pytest.raises(SceneError, match="innerConeAngle"):
        load_scene(b.write(tmp_path))
    # equal angles (Blender's hard-edged spot) load, with the inner cone nudged inside the outer one
    b.json["extensions"]["KHR_lights_punctual"]["lights"][0]["spot"]["innerConeAngle"] = 0.6
    scene = load_scene(b.write(tmp_path))
    (spot,) = scene.lights
    assert spot.outer_cone == 0.6 and 0.599 < spot.inner_cone < 0.6
    assert any("innerConeAngle equals" in w for w in scene.warnings)


def test_perspective_camera(tmp_path):
    b = one_triangle()
    b.json["cameras"] = [
        {"type": "perspective", "perspective": {"yfov": math.radians(40), "znear": 0.1}},
        {"type": "orthographic", "orthographic": {"xmag": 1, "ymag": 1, "znear": 0, "zfar": 1}},
    ]
    s = math.sqrt(0.5)
    b.node(camera=0, translation=[0, 1, 5], rotation=[0, s, 0, s])  # looks along -X
    b.node(camera=1)
    scene = load_scene(b.write(tmp_path))
    (cam,) = scene.cameras
    np.testing.assert_allclose(cam.eye, [0, 1, 5])
    np.testing.assert_allclose(cam.target, [-1, 1, 5], atol=1e-12)
    np.testing.assert_allclose(cam.up, [0, 1, 0], atol=1e-12)
    assert cam.fov_y == pytest.approx(40)
    assert any("orthographic" in w for w in scene.warnings)


# --------------------------------------------------------------------------- bad input


def test_node_cycle_is_rejected(tmp_path):
    b = one_triangle()
    b.json["nodes"][0]["children"] = [1]
    b.node(root=False, children=[2])
    b.node(root=False, children=[0])
    with pytest.raises(SceneError, match=r"cycle.*0 -> 1 -> 2 -> 0"):
        load_scene(b.write(tmp_path))


def test_self_parent_node_is_rejected(tmp_path):
    b = one_triangle()
    b.json["nodes"][0]["children"] = [0]
    with pytest.raises(SceneError, match="cycle"):
        load_scene(b.write(tmp_path))


def test_indices_out_of_range(tmp_path):
    b = GltfBuilder()
    b.node(mesh=b.mesh(TRIANGLE, indices=[0, 1, 3], name="broken"))
    with pytest.raises(SceneError, match=r"'broken'.*out of range"):
        load_scene(b.write(tmp_path))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_positions_name_the_mesh(tmp_path, bad):
    b = GltfBuilder()
    b.node(mesh=b.mesh(np.array([[0, 0, 0], [1, 0, bad], [0, 1, 0]]), name="spiky"))
    with pytest.raises(SceneError, match=r"'spiky'.*NaN or Inf"):
        load_scene(b.write(tmp_path))


def test_overflowing_node_transform_names_the_mesh(tmp_path):
    b = GltfBuilder()
    child = b.node(root=False, mesh=b.mesh(TRIANGLE, name="far"), scale=[1e200] * 3)
    b.node(children=[child], scale=[1e200] * 3)
    with pytest.raises(SceneError, match=r"'far'.*non-finite"):
        load_scene(b.write(tmp_path))


@pytest.mark.parametrize(
    "uri, message",
    [
        ("../outside.bin", r"'\.\.'"),
        ("sub/../../outside.bin", r"'\.\.'"),
        ("%2E%2E/outside.bin", r"'\.\.'"),
        ("/etc/passwd", "absolute"),
        ("http://example.com/a.bin", "only relative"),
        ("file:///etc/passwd", "only relative"),
        ("C:/windows/a.bin", "only relative"),
    ],
)
def test_uris_outside_the_folder_are_rejected(tmp_path, uri, message):
    (tmp_path / "outside.bin").write_bytes(b"\0" * 64)
    inner = tmp_path / "inner"
    inner.mkdir()
    path = one_triangle().write(inner, bin_uri=uri)
    with pytest.raises(SceneError, match=message):
        load_scene(path)


def test_uri_encoded_file_names(tmp_path):
    path = one_triangle().write(tmp_path, "My Scene.gltf", bin_uri="My%20Buffer%20%231.bin")
    assert (tmp_path / "My Buffer #1.bin").is_file()
    assert load_scene(path).triangle_count == 1


def test_data_uri_buffer(tmp_path):
    b = one_triangle()
    blob = bytes(b.blob)
    path = b.write(
        tmp_path, bin_uri="data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    )
    assert load_scene(path).triangle_count == 1
    assert not list(tmp_path.glob("*.bin"))


def test_data_uri_larger_than_its_buffer_is_refused_before_decoding(tmp_path, monkeypatch):
    b = one_triangle()
    blob = bytes(b.blob) + b"\0" * (-len(b.blob) % 4)
    payload = base64.b64encode(blob + b"\0" * 4).decode()  # 4 bytes more than byteLength declares
    path = b.write(tmp_path, bin_uri="data:application/octet-stream;base64," + payload)
    decoded = []
    monkeypatch.setattr(base64, "b64decode", lambda *a, **k: decoded.append(a) or b"")
    with pytest.raises(SceneError, match=rf"buffers\[0\]\.uri data decodes to {len(blob) + 4} bytes.*{len(blob)}"):
        load_scene(path)
    assert decoded == []  # refused from the payload's length, nothing decoded


@pytest.mark.parametrize("wrap", ["", "\n", "\r\n  "])
def test_data_uri_of_exactly_its_byte_length_loads(tmp_path, wrap):
    b = one_triangle()
    blob = bytes(b.blob) + b"\0" * (-len(b.blob) % 4)
    encoded = base64.b64encode(blob).decode()
    payload = wrap.join(encoded[i:i + 16] for i in range(0, len(encoded), 16))  # wrapped lines
    path = b.write(tmp_path, bin_uri="data:application/octet-stream;base64," + payload)
    assert load_scene(path).triangle_count == 1


def test_percent_encoded_data_uri_larger_than_its_buffer_is_refused(tmp_path):
    b = one_triangle()
    blob = bytes(b.blob) + b"\0" * (-len(b.blob) % 4)
    path = b.write(tmp_path, bin_uri="data:application/octet-stream," + quote_from_bytes(blob + b"\0"))
    with pytest.raises(SceneError, match="decodes to"):
        load_scene(path)


def test_missing_buffer_file_is_named(tmp_path):
    path = one_triangle().write(tmp_path, bin_uri="gone.bin")
    (tmp_path / "gone.bin").unlink()
    with pytest.raises(SceneError, match="gone.bin"):
        load_scene(path)


def test_missing_scene_file(tmp_path):
    with pytest.raises(SceneError, match="not found"):
        load_scene(tmp_path / "nothing.glb")


def test_buffer_shorter_than_declared(tmp_path):
    path = one_triangle().write(tmp_path)
    gltf = json.loads(path.read_text())
    gltf["buffers"][0]["byteLength"] += 100
    path.write_text(json.dumps(gltf))
    with pytest.raises(SceneError, match="byteLength"):
        load_scene(path)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (
            lambda g: g["meshes"][0].__setitem__("primitives", {"not": "a list"}),
            "primitives must be a JSON array",
        ),
        (lambda g: g["nodes"][0].__setitem__("mesh", "zero"), "must be an integer"),
        (lambda g: g["nodes"][0].__setitem__("mesh", 7), "out of range"),
        (lambda g: g["nodes"][0].__setitem__("translation", [0, "1", 0]), "finite number"),
        (lambda g: g["nodes"][0].__setitem__("scale", [1, 1]), "3 numbers"),
        (lambda g: g["accessors"][0].__setitem__("componentType", 9999), "componentType"),
        (lambda g: g["accessors"][0].__setitem__("count", 1000), "reads"),
        (lambda g: g["meshes"][0]["primitives"][0].__setitem__("mode", 9), "mode"),
        (lambda g: g.__setitem__("scene", 3), "scene"),
        (lambda g: g.pop("asset"), "asset"),
        (lambda g: g["asset"].__setitem__("version", "1.0"), "version"),
        (lambda g: g.__setitem__("materials", [{"doubleSided": "yes"}]), "doubleSided"),
        (lambda g: g.__setitem__("materials", [{"normalTexture": {"index": 0, "scale": "big"}}]), "scale"),
    ],
)
def test_wrong_json_types_and_values(tmp_path, mutate, message):
    path = one_triangle().write(tmp_path)
    gltf = json.loads(path.read_text())
    mutate(gltf)
    path.write_text(json.dumps(gltf))
    with pytest.raises(SceneError, match=message):
        load_scene(path)


@pytest.mark.parametrize(
    "content",
    [
        b"",
        b"not json",
        b"[1, 2, 3]",
        b"\xff\xfe\x00",
        b"glTF\x02\x00\x00\x00",
        b"glTF\x01\x00\x00\x00\x14\x00\x00\x00" + b"\0" * 8,
    ],
)
def test_garbage_files(tmp_path, content):
    path = tmp_path / "bad.glb"
    path.write_bytes(content)
    with pytest.raises(SceneError):
        load_scene(path)


def test_truncated_glb(tmp_path):
    path = one_triangle().write(tmp_path, "t.glb", glb=True)
    data = path.read_bytes()
    for cut in (16, 40, len(data) - 8):
        path.write_bytes(data[:cut])
        with pytest.raises(SceneError):
            load_scene(path)


def _glb_with_padded_json(b: GltfBuilder) -> tuple[bytearray, int]:
    """(GLB bytes, JSON chunk length) of a builder's scene whose JSON chunk ends in 1-4 spaces,
    so that dropping its last byte still leaves valid JSON."""
    data = bytes(b.blob) + b"\0" * (-len(b.blob) % 4)
    gltf = json.loads(json.dumps(b.json))
    gltf["buffers"] = [{"byteLength": len(data)}]
    js = json.dumps(gltf).encode()
    js += b" " * (4 - len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(data), 0x004E4942) + data
    return bytearray(b"glTF" + struct.pack("<II", 2, 12 + len(body)) + body), len(js)


@pytest.mark.parametrize("chunk, delta", [("JSON", -1), ("JSON", 1), ("BIN", -1), ("BIN", 1)])
def test_glb_chunk_length_off_by_one_is_refused(tmp_path, chunk, delta):
    glb, json_length = _glb_with_padded_json(one_triangle())
    path = tmp_path / "t.glb"
    path.write_bytes(bytes(glb))
    assert load_scene(path).triangle_count == 1
    at = 12 if chunk == "JSON" else 20 + json_length  # the chunk's length field
    struct.pack_into("<I", glb, at, struct.unpack_from("<I", glb, at)[0] + delta)
    path.write_bytes(bytes(glb))
    with pytest.raises(SceneError, match=r"GLB chunk .*(not a multiple of 4|past the end)"):
        load_scene(path)


def test_glb_header_length_must_match_the_file(tmp_path):
    glb, _ = _glb_with_padded_json(one_triangle())
    path = tmp_path / "t.glb"
    path.write_bytes(bytes(glb) + b"\0" * 4)  # trailing bytes the header does not count
    with pytest.raises(SceneError, match="header says"):
        load_scene(path)


def test_required_extensions(tmp_path):
    b = one_triangle()
    b.json["extensionsUsed"] = b.json["extensionsRequired"] = ["KHR_materials_sheen", "EXT_fancy_thing"]
    with pytest.raises(SceneError, match="EXT_fancy_thing"):
        load_scene(b.write(tmp_path))
    b.json["extensionsUsed"] = b.json["extensionsRequired"] = ["KHR_materials_sheen"]
    scene = load_scene(b.write(tmp_path))
    assert any("KHR_materials_sheen" in w for w in scene.warnings)


@pytest.mark.parametrize("ext", ["KHR_draco_mesh_compression", "EXT_meshopt_compression"])
def test_compressed_geometry_is_not_supported(tmp_path, ext):
    b = one_triangle()
    b.json["extensionsUsed"] = [ext]
    with pytest.raises(SceneError, match="not supported"):
        load_scene(b.write(tmp_path))
    b.json["extensionsUsed"] = []
    b.json["meshes"][0]["primitives"][0]["extensions"] = {"KHR_draco_mesh_compression": {}}
    with pytest.raises(SceneError, match="not supported"):
        load_scene(b.write(tmp_path))


def test_missing_image_fails_only_when_used(tmp_path):
    b = one_triangle()
    b.json["images"] = [{"uri": "absent.png"}]
    b.json["textures"] = [{"source": 0}]
    b.material(normalTexture={"index": 0})
    b.json["meshes"][0]["primitives"][0]["material"] = 0
    assert load_scene(b.write(tmp_path)).triangle_count == 1  # a normal map is not needed
    b.json["materials"][0]["pbrMetallicRoughness"] = {"baseColorTexture": {"index": 0}}
    with pytest.raises(SceneError, match="absent.png"):
        load_scene(b.write(tmp_path))


def test_undecodable_image(tmp_path):
    b = one_triangle()
    b.json["images"] = [{"uri": "data:image/png;base64," + base64.b64encode(b"nope").decode()}]
    b.json["textures"] = [{"source": 0}]
    b.material(pbrMetallicRoughness={"baseColorTexture": {"index": 0}})
    b.json["meshes"][0]["primitives"][0]["material"] = 0
    with pytest.raises(SceneError, match="could not be decoded"):
        load_scene(b.write(tmp_path))


# --------------------------------------------------------------------------- the shared sample scenes


def _scenes_dir() -> Path | None:
    value = os.environ.get("PROBEBAKE_SCENES")
    if value and Path(value).is_dir():
        return Path(value)
    return None


@pytest.fixture(scope="module")
def scenes_dir() -> Path:
    folder = _scenes_dir()
    if folder is None:
        pytest.skip(
            "PROBEBAKE_SCENES is unset or not a folder: the shared glTF sample scenes are not available"
        )
    return folder


# (file, triangles, lights, materials in Scene.materials, uv sets). Where the count differs from
# trimesh 5.2 (the README's table), the comment says why.
SAMPLE_SCENES = [
    ("bevy_cornell_box/CornellBox.glb", 36, 0, 5, 2),
    ("cornellbox_vinc3r_gltf/cornellBox-2.80-Eevee-gltf.gltf", 4410, 0, 13, 2),
    ("godot_occlusion_room/room.glb", 63720, 0, 2, 1),
    ("bevy_pccm_room/PCCMExample.glb", 12, 1, 1, 1),
    ("bevy_irradiance_volume_example/IrradianceVolumeExample.glb", 32, 0, 4, 1),
    ("bevy_mixed_lighting_example/MixedLightingExample.gltf", 40898, 1, 8, 2),
    ("godot_zdm2/zdm2.glb", 58772, 0, 1, 1),  # no materials in the file: the default one
    ("khronos_LightsPunctualLamp/LightsPunctualLamp.gltf", 6000, 5, 3, 1),
    ("khronos_EmissiveStrengthTest/EmissiveStrengthTest.glb", 90, 0, 6, 1),
    ("khronos_SimpleSparseAccessor/SimpleSparseAccessor.gltf", 12, 0, 1, 1),
    ("khronos_SimpleInstancing/SimpleInstancing.glb", 1500, 0, 1, 1),  # trimesh: 12 (one box, not 125)
    ("khronos_MeshPrimitiveModes/MeshPrimitiveModes.gltf", 16, 0, 1, 1),  # trimesh: 10 (drops the fan's 6)
    ("khronos_MultiUVTest/MultiUVTest.glb", 12, 0, 1, 2),
    ("khronos_TextureTransformTest/TextureTransformTest.gltf", 24, 0, 9, 1),
    ("khronos_TextureTransformMultiTest/TextureTransformMultiTest.glb", 3956, 0, 29, 2),
    ("khronos_BoxInterleaved/BoxInterleaved.glb", 12, 0, 1, 1),
    ("khronos_NegativeScaleTest/NegativeScaleTest.glb", 7724, 0, 6, 1),
    ("khronos_TriangleWithoutIndices/TriangleWithoutIndices.gltf", 1, 0, 1, 1),
    ("khronos_MultipleScenes/MultipleScenes.gltf", 2, 0, 1, 1),  # scene 1: the square
    ("khronos_BoxWithSpaces/Box With Spaces.gltf", 12, 0, 1, 1),
    ("malformed/BoxBadNormals-glTF-Binary/BoxBadNormals.glb", 12, 0, 1, 1),
]


def _all_finite(scene: Scene) -> bool:
    arrays = [scene.triangles, *scene.uv_sets, scene.environment]
    for m in scene.materials:
        arrays += [m.base_color, m.emissive]
        arrays += [t.image for t in (m.base_color_texture, m.emissive_texture) if t is not None]
        arrays += [t.uv_transform for t in (m.base_color_texture, m.emissive_texture) if t is not None]
    for light in scene.lights:
        arrays += [light.color, light.position, light.direction, np.array([light.intensity])]
    for cam in scene.cameras:
        arrays += [cam.eye, cam.target, cam.up]
    return all(np.isfinite(np.asarray(a, float)).all() for a in arrays)


@pytest.mark.parametrize(
    "rel, tris, lights, materials, uv_sets", SAMPLE_SCENES, ids=[s[0] for s in SAMPLE_SCENES]
)
def test_sample_scene_counts(scenes_dir, rel, tris, lights, materials, uv_sets):
    scene = load_scene(scenes_dir / rel)
    assert scene.triangle_count == tris
    assert len(scene.lights) == lights
    assert len(scene.materials) == materials
    assert len(scene.uv_sets) == uv_sets
    assert all(uv.shape == (tris, 3, 2) and uv.dtype == np.float32 for uv in scene.uv_sets)
    assert scene.material_index.shape == (tris,) and scene.material_index.dtype == np.int32
    assert len(scene.source_hash) == 64
    assert _all_finite(scene)
    for m in scene.materials:
        for tex in (m.base_color_texture, m.emissive_texture):
            if tex is not None:
                assert tex.image.ndim == 3 and tex.image.shape[2] == 4 and tex.image.dtype == np.float32
                assert 0 <= tex.image.min() and tex.image.max() <= 1


# Scenes trimesh loads correctly: same triangle count, total area and bounds as ours.
TRIMESH_AGREES = [
    s[0]
    for s in SAMPLE_SCENES
    if not s[0].startswith(
        ("khronos_SimpleInstancing", "khronos_MeshPrimitiveModes", "khronos_SimpleSparseAccessor")
    )
]


@pytest.mark.parametrize("rel", TRIMESH_AGREES)
def test_sample_scene_matches_trimesh_where_trimesh_is_right(scenes_dir, rel):
    trimesh = pytest.importorskip("trimesh")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reference = trimesh.load(scenes_dir / rel, force="scene").dump(concatenate=True)
    scene = load_scene(scenes_dir / rel)
    assert scene.triangle_count == len(reference.faces)
    np.testing.assert_allclose(scene.triangle_areas.sum(), reference.area, rtol=1e-6)
    np.testing.assert_allclose(scene.bounds, reference.bounds, atol=1e-5 * np.abs(reference.bounds).max())


@pytest.mark.parametrize(
    "rel",
    [
        "khronos_NegativeScaleTest/NegativeScaleTest.glb",
        "bevy_irradiance_volume_example/IrradianceVolumeExample.glb",
    ],
)
def test_sample_negative_scale_winding_matches_authored_normals(scenes_dir, rel):
    """Every triangle's winding normal agrees with the file's own vertex normals (transformed)."""
    trimesh = pytest.importorskip("trimesh")
    from scipy.spatial import cKDTree

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tm_scene = trimesh.load(scenes_dir / rel, force="scene")
    centres, normals = [], []
    for node in tm_scene.graph.nodes_geometry:
        transform, name = tm_scene.graph[node]
        mesh = tm_scene.geometry[name].copy()
        mesh.apply_transform(transform)
        centres.append(mesh.triangles_center)
        normals.append(mesh.vertex_normals[mesh.faces].mean(axis=1))
    scene = load_scene(scenes_dir / rel)
    _, nearest = cKDTree(np.concatenate(centres)).query(scene.triangles.mean(axis=1))
    agree = np.einsum("ij,ij->i", scene.face_normals, np.concatenate(normals)[nearest]) > 0
    assert agree.all()


def test_sample_sparse_accessor(scenes_dir):
    scene = load_scene(scenes_dir / "khronos_SimpleSparseAccessor/SimpleSparseAccessor.gltf")
    assert scene.bounds[1, 1] == 4.0  # trimesh ignores the sparse values and reports 1


def test_sample_instancing_grid(scenes_dir):
    """125 boxes: the one box (as trimesh reads it) times each instance's T * R * S, computed here
    from the raw accessors with trimesh's own quaternion code."""
    trimesh = pytest.importorskip("trimesh")
    path = scenes_dir / "khronos_SimpleInstancing/SimpleInstancing.glb"
    data = path.read_bytes()
    json_len = struct.unpack_from("<I", data, 12)[0]
    gltf = json.loads(data[20 : 20 + json_len])
    blob = data[20 + json_len + 8 :]
    attrs = gltf["nodes"][0]["extensions"]["EXT_mesh_gpu_instancing"]["attributes"]

    def read(index):
        acc = gltf["accessors"][index]
        view = gltf["bufferViews"][acc["bufferView"]]
        n = {"VEC3": 3, "VEC4": 4}[acc["type"]]
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        return np.frombuffer(blob, "<f4", acc["count"] * n, start).reshape(-1, n).astype(float)

    t, r, s = read(attrs["TRANSLATION"]), read(attrs["ROTATION"]), read(attrs["SCALE"])
    assert len(t) == 125
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        box = trimesh.load(path, force="scene").dump(concatenate=True).triangles  # (12, 3, 3), local
    scene = load_scene(path)
    assert scene.triangle_count == 125 * 12
    ours = scene.triangles.reshape(125, 12, 3, 3)
    for i in range(125):
        m = trimesh.transformations.quaternion_matrix([r[i, 3], *r[i, :3]])[:3, :3] * s[i]
        expected = box @ m.T + t[i]
        # same triangles, as sets of corner points (the winding is checked below)
        np.testing.assert_allclose(
            np.sort(ours[i].reshape(-1, 3), axis=0), np.sort(expected.reshape(-1, 3), axis=0), atol=1e-5
        )
    # every box is closed and outward-facing: the signed volume is positive
    volumes = np.einsum("bti,bti->bt", ours[:, :, 0], np.cross(ours[:, :, 1], ours[:, :, 2])).sum(1) / 6
    np.testing.assert_allclose(volumes, np.prod(s, axis=1), rtol=1e-4)
    # the translations form the full 5 x 5 x 5 grid
    assert all(len(np.unique(np.round(t[:, k], 4))) == 5 for k in range(3))


def test_sample_emissive_strength(scenes_dir):
    scene = load_scene(scenes_dir / "khronos_EmissiveStrengthTest/EmissiveStrengthTest.glb")
    by_name = {m.name: m for m in scene.materials}
    for strength in (1, 2, 4, 8, 16):
        np.testing.assert_allclose(
            by_name[f"Emit{strength}"].emissive, np.array([0.1, 0.5, 0.9]) * strength, rtol=1e-6
        )
    cornell = load_scene(scenes_dir / "bevy_cornell_box/CornellBox.glb")
    np.testing.assert_allclose(cornell.materials[0].emissive, [100, 100, 100])
    np.testing.assert_allclose(cornell.materials[0].base_color, [0.800000011920929] * 3)  # exact float


def test_sample_lights(scenes_dir):
    lamp = load_scene(scenes_dir / "khronos_LightsPunctualLamp/LightsPunctualLamp.gltf")
    assert [light.kind for light in lamp.lights] == ["point"] * 5
    assert sorted(light.intensity for light in lamp.lights) == [1.5, 15, 80, 80, 180]
    first = lamp.lights[0]
    np.testing.assert_allclose(
        first.position, [0.04622355476021767, 0.9077973365783693, 0.006696629337966442]
    )
    np.testing.assert_allclose(first.color, [1, 0.6318749785423279, 0.23909975588321689])
    np.testing.assert_array_equal(lamp.lights[1].color, [1, 1, 1])  # colour unset: white
    room = load_scene(scenes_dir / "bevy_pccm_room/PCCMExample.glb")
    (light,) = room.lights
    assert light.kind == "point" and light.intensity == pytest.approx(108702.82613176452)
    assert np.all(np.abs(light.position) < 5)  # inside the closed 10 m cube
    mixed = load_scene(scenes_dir / "bevy_mixed_lighting_example/MixedLightingExample.gltf")
    (sun,) = mixed.lights
    assert sun.kind == "directional" and sun.intensity == 2049
    assert sun.direction[1] < -0.5 and abs(np.linalg.norm(sun.direction) - 1) < 1e-12  # shines downwards


def test_sample_camera_and_second_uv_set(scenes_dir):
    scene = load_scene(scenes_dir / "khronos_MultiUVTest/MultiUVTest.glb")
    (cam,) = scene.cameras
    np.testing.assert_allclose(cam.eye, [7.481131553649902, 5.34366512298584, 6.5076398849487305])
    assert cam.fov_y == pytest.approx(math.degrees(0.5033799372418416))
    to_origin = -cam.eye / np.linalg.norm(cam.eye)
    assert (cam.target - cam.eye) @ to_origin > 0.95  # it looks at the cube at the origin
    assert scene.materials[0].emissive_texture.texcoord == 1
    assert np.abs(scene.uv_sets[1]).max() <= 0.25 + 1e-6 and scene.uv_sets[1].any()


def test_sample_texture_transform(scenes_dir):
    scene = load_scene(scenes_dir / "khronos_TextureTransformTest/TextureTransformTest.gltf")
    by_name = {m.name: m.base_color_texture for m in scene.materials}
    np.testing.assert_allclose(by_name["Offset U"].uv_transform, texture_transform_matrix((0.5, 0)))
    np.testing.assert_allclose(
        by_name["Rotation"].uv_transform, texture_transform_matrix(rotation=0.39269908169872414)
    )
    np.testing.assert_allclose(
        by_name["All"].uv_transform, texture_transform_matrix((-0.2, -0.1), 0.3, (1.5, 1.5))
    )
    assert by_name["Scale"].wrap_s == by_name["Scale"].wrap_t == 33071
    mixed = load_scene(scenes_dir / "bevy_mixed_lighting_example/MixedLightingExample.gltf")
    velvet = next(m for m in mixed.materials if m.name == "fabric Mystere Peacock Velvet")
    np.testing.assert_allclose(velvet.base_color_texture.uv_transform, [[7, 0, -3], [0, 7, 3], [0, 0, 1]])


def test_sample_surface_albedo_and_emission(scenes_dir):
    cornell = load_scene(scenes_dir / "bevy_cornell_box/CornellBox.glb")
    centre = np.full((cornell.triangle_count, 3), 1 / 3)
    tri = np.arange(cornell.triangle_count)
    emission = surface_emission(cornell, tri, centre)
    lit = cornell.material_index == 0  # the ceiling light
    np.testing.assert_allclose(emission[lit], 100.0)
    assert not emission[~lit].any()
    np.testing.assert_allclose(
        surface_albedo(cornell, tri, centre)[cornell.material_index == 3], [[0.5, 0, 0]] * 2
    )  # red wall
    mixed = load_scene(scenes_dir / "bevy_mixed_lighting_example/MixedLightingExample.gltf")
    rng = np.random.default_rng(0)
    bary = rng.dirichlet(np.ones(3), mixed.triangle_count)
    albedo = surface_albedo(mixed, np.arange(mixed.triangle_count), bary)
    assert np.isfinite(albedo).all() and albedo.min() >= 0 and albedo.max() <= 1
    used = set(mixed.material_index.tolist())
    textured = [i for i, m in enumerate(mixed.materials) if m.base_color_texture is not None and i in used]
    assert len(textured) >= 3
    varies = [albedo[mixed.material_index == i].std(axis=0).max() for i in textured]
    assert min(varies) > 1e-3  # the textures really are read, not a constant


def test_sample_multiple_scenes_loads_the_default_one(scenes_dir):
    scene = load_scene(scenes_dir / "khronos_MultipleScenes/MultipleScenes.gltf")
    assert scene.triangle_count == 2  # scene 1 is the square; scene 0 would be one triangle
    np.testing.assert_allclose(scene.triangle_areas.sum(), 1.0)


def test_sample_primitive_modes(scenes_dir):
    scene = load_scene(scenes_dir / "khronos_MeshPrimitiveModes/MeshPrimitiveModes.gltf")
    np.testing.assert_allclose(scene.face_normals[:, 2], 1.0, atol=1e-6)  # fan and strip keep CCW
    assert sum("skipped" in w for w in scene.warnings) == 4  # points, lines, line loop, line strip
    folder = scenes_dir / "malformed/glTF-Asset-Generator/Mesh_PrimitiveMode"
    for path in sorted(folder.glob("*.gltf")):
        loaded = load_scene(path)
        if loaded.triangle_count:  # every triangle mode gives the same unit quad facing +Z
            assert loaded.triangle_count == 2, path.name
            np.testing.assert_allclose(loaded.triangle_areas.sum(), 1.0, err_msg=path.name)
            np.testing.assert_allclose(loaded.face_normals[:, 2], 1.0, atol=1e-6, err_msg=path.name)
        else:
            assert any("skipped" in w for w in loaded.warnings), path.name


MALFORMED_ERRORS = [
    ("IndexOutOfRange/IndexOutOfRange.gltf", r"out of range.*largest 255, vertex count 24"),
    ("IndexOutOfRange/AllIndicesOutOfRange.gltf", r"36 of 36 indices are out of range"),
    ("BoxWithInfinites-glTF-Binary/BoxWithInfinites.glb", r"mesh 'Mesh'.*NaN or Inf"),
    ("MissingBin/BoxTextured.gltf", r"BoxTextured0\.bin.*missing"),
    ("RecursiveNodes/RecursiveNodes.gltf", r"cycle: nodes 0 -> 1 -> 0"),
    ("wrongTypes/badArray.gltf", r"meshes\[0\]\.primitives must be a JSON array"),
    ("wrongTypes/badNumber.gltf", r"normalTexture\.scale must be a finite number"),
]


@pytest.mark.parametrize("rel, message", MALFORMED_ERRORS, ids=[m[0] for m in MALFORMED_ERRORS])
def test_sample_malformed_files_are_rejected_clearly(scenes_dir, rel, message):
    path = scenes_dir / "malformed" / rel
    with pytest.raises(SceneError, match=message) as info:
        load_scene(path)
    assert str(info.value).startswith(path.name)


def test_every_sample_file_loads_or_raises_scene_error(scenes_dir):
    """No file in the shared folder crashes the loader with anything but SceneError, and
    every scene that loads is free of NaN / Inf."""
    files = sorted(p for ext in ("*.gltf", "*.glb") for p in scenes_dir.rglob(ext))
    assert len(files) >= 40
    for path in files:
        try:
            scene = load_scene(path)
        except SceneError as exc:
            assert str(exc).startswith(path.name)
            continue
        assert _all_finite(scene), path


# --------------------------------------------------------------------------- node-graph budget


def _layered_dag(b: GltfBuilder, levels: int, width: int, mesh: int | None) -> None:
    """`levels` layers of `width` nodes, each node listing every node of the next layer (no
    duplicates): width ** (levels + 1) leaf instances from a graph of (levels + 1) * width nodes."""
    first = len(b.json["nodes"])
    for lv in range(levels):
        nxt = first + (lv + 1) * width
        for _ in range(width):
            b.node(root=lv == 0, children=list(range(nxt, nxt + width)))
    for _ in range(width):
        b.node(root=False, **({} if mesh is None else {"mesh": mesh}))


def test_duplicate_children_are_refused_naming_the_node(tmp_path):
    """Issue 13.4's file: 41 nodes, each listing its child 10 times (10^40 instances)."""
    b = GltfBuilder()
    mesh = b.mesh(TRIANGLE)
    for i in range(40):
        b.node(root=i == 0, children=[i + 1] * 10)
    b.node(root=False, mesh=mesh)
    path = b.write(tmp_path, "dup.glb", glb=True)
    assert path.stat().st_size < 4096
    with pytest.raises(SceneError, match=r"nodes\[0\]\.children lists node 1 10 times"):
        load_scene(path)


def test_exponential_node_dag_is_refused_before_the_walk(tmp_path, monkeypatch):
    """2^41 instances from 82 nodes: refused from the counts, no node is walked."""
    from renderer.gltf import loader

    b = GltfBuilder()
    _layered_dag(b, levels=40, width=2, mesh=b.mesh(TRIANGLE))
    walked = []
    monkeypatch.setattr(loader, "walk_nodes", lambda *a: walked.append(a) or iter(()))
    with pytest.raises(SceneError, match="instantiates more than 1000000 nodes"):
        load_scene(b.write(tmp_path, "dag.glb", glb=True))
    assert walked == []


def test_instanced_triangles_over_the_limit_are_refused_before_the_walk(tmp_path, monkeypatch):
    """4^5 = 1024 instances of a 1-triangle mesh: 1024 load, a limit of 1023 refuses them unwalked."""
    from renderer.gltf import meshes

    b = GltfBuilder()
    _layered_dag(b, levels=4, width=4, mesh=b.mesh(TRIANGLE))
    assert load_scene(b.write(tmp_path), max_triangles=1024).triangle_count == 1024
    calls = []
    monkeypatch.setattr(meshes.MeshReader, "mesh_parts", lambda *a: calls.append(a) or [])
    with pytest.raises(SceneError, match="more than 1023 triangles"):
        load_scene(b.write(tmp_path), max_triangles=1023)
    assert calls == []


def test_instance_counts_are_memoised_per_node():
    """Each node's child list is read once, whatever the sharing (here 2^60 instances)."""
    from renderer.gltf.nodes import NodeGraph, instanced_total, subtree_totals

    class CountingList(list):
        reads = 0

        def __getitem__(self, i):
            CountingList.reads += 1
            return super().__getitem__(i)

    levels, width = 60, 2
    children = [list(range((lv + 1) * width, (lv + 2) * width)) for lv in range(levels) for _ in range(width)]
    children += [[] for _ in range(width)]
    postorder = list(range(len(children)))[::-1]  # every child index is larger than its parent's
    graph = NodeGraph(CountingList(children), postorder)
    assert instanced_total(graph, [0, 1], [1] * len(children), limit=10**30) == 2 ** (levels + 2) - 2
    assert CountingList.reads == len(children)
    assert instanced_total(graph, [0, 1], [1] * len(children), limit=1000) == 1001  # capped
    diamond = NodeGraph([[1, 2], [3], [3], []], [3, 1, 2, 0])  # 0 -> 1, 2 -> 3: node 3 twice
    assert subtree_totals(diamond, [1, 1, 1, 1], limit=100) == [5, 2, 2, 1]
    assert subtree_totals(diamond, [0, 0, 0, 7], limit=100) == [14, 7, 7, 7]


def test_triangle_estimates_match_the_loaded_scenes(scenes_dir):
    """The budget counted from the JSON alone equals the triangles the walk makes, for
    every sample scene that loads (so no valid scene is refused by the estimate)."""
    from renderer.gltf.container import read_gltf_file
    from renderer.gltf.meshes import node_triangle_estimates
    from renderer.gltf.nodes import check_node_graph, instanced_total, scene_roots

    checked = 0
    for path in sorted(p for ext in ("*.gltf", "*.glb") for p in scenes_dir.rglob(ext)):
        try:
            scene = load_scene(path)
        except SceneError:
            continue
        gltf = read_gltf_file(path).gltf
        graph = check_node_graph(gltf, [])
        roots = scene_roots(gltf, [])
        assert instanced_total(graph, roots, node_triangle_estimates(gltf), 10**9) == scene.triangle_count, path
        checked += 1
    assert checked >= 30
