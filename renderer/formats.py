"""Bake outputs (DESIGN step 6): manifest.json + probes.bin laid out like glTF
buffers / bufferViews / accessors, probes.npz for Python users, stats.json."""

from __future__ import annotations

import json
import os
import struct
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import numpy as np

from .cancel import checkpoint

FORMAT_VERSION = "1.0"

CONVENTIONS = {
    "world": "glTF: right-handed, +Y up, metres",
    "sh_basis": "real orthonormal L2 spherical harmonics over the sphere, evaluated on the world direction",
    "sh_order": ["(0,0)", "(1,-1)", "(1,0)", "(1,1)", "(2,-2)", "(2,-1)", "(2,0)", "(2,1)", "(2,2)"],
    "sh_axes": "Y1-1 ~ y, Y10 ~ z, Y11 ~ x",
    "sh_constants": [0.282095, 0.488603, 0.488603, 0.488603, 1.092548, 1.092548, 0.315392, 1.092548, 0.546274],
    "sh_quantity": "radiance L_lm, linear, not pre-convolved; irradiance E(n) = sum A_l L_lm Y_lm(n) "
                   "with A_0 = pi, A_1 = 2pi/3, A_2 = pi/4",
    "sh_windowing": None,   # replaced per bake by sh_windowing_convention
    "units": "glTF light units used as given (point/spot candela, directional lux; a point light of "
             "intensity I gives irradiance I cos / r^2); emissive radiance = emissiveFactor x texture x "
             "KHR_materials_emissive_strength",
    "probe_order": "x fastest, then y, then z, in the volume's local axes",
    "probe_states": {"0": "valid", "1": "relocated", "2": "inactive (no geometry near, not captured)",
                     "3": "invalid (inside geometry, not captured)"},
    "filled_states": "SH and depth of states 2 and 3 are filled from captured neighbours",
    "distance": "radial distance from the probe's capture point, metres",
    "octahedral": "standard octahedral encoding (as DDGI) on (x, y, z) with z as the pole axis, "
                  "texel (column, row) centre at p = ((c - 1 + 0.5) / D, (r - 1 + 0.5) / D) * 2 - 1 "
                  "for an interior of D texels, a one-texel border (octahedral wrap) around it",
    "cube_faces": "OpenGL order +X -X +Y -Y +Z -Z, 90 degree faces",
}

_COMPONENT = {np.dtype(np.float32): 5126, np.dtype(np.uint8): 5121, np.dtype(np.int32): 5125,
              np.dtype(np.uint32): 5125}


_TYPE_OF_LAST_AXIS = {2: "VEC2", 3: "VEC3", 4: "VEC4"}
_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def accessor_for(shape: list[int], component_type: int, data: np.ndarray | None = None) -> dict:
    """A valid glTF accessor (without bufferView) for a row-major array of `shape`: the type
    from the last axis (3 -> VEC3, 2 -> VEC2, 4 -> VEC4, else SCALAR; (N, 9, 3) is N x 9 VEC3),
    count in elements of that type, min / max per component from `data` when given."""
    kind = _TYPE_OF_LAST_AXIS.get(shape[-1], "SCALAR") if len(shape) >= 2 else "SCALAR"
    comps = _COMPONENTS[kind]
    count = int(np.prod(shape)) // comps
    acc = {"componentType": component_type, "count": count, "type": kind}
    if data is not None and data.size:
        flat = np.asarray(data).reshape(count, comps)
        cast = float if flat.dtype.kind == "f" else int
        acc["min"] = [cast(v) for v in flat.min(axis=0)]
        acc["max"] = [cast(v) for v in flat.max(axis=0)]
    return acc


def write_json_atomic(path: Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False))
    os.replace(tmp, path)


WRITE_SLICE_BYTES = 64 << 20   # bytes written between two cancel checks (a 200k-probe bake writes GBs)


def write_npz(path: Path, arrays: Mapping[str, np.ndarray | list[np.ndarray]], mode: Literal["w", "a"] = "w",
              compresslevel: int | None = None) -> None:
    """np.savez's layout (NAME.npy entries, stored; np.load reads it), each array's bytes written
    in slices of WRITE_SLICE_BYTES without a copy, a cancel checked before each. A list value is
    written as one array, its parts concatenated along axis 0 (same dtype and trailing shape;
    never joined in memory). mode "a" adds entries to an existing file. compresslevel 1-9: deflated
    at that level (np.savez_compressed's layout; level 1 deflates a 64k-triangle scene ~4x faster
    than savez_compressed's 6), None: stored."""
    compression = zipfile.ZIP_STORED if compresslevel is None else zipfile.ZIP_DEFLATED
    with zipfile.ZipFile(path, mode=mode, compression=compression, compresslevel=compresslevel,
                         allowZip64=True) as z:
        for name, value in arrays.items():
            parts = [np.asarray(v, order="C") for v in value] if isinstance(value, list) else \
                [np.asarray(value, order="C")]   # (ascontiguousarray would make a 0-d array 1-d)
            if not parts:
                raise ValueError(f"{name}: an empty list of parts has no dtype or shape")
            head = parts[0]
            if any(p.dtype != head.dtype or p.shape[1:] != head.shape[1:] or p.ndim == 0 for p in parts[1:]):
                raise ValueError(f"{name}: parts of differing dtype or trailing shape")
            header = np.lib.format.header_data_from_array_1_0(head)
            if len(parts) > 1:
                header["shape"] = (sum(len(p) for p in parts),) + head.shape[1:]
            checkpoint()
            with z.open(f"{name}.npy", "w", force_zip64=True) as f:
                np.lib.format.write_array_header_1_0(f, header)
                for a in parts:
                    raw = memoryview(a.reshape(-1).view(np.uint8).data) if a.size else memoryview(b"")
                    for start in range(0, len(raw), WRITE_SLICE_BYTES):
                        checkpoint()
                        f.write(raw[start:start + WRITE_SLICE_BYTES])


def read_npz(path: Path | str) -> dict[str, np.ndarray]:
    """All arrays of an npz file (np.load's result as a dict, allow_pickle off): the stored
    entries (`write_npz`'s) read straight from their offsets, one read each and no zip CRC pass
    (np.load's zipfile reads each twice over: ~half a relight's state load), deflated ones
    through np.load. OSError / ValueError on a truncated or malformed file, ValueError on object
    arrays."""
    out: dict[str, np.ndarray] = {}
    deflated = []
    with open(path, "rb") as f, zipfile.ZipFile(f) as z:
        for info in z.infolist():
            if not info.filename.endswith(".npy"):
                raise ValueError(f"{path}: entry {info.filename!r} is not an array")
            name = info.filename[:-4]
            if info.compress_type != zipfile.ZIP_STORED:
                deflated.append(name)
                continue
            f.seek(info.header_offset)
            local = f.read(30)
            if len(local) != 30 or local[:4] != b"PK\x03\x04":
                raise ValueError(f"{path}: bad local header of {info.filename!r}")
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            start = info.header_offset + 30 + name_len + extra_len
            f.seek(start)
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read_header(f)
            if dtype.hasobject:
                raise ValueError(f"{path}: {name} holds Python objects (refused, as np.load without pickles)")
            count = int(np.prod(shape, dtype=np.int64))
            if f.tell() - start + count * dtype.itemsize != info.file_size:
                raise ValueError(f"{path}: {name}'s size does not match its header")
            data = np.fromfile(f, dtype=dtype, count=count)
            if len(data) != count:
                raise ValueError(f"{path}: {name} is truncated")
            out[name] = data.reshape(shape[::-1]).T if fortran else data.reshape(shape)
    if deflated:
        with np.load(path, allow_pickle=False) as zz:
            out.update({k: zz[k] for k in deflated})
    return out


def write_probe_files(out_dir: Path, arrays: dict[str, np.ndarray], manifest: dict) -> None:
    """Write probes.npz, probes.bin and manifest.json (with the glTF-style layout) into out_dir.
    Every float array must be finite (checked)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for key, value in arrays.items():
        checkpoint()
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            raise ValueError(f"refusing to write non-finite values in {key}")
    tmp_npz = out_dir / "probes.tmp.npz"
    write_npz(tmp_npz, arrays)
    os.replace(tmp_npz, out_dir / "probes.npz")

    views, accessors, chunks = [], [], []
    offset = 0
    for key, value in arrays.items():
        if value.ndim == 0:
            continue
        checkpoint()
        data = np.ascontiguousarray(value.astype(np.uint32) if value.dtype.kind in "iu" and value.dtype
                                    != np.uint8 else value)
        if data.dtype == np.float64:
            data = data.astype(np.float32)
        raw = data.tobytes()
        pad = (-offset) % 4
        if pad:
            chunks.append(b"\0" * pad)
            offset += pad
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(raw), "name": key})
        acc = {"bufferView": len(views) - 1, **accessor_for(list(data.shape), _COMPONENT[data.dtype], data),
               "name": key, "shape": list(data.shape)}
        accessors.append(acc)
        chunks.append(raw)
        offset += len(raw)
    tmp_bin = out_dir / "probes.bin.tmp"
    with open(tmp_bin, "wb") as f:   # the chunks one after another (no joined copy), a cancel checked between
        for chunk in chunks:
            for start in range(0, len(chunk), WRITE_SLICE_BYTES):
                checkpoint()
                f.write(chunk[start:start + WRITE_SLICE_BYTES])
    os.replace(tmp_bin, out_dir / "probes.bin")
    manifest = dict(manifest)
    manifest["buffers"] = [{"uri": "probes.bin", "byteLength": offset}]
    manifest["bufferViews"] = views
    manifest["accessors"] = accessors
    manifest["layout_note"] = ("accessors follow glTF (componentType 5126 float32, 5121 uint8, 5125 uint32); "
                               "type by the array's last axis (3 VEC3, 2 VEC2, 4 VEC4, else SCALAR), count = "
                               "elements of that type, min / max per component; the full array shape in "
                               "'shape', row-major")
    write_json_atomic(out_dir / "manifest.json", manifest)


def read_accessor(out_dir: Path, manifest: dict, name: str) -> np.ndarray:
    """Read one accessor back from probes.bin (for importers and tests)."""
    acc = next(a for a in manifest["accessors"] if a["name"] == name)
    view = manifest["bufferViews"][acc["bufferView"]]
    dtype = {5126: np.float32, 5121: np.uint8, 5125: np.uint32}[acc["componentType"]]
    with open(out_dir / "probes.bin", "rb") as f:
        f.seek(view["byteOffset"])
        raw = f.read(view["byteLength"])
    return np.frombuffer(raw, dtype).reshape(acc["shape"])


def sh_windowing_convention(mode: str) -> dict | None:
    """The manifest's record of the deringing window sampling applies to the stored (raw) SH (None: none)."""
    if mode == "none":
        return None
    return {"method": "laplacian (Sloan 2017, Deringing Spherical Harmonics)",
            "applied": "at sampling: the stored SH are the raw projection; irradiance uses "
                       "L_lm / (1 + lambda l^2 (l+1)^2)",
            "lambda": "per probe in probes.npz v{i}_sh_window and the v{i}_sh_window accessor (0: none)",
            "criterion": "per probe, the smallest lambda that makes irradiance >= 0 in every channel on "
                         "1024 Fibonacci directions (renderer/sh.py dering_irradiance)"}
