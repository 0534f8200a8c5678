"""glTF export: `probes.gltf` + `probes.bin`, a glTF 2.0 document with no scene whose buffer,
buffer views and accessors describe the probe arrays, so glTF tooling (validators, loaders that
read accessors) reads them. Arrays map to accessor types by their last axis: 3 -> VEC3 (count
= the product of the others: `v0_sh` (N, 9, 3) is N x 9 VEC3), 2 -> VEC2, 4 -> VEC4, else
SCALAR; min / max per component; the array's full shape stays in the accessor's `extras`. The
manifest's conventions go in the asset's `extras`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from ..formats import accessor_for
from .common import ExportResult

DTYPE_OF = {5126: "<f4", 5121: "u1", 5125: "<u4"}


def gltf_document(manifest: dict, blob: bytes, bin_uri: str = "probes.bin") -> dict:
    """The glTF document for a bake's manifest (any accessor layout it was written with)."""
    views, accessors = [], []
    for acc in manifest["accessors"]:
        view = manifest["bufferViews"][acc["bufferView"]]
        shape = list(acc.get("shape") or [acc["count"]])
        dtype = np.dtype(DTYPE_OF[acc["componentType"]])
        data = np.frombuffer(blob, dtype, count=int(np.prod(shape)), offset=view["byteOffset"])
        out = accessor_for(shape, acc["componentType"], data)
        views.append({"buffer": 0, "byteOffset": view["byteOffset"], "byteLength": view["byteLength"],
                      "name": view.get("name", acc.get("name"))})
        accessors.append({"bufferView": len(views) - 1, **out, "name": acc.get("name"),
                          "extras": {"shape": shape}})
    extras = {k: manifest[k] for k in ("format_version", "conventions", "volumes") if k in manifest}
    return {
        "asset": {"version": "2.0", "generator": "probebake", "extras": extras},
        "buffers": [{"uri": bin_uri, "byteLength": len(blob)}],
        "bufferViews": views,
        "accessors": accessors,
    }


def export_gltf(bake_dir: Path, out_dir: Path) -> ExportResult:
    manifest_path, bin_path = bake_dir / "manifest.json", bake_dir / "probes.bin"
    if not manifest_path.is_file() or not bin_path.is_file():
        raise ValueError(f"{bake_dir} is not a bake output folder (manifest.json and probes.bin needed)")
    manifest = json.loads(manifest_path.read_text())
    blob = bin_path.read_bytes()
    doc = gltf_document(manifest, blob)
    if out_dir.resolve() != bake_dir.resolve():
        shutil.copyfile(bin_path, out_dir / "probes.bin")
    (out_dir / "probes.gltf").write_text(json.dumps(doc, indent=2))
    return ExportResult("gltf", ["probes.gltf", "probes.bin"])
