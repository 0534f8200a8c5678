"""glTF 2.0 / GLB ingest: a file -> `renderer.scene_types.Scene`.

The glTF JSON, its buffers and accessors are parsed by `renderer.gltf` with numpy rather
than through trimesh, because trimesh silently drops or quantises what a bake needs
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

This module is the facade: `load_scene` plus the helpers other modules import.
"""

from __future__ import annotations

from pathlib import Path

from renderer.gltf.container import MAX_BUFFER_BYTES, MAX_FILE_BYTES
from renderer.gltf.extensions import COMPRESSION_EXTENSIONS, IGNORED_EXTENSIONS, SUPPORTED_EXTENSIONS
from renderer.gltf.loader import load_gltf
from renderer.gltf.materials import (
    MAX_IMAGE_PIXELS,
    WRAP_CLAMP,
    WRAP_MIRROR,
    WRAP_REPEAT,
    srgb_to_linear,
    texture_transform_matrix,
)
from renderer.gltf.meshes import triangulate
from renderer.gltf.nodes import MAX_NODE_VISITS, quaternions_to_matrices, trs_matrices
from renderer.scene_types import Scene, SceneError

__all__ = [
    "COMPRESSION_EXTENSIONS", "IGNORED_EXTENSIONS", "MAX_BUFFER_BYTES", "MAX_FILE_BYTES", "MAX_IMAGE_PIXELS",
    "MAX_NODE_VISITS", "SUPPORTED_EXTENSIONS", "WRAP_CLAMP", "WRAP_MIRROR", "WRAP_REPEAT",
    "load_scene", "quaternions_to_matrices", "srgb_to_linear", "texture_transform_matrix",
    "triangulate", "trs_matrices",
]


def load_scene(path: str | Path, *, max_triangles: int = 5_000_000) -> Scene:
    """Load a .glb or .gltf file into a world-space `Scene`.

    Raises SceneError (message starts with the file name) for anything that is
    missing, malformed or unsupported; TooManyTriangles (a SceneError) past `max_triangles`."""
    path = Path(path)
    try:
        scene = load_gltf(path, max_triangles)
        scene.source_dir = str(path.resolve().parent)   # environment image names resolve here
        return scene
    except SceneError as exc:   # the same kind (and code: TooManyTriangles, ...), the file named
        raise type(exc)(f"{path.name}: {exc}") from None
    except MemoryError:
        raise SceneError(f"{path.name}: scene too large to load into memory") from None
    except RecursionError:
        raise SceneError(f"{path.name}: glTF JSON nested too deeply") from None
    except Exception as exc:  # noqa: BLE001 - every parse failure becomes a SceneError
        raise SceneError(f"{path.name}: malformed glTF ({type(exc).__name__}: {exc})") from exc
