"""Content-addressed scene storage: uploads streamed to disk with a cap, zips extracted safely.

Layout under the data dir:

    scenes/<sha256>/upload.bin      the bytes as uploaded (their SHA-256 is the scene id)
    scenes/<sha256>/scene.glb       a GLB upload, or
    scenes/<sha256>/files/...       a zip's extracted files (one .gltf and what it refers to)
    tmp/                            staging; a scene folder appears only complete (rename)

A zip is extracted entry by entry with caps on entry count, total size and per-entry compression
ratio; names that are absolute, contain `..`, or are links are refused. The GLB layout and every URI
in the glTF are checked before the loader runs, by the loader's own container code
(`renderer.gltf.container`), so the two cannot drift apart.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import shutil
import stat
import urllib.parse
import uuid
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from renderer.gltf.container import (
    GLB_MAGIC,
    check_data_uri_size,
    parse_gltf_json,
    read_glb_json,
    relative_file_name,
    resolve_in_folder,
)
from renderer.scene_types import SceneError, TooManyTriangles
from service.errors import ApiError
from service.settings import Settings

log = logging.getLogger("probebake.service")

ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")
ZIP_RATIO_FLOOR = 64 * 1024   # entries (and archives) that expand to less are not ratio-checked
CHUNK = 1 << 20
MAX_GLB_JSON_BYTES = 64 * 1024 * 1024


@dataclass
class Upload:
    path: Path
    sha256: str
    size: int
    head: bytes


class UploadWriter:
    """Receives the body chunk by chunk: hashes it, writes it, and stops at the size cap (413)."""

    def __init__(self, tmp_dir: Path, max_bytes: int):
        tmp_dir.mkdir(parents=True, exist_ok=True)
        self.path = tmp_dir / f"upload-{uuid.uuid4().hex}.bin"
        self.max_bytes = max_bytes
        self._hash = hashlib.sha256()
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in finish()/discard()
        self.size = 0
        self.head = b""

    def write(self, chunk: bytes) -> None:
        if not chunk:
            return
        self.size += len(chunk)
        if self.size > self.max_bytes:
            self.discard()
            raise too_large(self.max_bytes)
        if len(self.head) < 64:
            self.head += chunk[: 64 - len(self.head)]
        self._hash.update(chunk)
        self._file.write(chunk)

    def finish(self) -> Upload:
        self._file.close()
        if self.size == 0:
            self.discard()
            raise ApiError(400, "empty_upload", "the request body is empty: send the .glb or .zip file as the body")
        return Upload(self.path, self._hash.hexdigest(), self.size, self.head)

    def discard(self) -> None:
        if not self._file.closed:
            self._file.close()
        self.path.unlink(missing_ok=True)


def too_large(max_bytes: int) -> ApiError:
    return ApiError(
        413,
        "upload_too_large",
        f"the upload is larger than the limit of {max_bytes} bytes (setting PROBEBAKE_MAX_UPLOAD_BYTES)",
    )


def detect_format(head: bytes) -> str:
    """'glb', 'zip' or 'gltf' (a bare glTF JSON) from the first bytes."""
    if head.startswith(GLB_MAGIC):
        return "glb"
    if head.startswith(ZIP_MAGICS):
        return "zip"
    if head.lstrip(b" \t\r\n\xef\xbb\xbf").startswith(b"{"):
        return "gltf"
    raise ApiError(
        415,
        "unsupported_format",
        "the upload is neither a GLB (starts with 'glTF'), a zip holding one .gltf, nor glTF JSON "
        f"(first bytes: {head[:8]!r})",
    )


def json_too_large(size: int, limit: int) -> ApiError:
    return ApiError(
        413,
        "gltf_json_too_large",
        f"the glTF JSON is {size} bytes, over the limit of {limit} (PROBEBAKE_MAX_GLTF_JSON_BYTES): "
        "put large data: URIs into a .bin file (a GLB, or a zip with the .gltf and its files)",
    )


def scene_invalid(message: str) -> ApiError:
    return ApiError(422, "scene_invalid", message)


# ---- zip extraction ----------------------------------------------------------------------------


def _safe_member_path(name: str) -> PurePosixPath | None:
    """The relative path an entry may be extracted to, or None for a directory entry."""
    if "\x00" in name:
        raise ApiError(400, "zip_unsafe", f"zip entry name holds a NUL byte: {name!r}")
    norm = name.replace("\\", "/")
    if norm.endswith("/"):
        return None
    if norm.startswith("/") or (len(norm) > 1 and norm[1] == ":"):
        raise ApiError(400, "zip_unsafe", f"zip entry {name!r} has an absolute path")
    parts = [p for p in norm.split("/") if p not in ("", ".")]
    if any(p == ".." for p in parts):
        raise ApiError(400, "zip_unsafe", f"zip entry {name!r} points outside the archive ('..')")
    if not parts:
        return None
    return PurePosixPath(*parts)


class ZipUpload:
    """A zip upload opened for extraction under the caps of `settings`: every entry's name and
    kind checked up front, the total and the whole archive's ratio checked against the declared
    sizes (so that many entries just under a per-entry threshold cannot add up to a bomb), then
    `extract` writes one member at a time, stopping the moment it expands past what it declared
    or the total passes the limit."""

    def __init__(self, zip_path: Path, dest: Path, settings: Settings):
        self.settings, self.dest = settings, dest
        try:
            self.zf = zipfile.ZipFile(zip_path)
        except (zipfile.BadZipFile, OSError, ValueError) as exc:
            raise ApiError(400, "zip_invalid", f"the upload is not a readable zip: {exc}") from None
        archive_bytes = max(zip_path.stat().st_size, 1)
        try:
            self.members = self._check(self.zf.infolist(), archive_bytes)
        except BaseException:
            self.zf.close()
            raise
        self.written: list[PurePosixPath] = []
        self.total = 0

    def _check(self, infos: list[zipfile.ZipInfo], archive_bytes: int) -> dict[str, zipfile.ZipInfo]:
        settings = self.settings
        if len(infos) > settings.max_zip_entries:
            raise ApiError(
                413,
                "zip_too_many_entries",
                f"the zip holds {len(infos)} entries; the limit is {settings.max_zip_entries}",
            )
        declared = sum(i.file_size for i in infos)
        if declared > settings.max_zip_total_bytes:
            raise ApiError(
                413,
                "zip_too_large",
                f"the zip expands to {declared} bytes; the limit is {settings.max_zip_total_bytes}",
            )
        members: dict[str, zipfile.ZipInfo] = {}
        seen: set[str] = set()
        for info in infos:
            rel = _safe_member_path(info.filename)
            if rel is None:
                continue
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise ApiError(400, "zip_unsafe", f"zip entry {info.filename!r} is a symbolic link")
            if mode and not (stat.S_ISREG(mode) or stat.S_IFMT(mode) == 0):
                raise ApiError(400, "zip_unsafe", f"zip entry {info.filename!r} is not a regular file")
            if info.flag_bits & 0x1:
                raise ApiError(400, "zip_unsafe", f"zip entry {info.filename!r} is encrypted")
            key = str(rel).lower()
            if key in seen:
                raise ApiError(400, "zip_unsafe", f"zip holds {info.filename!r} twice")
            seen.add(key)
            if info.file_size > ZIP_RATIO_FLOOR and info.file_size > settings.max_zip_ratio * max(
                info.compress_size, 1
            ):
                raise ApiError(
                    413,
                    "zip_ratio",
                    f"zip entry {info.filename!r} expands {info.file_size / max(info.compress_size, 1):.0f}"
                    f" times; the limit is {settings.max_zip_ratio:g} (a zip bomb?)",
                )
            members[str(rel)] = info
        for name in members:   # a file where another entry needs a folder: refused whatever is extracted
            for parent in PurePosixPath(name).parents:
                if str(parent) in members:
                    raise ApiError(
                        400,
                        "zip_invalid",
                        f"cannot extract {name!r}: a file in the zip has the name of its folder",
                    )
        # the whole archive's ratio (a small file may compress very well; the archive as a whole may not)
        if declared > ZIP_RATIO_FLOOR and declared > settings.max_zip_ratio * archive_bytes:
            raise ApiError(
                413,
                "zip_ratio",
                f"the zip's {len(infos)} entries expand to {declared} bytes, {declared / archive_bytes:.0f} times "
                f"its size; the limit is {settings.max_zip_ratio:g} (a zip bomb?)",
            )
        return members

    def files(self) -> list[PurePosixPath]:
        return [PurePosixPath(name) for name in self.members]

    def extract(self, rel: PurePosixPath) -> Path:
        """Write member `rel` under dest (once); returns its path."""
        info = self.members[str(rel)]
        target = self.dest.joinpath(*rel.parts)
        if rel in self.written:
            return target
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
        except OSError:
            raise ApiError(
                400,
                "zip_invalid",
                f"cannot extract {info.filename!r}: a file in the zip has the name of its folder",
            ) from None
        limit, max_total = info.file_size, self.settings.max_zip_total_bytes
        try:
            with self.zf.open(info) as src, open(target, "xb") as out:
                got = 0
                while True:
                    buf = src.read(CHUNK)
                    if not buf:
                        break
                    got += len(buf)
                    self.total += len(buf)
                    if got > limit or self.total > max_total:
                        raise ApiError(
                            413,
                            "zip_too_large",
                            f"zip entry {info.filename!r} expands past its declared size or the "
                            f"total limit of {max_total} bytes",
                        )
                    out.write(buf)
        except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, EOFError, OSError, zlib.error) as exc:
            if isinstance(exc, FileExistsError):
                raise ApiError(400, "zip_unsafe", f"zip holds {info.filename!r} twice") from None
            raise ApiError(400, "zip_invalid", f"cannot extract {info.filename!r}: {exc}") from None
        self.written.append(rel)
        return target

    def close(self) -> None:
        self.zf.close()


def extract_zip(zip_path: Path, dest: Path, settings: Settings) -> list[PurePosixPath]:
    """Extract every file of a zip upload into `dest` under the caps of `settings`."""
    archive = ZipUpload(zip_path, dest, settings)
    try:
        dest.mkdir(parents=True, exist_ok=True)
        for rel in archive.files():
            archive.extract(rel)
        return list(archive.written)
    finally:
        archive.close()


def referenced_files(doc: dict[str, Any]) -> list[str]:
    """The relative file names (percent-decoded) of every buffer and image URI that is not data:."""
    names = []
    for section in ("buffers", "images"):
        items = doc.get(section)
        if not isinstance(items, list):
            continue
        for item in items:
            if isinstance(item, dict) and isinstance(item.get("uri"), str) and not item["uri"].startswith("data:"):
                names.append(urllib.parse.unquote(item["uri"]))
    return names


def _pick_entry(files: list[PurePosixPath]) -> PurePosixPath:
    candidates = [f for f in files if "__MACOSX" not in f.parts and not f.name.startswith("._")]
    gltf = [f for f in candidates if f.suffix.lower() == ".gltf"]
    if len(gltf) == 1:
        return gltf[0]
    if len(gltf) > 1:
        names = ", ".join(str(f) for f in gltf[:5])
        raise ApiError(400, "zip_ambiguous", f"the zip holds {len(gltf)} .gltf files ({names}); it must hold one")
    glb = [f for f in candidates if f.suffix.lower() == ".glb"]
    if len(glb) == 1:
        return glb[0]
    raise ApiError(400, "zip_no_gltf", "the zip holds no .gltf file (it must hold one .gltf and its files)")


def _member_for(name: str, entry: PurePosixPath) -> PurePosixPath | None:
    """The zip member a relative URI of the .gltf at `entry` names (None: it would leave the archive;
    check_uris then names the problem)."""
    parts = [p for p in (entry.parent / name.replace("\\", "/")).parts if p not in ("", ".")]
    out: list[str] = []
    for p in parts:
        if p == "..":
            if not out:
                return None
            out.pop()
        else:
            out.append(p)
    return PurePosixPath(*out) if out else None


# ---- glTF URI checks -----------------------------------------------------------------------------


def read_gltf_document(path: Path, fmt: str, max_json_bytes: int = MAX_GLB_JSON_BYTES) -> dict[str, Any]:
    """The glTF JSON of a staged .glb (its JSON chunk only, the GLB layout checked) or .gltf,
    read by the renderer's own container code; any problem is a 422. JSON over `max_json_bytes`
    is refused (413) before it is read: parsing amplifies it several times in memory, and big
    data belongs in a .bin (a GLB's BIN chunk or a zip's file), not in a data: URI."""
    size = path.stat().st_size if fmt != "glb" else None
    if size is not None and size > max_json_bytes:
        raise json_too_large(size, max_json_bytes)
    try:
        raw = read_glb_json(path, max_json_bytes) if fmt == "glb" else path.read_bytes()
        return parse_gltf_json(raw)
    except SceneError as exc:
        raise scene_invalid(str(exc)) from None


def check_uris(doc: dict[str, Any], base: Path, kind: str) -> None:
    """Every buffer and image URI must be a data: URI (a buffer's no larger than its byteLength)
    or a relative path to a file of the upload, by the loader's own URI rules; only a zip
    upload can bring files. Malformed entries are left to the loader."""
    for section in ("buffers", "images"):
        items = doc.get(section)
        if not isinstance(items, list):
            continue
        for i, item in enumerate(items):
            if not isinstance(item, dict) or not isinstance(item.get("uri"), str):
                continue
            uri, where = item["uri"], f"{section}[{i}]"
            declared = item.get("byteLength")
            try:
                if uri.startswith("data:"):
                    if section == "buffers" and isinstance(declared, int) and not isinstance(declared, bool):
                        check_data_uri_size(uri, where, declared)
                    continue
                name = relative_file_name(uri, where)
                if kind != "zip":
                    raise scene_invalid(
                        f"{where}.uri {uri!r} refers to an external file; upload a zip holding the .gltf and its files"
                    )
                target = resolve_in_folder(name, base, uri, where)
            except SceneError as exc:
                raise scene_invalid(str(exc)) from None
            if not target.is_file():
                raise scene_invalid(f"{where}.uri {uri!r}: file {name!r} is missing from the upload")


# ---- the parse pool --------------------------------------------------------------------------------


class ParsePool:
    """Uploads are staged and parsed in two lanes of bounded threads, so that slow files cannot
    hold every slot: uploads up to `small_bytes` have a lane of their own (a 12-triangle GLB is
    answered at once while two large, slow ones are parsing), larger ones queue in theirs. A
    parse's size is `parse_weight`: a small file whose node graph instances much geometry is large.
    Each lane runs at most `workers` parses at a time; the rest wait without a thread."""

    def __init__(self, small_bytes: int = 1 << 20, small_workers: int = 2, large_workers: int = 2):
        import asyncio
        from concurrent.futures import ThreadPoolExecutor

        self.small_bytes = small_bytes
        self.lanes = {
            "small": (ThreadPoolExecutor(small_workers, thread_name_prefix="parse-small"),
                      asyncio.Semaphore(small_workers)),
            "large": (ThreadPoolExecutor(large_workers, thread_name_prefix="parse-large"),
                      asyncio.Semaphore(large_workers)),
        }

    def lane(self, size: int) -> str:
        return "small" if size <= self.small_bytes else "large"

    async def run(self, size: int, fn: Any, *args: Any) -> Any:
        """fn(*args) in the lane for an upload of `size` bytes."""
        import asyncio

        executor, slots = self.lanes[self.lane(size)]
        async with slots:
            return await asyncio.get_running_loop().run_in_executor(executor, fn, *args)

    def shutdown(self) -> None:
        for executor, _ in self.lanes.values():
            executor.shutdown(wait=False, cancel_futures=True)


# ---- the whole ingest ------------------------------------------------------------------------------


ENVIRONMENT_SUFFIXES = (".hdr", ".exr")   # kept from a zip although no glTF refers to them


@dataclass
class PreparedScene:
    staging: Path  # folder that becomes scenes/<id>/
    format: str  # glb | gltf
    entry: str  # path of the .glb/.gltf relative to the folder
    weight: int = 0  # bytes it counts as in the parse pool (parse_weight)


BYTES_PER_INSTANCED_TRIANGLE = 36   # 9 float32 per triangle: what expanding the node graph makes
BYTES_PER_NODE_INSTANCE = 64


def parse_weight(doc: dict[str, Any], size: int) -> int:
    """The bytes an upload counts as when the parse pool picks its lane: its size, or what its
    node graph expands to (instanced triangles and node instances, counted from the JSON in
    milliseconds without expanding anything), whichever is larger. A 2 KB file whose node DAG
    instantiates a mesh 4,096 times parses in the lane of large files, not beside the small ones.
    A graph the loader will refuse (duplicate children, cycles) counts as its size: it is refused
    at once."""
    from renderer.gltf.meshes import node_triangle_estimates
    from renderer.gltf.nodes import MAX_NODE_VISITS, check_node_graph, instanced_total, scene_roots

    try:
        warnings: list[str] = []
        roots = scene_roots(doc, warnings)
        graph = check_node_graph(doc, warnings)
        nodes = instanced_total(graph, roots, [1] * len(graph.children), MAX_NODE_VISITS)
        triangles = instanced_total(graph, roots, node_triangle_estimates(doc), 1 << 40)
    except Exception:   # a routing hint only: whatever is malformed, the loader itself reports (a 422)
        return size
    return max(size, triangles * BYTES_PER_INSTANCED_TRIANGLE + nodes * BYTES_PER_NODE_INSTANCE)


def prepare_upload(upload: Upload, tmp_dir: Path, settings: Settings) -> PreparedScene:
    """Turn an upload into a staged scene folder (validated layout, URIs checked). Blocking."""
    kind = detect_format(upload.head)
    staging = tmp_dir / f"scene-{uuid.uuid4().hex}"
    staging.mkdir(parents=True)
    try:
        if kind == "zip":
            # only the .gltf, the files it refers to and environment images (.hdr / .exr, which a
            # bake's settings.environment names; issue 11) are extracted (and kept)
            archive = ZipUpload(upload.path, staging / "files", settings)
            try:
                rel = _pick_entry(archive.files())
                entry_path = archive.extract(rel)
                entry = str(Path("files", *rel.parts))
                if entry_path.suffix.lower() == ".gltf":
                    doc = read_gltf_document(entry_path, "gltf", settings.max_gltf_json_bytes)
                    for name in referenced_files(doc):
                        member = _member_for(name, rel)
                        if member is not None and str(member) in archive.members:
                            archive.extract(member)
                for member in archive.files():
                    if member.suffix.lower() in ENVIRONMENT_SUFFIXES and str(member) in archive.members:
                        archive.extract(member)
            finally:
                archive.close()
        else:
            entry = "scene.glb" if kind == "glb" else "scene.gltf"
            entry_path = staging / entry
            shutil.copyfile(upload.path, entry_path)
        fmt = "glb" if entry_path.suffix.lower() == ".glb" else "gltf"
        doc = read_gltf_document(entry_path, fmt, settings.max_gltf_json_bytes)
        check_uris(doc, entry_path.parent, kind)
        os.replace(upload.path, staging / "upload.bin")
        return PreparedScene(staging, fmt, entry, parse_weight(doc, upload.size))
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _floats(v: Any) -> list[float]:
    out = []
    for x in list(v):
        f = float(x)
        out.append(f if math.isfinite(f) else 0.0)
    return out


def summarize_scene(scene: Any, scene_id: str, fmt: str, size: int) -> dict[str, Any]:
    """The SceneSummary dict of a loaded `renderer.scene_types.Scene`."""
    lights = [
        {
            "kind": str(light.kind),
            "color": _floats(light.color),
            "intensity": float(light.intensity),
            "position": _floats(light.position),
            "name": str(getattr(light, "name", "") or ""),
        }
        for light in scene.lights
    ]
    materials = [
        {
            "name": str(m.name),
            "base_color": _floats(m.base_color),
            "emissive": _floats(m.emissive),
            "double_sided": bool(m.double_sided),
        }
        for m in scene.materials
    ]
    bounds = [_floats(row) for row in scene.bounds]
    return {
        "id": scene_id,
        "triangles": int(scene.triangle_count),
        "bounds": bounds,
        "lights": lights,
        "materials": materials,
        "warnings": [str(w) for w in scene.warnings],
        "format": fmt,
        "size_bytes": int(size),
    }


def load_and_summarize(prepared: PreparedScene, scene_id: str, size: int, settings: Settings) -> dict[str, Any]:
    """Run the renderer's loader on a staged scene; SceneError (or any loader failure) -> 422."""
    from service.worker import resolve_callable

    load_scene = resolve_callable(settings.scene_loader)
    path = prepared.staging / prepared.entry
    try:
        scene = load_scene(path, max_triangles=settings.max_triangles)
    except MemoryError:
        raise ApiError(413, "scene_too_large", "the scene does not fit in memory") from None
    except RecursionError:
        raise scene_invalid("the scene's node hierarchy is too deep or cyclic") from None
    except Exception as exc:  # SceneError, or a loader bug: either way the user gets a 4xx, not a crash
        message = str(exc) or type(exc).__name__
        if isinstance(exc, TooManyTriangles):
            raise ApiError(
                413, exc.code, f"{message} (PROBEBAKE_MAX_TRIANGLES={settings.max_triangles})"
            ) from None
        if isinstance(exc, SceneError):
            raise scene_invalid(message) from None
        log.exception("scene loader failed on %s", scene_id)
        raise ApiError(422, "scene_unreadable", f"the scene could not be read ({type(exc).__name__}: {exc})") from None
    if scene.triangle_count == 0:
        why = "; ".join(str(w) for w in scene.warnings) or "no mesh with triangle primitives in the default scene"
        raise scene_invalid(f"the scene has no triangles to bake ({why})")
    if scene.triangle_count > settings.max_triangles:
        raise ApiError(
            413,
            "too_many_triangles",
            f"the scene has {scene.triangle_count} triangles; the limit is {settings.max_triangles}",
        )
    return summarize_scene(scene, scene_id, prepared.format, size)
