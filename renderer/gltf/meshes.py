"""glTF meshes -> world-space triangles: primitives (TRIANGLES, strips, fans; points and
lines skipped), default morph-target weights, per-instance transforms with mirrored
winding fixed, and the assembly of all parts into one `Scene`.

A part is a dict: triangles (T, 3, 3) float64 world positions, material (int, -1: the
default material) and uvs {set: (T, 3, 2) float32}.
"""

from __future__ import annotations

import json
import re
from typing import Any

import numpy as np

from renderer.gltf.accessors import INDEX_COMPONENT_TYPES, AccessorReader
from renderer.gltf.checks import as_dict, as_float, as_int, as_list, as_str, entry
from renderer.gltf.extensions import COMPRESSION_EXTENSIONS
from renderer.scene_types import Camera, Light, Material, Scene, SceneError, TooManyTriangles

MODE_NAMES = {0: "POINTS", 1: "LINES", 2: "LINE_LOOP", 3: "LINE_STRIP",
              4: "TRIANGLES", 5: "TRIANGLE_STRIP", 6: "TRIANGLE_FAN"}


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


def _triangle_count(index_count: int, mode: int) -> int:
    """Triangles `triangulate` makes from `index_count` indices in `mode` (0 below mode 4)."""
    if mode == 4:
        return index_count // 3
    return max(index_count - 2, 0) if mode in (5, 6) else 0


def _list_or_empty(value: Any) -> list:
    return value if isinstance(value, list) else []


def node_triangle_estimates(gltf: dict) -> list[int]:
    """(n_nodes,) triangles each node's own mesh adds per instance of the node, its
    EXT_mesh_gpu_instancing count included, from the JSON's counts alone (no buffer is
    read). Exact for a valid file; whatever is malformed counts 0 here and is reported
    by the walk."""
    accessors = _list_or_empty(gltf.get("accessors"))
    meshes = _list_or_empty(gltf.get("meshes"))

    def count_of(ref: Any) -> int:
        if isinstance(ref, int) and not isinstance(ref, bool) and 0 <= ref < len(accessors):
            acc = accessors[ref]
            if isinstance(acc, dict) and isinstance(acc.get("count"), int) and acc["count"] > 0:
                return int(acc["count"])
        return 0

    per_mesh: dict[int, int] = {}
    for m, mesh in enumerate(meshes):
        total = 0
        prims = mesh.get("primitives") if isinstance(mesh, dict) else None
        for prim in prims if isinstance(prims, list) else []:
            if not isinstance(prim, dict) or not isinstance(prim.get("attributes"), dict):
                continue
            mode = prim.get("mode", 4)
            if "POSITION" not in prim["attributes"] or mode not in (4, 5, 6) or isinstance(mode, bool):
                continue
            ref = prim["indices"] if "indices" in prim else prim["attributes"]["POSITION"]
            total += _triangle_count(count_of(ref), int(mode))
        per_mesh[m] = total
    out = []
    nodes = _list_or_empty(gltf.get("nodes"))
    for node in nodes:
        mesh = node.get("mesh") if isinstance(node, dict) else None
        own = per_mesh.get(mesh, 0) if isinstance(mesh, int) and not isinstance(mesh, bool) else 0
        ext = node.get("extensions") if isinstance(node, dict) else None
        inst = ext.get("EXT_mesh_gpu_instancing") if isinstance(ext, dict) else None
        attrs = inst.get("attributes") if isinstance(inst, dict) else None
        if own and isinstance(attrs, dict):
            counts = [count_of(attrs[k]) for k in ("TRANSLATION", "ROTATION", "SCALE") if k in attrs]
            if counts:
                own *= min(counts)
        out.append(own)
    return out


class MeshReader:
    """Builds world-space parts of meshes at node instances; primitives are decoded once
    per (mesh, primitive, morph weights). Counts triangles against `max_triangles`."""

    def __init__(self, gltf: dict, accessors: AccessorReader, max_triangles: int, warnings: list[str]) -> None:
        self.gltf = gltf
        self.accessors = accessors
        self.max_triangles = int(max_triangles)
        self.warnings = warnings
        self.skipped_modes: dict[str, int] = {}
        self._primitive_cache: dict[tuple[int, int, str], dict | None] = {}
        self._triangle_total = 0

    def mesh_parts(self, node: dict, mesh_ref: Any, world: np.ndarray, instances: np.ndarray | None,
                   where: str) -> list[dict]:
        """World-space parts of one mesh at one node: `world` (4, 4), `instances` (N, 4, 4)
        EXT_mesh_gpu_instancing local transforms or None."""
        mesh_index, mesh = entry(self.gltf, "meshes", mesh_ref, f"{where}.mesh")
        mwhere = f"meshes[{mesh_index}]"
        mesh_name = as_str(mesh.get("name", ""), f"{mwhere}.name") or f"#{mesh_index}"
        weights = node.get("weights", mesh.get("weights"))
        with np.errstate(over="ignore", invalid="ignore"):
            matrices = world[None] if instances is None else world[None] @ instances  # (K, 4, 4)
        parts = []
        for p, raw in enumerate(as_list(mesh.get("primitives"), f"{mwhere}.primitives")):
            prim = self._primitive(mesh_index, p, raw, weights, mesh_name)
            if prim is None:
                continue
            tri_idx = prim["triangles"]
            count = len(tri_idx) * len(matrices)
            self._triangle_total += count
            if self._triangle_total > self.max_triangles:
                raise TooManyTriangles(f"scene has more than {self.max_triangles} triangles (limit max_triangles)")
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
        prim = as_dict(raw, pwhere)
        prim_extensions = as_dict(prim.get("extensions", {}), f"{pwhere}.extensions")
        if any(e in COMPRESSION_EXTENSIONS for e in prim_extensions):
            raise SceneError(f"{label} is Draco-compressed, which is not supported")
        mode = as_int(prim.get("mode", 4), f"{pwhere}.mode", 0, 7)
        attributes = as_dict(prim.get("attributes"), f"{pwhere}.attributes")
        material = -1
        if "material" in prim:
            material, _ = entry(self.gltf, "materials", prim["material"], f"{pwhere}.material")
        result = None
        if mode < 4:
            self.skipped_modes[MODE_NAMES[mode]] = self.skipped_modes.get(MODE_NAMES[mode], 0) + 1
        elif "POSITION" not in attributes:
            self.warnings.append(f"{label} has no POSITION attribute; skipped")
        else:
            positions = self.accessors.accessor(attributes["POSITION"], f"{pwhere}.attributes.POSITION")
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
            estimate = _triangle_count(len(indices), mode)
            if self._triangle_total + estimate > self.max_triangles:
                raise TooManyTriangles(f"scene has more than {self.max_triangles} triangles (limit max_triangles)")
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
                    self.accessors.accessor(accessor_ref, f"{pwhere}.attributes.{name}")  # validated, not used
            result = {"positions": positions, "triangles": triangulate(indices, mode),
                      "uvs": uvs, "material": material}
        self._primitive_cache[key] = result
        return result

    def _indices(self, ref: Any, where: str) -> np.ndarray:
        """(K,) int64 vertex indices of an index accessor."""
        i, acc = entry(self.gltf, "accessors", ref, where)
        ctype = acc.get("componentType")
        if ctype not in INDEX_COMPONENT_TYPES or acc.get("type") != "SCALAR" or acc.get("normalized"):
            raise SceneError(f"{where}: accessors[{i}] must be SCALAR unsigned byte, short or int")
        return self.accessors.accessor(i, where)[:, 0]

    def _uv(self, ref: Any, n_vertices: int, where: str, label: str) -> np.ndarray:
        """(V, 2) float64 texture coordinates, NaN/Inf replaced by 0 (with a warning)."""
        uv = self.accessors.accessor(ref, where)
        if uv.shape != (n_vertices, 2):
            raise SceneError(f"{label}: {where.rsplit('.', 1)[-1]} must be VEC2 with one entry per vertex")
        uv = uv.astype(np.float64)
        if not np.isfinite(uv).all():
            self.warnings.append(f"{label}: NaN/Inf texture coordinates replaced by 0")
            uv = np.nan_to_num(uv, nan=0.0, posinf=0.0, neginf=0.0)
        return uv

    def _check_vertex_colors(self, ref: Any, n_vertices: int, where: str, label: str) -> None:
        colors = self.accessors.accessor(ref, where)
        if len(colors) != n_vertices or colors.shape[1] not in (3, 4):
            raise SceneError(f"{label}: COLOR_0 must be VEC3/VEC4 with one entry per vertex")
        if not np.allclose(colors[:, :3], 1.0, atol=1e-3):
            self.warnings.append(f"{label}: COLOR_0 vertex colours ignored (albedo uses the material only)")

    def _morphed(self, positions: np.ndarray, prim: dict, weights: Any, where: str) -> np.ndarray:
        """(V, 3) positions with the default morph-target weights (node or mesh `weights`) applied."""
        targets = as_list(prim.get("targets", []), f"{where}.targets")
        if not targets or weights is None:
            return positions
        weights = as_list(weights, f"{where}: weights")
        if len(weights) != len(targets):
            raise SceneError(f"{where}: {len(weights)} morph weights for {len(targets)} targets")
        out = positions.copy()
        for t, (target, w) in enumerate(zip(targets, weights, strict=True)):
            w = as_float(w, f"{where}: weights[{t}]")
            target = as_dict(target, f"{where}.targets[{t}]")
            if w != 0 and "POSITION" in target:
                delta = self.accessors.accessor(target["POSITION"], f"{where}.targets[{t}].POSITION")
                if delta.shape != positions.shape:
                    raise SceneError(f"{where}.targets[{t}].POSITION does not match POSITION's shape")
                out += w * delta
        return out


def assemble_scene(parts: list[dict], materials: list[Material], lights: list[Light], cameras: list[Camera],
                   warnings: list[str], skipped_modes: dict[str, int], source_hash: str) -> Scene:
    """All parts, in walk order, -> one Scene: the default material appended if a part
    needs it, UV sets aligned across parts (zeros where a primitive has none)."""
    for mode, count in sorted(skipped_modes.items()):
        warnings.append(f"{count} primitive(s) with mode {mode} skipped "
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
        warnings.append(f"material {name!r} reads TEXCOORD_{s} on a primitive without it (uv = 0)")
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
        warnings.append("the scene has no triangles")
    if len(triangles):
        with np.errstate(over="ignore", invalid="ignore"):
            e1 = triangles[:, 1] - triangles[:, 0]
            e2 = triangles[:, 2] - triangles[:, 0]
            e3 = triangles[:, 2] - triangles[:, 1]
            longest = np.max([np.einsum("ij,ij->i", e, e) for e in (e1, e2, e3)], axis=0)
            degenerate = int((np.linalg.norm(np.cross(e1, e2), axis=1) <= 1e-12 * longest).sum())
        if degenerate:
            warnings.append(f"{degenerate} degenerate (zero-area) triangle(s) kept")
    return Scene(triangles=triangles, material_index=material_index, materials=materials,
                 lights=lights, uv_sets=uv_sets, cameras=cameras, warnings=warnings,
                 source_hash=source_hash)
