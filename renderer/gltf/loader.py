"""One glTF load, in order: container -> asset and extensions -> buffers -> images ->
node graph checks and instance budget -> materials -> node walk (meshes, lights,
cameras) -> Scene. The order fixes the content hash (files in the order read) and the
order of warnings."""

from __future__ import annotations

from pathlib import Path

from renderer.gltf.accessors import AccessorReader
from renderer.gltf.checks import as_dict
from renderer.gltf.container import read_buffers, read_gltf_file
from renderer.gltf.extensions import check_asset_and_extensions
from renderer.gltf.image_based import read_image_based_light
from renderer.gltf.lights import read_camera, read_light
from renderer.gltf.materials import MaterialReader, read_image_bytes
from renderer.gltf.meshes import MeshReader, assemble_scene, node_triangle_estimates
from renderer.gltf.nodes import (
    check_instance_budget,
    check_node_graph,
    instance_matrices,
    scene_roots,
    walk_nodes,
)
from renderer.scene_types import Camera, Light, Scene


def load_gltf(path: Path, max_triangles: int) -> Scene:
    """A .glb / .gltf file -> world-space Scene; raises SceneError (without the file name)."""
    warnings: list[str] = []
    file = read_gltf_file(path)
    gltf = file.gltf
    check_asset_and_extensions(gltf, warnings)
    accessors = AccessorReader(gltf, read_buffers(file))
    image_bytes = read_image_bytes(file, accessors)
    roots = scene_roots(gltf, warnings)
    graph = check_node_graph(gltf, warnings)
    materials = MaterialReader(file, image_bytes, warnings).all_materials()
    check_instance_budget(graph, roots, node_triangle_estimates(gltf), max_triangles)
    meshes = MeshReader(gltf, accessors, max_triangles, warnings)
    parts: list[dict] = []
    lights: list[Light] = []
    cameras: list[Camera] = []
    for _, node, world, where in walk_nodes(gltf, graph, roots):
        extensions = as_dict(node.get("extensions", {}), f"{where}.extensions")
        if "mesh" in node:
            if "skin" in node:
                warnings.append(f"{where}: skinning ignored, the mesh is used in its bind pose")
            instances = instance_matrices(node, extensions, where, accessors)
            parts.extend(meshes.mesh_parts(node, node["mesh"], world, instances, where))
        if "KHR_lights_punctual" in extensions:
            lights.append(read_light(gltf, extensions["KHR_lights_punctual"], world, where, warnings))
        if "camera" in node:
            camera = read_camera(gltf, node["camera"], world, where, warnings)
            if camera is not None:
                cameras.append(camera)
    image_based = read_image_based_light(gltf, warnings, image_bytes, file)   # EXT_lights_image_based (issue 11)
    scene = assemble_scene(parts, materials, lights, cameras, warnings, meshes.skipped_modes,
                           file.hash.hexdigest())
    scene.environment_map = image_based
    return scene
