"""The glTF container: a .glb / .gltf file -> its JSON document and the bytes it refers to.

GLB layout checks follow the glTF 2.0 spec strictly: the header's length is the file's
length, every chunk length is a multiple of 4 and the chunks tile the file exactly, the
first chunk is JSON (so a chunk length off by one byte is refused, not read shifted).
URIs are data: URIs or relative file names that resolve inside the scene's folder (no
scheme, no absolute path, no `..`). The service's upload checks use the same functions.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import mmap
import re
import struct
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from renderer.gltf.checks import as_dict, as_int, as_str, section
from renderer.scene_types import SceneError

MAX_FILE_BYTES = 1 << 30          # the .glb / .gltf itself
MAX_BUFFER_BYTES = 256 << 20      # one glTF buffer or external file

GLB_MAGIC = b"glTF"
CHUNK_JSON, CHUNK_BIN = 0x4E4F534A, 0x004E4942
_URI_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*:")
# What str.split() strips from an ASCII string (base64 payloads may be wrapped).
_ASCII_WHITESPACE = " \t\n\r\x0b\x0c\x1c\x1d\x1e\x1f"


# --------------------------------------------------------------------------- GLB and JSON

def glb_chunk_spans(data: Any) -> tuple[tuple[int, int], tuple[int, int] | None]:
    """(start, end) byte spans of the JSON chunk and of the BIN chunk (None if absent) of a
    GLB held in `data` (bytes, mmap: anything struct can read), after every layout check."""
    if len(data) < 20:
        raise SceneError("GLB file is truncated (no header)")
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    if magic != GLB_MAGIC:
        raise SceneError("not a GLB file (it does not start with 'glTF')")
    if version != 2:
        raise SceneError(f"GLB container version {version} is not supported (need 2)")
    if length > len(data):
        raise SceneError(f"GLB file is truncated: header says {length} bytes, file has {len(data)}")
    if length < len(data):
        raise SceneError(f"GLB header says {length} bytes, but the file has {len(data)}")
    offset, json_span, bin_span = 12, None, None
    while offset < length:
        if offset + 8 > length:
            raise SceneError(f"GLB chunk header at byte {offset} is truncated")
        chunk_length, chunk_type = struct.unpack_from("<II", data, offset)
        start, end = offset + 8, offset + 8 + chunk_length
        if end > length:
            raise SceneError("GLB chunk runs past the end of the file")
        if chunk_length % 4:
            raise SceneError(f"GLB chunk at byte {offset} has length {chunk_length}, not a multiple of 4 "
                             "(chunks are padded to 4 bytes)")
        if json_span is None:
            if chunk_type != CHUNK_JSON:
                raise SceneError("GLB file does not start with a JSON chunk")
            json_span = (start, end)
        elif chunk_type == CHUNK_BIN and bin_span is None:
            bin_span = (start, end)
        offset = end
    if json_span is None:
        raise SceneError("GLB file has no JSON chunk")
    return json_span, bin_span


def split_glb(data: bytes) -> tuple[bytes, bytes | None]:
    """GLB bytes -> (JSON chunk bytes, BIN chunk bytes or None)."""
    (js, je), bin_span = glb_chunk_spans(data)
    return data[js:je], None if bin_span is None else data[bin_span[0]:bin_span[1]]


def read_glb_json(path: Path, max_json_bytes: int) -> bytes:
    """The JSON chunk of a GLB file, with the whole layout checked but the BIN chunk left
    unread (the file is mapped, not loaded)."""
    with open(path, "rb") as f:
        size = f.seek(0, 2)
        if size < 20:
            raise SceneError("GLB file is truncated (no header)")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            (start, end), _ = glb_chunk_spans(data)
            if end - start > max_json_bytes:
                raise SceneError(f"the GLB's JSON chunk is {end - start} bytes, over the limit of {max_json_bytes}")
            return data[start:end]


def parse_gltf_json(raw: bytes) -> dict:
    """UTF-8 (BOM allowed) glTF JSON bytes -> the document (a JSON object)."""
    try:
        gltf = json.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError as exc:
        raise SceneError(f"not a glTF file: the JSON is not UTF-8 ({exc.reason})") from None
    except json.JSONDecodeError as exc:
        raise SceneError(f"not a glTF file: invalid JSON at line {exc.lineno} ({exc.msg})") from None
    except RecursionError:
        raise SceneError("glTF JSON nested too deeply") from None
    return as_dict(gltf, "the glTF JSON")


# --------------------------------------------------------------------------- URIs

def data_uri_min_size(uri: str) -> int:
    """The fewest bytes a data: URI's payload decodes to, counted without decoding it
    (exact for valid base64; percent-encoding: each %XX is one byte)."""
    header, _, payload = uri[5:].partition(",")
    if not header.endswith(";base64"):
        return len(payload) - 2 * payload.count("%")
    if payload.isascii():
        chars = len(payload) - sum(payload.count(c) for c in _ASCII_WHITESPACE)
    else:  # other whitespace is stripped before decoding too: count what is left
        chars = len("".join(payload.split()))
    padding = len(payload.rstrip()) - len(payload.rstrip().rstrip("="))
    return max(chars * 3 // 4 - min(padding, 2), 0)


def check_data_uri_size(uri: str, where: str, max_bytes: int) -> None:
    """Refuse a data: URI whose payload decodes to more than `max_bytes`, without decoding it."""
    size = data_uri_min_size(uri)
    if size > max_bytes:
        raise SceneError(f"{where}.uri data decodes to {size} bytes, more than the {max_bytes} it may hold")


def decode_data_uri(uri: str, where: str, max_bytes: int = MAX_BUFFER_BYTES) -> bytes:
    """The payload of a data: URI; refused before decoding when it would exceed
    `max_bytes` (a buffer's declared byteLength, or MAX_BUFFER_BYTES)."""
    header, sep, payload = uri[5:].partition(",")
    if not sep:
        raise SceneError(f"{where}.uri is a data: URI without a ',' before its payload")
    if len(payload) * 3 // 4 > MAX_BUFFER_BYTES:
        raise SceneError(f"{where}.uri data is over the {MAX_BUFFER_BYTES >> 20} MiB limit")
    check_data_uri_size(uri, where, max_bytes)
    if header.endswith(";base64"):
        try:
            data = base64.b64decode("".join(payload.split()), validate=True)
        except (binascii.Error, ValueError):
            raise SceneError(f"{where}.uri holds invalid base64 data") from None
    else:
        data = urllib.parse.unquote_to_bytes(payload)
    if len(data) > max_bytes:
        raise SceneError(f"{where}.uri data decodes to {len(data)} bytes, more than the {max_bytes} it may hold")
    return data


def relative_file_name(uri: str, where: str) -> str:
    """The file name a non-data: URI names (percent-decoded), refused when it has a URL
    scheme, is absolute, holds a NUL or steps up with `..`."""
    name = urllib.parse.unquote(uri)
    if _URI_SCHEME.match(name):
        raise SceneError(f"{where}.uri {uri!r} has a URL scheme: only relative file names and data: URIs "
                         "are allowed")
    if name.startswith(("/", "\\")) or "\x00" in name:
        raise SceneError(f"{where}.uri {uri!r}: absolute paths are not allowed (they point outside the "
                         "scene's folder)")
    if ".." in re.split(r"[\\/]", name):
        raise SceneError(f"{where}.uri {uri!r}: '..' is not allowed (files must sit beside the scene, "
                         "not outside its folder)")
    return name


def resolve_in_folder(name: str, folder: Path, uri: str, where: str) -> Path:
    """The resolved path of relative file `name` under `folder` (links followed), refused
    when it lands outside the folder. The file need not exist."""
    folder = folder.resolve()
    target = (folder / name).resolve()
    if not target.is_relative_to(folder):
        raise SceneError(f"{where}.uri {uri!r} points outside the scene's folder")
    return target


# --------------------------------------------------------------------------- one file

@dataclass
class GltfFile:
    """A parsed .glb / .gltf: its JSON document, the GLB BIN chunk, and a SHA-256 over the
    file and every external file read through it (each once, in the order read)."""

    path: Path
    gltf: dict
    glb_bin: bytes | None = None
    hash: Any = field(default_factory=hashlib.sha256)
    _hashed_files: set[Path] = field(default_factory=set)

    def read_uri(self, uri: Any, where: str, missing_ok: bool = False,
                 max_bytes: int = MAX_BUFFER_BYTES) -> bytes | None:
        """Bytes of a data: URI (at most `max_bytes`) or of a relative file inside the
        scene's folder (None for a missing file when missing_ok)."""
        uri = as_str(uri, f"{where}.uri")
        if uri.startswith("data:"):
            return decode_data_uri(uri, where, max_bytes)
        name = relative_file_name(uri, where)
        target = resolve_in_folder(name, self.path.parent, uri, where)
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


def read_gltf_file(path: Path) -> GltfFile:
    """Read and parse one .glb or .gltf file (its external files are read later)."""
    if not path.is_file():
        raise SceneError("file not found")
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise SceneError(f"file is {size / 2**20:.0f} MiB, over the {MAX_FILE_BYTES >> 20} MiB limit")
    data = path.read_bytes()
    glb_bin = None
    if data[:4] == GLB_MAGIC:
        json_bytes, glb_bin = split_glb(data)
    else:
        json_bytes = data
    file = GltfFile(path=path, gltf=parse_gltf_json(json_bytes), glb_bin=glb_bin)
    file.hash.update(data)
    file._hashed_files.add(path.resolve())
    return file


def read_buffers(file: GltfFile) -> list[memoryview]:
    """Every glTF buffer's bytes, cut to its byteLength; a data: URI may not hold more."""
    buffers = []
    for i, raw in enumerate(section(file.gltf, "buffers")):
        where = f"buffers[{i}]"
        buf = as_dict(raw, where)
        length = as_int(buf.get("byteLength"), f"{where}.byteLength", 1)
        if length > MAX_BUFFER_BYTES:
            raise SceneError(f"{where} is {length >> 20} MiB, over the "
                             f"{MAX_BUFFER_BYTES >> 20} MiB limit")
        if "uri" in buf:
            data = file.read_uri(buf["uri"], where, max_bytes=length)
        elif i == 0 and file.glb_bin is not None:
            data = file.glb_bin
        else:
            raise SceneError(f"{where} has no uri and there is no GLB binary chunk for it")
        assert data is not None  # missing_ok is False
        if len(data) < length:
            raise SceneError(f"{where} holds {len(data)} bytes, fewer than its byteLength {length}")
        buffers.append(memoryview(data)[:length])
    return buffers
