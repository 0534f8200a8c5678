"""Procedural test scenes built in code (no files): boxes, rooms, quads.

Every builder returns a `renderer.scene_types.Scene`. Rooms are seen from inside:
their walls' front faces point inwards.
"""

from __future__ import annotations

import numpy as np

from renderer.scene_types import Light, Material, Scene

# The 6 faces of the unit cube [0,1]^3 as quads (4 corners, CCW seen from outside).
_CUBE_QUADS = np.array([
    [[1, 0, 0], [1, 1, 0], [1, 1, 1], [1, 0, 1]],  # +X
    [[0, 0, 0], [0, 0, 1], [0, 1, 1], [0, 1, 0]],  # -X
    [[0, 1, 0], [0, 1, 1], [1, 1, 1], [1, 1, 0]],  # +Y
    [[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]],  # -Y
    [[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],  # +Z
    [[0, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 0]],  # -Z
], dtype=np.float64)


def quad_triangles(quad: np.ndarray) -> np.ndarray:
    """(4, 3) corners in order -> (2, 3, 3) triangles with the same winding."""
    q = np.asarray(quad, dtype=np.float64)
    return np.stack([q[[0, 1, 2]], q[[0, 2, 3]]])


def box_triangles(lo, hi, inward: bool = False) -> np.ndarray:
    """(12, 3, 3) triangles of an axis-aligned box; outward-facing unless `inward`."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    tris = np.concatenate([quad_triangles(lo + q * (hi - lo)) for q in _CUBE_QUADS])
    if inward:
        tris = tris[:, ::-1]
    return tris


def make_scene(parts: list[tuple[np.ndarray, Material]], lights=(), environment=(0, 0, 0)) -> Scene:
    """Assemble (triangles, material) parts into one Scene."""
    materials, tris, index = [], [], []
    for i, (t, m) in enumerate(parts):
        materials.append(m)
        tris.append(np.asarray(t, float).reshape(-1, 3, 3))
        index.append(np.full(len(tris[-1]), i, np.int32))
    return Scene(
        triangles=np.concatenate(tris) if tris else np.zeros((0, 3, 3)),
        material_index=np.concatenate(index) if index else np.zeros(0, np.int32),
        materials=materials,
        lights=list(lights),
        environment=np.asarray(environment, float),
    )


def furnace_box(size: float = 2.0, emission: float = 1.0, albedo=0.5, double_sided: bool = False) -> Scene:
    """Closed box centred on the origin, every wall emitting `emission` with `albedo`.
    Exact radiance everywhere inside: emission / (1 - albedo)."""
    h = size / 2
    mat = Material("furnace", base_color=np.broadcast_to(np.asarray(albedo, float), 3).copy(),
                   emissive=np.full(3, emission), double_sided=double_sided)
    return make_scene([(box_triangles([-h] * 3, [h] * 3, inward=True), mat)])


def emissive_quad(center=(0, 1, 0), size: float = 1.0, radiance: float = 1.0, facing_down: bool = True) -> Scene:
    """One square emitter in the XZ plane at `center`, facing -Y (down) by default. Nothing else."""
    c, s = np.asarray(center, float), size / 2
    quad = np.array([[-s, 0, -s], [s, 0, -s], [s, 0, s], [-s, 0, s]]) + c  # CCW seen from -Y
    tris = quad_triangles(quad)
    if not facing_down:
        tris = tris[:, ::-1]
    mat = Material("panel", base_color=np.zeros(3), emissive=np.full(3, radiance))
    return make_scene([(tris, mat)])


def cornell_room(point_light: bool = True, panel_radiance: float = 10.0) -> Scene:
    """Closed 2 x 2 x 2 m room (y from 0 to 2), red left wall, green right wall, two
    white blocks, an emissive 0.6 m ceiling panel and optionally a point light."""
    white = Material("white", base_color=np.array([0.73, 0.73, 0.73]))
    red = Material("red", base_color=np.array([0.63, 0.065, 0.05]))
    green = Material("green", base_color=np.array([0.14, 0.45, 0.091]))
    light = Material("light", base_color=np.array([0.78, 0.78, 0.78]), emissive=np.full(3, panel_radiance))
    room = box_triangles([-1, 0, -1], [1, 2, 1], inward=True)
    # faces: 0-1 +X wall, 2-3 -X wall, 4-5 ceiling, 6-7 floor, 8-9 +Z, 10-11 -Z
    parts = [
        (room[[4, 5, 6, 7, 8, 9, 10, 11]], white),
        (room[[2, 3]], red),
        (room[[0, 1]], green),
        (box_triangles([-0.6, 0, -0.5], [-0.1, 1.2, 0.0]), white),
        (box_triangles([0.15, 0, 0.1], [0.65, 0.6, 0.6]), white),
    ]
    s = 0.3
    panel = quad_triangles(np.array([[-s, 1.999, -s], [s, 1.999, -s], [s, 1.999, s], [-s, 1.999, s]]))  # faces -Y
    parts.append((panel, light))
    lights = []
    if point_light:
        lights.append(Light("point", color=np.ones(3), intensity=2.0, position=np.array([0.5, 1.6, -0.5])))
    return make_scene(parts, lights)


def two_rooms(wall_thickness: float = 0.02, lit: str = "left") -> Scene:
    """Two sealed 2 x 2 x 2 m rooms side by side along X, separated by a wall of the given
    thickness (0: one double-sided quad). Only one room has a ceiling panel."""
    white = Material("white", base_color=np.full(3, 0.7))
    white2 = Material("white_double", base_color=np.full(3, 0.7), double_sided=True)
    light = Material("light", base_color=np.zeros(3), emissive=np.full(3, 10.0))
    t = wall_thickness / 2
    parts = []
    left = box_triangles([-2 - t, 0, -1], [-t, 2, 1], inward=True)
    right = box_triangles([t, 0, -1], [2 + t, 2, 1], inward=True)
    if wall_thickness > 0:
        parts += [(left, white), (right, white)]
    else:
        # drop the shared walls (+X of left, -X of right) and put one double-sided quad
        parts += [(left[2:], white), (right[[0, 1, 4, 5, 6, 7, 8, 9, 10, 11]], white)]
        wall = quad_triangles(np.array([[0, 0, -1], [0, 2, -1], [0, 2, 1], [0, 0, 1]], float))
        parts.append((wall, white2))
    cx = -1 - t if lit == "left" else 1 + t
    s = 0.3
    panel = quad_triangles(np.array([[cx - s, 1.999, -s], [cx + s, 1.999, -s], [cx + s, 1.999, s],
                                     [cx - s, 1.999, s]]))  # faces -Y
    parts.append((panel, light))
    return make_scene(parts)


def transform_scene(scene: Scene, rotation: np.ndarray | None = None, scale: float = 1.0,
                    translation=(0, 0, 0)) -> Scene:
    """A copy of `scene` with x -> R (scale x) + t applied to triangles and lights."""
    R = np.eye(3) if rotation is None else np.asarray(rotation, float)
    t = np.asarray(translation, float)
    tris = scene.triangles @ (R.T * scale) + t
    lights = []
    for light in scene.lights:
        lights.append(Light(light.kind, light.color.copy(), light.intensity, R @ light.position * scale + t,
                            R @ light.direction, light.range * scale, light.inner_cone, light.outer_cone))
    return Scene(tris, scene.material_index.copy(), scene.materials, lights, list(scene.uv_sets),
                 scene.environment.copy())
