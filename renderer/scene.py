"""glTF 2.0 / GLB ingest: a file -> `renderer.scene_types.Scene`.

The glTF JSON, its buffers and accessors are parsed here with numpy rather than
through trimesh, because trimesh silently drops or quantises what a bake needs
(sparse accessors, EXT_mesh_gpu_instancing, triangle fans, 8-bit base colours,
KHR_materials_emissive_strength, the default `scene`). PIL decodes images.

What is read: the default scene's node tree (matrix or TRS, cycles rejected),
mesh primitives (TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN; points and lines are
skipped with a warning), default morph-target weights, EXT_mesh_gpu_instancing,
materials (baseColor, emissive x KHR_materials_emissive_strength, doubleSided,
textures with texCoord, KHR_texture_transform and sampler wrap modes),
KHR_lights_punctual and perspective cameras.

External files are resolved only inside the folder of the glTF file: no `..`,
no absolute paths, no URL schemes other than `data:`. Every problem is raised as
one `SceneError` whose message names the file and what is wrong.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import io
import json
import math
import re
import struct
import urllib.parse
from pathlib import Path
from typing import Any

import numpy as np

from renderer.scene_types import Camera, Light, Material, Scene, SceneError, Texture

MAX_FILE_BYTES = 1 << 30          # the .glb / .gltf itself
MAX_BUFFER_BYTES = 256 << 20      # one glTF buffer or external file
MAX_IMAGE_PIXELS = 8192 * 8192    # one decoded texture (float32 RGBA: 1 GiB)
MAX_NODE_VISITS = 1_000_000       # node instances reached from the scene roots

WRAP_REPEAT, WRAP_CLAMP, WRAP_MIRROR = 10497, 33071, 33648

# Extensions whose data this loader reads (or that need nothing from it).
SUPPORTED_EXTENSIONS = frozenset({
    "KHR_texture_transform",
    "KHR_materials_emissive_strength",
    "KHR_lights_punctual",
    "EXT_mesh_gpu_instancing",
    "KHR_mesh_quantization",
    "EXT_texture_webp",
})
# Extensions that only change shading a Lambert light transport does not model.
IGNORED_EXTENSIONS = frozenset({
    "KHR_materials_sheen", "KHR_materials_clearcoat", "KHR_materials_specular",
    "KHR_materials_ior", "KHR_materials_iridescence", "KHR_materials_anisotropy",
    "KHR_materials_unlit", "KHR_materials_transmission", "KHR_materials_volume",
    "KHR_materials_dispersion", "KHR_materials_diffuse_transmission",
    "KHR_materials_variants",
})
COMPRESSION_EXTENSIONS = frozenset({
    "KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression",
})

_COMPONENT_DTYPES = {
    5120: np.dtype("<i1"), 5121: np.dtype("<u1"), 5122: np.dtype("<i2"),
    5123: np.dtype("<u2"), 5125: np.dtype("<u4"), 5126: np.dtype("<f4"),
}
_NORMALIZE_DIVISORS = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_INDEX_COMPONENT_TYPES = (5121, 5123, 5125)
_MODE_NAMES = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP",
               4: "TRIANGLES", 5: "TRIANGLE_STRIP", 6: "TRIANGLE_FAN"}
_GLB_MAGIC = b"glTF"
_CHUNK_JSON, _CHUNK_BIN = 0x4E4F534A, 0x004E4942
_URI_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*:")


def load_scene(path: str | Path, *, max_triangles: int = 5_000_000) -> Scene:
    """Load a .glb or .gltf file into a world-space `Scene`.

    Raises SceneError (message starts with the file name) for anything that is
    missing, malformed, unsupported, or larger than `max_triangles` triangles."""
    path = Path(path)
    try:
        return _GltfLoader(path, max_triangles).load()
    except SceneError as exc:
        raise SceneError(f"{path.name}: {exc}") from None
    except MemoryError:
        raise SceneError(f"{path.name}: scene too large to load into memory") from None
    except RecursionError:
        raise SceneError(f"{path.name}: glTF JSON nested too deeply") from None
    except Exception as exc:  # noqa: BLE001 - every parse failure becomes a SceneError
        raise SceneError(f"{path.name}: malformed glTF ({type(exc).__name__}: {exc})") from exc


# --------------------------------------------------------------------------- JSON checks

def _as_dict(value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise SceneError(f"{where} must be a JSON object, got {type(value).__name__}")
    return value


def _as_list(value: Any, where: str) -> list:
    if not isinstance(value, list):
        raise SceneError(f"{where} must be a JSON array, got {type(value).__name__}")
    return value


def _as_int(value: Any, where: str, lo: int = 0, hi: int | None = None) -> int:
    """An integer in [lo, hi) (hi=None: no upper bound)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or (
            isinstance(value, float) and not value.is_integer()):
        raise SceneError(f"{where} must be an integer, got {value!r}")
    value = int(value)
    if hi is not None and hi <= lo:
        raise SceneError(f"{where} = {value} refers to an entry of an empty list")
    if value < lo or (hi is not None and value >= hi):
        bound = f"[{lo}, {hi - 1}]" if hi is not None else f">= {lo}"
        raise SceneError(f"{where} = {value} is out of range {bound}")
    return value


def _as_float(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SceneError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _as_floats(value: Any, n: int, where: str) -> np.ndarray:
    """(n,) float64 from a JSON array of n finite numbers."""
    items = _as_list(value, where)
    if len(items) != n:
        raise SceneError(f"{where} must hold {n} numbers, got {len(items)}")
    return np.array([_as_float(v, f"{where}[{i}]") for i, v in enumerate(items)], dtype=np.float64)


def _as_bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise SceneError(f"{where} must be true or false, got {value!r}")
    return value


def _as_str(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise SceneError(f"{where} must be a string, got {value!r}")
    return value


# --------------------------------------------------------------------------- math helpers

def quaternions_to_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (x, y, z, w), normalised here -> (N, 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norm == 0):
        raise SceneError("a rotation quaternion is all zeros")
    x, y, z, w = (q / norm).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)


def trs_matrices(translation: np.ndarray, rotation: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(N, 3), (N, 4) xyzw, (N, 3) -> (N, 4, 4) matrices T * R * S."""
    rot = quaternions_to_matrices(rotation)
    m = np.zeros((len(rot), 4, 4))
    m[:, :3, :3] = rot * np.asarray(scale, np.float64).reshape(-1, 1, 3)
    m[:, :3, 3] = np.asarray(translation, np.float64).reshape(-1, 3)
    m[:, 3, 3] = 1.0
    return m


def texture_transform_matrix(offset=(0.0, 0.0), rotation: float = 0.0, scale=(1.0, 1.0)) -> np.ndarray:
    """(3, 3) KHR_texture_transform matrix on (u, v, 1): Translation * Rotation * Scale,
    with the rotation matrix exactly as the extension defines it."""
    c, s = math.cos(rotation), math.sin(rotation)
    translation_m = np.array([[1.0, 0.0, offset[0]], [0.0, 1.0, offset[1]], [0.0, 0.0, 1.0]])
    rotation_m = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    scale_m = np.diag([float(scale[0]), float(scale[1]), 1.0])
    return translation_m @ rotation_m @ scale_m


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The exact sRGB EOTF (IEC 61966-2-1), elementwise on values in [0, 1]."""
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def triangulate(indices: np.ndarray, mode: int) -> np.ndarray:
    """(K,) vertex indices of one primitive -> (T, 3) triangles, CCW kept.

    TRIANGLES drops a trailing partial triangle; strips alternate the winding of
    odd triangles back to CCW; fans are (v0, v[i+1], v[i+2])."""
    indices = np.asarray(indices, dtype=np.int64).reshape(-1)
    k = len(indices)
    if mode == 4:
        return indices[: k - k % 3].reshape(-1, 3)
    if k < 3:
        return np.zeros((0, 3), dtype=np.int64)
    i = np.arange(k - 2)
    if mode == 5:
        odd = (i % 2).astype(bool)
        return np.stack([indices[i], indices[i + 1 + odd], indices[i + 2 - odd]], axis=1)
    if mode == 6:
        return np.stack([np.full(k - 2, indices[0]), indices[i + 1], indices[i + 2]], axis=1)
    raise SceneError(f"primitive mode {mode} has no triangles")


# --------------------------------------------------------------------------- the loader

class _GltfLoader:
    """One load: holds the JSON, buffers and caches; `load()` builds the Scene."""

    def __init__(self, path: Path, max_triangles: int) -> None:
        self.path = path
        self.folder = path.parent
        self.max_triangles = int(max_triangles)
        self.warnings: list[str] = []
        self.hash = hashlib.sha256()
        self._hashed_files: set[Path] = set()
        self.gltf: dict = {}
        self.glb_bin: bytes | None = None
        self.buffers: list[memoryview] = []
        self.image_bytes: list[bytes | None] = []
        self._accessor_cache: dict[int, np.ndarray] = {}
        self._image_cache: dict[int, np.ndarray] = {}
        self._primitive_cache: dict[tuple[int, int, str], dict | None] = {}
        self._skipped_modes: dict[str, int] = {}
        self._triangle_total = 0

    # ----- top level

    def load(self) -> Scene:
        self._read_container()
        self._check_asset_and_extensions()
        self._load_buffers()
        self._load_image_bytes()
        roots = self._scene_roots()
        self._check_node_graph()
        materials = [self._material(i) for i in range(len(self._section("materials")))]
        parts, lights, cameras = self._walk_nodes(roots)
        return self._assemble(parts, materials, lights, cameras)

    def _read_container(self) -> None:
        if not self.path.is_file():
            raise SceneError("file not found")
        size = self.path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise SceneError(f"file is {size / 2**20:.0f} MiB, over the {MAX_FILE_BYTES >> 20} MiB limit")
        data = self.path.read_bytes()
        self.hash.update(data)
        self._hashed_files.add(self.path.resolve())
        if data[:4] == _GLB_MAGIC:
            json_bytes = self._parse_glb(data)
        else:
            json_bytes = data
        try:
            gltf = json.loads(json_bytes.decode("utf-8-sig"))
        except UnicodeDecodeError as exc:
            raise SceneError(f"not a glTF file: the JSON is not UTF-8 ({exc.reason})") from None
        except json.JSONDecodeError as exc:
            raise SceneError(f"not a glTF file: invalid JSON at line {exc.lineno} ({exc.msg})") from None
        self.gltf = _as_dict(gltf, "the glTF JSON")

    def _parse_glb(self, data: bytes) -> bytes:
        """GLB container -> JSON chunk bytes; keeps the BIN chunk in self.glb_bin."""
        if len(data) < 20:
            raise SceneError("GLB file is truncated (no header)")
        _, version, length = struct.unpack_from("<4sII", data, 0)
        if version != 2:
            raise SceneError(f"GLB container version {version} is not supported (need 2)")
        if length > len(data):
            raise SceneError(f"GLB file is truncated: header says {length} bytes, file has {len(data)}")
        offset, json_bytes = 12, None
        while offset + 8 <= length:
            chunk_length, chunk_type = struct.unpack_from("<II", data, offset)
            start, end = offset + 8, offset + 8 + chunk_length
            if end > length:
                raise SceneError("GLB chunk runs past the end of the file")
            if json_bytes is None:
                if chunk_type != _CHUNK_JSON:
                    raise SceneError("GLB file does not start with a JSON chunk")
                json_bytes = data[start:end]
            elif chunk_type == _CHUNK_BIN and self.glb_bin is None:
                self.glb_bin = data[start:end]
            offset = end + (-chunk_length % 4)  # chunks are 4-byte aligned
        if json_bytes is None:
            raise SceneError("GLB file has no JSON chunk")
        return json_bytes

    def _check_asset_and_extensions(self) -> None:
        asset = _as_dict(self.gltf.get("asset"), "asset")
        version = _as_str(asset.get("version"), "asset.version")
        if not version.startswith("2."):
            raise SceneError(f"glTF version {version!r} is not supported (need 2.x)")
        used = [_as_str(e, "extensionsUsed[]") for e in _as_list(self.gltf.get("extensionsUsed", []),
                                                                  "extensionsUsed")]
        required = [_as_str(e, "extensionsRequired[]")
                    for e in _as_list(self.gltf.get("extensionsRequired", []), "extensionsRequired")]
        for name in sorted(set(used) | set(required)):
            if name in COMPRESSION_EXTENSIONS:
                raise SceneError(f"compressed geometry ({name}) is not supported: export without "
                                 "Draco / meshopt compression")
        unsupported = [e for e in required if e not in SUPPORTED_EXTENSIONS | IGNORED_EXTENSIONS]
        if unsupported:
            raise SceneError("required glTF extension(s) not supported: " + ", ".join(unsupported))
        ignored = sorted({e for e in used + required if e not in SUPPORTED_EXTENSIONS})
        if ignored:
            self.warnings.append("glTF extensions ignored (they do not change diffuse light "
                                 "transport, or are unknown): " + ", ".join(ignored))

    # ----- sections and entries

    def _section(self, name: str) -> list:
        return _as_list(self.gltf.get(name, []), name)

    def _entry(self, section: str, index: Any, where: str) -> tuple[int, dict]:
        items = self._section(section)
        if not items:
            raise SceneError(f"{where} = {index!r} refers to `{section}`, which is empty or missing")
        i = _as_int(index, where, 0, len(items))
        return i, _as_dict(items[i], f"{section}[{i}]")

    # ----- files, buffers, images

    def _read_uri(self, uri: Any, where: str, missing_ok: bool = False) -> bytes | None:
        """Bytes of a data: URI or of a relative file inside the scene's folder
        (None for a missing file when missing_ok)."""
        uri = _as_str(uri, f"{where}.uri")
        if uri.startswith("data:"):
            return _decode_data_uri(uri, where)
        name = urllib.parse.unquote(uri)
        if _URI_SCHEME.match(name):
            raise SceneError(f"{where}.uri {uri!r}: only relative file names and data: URIs are allowed")
        if name.startswith(("/", "\\")) or "\x00" in name:
            raise SceneError(f"{where}.uri {uri!r}: absolute paths are not allowed")
        if ".." in re.split(r"[\\/]", name):
            raise SceneError(f"{where}.uri {uri!r}: '..' is not allowed (files must sit beside the scene)")
        folder = self.folder.resolve()
        target = (folder / name).resolve()
        if not target.is_relative_to(folder):
            raise SceneError(f"{where}.uri {uri!r} points outside the scene's folder")
        if not target.is_file():
            if missing_ok:
                return None
            raise SceneError(f"{where}: file {name!r} is missing (it must sit beside {self.path.name})")
        size = target.stat().st_size
        if size > MAX_BUFFER_BYTES:
            raise SceneError(f"{where}: file {name!r} is {size >> 20} MiB, over the "
                             f"{MAX_BUFFER_BYTES >> 20} MiB limit")
        data = target.read_bytes()
        if target not in self._hashed_files:
            self._hashed_files.add(target)
            self.hash.update(data)
        return data

    def _load_buffers(self) -> None:
        for i, raw in enumerate(self._section("buffers")):
            where = f"buffers[{i}]"
            buf = _as_dict(raw, where)
            length = _as_int(buf.get("byteLength"), f"{where}.byteLength", 1)
            if length > MAX_BUFFER_BYTES:
                raise SceneError(f"{where} is {length >> 20} MiB, over the "
                                 f"{MAX_BUFFER_BYTES >> 20} MiB limit")
            if "uri" in buf:
                data = self._read_uri(buf["uri"], where)
            elif i == 0 and self.glb_bin is not None:
                data = self.glb_bin
            else:
                raise SceneError(f"{where} has no uri and there is no GLB binary chunk for it")
            if len(data) < length:
                raise SceneError(f"{where} holds {len(data)} bytes, fewer than its byteLength {length}")
            self.buffers.append(memoryview(data)[:length])

    def _load_image_bytes(self) -> None:
        """Encoded bytes of every image (hashed in order); decoding waits until a
        material needs it. A missing file is only an error if a material uses it."""
        for i, raw in enumerate(self._section("images")):
            where = f"images[{i}]"
            image = _as_dict(raw, where)
            if "uri" in image:
                self.image_bytes.append(self._read_uri(image["uri"], where, missing_ok=True))
            elif "bufferView" in image:
                self.image_bytes.append(self._buffer_view_bytes(image["bufferView"], f"{where}.bufferView"))
            else:
                raise SceneError(f"{where} has neither a uri nor a bufferView")

    def _buffer_view(self, index: Any, where: str) -> tuple[dict, memoryview]:
        """(bufferView JSON, its bytes)."""
        i, view = self._entry("bufferViews", index, where)
        vwhere = f"bufferViews[{i}]"
        if any(e in COMPRESSION_EXTENSIONS for e in _as_dict(view.get("extensions", {}), vwhere)):
            raise SceneError(f"{vwhere} is meshopt-compressed, which is not supported")
        b = _as_int(view.get("buffer"), f"{vwhere}.buffer", 0, len(self.buffers))
        offset = _as_int(view.get("byteOffset", 0), f"{vwhere}.byteOffset")
        length = _as_int(view.get("byteLength"), f"{vwhere}.byteLength", 1)
        buf = self.buffers[b]
        if offset + length > len(buf):
            raise SceneError(f"{vwhere} (bytes {offset}..{offset + length}) runs past the end of "
                             f"buffers[{b}] ({len(buf)} bytes)")
        return view, buf[offset:offset + length]

    def _buffer_view_bytes(self, index: Any, where: str) -> bytes:
        return bytes(self._buffer_view(index, where)[1])

    def _strided(self, view_index: Any, byte_offset: int, count: int, dtype: np.dtype, ncomp: int,
                 where: str, allow_stride: bool = True) -> np.ndarray:
        """(count, ncomp) elements read from a bufferView, honouring byteStride."""
        view, data = self._buffer_view(view_index, where)
        element = dtype.itemsize * ncomp
        stride = element
        if allow_stride and "byteStride" in view:
            stride = _as_int(view["byteStride"], f"{where}: bufferView byteStride", 4, 253)
            if stride < element:
                raise SceneError(f"{where}: byteStride {stride} is smaller than one element "
                                 f"({element} bytes)")
        if count == 0:
            return np.zeros((0, ncomp), dtype=dtype)
        end = byte_offset + stride * (count - 1) + element
        if end > len(data):
            raise SceneError(f"{where} reads {end} bytes from a bufferView of {len(data)} bytes")
        arr = np.ndarray((count, ncomp), dtype=dtype, buffer=data, offset=byte_offset,
                         strides=(stride, dtype.itemsize))
        return np.array(arr)  # aligned copy, native byte order

    def accessor(self, index: Any, where: str) -> np.ndarray:
        """(count, ncomp) array of one accessor, sparse substitution applied:
        float64 for float and normalized types, int64 for plain integer types."""
        i, acc = self._entry("accessors", index, where)
        if i in self._accessor_cache:
            return self._accessor_cache[i]
        awhere = f"accessors[{i}]"
        ctype = _as_int(acc.get("componentType"), f"{awhere}.componentType")
        if ctype not in _COMPONENT_DTYPES:
            raise SceneError(f"{awhere}.componentType {ctype} is not a glTF component type")
        dtype = _COMPONENT_DTYPES[ctype]
        kind = acc.get("type")
        if kind not in _TYPE_SIZES:
            raise SceneError(f"{awhere}.type {kind!r} is not supported here (need SCALAR or VEC2-4)")
        ncomp = _TYPE_SIZES[kind]
        count = _as_int(acc.get("count"), f"{awhere}.count", 1)
        normalized = _as_bool(acc.get("normalized", False), f"{awhere}.normalized")
        if normalized and ctype not in _NORMALIZE_DIVISORS:
            raise SceneError(f"{awhere} is normalized but its componentType is {ctype}")
        if count * ncomp * dtype.itemsize > MAX_BUFFER_BYTES:
            raise SceneError(f"{awhere} is over the {MAX_BUFFER_BYTES >> 20} MiB limit")
        if "bufferView" in acc:
            offset = _as_int(acc.get("byteOffset", 0), f"{awhere}.byteOffset")
            data = self._strided(acc["bufferView"], offset, count, dtype, ncomp, awhere)
        else:
            data = np.zeros((count, ncomp), dtype=dtype)
        if "sparse" in acc:
            self._apply_sparse(_as_dict(acc["sparse"], f"{awhere}.sparse"), data, dtype, ncomp, awhere)
        if ctype == 5126:
            out = data.astype(np.float64)
        elif normalized:
            out = np.maximum(data.astype(np.float64) / _NORMALIZE_DIVISORS[ctype], -1.0)
        else:
            out = data.astype(np.int64)
        self._accessor_cache[i] = out
        return out

    def _apply_sparse(self, sparse: dict, data: np.ndarray, dtype: np.dtype, ncomp: int, where: str) -> None:
        swhere = f"{where}.sparse"
        n = _as_int(sparse.get("count"), f"{swhere}.count", 1, len(data) + 1)
        ind = _as_dict(sparse.get("indices"), f"{swhere}.indices")
        ictype = _as_int(ind.get("componentType"), f"{swhere}.indices.componentType")
        if ictype not in _INDEX_COMPONENT_TYPES:
            raise SceneError(f"{swhere}.indices.componentType {ictype} must be an unsigned integer type")
        ind_offset = _as_int(ind.get("byteOffset", 0), f"{swhere}.indices.byteOffset")
        idx = self._strided(ind.get("bufferView"), ind_offset, n, _COMPONENT_DTYPES[ictype], 1,
                            f"{swhere}.indices", allow_stride=False)[:, 0]
        vals = _as_dict(sparse.get("values"), f"{swhere}.values")
        val_offset = _as_int(vals.get("byteOffset", 0), f"{swhere}.values.byteOffset")
        values = self._strided(vals.get("bufferView"), val_offset, n, dtype, ncomp, f"{swhere}.values",
                               allow_stride=False)
        if idx.max() >= len(data):
            raise SceneError(f"{swhere}.indices reach {int(idx.max())}, past the accessor's "
                             f"count {len(data)}")
        data[idx.astype(np.int64)] = values

    # ----- materials and textures

    def _material(self, index: int) -> Material:
        where = f"materials[{index}]"
        mat = _as_dict(self._section("materials")[index], where)
        name = _as_str(mat.get("name", f"material_{index}"), f"{where}.name")
        pbr = _as_dict(mat.get("pbrMetallicRoughness", {}), f"{where}.pbrMetallicRoughness")
        base = _as_floats(pbr.get("baseColorFactor", [1, 1, 1, 1]), 4, f"{where}.baseColorFactor")[:3]
        if np.any((base < 0) | (base > 1)):
            self.warnings.append(f"material {name!r}: baseColorFactor outside [0, 1], clipped")
            base = np.clip(base, 0.0, 1.0)
        for key in ("metallicFactor", "roughnessFactor"):
            if key in pbr:
                _as_float(pbr[key], f"{where}.pbrMetallicRoughness.{key}")
        emissive = _as_floats(mat.get("emissiveFactor", [0, 0, 0]), 3, f"{where}.emissiveFactor")
        if np.any(emissive < 0):
            raise SceneError(f"{where}.emissiveFactor must not be negative")
        extensions = _as_dict(mat.get("extensions", {}), f"{where}.extensions")
        if "KHR_materials_emissive_strength" in extensions:
            ext = _as_dict(extensions["KHR_materials_emissive_strength"],
                           f"{where}.extensions.KHR_materials_emissive_strength")
            strength = _as_float(ext.get("emissiveStrength", 1.0), f"{where}.emissiveStrength")
            if strength < 0:
                raise SceneError(f"{where}.emissiveStrength must not be negative")
            emissive = emissive * strength
        double_sided = _as_bool(mat.get("doubleSided", False), f"{where}.doubleSided")
        alpha_mode = _as_str(mat.get("alphaMode", "OPAQUE"), f"{where}.alphaMode")
        if alpha_mode not in ("OPAQUE", "MASK", "BLEND"):
            raise SceneError(f"{where}.alphaMode {alpha_mode!r} is not OPAQUE, MASK or BLEND")
        if alpha_mode != "OPAQUE":
            self.warnings.append(f"material {name!r}: alphaMode {alpha_mode} treated as opaque")
        if "alphaCutoff" in mat:
            _as_float(mat["alphaCutoff"], f"{where}.alphaCutoff")
        # Textures this loader does not use are still checked, so a broken file is reported.
        for key, factor in (("normalTexture", "scale"), ("occlusionTexture", "strength")):
            if key in mat:
                self._check_texture_info(mat[key], f"{where}.{key}", factor)
        if "metallicRoughnessTexture" in pbr:
            self._check_texture_info(pbr["metallicRoughnessTexture"], f"{where}.metallicRoughnessTexture")
        return Material(
            name=name,
            base_color=base,
            base_color_texture=self._texture(pbr.get("baseColorTexture"), f"{where}.baseColorTexture"),
            emissive=emissive,
            emissive_texture=self._texture(mat.get("emissiveTexture"), f"{where}.emissiveTexture"),
            double_sided=double_sided,
        )

    def _check_texture_info(self, info: Any, where: str, factor: str | None = None) -> dict:
        info = _as_dict(info, where)
        if factor is not None and factor in info:
            _as_float(info[factor], f"{where}.{factor}")
        if "index" not in info:
            raise SceneError(f"{where} has no texture index")
        self._entry("textures", info["index"], f"{where}.index")
        _as_int(info.get("texCoord", 0), f"{where}.texCoord")
        return info

    def _texture(self, info: Any, where: str) -> Texture | None:
        """A colour (sRGB) texture reference -> Texture, or None when absent or undecodable."""
        if info is None:
            return None
        info = self._check_texture_info(info, where)
        tex_index, tex = self._entry("textures", info["index"], f"{where}.index")
        texcoord = _as_int(info.get("texCoord", 0), f"{where}.texCoord")
        uv_transform = np.eye(3)
        extensions = _as_dict(info.get("extensions", {}), f"{where}.extensions")
        if "KHR_texture_transform" in extensions:
            twhere = f"{where}.KHR_texture_transform"
            tt = _as_dict(extensions["KHR_texture_transform"], twhere)
            uv_transform = texture_transform_matrix(
                _as_floats(tt.get("offset", [0, 0]), 2, f"{twhere}.offset"),
                _as_float(tt.get("rotation", 0.0), f"{twhere}.rotation"),
                _as_floats(tt.get("scale", [1, 1]), 2, f"{twhere}.scale"))
            if "texCoord" in tt:
                texcoord = _as_int(tt["texCoord"], f"{twhere}.texCoord")
        twhere = f"textures[{tex_index}]"
        source = tex.get("source")
        tex_ext = _as_dict(tex.get("extensions", {}), f"{twhere}.extensions")
        if "EXT_texture_webp" in tex_ext:
            source = _as_dict(tex_ext["EXT_texture_webp"], f"{twhere}.EXT_texture_webp").get("source", source)
        if source is None:
            kinds = ", ".join(tex_ext) or "no source"
            self.warnings.append(f"{twhere} has no image probebake can decode ({kinds}); "
                                 f"{where} is ignored and the material uses its factor alone")
            return None
        image_index, _ = self._entry("images", source, f"{twhere}.source")
        wrap_s, wrap_t = WRAP_REPEAT, WRAP_REPEAT
        if "sampler" in tex:
            s_index, sampler = self._entry("samplers", tex["sampler"], f"{twhere}.sampler")
            wrap_s = _as_int(sampler.get("wrapS", WRAP_REPEAT), f"samplers[{s_index}].wrapS")
            wrap_t = _as_int(sampler.get("wrapT", WRAP_REPEAT), f"samplers[{s_index}].wrapT")
            for value, key in ((wrap_s, "wrapS"), (wrap_t, "wrapT")):
                if value not in (WRAP_REPEAT, WRAP_CLAMP, WRAP_MIRROR):
                    raise SceneError(f"samplers[{s_index}].{key} = {value} is not a glTF wrap mode")
        return Texture(image=self._decoded_image(image_index), uv_transform=uv_transform,
                       texcoord=texcoord, wrap_s=wrap_s, wrap_t=wrap_t)

    def _decoded_image(self, index: int) -> np.ndarray:
        """(H, W, 4) float32 linear RGBA of a colour image (RGB sRGB-decoded, alpha linear)."""
        if index in self._image_cache:
            return self._image_cache[index]
        data = self.image_bytes[index]
        if data is None:
            self._read_uri(self._section("images")[index]["uri"], f"images[{index}]")  # names the file
            raise SceneError(f"images[{index}] is missing")
        image = _decode_image(data, f"images[{index}]")
        image[..., :3] = srgb_to_linear(image[..., :3])
        self._image_cache[index] = image
        return image

    # ----- scene graph

    def _scene_roots(self) -> list[int]:
        scenes = self._section("scenes")
        nodes = self._section("nodes")
        if "scene" in self.gltf or scenes:
            index, scene = self._entry("scenes", self.gltf.get("scene", 0), "scene")
            roots = _as_list(scene.get("nodes", []), f"scenes[{index}].nodes")
            return [_as_int(n, f"scenes[{index}].nodes[]", 0, len(nodes)) for n in roots]
        children = {c for i, n in enumerate(nodes) for c in self._children(i)}
        if nodes:
            self.warnings.append("the file defines no scene: every root node is loaded")
        return [i for i in range(len(nodes)) if i not in children]

    def _children(self, index: int) -> list[int]:
        nodes = self._section("nodes")
        node = _as_dict(nodes[index], f"nodes[{index}]")
        return [_as_int(c, f"nodes[{index}].children[]", 0, len(nodes))
                for c in _as_list(node.get("children", []), f"nodes[{index}].children")]

    def _check_node_graph(self) -> None:
        """Reject cycles in the node hierarchy (iterative DFS, no recursion); warn on shared children."""
        n = len(self._section("nodes"))
        children = [self._children(i) for i in range(n)]
        parents = np.zeros(n, dtype=np.int64)
        for c in children:
            parents[c] += 1
        if np.any(parents > 1):
            self.warnings.append(f"node(s) {np.flatnonzero(parents > 1)[:5].tolist()} have several parents "
                                 "(glTF requires a tree); each parent instances them")
        state = np.zeros(n, dtype=np.int8)  # 0 unseen, 1 on the current path, 2 done
        for start in range(n):
            if state[start]:
                continue
            state[start] = 1
            stack = [(start, iter(children[start]))]
            while stack:
                node, it = stack[-1]
                child = next(it, None)
                if child is None:
                    state[node] = 2
                    stack.pop()
                elif state[child] == 1:
                    path = [s[0] for s in stack]
                    cycle = path[path.index(child):] + [child]
                    raise SceneError("node hierarchy has a cycle: nodes " + " -> ".join(map(str, cycle)))
                elif state[child] == 0:
                    state[child] = 1
                    stack.append((child, iter(children[child])))

    def _local_matrix(self, node: dict, where: str) -> np.ndarray:
        """(4, 4) local transform from `matrix` (column-major) or TRS."""
        if "matrix" in node:
            return _as_floats(node["matrix"], 16, f"{where}.matrix").reshape(4, 4).T
        t = _as_floats(node.get("translation", [0, 0, 0]), 3, f"{where}.translation")
        r = _as_floats(node.get("rotation", [0, 0, 0, 1]), 4, f"{where}.rotation")
        s = _as_floats(node.get("scale", [1, 1, 1]), 3, f"{where}.scale")
        if not np.any(r):
            raise SceneError(f"{where}.rotation is all zeros")
        return trs_matrices(t[None], r[None], s[None])[0]

    def _walk_nodes(self, roots: list[int]) -> tuple[list[dict], list[Light], list[Camera]]:
        """Depth-first over the scene's node tree: world-space triangle parts, lights, cameras."""
        nodes = self._section("nodes")
        parts: list[dict] = []
        lights: list[Light] = []
        cameras: list[Camera] = []
        stack = [(r, np.eye(4)) for r in reversed(roots)]
        visits = 0
        while stack:
            index, parent = stack.pop()
            visits += 1
            if visits > MAX_NODE_VISITS:
                raise SceneError(f"the node tree instantiates more than {MAX_NODE_VISITS} nodes")
            where = f"nodes[{index}]"
            node = _as_dict(nodes[index], where)
            with np.errstate(over="ignore", invalid="ignore"):  # checked where it is used
                world = parent @ self._local_matrix(node, where)
            extensions = _as_dict(node.get("extensions", {}), f"{where}.extensions")
            if "mesh" in node:
                if "skin" in node:
                    self.warnings.append(f"{where}: skinning ignored, the mesh is used in its bind pose")
                instances = self._instance_matrices(node, extensions, where)
                parts.extend(self._mesh_part(node, node["mesh"], world, instances, where))
            if "KHR_lights_punctual" in extensions:
                lights.append(self._light(extensions["KHR_lights_punctual"], world, where))
            if "camera" in node:
                camera = self._camera(node["camera"], world, where)
                if camera is not None:
                    cameras.append(camera)
            stack.extend((c, world) for c in reversed(self._children(index)))
        return parts, lights, cameras

    def _instance_matrices(self, node: dict, extensions: dict, where: str) -> np.ndarray | None:
        """(N, 4, 4) EXT_mesh_gpu_instancing local instance transforms, or None."""
        if "EXT_mesh_gpu_instancing" not in extensions:
            return None
        iwhere = f"{where}.EXT_mesh_gpu_instancing"
        ext = _as_dict(extensions["EXT_mesh_gpu_instancing"], iwhere)
        attrs = _as_dict(ext.get("attributes", {}), f"{iwhere}.attributes")
        columns = {}
        for key, ncomp in (("TRANSLATION", 3), ("ROTATION", 4), ("SCALE", 3)):
            if key in attrs:
                values = self.accessor(attrs[key], f"{iwhere}.{key}")
                if values.shape[1] != ncomp:
                    raise SceneError(f"{iwhere}.{key} must be a VEC{ncomp} accessor")
                if not np.isfinite(values).all():
                    raise SceneError(f"{iwhere}.{key} holds NaN or Inf")
                columns[key] = values.astype(np.float64)
        counts = {len(v) for v in columns.values()}
        if not counts:
            return None
        if len(counts) > 1:
            raise SceneError(f"{iwhere}: TRANSLATION, ROTATION and SCALE have different counts")
        n = counts.pop()
        return trs_matrices(columns.get("TRANSLATION", np.zeros((n, 3))),
                            columns.get("ROTATION", np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))),
                            columns.get("SCALE", np.ones((n, 3))))

    def _light(self, ref: Any, world: np.ndarray, where: str) -> Light:
        ref = _as_dict(ref, f"{where}.KHR_lights_punctual")
        ext = _as_dict(_as_dict(self.gltf.get("extensions", {}), "extensions").get("KHR_lights_punctual", {}),
                       "extensions.KHR_lights_punctual")
        defs = _as_list(ext.get("lights", []), "extensions.KHR_lights_punctual.lights")
        i = _as_int(ref.get("light"), f"{where}.KHR_lights_punctual.light", 0, len(defs))
        lwhere = f"KHR_lights_punctual.lights[{i}]"
        light = _as_dict(defs[i], lwhere)
        kind = _as_str(light.get("type"), f"{lwhere}.type")
        if kind not in ("point", "spot", "directional"):
            raise SceneError(f"{lwhere}.type {kind!r} is not point, spot or directional")
        color = _as_floats(light.get("color", [1, 1, 1]), 3, f"{lwhere}.color")
        intensity = _as_float(light.get("intensity", 1.0), f"{lwhere}.intensity")
        if np.any(color < 0) or intensity < 0:
            raise SceneError(f"{lwhere}: color and intensity must not be negative")
        light_range = float("inf")
        if "range" in light and kind != "directional":
            light_range = _as_float(light["range"], f"{lwhere}.range")
            if light_range <= 0:
                raise SceneError(f"{lwhere}.range must be positive")
        inner, outer = 0.0, math.pi / 4
        if kind == "spot":
            spot = _as_dict(light.get("spot", {}), f"{lwhere}.spot")
            inner = _as_float(spot.get("innerConeAngle", 0.0), f"{lwhere}.spot.innerConeAngle")
            outer = _as_float(spot.get("outerConeAngle", math.pi / 4), f"{lwhere}.spot.outerConeAngle")
            if not (0.0 <= inner <= outer <= math.pi / 2 + 1e-9) or outer <= 0:
                raise SceneError(f"{lwhere}.spot needs 0 <= innerConeAngle < outerConeAngle <= pi/2, "
                                 f"got {inner} and {outer}")
            if inner == outer:  # Blender exports this for a hard-edged spot; keep the falloff finite
                inner = outer * (1 - 1e-4)
                self.warnings.append(f"{lwhere}: innerConeAngle equals outerConeAngle; inner set to "
                                     "outer x (1 - 1e-4) (a hard edge)")
        direction = world[:3, :3] @ np.array([0.0, 0.0, -1.0])
        length = np.linalg.norm(direction)
        if length == 0 or not np.isfinite(length):
            raise SceneError(f"{where}: the light's node transform has no -Z direction (zero scale)")
        return Light(kind=kind, color=color, intensity=intensity, position=world[:3, 3].copy(),
                     direction=direction / length, range=light_range, inner_cone=inner, outer_cone=outer,
                     name=_as_str(light.get("name", ""), f"{lwhere}.name"))

    def _camera(self, ref: Any, world: np.ndarray, where: str) -> Camera | None:
        i, cam = self._entry("cameras", ref, f"{where}.camera")
        cwhere = f"cameras[{i}]"
        kind = cam.get("type")
        if kind != "perspective":
            self.warnings.append(f"{cwhere}: {kind} camera skipped (only perspective cameras are read)")
            return None
        persp = _as_dict(cam.get("perspective"), f"{cwhere}.perspective")
        yfov = _as_float(persp.get("yfov"), f"{cwhere}.perspective.yfov")
        if not 0 < yfov < math.pi:
            raise SceneError(f"{cwhere}.perspective.yfov must be in (0, pi) radians, got {yfov}")
        forward = world[:3, :3] @ np.array([0.0, 0.0, -1.0])
        up = world[:3, :3] @ np.array([0.0, 1.0, 0.0])
        if np.linalg.norm(forward) == 0 or np.linalg.norm(up) == 0:
            raise SceneError(f"{where}: the camera's node transform has zero scale")
        eye = world[:3, 3].copy()
        return Camera(eye=eye, target=eye + forward / np.linalg.norm(forward), up=up / np.linalg.norm(up),
                      fov_y=math.degrees(yfov), name=_as_str(cam.get("name", ""), f"{cwhere}.name"))

    # ----- meshes

    def _mesh_part(self, node: dict, mesh_ref: Any, world: np.ndarray, instances: np.ndarray | None,
                   where: str) -> list[dict]:
        """World-space parts of one mesh at one node: dicts with triangles (T, 3, 3),
        material (int, -1 = default) and uvs {set: (T, 3, 2) float32}."""
        mesh_index, mesh = self._entry("meshes", mesh_ref, f"{where}.mesh")
        mwhere = f"meshes[{mesh_index}]"
        mesh_name = _as_str(mesh.get("name", ""), f"{mwhere}.name") or f"#{mesh_index}"
        weights = node.get("weights", mesh.get("weights"))
        with np.errstate(over="ignore", invalid="ignore"):
            matrices = world[None] if instances is None else world[None] @ instances  # (K, 4, 4)
        parts = []
        for p, raw in enumerate(_as_list(mesh.get("primitives"), f"{mwhere}.primitives")):
            prim = self._primitive(mesh_index, p, raw, weights, mesh_name)
            if prim is None:
                continue
            tri_idx = prim["triangles"]
            count = len(tri_idx) * len(matrices)
            self._triangle_total += count
            if self._triangle_total > self.max_triangles:
                raise SceneError(f"scene has more than {self.max_triangles} triangles (limit max_triangles)")
            if not len(tri_idx):
                continue
            pos = prim["positions"]  # (V, 3)
            with np.errstate(over="ignore", invalid="ignore"):
                world_pos = np.einsum("kij,vj->kvi", matrices[:, :3, :3], pos) + matrices[:, None, :3, 3]
            if not np.isfinite(world_pos).all() or not np.isfinite(matrices).all():
                raise SceneError(f"mesh {mesh_name!r}: its node transform makes positions non-finite")
            flip = np.linalg.det(matrices[:, :3, :3]) < 0  # (K,)
            # Per instance, a mirrored transform swaps corners 1 and 2 to keep CCW = front.
            order = np.where(flip[:, None], [0, 2, 1], [0, 1, 2])  # (K, 3)
            corners = tri_idx[None, :, :]  # (1, T, 3)
            corners = np.take_along_axis(np.broadcast_to(corners, (len(matrices),) + tri_idx.shape),
                                         np.broadcast_to(order[:, None, :], (len(matrices),) + tri_idx.shape),
                                         axis=2)  # (K, T, 3)
            k_index = np.arange(len(matrices))[:, None, None]
            triangles = world_pos[k_index, corners].reshape(-1, 3, 3)
            uvs = {s: uv[corners].reshape(-1, 3, 2).astype(np.float32) for s, uv in prim["uvs"].items()}
            parts.append({"triangles": triangles, "material": prim["material"], "uvs": uvs})
        return parts

    def _primitive(self, mesh_index: int, prim_index: int, raw: Any, weights: Any,
                   mesh_name: str) -> dict | None:
        """Local-space data of one primitive (cached per mesh): positions (V, 3), triangles
        (T, 3) vertex indices, uvs {set: (V, 2)}, material index (-1 = default); None if skipped."""
        key = (mesh_index, prim_index, json.dumps(weights))
        if key in self._primitive_cache:
            return self._primitive_cache[key]
        pwhere = f"meshes[{mesh_index}].primitives[{prim_index}]"
        label = f"mesh {mesh_name!r} primitive {prim_index}"
        prim = _as_dict(raw, pwhere)
        prim_extensions = _as_dict(prim.get("extensions", {}), f"{pwhere}.extensions")
        if any(e in COMPRESSION_EXTENSIONS for e in prim_extensions):
            raise SceneError(f"{label} is Draco-compressed, which is not supported")
        mode = _as_int(prim.get("mode", 4), f"{pwhere}.mode", 0, 7)
        attributes = _as_dict(prim.get("attributes"), f"{pwhere}.attributes")
        material = -1
        if "material" in prim:
            material, _ = self._entry("materials", prim["material"], f"{pwhere}.material")
        result = None
        if mode < 4:
            self._skipped_modes[_MODE_NAMES[mode]] = self._skipped_modes.get(_MODE_NAMES[mode], 0) + 1
        elif "POSITION" not in attributes:
            self.warnings.append(f"{label} has no POSITION attribute; skipped")
        else:
            positions = self.accessor(attributes["POSITION"], f"{pwhere}.attributes.POSITION")
            if positions.shape[1] != 3:
                raise SceneError(f"{label}: POSITION must be a VEC3 accessor")
            positions = self._morphed(positions.astype(np.float64), prim, weights, pwhere)
            if not np.isfinite(positions).all():
                bad = int((~np.isfinite(positions).all(axis=1)).sum())
                raise SceneError(f"{label}: {bad} vertex position(s) are NaN or Inf")
            n_vertices = len(positions)
            if "indices" in prim:
                indices = self._indices(prim["indices"], f"{pwhere}.indices")
                if len(indices) and (indices.max() >= n_vertices):
                    bad = int((indices >= n_vertices).sum())
                    raise SceneError(f"{label}: {bad} of {len(indices)} indices are out of range "
                                     f"(largest {int(indices.max())}, vertex count {n_vertices})")
            else:
                indices = np.arange(n_vertices, dtype=np.int64)
            estimate = len(indices) // 3 if mode == 4 else max(len(indices) - 2, 0)
            if self._triangle_total + estimate > self.max_triangles:
                raise SceneError(f"scene has more than {self.max_triangles} triangles (limit max_triangles)")
            if mode == 4 and len(indices) % 3:
                self.warnings.append(f"{label}: {len(indices)} indices is not a multiple of 3; "
                                     "the trailing ones are ignored")
            uvs = {}
            for name, accessor_ref in attributes.items():
                match = re.fullmatch(r"TEXCOORD_(\d+)", str(name))
                if match:
                    uvs[int(match.group(1))] = self._uv(accessor_ref, n_vertices,
                                                        f"{pwhere}.attributes.{name}", label)
                elif name == "COLOR_0":
                    self._check_vertex_colors(accessor_ref, n_vertices, f"{pwhere}.attributes.COLOR_0", label)
                else:
                    self.accessor(accessor_ref, f"{pwhere}.attributes.{name}")  # validated, not used
            result = {"positions": positions, "triangles": triangulate(indices, mode),
                      "uvs": uvs, "material": material}
        self._primitive_cache[key] = result
        return result

    def _indices(self, ref: Any, where: str) -> np.ndarray:
        i, acc = self._entry("accessors", ref, where)
        ctype = acc.get("componentType")
        if ctype not in _INDEX_COMPONENT_TYPES or acc.get("type") != "SCALAR" or acc.get("normalized"):
            raise SceneError(f"{where}: accessors[{i}] must be SCALAR unsigned byte, short or int")
        return self.accessor(i, where)[:, 0]

    def _uv(self, ref: Any, n_vertices: int, where: str, label: str) -> np.ndarray:
        uv = self.accessor(ref, where)
        if uv.shape != (n_vertices, 2):
            raise SceneError(f"{label}: {where.rsplit('.', 1)[-1]} must be VEC2 with one entry per vertex")
        uv = uv.astype(np.float64)
        if not np.isfinite(uv).all():
            self.warnings.append(f"{label}: NaN/Inf texture coordinates replaced by 0")
            uv = np.nan_to_num(uv, nan=0.0, posinf=0.0, neginf=0.0)
        return uv

    def _check_vertex_colors(self, ref: Any, n_vertices: int, where: str, label: str) -> None:
        colors = self.accessor(ref, where)
        if len(colors) != n_vertices or colors.shape[1] not in (3, 4):
            raise SceneError(f"{label}: COLOR_0 must be VEC3/VEC4 with one entry per vertex")
        if not np.allclose(colors[:, :3], 1.0, atol=1e-3):
            self.warnings.append(f"{label}: COLOR_0 vertex colours ignored (albedo uses the material only)")

    def _morphed(self, positions: np.ndarray, prim: dict, weights: Any, where: str) -> np.ndarray:
        """Positions with the default morph-target weights (node or mesh `weights`) applied."""
        targets = _as_list(prim.get("targets", []), f"{where}.targets")
        if not targets or weights is None:
            return positions
        weights = _as_list(weights, f"{where}: weights")
        if len(weights) != len(targets):
            raise SceneError(f"{where}: {len(weights)} morph weights for {len(targets)} targets")
        out = positions.copy()
        for t, (target, w) in enumerate(zip(targets, weights, strict=True)):
            w = _as_float(w, f"{where}: weights[{t}]")
            target = _as_dict(target, f"{where}.targets[{t}]")
            if w != 0 and "POSITION" in target:
                delta = self.accessor(target["POSITION"], f"{where}.targets[{t}].POSITION")
                if delta.shape != positions.shape:
                    raise SceneError(f"{where}.targets[{t}].POSITION does not match POSITION's shape")
                out += w * delta
        return out

    # ----- assembly

    def _assemble(self, parts: list[dict], materials: list[Material], lights: list[Light],
                  cameras: list[Camera]) -> Scene:
        for mode, count in sorted(self._skipped_modes.items()):
            self.warnings.append(f"{count} primitive(s) with mode {mode} skipped "
                                 "(points and lines have no surface)")
        default_index = len(materials)
        if any(p["material"] < 0 for p in parts):
            materials.append(Material(name="default", base_color=np.full(3, 0.8), double_sided=False))
        for p in parts:
            p["material"] = default_index if p["material"] < 0 else p["material"]
        # UV sets: TEXCOORD_0 always, TEXCOORD_1 if any primitive has it, higher sets if a texture reads them.
        referenced = {t.texcoord for m in materials for t in (m.base_color_texture, m.emissive_texture)
                      if t is not None}
        present = {s for p in parts for s in p["uvs"] if s <= 1 or s in referenced}
        n_sets = 1 + max(present | {0})
        missing = set()
        for p in parts:
            m = materials[p["material"]]
            for tex in (m.base_color_texture, m.emissive_texture):
                if tex is not None and tex.texcoord not in p["uvs"]:
                    missing.add((m.name, tex.texcoord))
        for name, s in sorted(missing):
            self.warnings.append(f"material {name!r} reads TEXCOORD_{s} on a primitive without it (uv = 0)")
        if parts:
            triangles = np.concatenate([p["triangles"] for p in parts])
            material_index = np.concatenate([np.full(len(p["triangles"]), p["material"], np.int32)
                                             for p in parts])
            uv_sets = [np.concatenate([p["uvs"].get(s, np.zeros((len(p["triangles"]), 3, 2), np.float32))
                                       for p in parts]) for s in range(n_sets)]
        else:
            triangles = np.zeros((0, 3, 3))
            material_index = np.zeros(0, np.int32)
            uv_sets = [np.zeros((0, 3, 2), np.float32)]
            self.warnings.append("the scene has no triangles")
        if len(triangles):
            with np.errstate(over="ignore", invalid="ignore"):
                e1 = triangles[:, 1] - triangles[:, 0]
                e2 = triangles[:, 2] - triangles[:, 0]
                e3 = triangles[:, 2] - triangles[:, 1]
                longest = np.max([np.einsum("ij,ij->i", e, e) for e in (e1, e2, e3)], axis=0)
                degenerate = int((np.linalg.norm(np.cross(e1, e2), axis=1) <= 1e-12 * longest).sum())
            if degenerate:
                self.warnings.append(f"{degenerate} degenerate (zero-area) triangle(s) kept")
        return Scene(triangles=triangles, material_index=material_index, materials=materials,
                     lights=lights, uv_sets=uv_sets, cameras=cameras, warnings=self.warnings,
                     source_hash=self.hash.hexdigest())


# --------------------------------------------------------------------------- decoding helpers

def _decode_data_uri(uri: str, where: str) -> bytes:
    header, sep, payload = uri[5:].partition(",")
    if not sep:
        raise SceneError(f"{where}.uri is a data: URI without a ',' before its payload")
    if len(payload) * 3 // 4 > MAX_BUFFER_BYTES:
        raise SceneError(f"{where}.uri data is over the {MAX_BUFFER_BYTES >> 20} MiB limit")
    if header.endswith(";base64"):
        try:
            return base64.b64decode("".join(payload.split()), validate=True)
        except (binascii.Error, ValueError):
            raise SceneError(f"{where}.uri holds invalid base64 data") from None
    return urllib.parse.unquote_to_bytes(payload)


def _decode_image(data: bytes, where: str) -> np.ndarray:
    """Encoded PNG / JPEG / WebP bytes -> (H, W, 4) float32 in [0, 1] (no colour conversion)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
            if w * h > MAX_IMAGE_PIXELS:
                raise SceneError(f"{where} is {w}x{h}, over the {MAX_IMAGE_PIXELS} pixel limit")
            im.load()
            if im.mode in ("I;16", "I;16L", "I;16B", "I", "F"):
                grey = np.asarray(im, dtype=np.float64)
                grey = grey / (1.0 if im.mode == "F" else 65535.0)
                rgba = np.empty(grey.shape + (4,), np.float32)
                rgba[..., :3] = np.clip(grey, 0, 1)[..., None]
                rgba[..., 3] = 1.0
                return rgba
            return np.asarray(im.convert("RGBA"), dtype=np.float32) / np.float32(255.0)
    except SceneError:
        raise
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as exc:
        raise SceneError(f"{where} could not be decoded as an image ({exc})") from None
