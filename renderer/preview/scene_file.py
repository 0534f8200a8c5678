"""`scene.npz` in a bake folder: the scene as the preview needs it (triangles, materials with
their texture images, UV sets, lights, environment, cameras), so that `probebake preview DIR`
works without the original glTF file."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..formats import write_npz
from ..scene_types import Camera, Light, Material, Scene, Texture
from .camera import validate_camera

PREVIEW_SCENE_FILE = "scene.npz"
PREVIEW_SCENE_VERSION = 1


def save_preview_scene(out_dir: Path | str, scene: Scene) -> Path:
    """Write `scene.npz` into a bake folder: what `render_preview` needs when it is not given the
    Scene (the `probebake preview` CLI): triangles (T, 3, 3) float64, material_index (T,), UV sets,
    the materials (factors, double_sided, texture images as float16 with their UV set, transform
    and wrap modes), lights, environment and cameras as JSON. Returns the path."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {
        "version": np.array(PREVIEW_SCENE_VERSION, np.int64),
        "triangles": np.ascontiguousarray(scene.triangles, np.float64),
        "material_index": np.ascontiguousarray(scene.material_index, np.int32),
        "environment": np.asarray(scene.environment, np.float64),
    }
    for k, uv in enumerate(scene.uv_sets):
        arrays[f"uv{k}"] = np.ascontiguousarray(uv, np.float32)
    textures: list[Texture] = []

    def texture_entry(tex: Texture | None):
        if tex is None:
            return None
        for i, known in enumerate(textures):
            if known is tex:
                return i
        textures.append(tex)
        return len(textures) - 1

    materials = []
    for m in scene.materials:
        entry = {"name": m.name, "base_color": np.asarray(m.base_color, float).tolist(),
                 "emissive": np.asarray(m.emissive, float).tolist(), "double_sided": bool(m.double_sided),
                 "base_color_texture": texture_entry(m.base_color_texture),
                 "emissive_texture": texture_entry(m.emissive_texture)}
        materials.append(entry)
    texture_meta = []
    for i, tex in enumerate(textures):
        arrays[f"texture{i}"] = np.asarray(tex.image, np.float32).astype(np.float16)
        texture_meta.append({"uv_transform": np.asarray(tex.uv_transform, float).tolist(),
                             "texcoord": int(tex.texcoord), "wrap_s": int(tex.wrap_s), "wrap_t": int(tex.wrap_t)})
    lights = [{"kind": light.kind, "color": np.asarray(light.color, float).tolist(),
               "intensity": float(light.intensity), "position": np.asarray(light.position, float).tolist(),
               "direction": np.asarray(light.direction, float).tolist(),
               "range": None if not math.isfinite(light.range) else float(light.range),
               "inner_cone": float(light.inner_cone), "outer_cone": float(light.outer_cone),
               "name": light.name} for light in scene.lights]
    cameras = [validate_camera(c) for c in scene.cameras]
    meta = {"materials": materials, "textures": texture_meta, "lights": lights, "cameras": cameras,
            "uv_sets": len(scene.uv_sets), "source_hash": scene.source_hash}
    arrays["meta_json"] = np.array(json.dumps(meta))
    path = out_dir / PREVIEW_SCENE_FILE
    tmp = out_dir / "scene.tmp.npz"
    write_npz(tmp, arrays, compresslevel=1)   # deflated fast: scene.npz is written by every bake
    tmp.replace(path)
    return path


def load_preview_scene(bake_dir: Path | str) -> Scene:
    """The Scene saved by `save_preview_scene`; else the glTF file named in manifest["scene"]["path"].
    Raises ValueError when neither is there."""
    bake_dir = Path(bake_dir)
    path = bake_dir / PREVIEW_SCENE_FILE
    if path.is_file():
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta_json"]))
            textures = []
            for i, t in enumerate(meta["textures"]):
                textures.append(Texture(image=data[f"texture{i}"].astype(np.float32),
                                        uv_transform=np.asarray(t["uv_transform"], float), texcoord=t["texcoord"],
                                        wrap_s=t["wrap_s"], wrap_t=t["wrap_t"]))

            def tex(i):
                return None if i is None else textures[i]

            materials = [Material(m["name"], np.asarray(m["base_color"], float), tex(m["base_color_texture"]),
                                  np.asarray(m["emissive"], float), tex(m["emissive_texture"]), m["double_sided"])
                         for m in meta["materials"]]
            lights = [Light(kind=li["kind"], color=np.asarray(li["color"], float), intensity=li["intensity"],
                            position=np.asarray(li["position"], float),
                            direction=np.asarray(li["direction"], float),
                            range=float("inf") if li["range"] is None else li["range"],
                            inner_cone=li["inner_cone"], outer_cone=li["outer_cone"], name=li["name"])
                      for li in meta["lights"]]
            cameras = [Camera(np.asarray(c["eye"], float), np.asarray(c["target"], float),
                              np.asarray(c["up"], float), c["fov_y"], c.get("name", "")) for c in meta["cameras"]]
            return Scene(data["triangles"], data["material_index"], materials, lights,
                         [data[f"uv{k}"] for k in range(meta["uv_sets"])], data["environment"], cameras,
                         source_hash=meta.get("source_hash", ""))
    manifest_path = bake_dir / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    source = (manifest.get("scene") or {}).get("path")
    if source and Path(source).is_file():
        from ..scene import load_scene
        return load_scene(source)
    raise ValueError(f"{bake_dir} holds no {PREVIEW_SCENE_FILE} and its manifest names no scene file that "
                     "exists: bake it again (bakes write scene.npz) or pass the scene")
