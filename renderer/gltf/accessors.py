"""glTF accessors -> numpy: buffer views, strided reads (byteStride) and sparse substitution.

Every read is bounds-checked against its bufferView and buffer; values come back as
(count, ncomp) arrays, float64 for float and normalized types, int64 for integer types.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from renderer.gltf.checks import as_bool, as_dict, as_int, entry
from renderer.gltf.container import MAX_BUFFER_BYTES
from renderer.gltf.extensions import COMPRESSION_EXTENSIONS
from renderer.scene_types import SceneError

COMPONENT_DTYPES: dict[int, np.dtype] = {
    5120: np.dtype("<i1"), 5121: np.dtype("<u1"), 5122: np.dtype("<i2"),
    5123: np.dtype("<u2"), 5125: np.dtype("<u4"), 5126: np.dtype("<f4"),
}
NORMALIZE_DIVISORS = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
TYPE_SIZES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
INDEX_COMPONENT_TYPES = (5121, 5123, 5125)


class AccessorReader:
    """Reads accessors of one document from its loaded buffers (one memoryview per glTF
    buffer); each accessor is decoded once and cached."""

    def __init__(self, gltf: dict, buffers: list[memoryview]) -> None:
        self.gltf = gltf
        self.buffers = buffers
        self._cache: dict[int, np.ndarray] = {}

    def buffer_view(self, index: Any, where: str) -> tuple[dict, memoryview]:
        """(bufferView JSON, its bytes)."""
        i, view = entry(self.gltf, "bufferViews", index, where)
        vwhere = f"bufferViews[{i}]"
        if any(e in COMPRESSION_EXTENSIONS for e in as_dict(view.get("extensions", {}), vwhere)):
            raise SceneError(f"{vwhere} is meshopt-compressed, which is not supported")
        b = as_int(view.get("buffer"), f"{vwhere}.buffer", 0, len(self.buffers))
        offset = as_int(view.get("byteOffset", 0), f"{vwhere}.byteOffset")
        length = as_int(view.get("byteLength"), f"{vwhere}.byteLength", 1)
        buf = self.buffers[b]
        if offset + length > len(buf):
            raise SceneError(f"{vwhere} (bytes {offset}..{offset + length}) runs past the end of "
                             f"buffers[{b}] ({len(buf)} bytes)")
        return view, buf[offset:offset + length]

    def buffer_view_bytes(self, index: Any, where: str) -> bytes:
        return bytes(self.buffer_view(index, where)[1])

    def strided(self, view_index: Any, byte_offset: int, count: int, dtype: np.dtype, ncomp: int,
                where: str, allow_stride: bool = True) -> np.ndarray:
        """(count, ncomp) elements read from a bufferView, honouring byteStride."""
        view, data = self.buffer_view(view_index, where)
        element = dtype.itemsize * ncomp
        stride = element
        if allow_stride and "byteStride" in view:
            stride = as_int(view["byteStride"], f"{where}: bufferView byteStride", 4, 253)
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
        i, acc = entry(self.gltf, "accessors", index, where)
        if i in self._cache:
            return self._cache[i]
        awhere = f"accessors[{i}]"
        ctype = as_int(acc.get("componentType"), f"{awhere}.componentType")
        if ctype not in COMPONENT_DTYPES:
            raise SceneError(f"{awhere}.componentType {ctype} is not a glTF component type")
        dtype = COMPONENT_DTYPES[ctype]
        kind = acc.get("type")
        if kind not in TYPE_SIZES:
            raise SceneError(f"{awhere}.type {kind!r} is not supported here (need SCALAR or VEC2-4)")
        ncomp = TYPE_SIZES[kind]
        count = as_int(acc.get("count"), f"{awhere}.count", 1)
        normalized = as_bool(acc.get("normalized", False), f"{awhere}.normalized")
        if normalized and ctype not in NORMALIZE_DIVISORS:
            raise SceneError(f"{awhere} is normalized but its componentType is {ctype}")
        if count * ncomp * dtype.itemsize > MAX_BUFFER_BYTES:
            raise SceneError(f"{awhere} is over the {MAX_BUFFER_BYTES >> 20} MiB limit")
        if "bufferView" in acc:
            offset = as_int(acc.get("byteOffset", 0), f"{awhere}.byteOffset")
            data = self.strided(acc["bufferView"], offset, count, dtype, ncomp, awhere)
        else:
            data = np.zeros((count, ncomp), dtype=dtype)
        if "sparse" in acc:
            self._apply_sparse(as_dict(acc["sparse"], f"{awhere}.sparse"), data, dtype, ncomp, awhere)
        if ctype == 5126:
            out = data.astype(np.float64)
        elif normalized:
            out = np.maximum(data.astype(np.float64) / NORMALIZE_DIVISORS[ctype], -1.0)
        else:
            out = data.astype(np.int64)
        self._cache[i] = out
        return out

    def _apply_sparse(self, sparse: dict, data: np.ndarray, dtype: np.dtype, ncomp: int, where: str) -> None:
        """Write `sparse`'s values into `data` (count, ncomp) at its indices, in place."""
        swhere = f"{where}.sparse"
        n = as_int(sparse.get("count"), f"{swhere}.count", 1, len(data) + 1)
        ind = as_dict(sparse.get("indices"), f"{swhere}.indices")
        ictype = as_int(ind.get("componentType"), f"{swhere}.indices.componentType")
        if ictype not in INDEX_COMPONENT_TYPES:
            raise SceneError(f"{swhere}.indices.componentType {ictype} must be an unsigned integer type")
        ind_offset = as_int(ind.get("byteOffset", 0), f"{swhere}.indices.byteOffset")
        idx = self.strided(ind.get("bufferView"), ind_offset, n, COMPONENT_DTYPES[ictype], 1,
                           f"{swhere}.indices", allow_stride=False)[:, 0]
        vals = as_dict(sparse.get("values"), f"{swhere}.values")
        val_offset = as_int(vals.get("byteOffset", 0), f"{swhere}.values.byteOffset")
        values = self.strided(vals.get("bufferView"), val_offset, n, dtype, ncomp, f"{swhere}.values",
                              allow_stride=False)
        if idx.max() >= len(data):
            raise SceneError(f"{swhere}.indices reach {int(idx.max())}, past the accessor's "
                             f"count {len(data)}")
        data[idx.astype(np.int64)] = values
