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


def furnished_box(width: float = 2.4, depth: float = 2.0, height: float = 2.2) -> Scene:
    """A closed room (x 0..width, y 0..height, z 0..depth; walls facing inwards) with furniture
    near its walls, not the Cornell layout: a block 8 cm off the -X wall, a 3 cm slab (a shelf)
    at mid height 4 cm off the +Z wall, a low box in the open, an off-centre 0.5 m ceiling panel.
    For receiver tests on a scene no constant was tuned on (issue 9)."""
    white = Material("white", base_color=np.full(3, 0.7))
    warm = Material("warm", base_color=np.array([0.7, 0.45, 0.3]))
    blue = Material("blue", base_color=np.array([0.2, 0.3, 0.6]))
    light = Material("light", base_color=np.full(3, 0.8), emissive=np.full(3, 12.0))
    room = box_triangles([0, 0, 0], [width, height, depth], inward=True)
    parts = [
        (room[[0, 1, 4, 5, 6, 7, 8, 9]], white),
        (room[[2, 3, 10, 11]], warm),
        (box_triangles([0.08, 0.0, 0.3], [0.48, 0.9, 0.9]), blue),                       # block near -X
        (box_triangles([0.9, 1.1, depth - 0.34], [1.9, 1.13, depth - 0.04]), white),      # shelf near +Z
        (box_triangles([1.5, 0.0, 0.5], [2.0, 0.35, 1.0]), warm),                         # low box
    ]
    cx, cz, s = 0.65 * width, 0.4 * depth, 0.25
    y = height - 0.001
    parts.append((quad_triangles(np.array([[cx - s, y, cz - s], [cx + s, y, cz - s], [cx + s, y, cz + s],
                                           [cx - s, y, cz + s]])), light))
    return make_scene(parts)


def back_to_back_panel(x: float = 0.31, y=(0.13, 1.41), z=(-0.83, 0.03)) -> tuple[np.ndarray, np.ndarray]:
    """A panel in the plane X = x modelled as two single-sided quads back to back (as level
    editors leave touching brushes): (2, 3, 3) facing +X and (2, 3, 3) facing -X, split along
    the other diagonal, so that the two coincide everywhere but share no triangle."""
    q = np.array([[x, y[0], z[0]], [x, y[1], z[0]], [x, y[1], z[1]], [x, y[0], z[1]]], float)
    plus = quad_triangles(q)
    minus = quad_triangles(q[[1, 2, 3, 0]])[:, ::-1]
    return plus, minus


def panel_room(angle: float = 0.37) -> Scene:
    """cornell_room with a back_to_back_panel standing in it (clear of the blocks), the whole
    scene turned by `angle` about Y so that the panel's plane is not axis-aligned: which of its
    two coincident faces a ray reports was then float rounding, so the scene's scale (issue 15)."""
    base = cornell_room()
    white = Material("white", base_color=np.full(3, 0.73))
    plus, minus = back_to_back_panel()
    parts = [(base.triangles[base.material_index == i], m) for i, m in enumerate(base.materials)]
    scene = make_scene(parts + [(plus, white), (minus, white)], lights=base.lights)
    c, s = np.cos(angle), np.sin(angle)
    return transform_scene(scene, rotation=np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]))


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


def _ceiling_panel(cx: float, cz: float, y: float, half: float) -> np.ndarray:
    """(2, 3, 3) a square emitter at height y facing -Y (down)."""
    return quad_triangles(np.array([[cx - half, y, cz - half], [cx + half, y, cz - half],
                                    [cx + half, y, cz + half], [cx - half, y, cz + half]]))


def furnished_house(yard: bool = True) -> Scene:
    """A closed 6 x 3 x 5 m living room (inner faces x 0..6, y 0..3, z 0..5) with 0.2 m walls and
    roof and a 1 m foundation (solid: the shell between the inner and outer boxes), furniture
    against and near the walls (sofa, shelf, table, cabinet), two ceiling panels, and a 26 x 25 m
    yard (ground at y = -0.1) around it. Nothing lights the yard: its exact irradiance is 0."""
    wall = Material("plaster", base_color=np.array([0.75, 0.72, 0.68]))
    floor = Material("wood", base_color=np.array([0.45, 0.30, 0.18]))
    cloth = Material("sofa", base_color=np.array([0.20, 0.30, 0.55]))
    wood = Material("furniture", base_color=np.array([0.55, 0.40, 0.25]))
    grass = Material("grass", base_color=np.array([0.20, 0.35, 0.12]))
    panel = Material("panel", base_color=np.full(3, 0.8), emissive=np.full(3, 8.0))
    inner = box_triangles([0, 0, 0], [6, 3, 5], inward=True)
    parts = [
        (inner[[0, 1, 2, 3, 4, 5, 8, 9, 10, 11]], wall),     # walls and ceiling
        (inner[[6, 7]], floor),
        (box_triangles([-0.2, -1.0, -0.2], [6.2, 3.2, 5.2]), wall),   # the shell's outside
        (box_triangles([1.0, 0.0, 0.05], [3.0, 0.8, 0.95]), cloth),   # sofa, 5 cm off the back wall
        (box_triangles([5.6, 0.0, 1.0], [5.98, 2.0, 3.0]), wood),     # shelf, 2 cm off the side wall
        (box_triangles([2.3, 0.70, 2.2], [3.7, 0.75, 3.0]), wood),    # table top
        (box_triangles([2.95, 0.0, 2.55], [3.05, 0.70, 2.65]), wood),  # its pedestal
        (box_triangles([0.0, 0.0, 4.2], [0.8, 1.0, 5.0]), wood),      # cabinet in a corner
        (_ceiling_panel(1.8, 2.5, 2.999, 0.35), panel),
        (_ceiling_panel(4.2, 2.5, 2.999, 0.35), panel),
    ]
    if yard:
        g = quad_triangles(np.array([[-10, -0.1, -10], [-10, -0.1, 15], [16, -0.1, 15], [16, -0.1, -10]], float))
        parts.append((g, grass))
    return make_scene(parts)


def sun_over_closed_room(sun: bool = True) -> Scene:
    """cornell_room's 2 x 2 x 2 m room (panel only) under a 0.2 m roof slab, a mast rising to
    y = 5 m beside it (so `auto` bounds reach far above the roof) and a ground plane; with `sun`
    a 20 lux directional light from above. The room is closed: the sun adds exactly nothing
    inside it."""
    base = cornell_room(point_light=False)
    white = Material("white", base_color=np.full(3, 0.7))
    extra = [
        (box_triangles([-1.05, 2.0, -1.05], [1.05, 2.2, 1.05]), white),   # roof slab on the ceiling
        (box_triangles([1.5, -0.1, -0.1], [1.7, 5.0, 0.1]), white),       # mast
        (quad_triangles(np.array([[-4, -0.01, -4], [-4, -0.01, 4], [4, -0.01, 4], [4, -0.01, -4]], float)), white),
    ]
    materials = list(base.materials) + [white]
    tris = [base.triangles] + [t for t, _ in extra]
    index = [base.material_index] + [np.full(len(t), len(materials) - 1, np.int32) for t, _ in extra]
    down = np.array([0.3, -1.0, 0.2]) / np.linalg.norm([0.3, -1.0, 0.2])
    lights = [Light("directional", np.ones(3), 20.0, direction=down)] if sun else []
    return Scene(np.concatenate(tris), np.concatenate(index), materials, lights, environment=np.zeros(3))


def open_field(half: float = 20.0, ground_albedo: float = 0.0, block: bool = False, sky=(1.0, 1.0, 1.0)) -> Scene:
    """A 2 half x 2 half m ground square at y = 0 (front up) under a constant sky of radiance
    `sky`; with `block` a 1 x 1 x 1 m box standing on it at (3, 0, 0)..(4, 1, 1). With a black
    ground, a probe at height h over the centre (and clear of the block) sees exactly
    L_sky x (4 pi - the square's solid angle 4 asin(half^2 / (half^2 + h^2)))."""
    ground = Material("ground", base_color=np.full(3, float(ground_albedo)))
    parts = [(quad_triangles(np.array([[-half, 0, -half], [-half, 0, half], [half, 0, half], [half, 0, -half]],
                                      float)), ground)]
    if block:
        parts.append((box_triangles([3.0, 0.0, 0.0], [4.0, 1.0, 1.0]), Material("block", base_color=np.full(3, 0.6))))
    return make_scene(parts, environment=sky)


def _wall_x_with_hole(x: float, depth: float, height: float, hole: tuple[float, float, float, float],
                      inward_sign: float) -> np.ndarray:
    """Triangles of the wall x = const over z 0..depth, y 0..height, minus the opening
    hole = (z0, z1, y0, y1), facing -X (inward_sign -1) or +X (+1)."""
    z0, z1, y0, y1 = hole
    rects = [(0, depth, 0, y0), (0, depth, y1, height), (0, z0, y0, y1), (z1, depth, y0, y1)]
    tris = []
    for za, zb, ya, yb in rects:
        q = np.array([[x, ya, za], [x, ya, zb], [x, yb, zb], [x, yb, za]], float)   # normal -X
        t = quad_triangles(q)
        tris.append(t if inward_sign < 0 else t[:, ::-1])
    return np.concatenate(tris)


def window_room(window: tuple[float, float, float, float] = (1.4, 2.6, 1.0, 2.0), ground: bool = True,
                sun: float = 0.0) -> Scene:
    """A closed 4 x 3 x 4 m room (inner faces x 0..4, y 0..3, z 0..4, facing in, single-sided:
    from outside they are back faces and occlude) whose +X wall has one opening
    `window` = (z0, z1, y0, y1) (default 1.2 x 1 m); no light of its own. With `ground` a
    30 x 30 m grass square at y = -0.02 outside; with `sun` > 0 a directional light of that many
    lux shining in through the window from above. Bake it under a sky (settings.environment)."""
    wall = Material("plaster", base_color=np.array([0.75, 0.72, 0.68]))
    floor = Material("wood", base_color=np.array([0.45, 0.30, 0.18]))
    grass = Material("grass", base_color=np.array([0.20, 0.35, 0.12]))
    inner = box_triangles([0, 0, 0], [4, 3, 4], inward=True)
    # box_triangles' quads: 0 +X, 1 -X, 2 +Y, 3 -Y, 4 +Z, 5 -Z (two triangles each)
    keep = [2, 3, 4, 5, 8, 9, 10, 11]                          # -X wall, ceiling, +-Z walls
    parts = [(inner[keep], wall), (inner[[6, 7]], floor),
             (_wall_x_with_hole(4.0, 4.0, 3.0, window, -1.0), wall)]
    if ground:
        parts.append((quad_triangles(np.array([[-13, -0.02, -13], [-13, -0.02, 17], [17, -0.02, 17],
                                               [17, -0.02, -13]], float)), grass))
    lights = []
    if sun > 0:
        down = np.array([-0.6, -0.5, 0.1]) / np.linalg.norm([-0.6, -0.5, 0.1])
        lights.append(Light("directional", np.array([1.0, 0.95, 0.85]), float(sun), direction=down))
    return make_scene(parts, lights=lights)


def procedural_sky(width: int = 256, sun_dir=(0.55, 0.45, 0.2), sun_radiance: float = 40.0,
                   sun_radius_deg: float = 6.0, horizon_deg: float = 0.0) -> np.ndarray:
    """(width / 2, width, 3) float32 equirectangular sky (renderer/environment.py's mapping): a
    blue gradient brighter at the horizon, a dim brown lower half and a smooth sun lobe around
    sun_dir (a few degrees wide, so that the reference's and our bilinear lookups agree).
    horizon_deg > 0 blends sky and lower half smoothly over about that many degrees (tanh)
    instead of the hard edge at the horizon (which any resampling blurs by a pixel)."""
    from renderer.environment import equirect_directions

    h = width // 2
    u = (np.arange(width) + 0.5) / width
    z = np.cos(np.pi * (np.arange(h) + 0.5) / h)
    uu, zz = np.meshgrid(u, z)
    d = equirect_directions(uu.ravel(), zz.ravel()).reshape(h, width, 3)
    y = d[..., 1:2]
    zenith, horizon = np.array([0.25, 0.45, 0.9]), np.array([0.9, 0.95, 1.0])
    up = np.clip(y, 0, 1)
    sky = horizon + (zenith - horizon) * np.sqrt(up)
    lower = np.array([0.25, 0.2, 0.15]) * (1 - 0.5 * np.clip(-y, 0, 1))
    if horizon_deg > 0:
        blend = 0.5 * (1 + np.tanh(y / np.sin(np.radians(horizon_deg))))
        img = blend * sky + (1 - blend) * lower
    else:
        img = np.where(y >= 0, sky, lower)
    s = np.asarray(sun_dir, float) / np.linalg.norm(sun_dir)
    ang = np.degrees(np.arccos(np.clip(d @ s, -1, 1)))
    img = img + sun_radiance * np.exp(-0.5 * (ang / (sun_radius_deg / 2)) ** 2)[..., None] * np.array([1, 0.9, 0.75])
    return img.astype(np.float32)


# The OpenGL cube-map table written out from the spec (not renderer/sh.py's copy): for each face
# +X -X +Y -Y +Z -Z, the texel at (s, t) in [-1, 1]^2 (s with the column, t with the row, row 0
# the image's top) looks along major + s * s_axis + t * t_axis.
CUBE_FACES_GL = [((1, 0, 0), (0, 0, -1), (0, -1, 0)), ((-1, 0, 0), (0, 0, 1), (0, -1, 0)),
                 ((0, 1, 0), (1, 0, 0), (0, 0, 1)), ((0, -1, 0), (1, 0, 0), (0, 0, -1)),
                 ((0, 0, 1), (1, 0, 0), (0, -1, 0)), ((0, 0, -1), (-1, 0, 0), (0, -1, 0))]


def cube_texel_directions(n: int) -> np.ndarray:
    """(6, n, n, 3) unit directions of the texel centres of an n x n cube map [face, row, column]."""
    c = (np.arange(n) + 0.5) / n * 2 - 1
    t, s = np.meshgrid(c, c, indexing="ij")
    out = []
    for major, s_axis, t_axis in CUBE_FACES_GL:
        m, sa, ta = (np.asarray(a, float) for a in (major, s_axis, t_axis))
        d = m + s[..., None] * sa + t[..., None] * ta
        out.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
    return np.stack(out)


def rgbd_encode(linear: np.ndarray) -> np.ndarray:
    """(H, W, 3) linear radiance -> (H, W, 4) uint8 RGBD as Babylon.js writes it: D = floor(255 /
    max(rgb)) / 255 clamped to [1/255, 1], rgb = (linear x D) ^ (1 / 2.2); decoded as rgb^2.2 / D."""
    x = np.asarray(linear, np.float64)
    peak = np.maximum(x.max(axis=-1, keepdims=True), 1e-7)
    d = np.clip(np.floor(np.maximum(255.0 / peak, 1.0)) / 255.0, 1 / 255, 1.0)
    rgb = np.clip(x * d, 0, 1) ** (1 / 2.2)
    return np.round(np.concatenate([rgb, d], axis=-1) * 255).astype(np.uint8)


def png_bytes(pixels: np.ndarray) -> bytes:
    """(H, W, 3 or 4) uint8 -> PNG bytes (RGB or RGBA)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels, np.uint8), "RGBA" if pixels.shape[2] == 4 else "RGB").save(buf, "PNG")
    return buf.getvalue()


def scene_glb(scene: Scene, image_based: dict | None = None, images: list[bytes] | None = None) -> bytes:
    """`scene` (triangles, base colours, doubleSided) as GLB bytes, with an optional
    EXT_lights_image_based light dict (irradianceCoefficients, specularImages, rotation,
    intensity) that the default scene names; `images` (encoded bytes, PNG unless their
    signature says JPEG) become images[0..] as data: URIs."""
    import base64
    import json
    import struct

    from tests.test_service_support import glb_bytes

    parts = []
    for i, m in enumerate(scene.materials):
        tris = scene.triangles[scene.material_index == i]
        if len(tris):
            parts.append((tris, {"pbrMetallicRoughness": {"baseColorFactor": [*map(float, m.base_color), 1.0]},
                                 "doubleSided": bool(m.double_sided)}))
    glb = glb_bytes(parts)
    if image_based is None:
        return glb
    json_len = struct.unpack_from("<I", glb, 12)[0]
    doc = json.loads(glb[20:20 + json_len])
    blob_chunk = glb[20 + json_len:]
    doc["extensionsUsed"] = ["EXT_lights_image_based"]
    doc["extensions"] = {"EXT_lights_image_based": {"lights": [image_based]}}
    doc["scenes"][0]["extensions"] = {"EXT_lights_image_based": {"light": 0}}
    for data in images or []:
        mime = "image/jpeg" if data[:3] == b"\xff\xd8\xff" else "image/png"
        doc.setdefault("images", []).append({"uri": f"data:{mime};base64," + base64.b64encode(data).decode()})
    raw = json.dumps(doc, separators=(",", ":")).encode()
    while len(raw) % 4:
        raw += b" "
    body = struct.pack("<II", len(raw), 0x4E4F534A) + raw + blob_chunk
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def sphere_triangles(center, radius: float, rings: int = 32, segments: int = 32) -> np.ndarray:
    """(2 * rings * segments, 3, 3) outward triangles of a UV sphere (degenerate caps included)."""
    theta = np.linspace(0, np.pi, rings + 1)
    phi = np.linspace(0, 2 * np.pi, segments + 1)
    p = np.stack([np.sin(theta)[:, None] * np.cos(phi)[None], np.cos(theta)[:, None] * np.ones_like(phi)[None],
                  np.sin(theta)[:, None] * np.sin(phi)[None]], axis=-1) * radius + np.asarray(center, float)
    a, b, c, d = p[:-1, :-1], p[1:, :-1], p[1:, 1:], p[:-1, 1:]
    return np.concatenate([np.stack([a, d, c], axis=2).reshape(-1, 3, 3),
                           np.stack([a, c, b], axis=2).reshape(-1, 3, 3)])


def cornell_with_spheres(spheres: int, rings: int = 32) -> Scene:
    """The Cornell room with `spheres` grey spheres (2 x rings^2 triangles each) on a grid under
    the ceiling: a scene whose triangle count (vertex work) is set at will."""
    room = cornell_room()
    k = int(np.ceil(np.sqrt(max(spheres, 1))))
    balls = [sphere_triangles(((i % k + 0.5) / k * 1.6 - 0.8, 1.55, (i // k + 0.5) / k * 1.6 - 0.8), 0.35 / k,
                              rings, rings) for i in range(spheres)]
    if not balls:
        return room
    balls_tris = np.concatenate(balls)
    return Scene(triangles=np.concatenate([room.triangles, balls_tris]),
                 material_index=np.concatenate([room.material_index,
                                                np.full(len(balls_tris), len(room.materials), np.int32)]),
                 materials=[*room.materials, Material("spheres", base_color=np.array([0.5, 0.5, 0.5]))],
                 lights=room.lights, environment=room.environment)
