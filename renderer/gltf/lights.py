"""KHR_lights_punctual lights and perspective cameras of a node -> `Light` / `Camera` in
world space (a (4, 4) world matrix of the node that holds them)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from renderer.gltf.checks import as_dict, as_float, as_floats, as_int, as_list, as_str, entry
from renderer.scene_types import Camera, Light, SceneError


def read_light(gltf: dict, ref: Any, world: np.ndarray, where: str, warnings: list[str]) -> Light:
    """The light a node's KHR_lights_punctual `ref` names, placed by `world` (4, 4):
    position its translation, direction its -Z axis."""
    ref = as_dict(ref, f"{where}.KHR_lights_punctual")
    ext = as_dict(as_dict(gltf.get("extensions", {}), "extensions").get("KHR_lights_punctual", {}),
                  "extensions.KHR_lights_punctual")
    defs = as_list(ext.get("lights", []), "extensions.KHR_lights_punctual.lights")
    i = as_int(ref.get("light"), f"{where}.KHR_lights_punctual.light", 0, len(defs))
    lwhere = f"KHR_lights_punctual.lights[{i}]"
    light = as_dict(defs[i], lwhere)
    kind = as_str(light.get("type"), f"{lwhere}.type")
    if kind not in ("point", "spot", "directional"):
        raise SceneError(f"{lwhere}.type {kind!r} is not point, spot or directional")
    color = as_floats(light.get("color", [1, 1, 1]), 3, f"{lwhere}.color")
    intensity = as_float(light.get("intensity", 1.0), f"{lwhere}.intensity")
    if np.any(color < 0) or intensity < 0:
        raise SceneError(f"{lwhere}: color and intensity must not be negative")
    light_range = float("inf")
    if "range" in light and kind != "directional":
        light_range = as_float(light["range"], f"{lwhere}.range")
        if light_range <= 0:
            raise SceneError(f"{lwhere}.range must be positive")
    inner, outer = 0.0, math.pi / 4
    if kind == "spot":
        spot = as_dict(light.get("spot", {}), f"{lwhere}.spot")
        inner = as_float(spot.get("innerConeAngle", 0.0), f"{lwhere}.spot.innerConeAngle")
        outer = as_float(spot.get("outerConeAngle", math.pi / 4), f"{lwhere}.spot.outerConeAngle")
        if not (0.0 <= inner <= outer <= math.pi / 2 + 1e-9) or outer <= 0:
            raise SceneError(f"{lwhere}.spot needs 0 <= innerConeAngle < outerConeAngle <= pi/2, "
                             f"got {inner} and {outer}")
        if inner == outer:  # Blender exports this for a hard-edged spot; keep the falloff finite
            inner = outer * (1 - 1e-4)
            warnings.append(f"{lwhere}: innerConeAngle equals outerConeAngle; inner set to "
                            "outer x (1 - 1e-4) (a hard edge)")
    direction = world[:3, :3] @ np.array([0.0, 0.0, -1.0])
    length = np.linalg.norm(direction)
    if length == 0 or not np.isfinite(length):
        raise SceneError(f"{where}: the light's node transform has no -Z direction (zero scale)")
    return Light(kind=kind, color=color, intensity=intensity, position=world[:3, 3].copy(),
                 direction=direction / length, range=light_range, inner_cone=inner, outer_cone=outer,
                 name=as_str(light.get("name", ""), f"{lwhere}.name"))


def read_camera(gltf: dict, ref: Any, world: np.ndarray, where: str, warnings: list[str]) -> Camera | None:
    """The perspective camera a node's `camera` names, placed by `world` (4, 4): looking
    along its -Z, up its +Y. None (with a warning) for other camera types."""
    i, cam = entry(gltf, "cameras", ref, f"{where}.camera")
    cwhere = f"cameras[{i}]"
    kind = cam.get("type")
    if kind != "perspective":
        warnings.append(f"{cwhere}: {kind} camera skipped (only perspective cameras are read)")
        return None
    persp = as_dict(cam.get("perspective"), f"{cwhere}.perspective")
    yfov = as_float(persp.get("yfov"), f"{cwhere}.perspective.yfov")
    if not 0 < yfov < math.pi:
        raise SceneError(f"{cwhere}.perspective.yfov must be in (0, pi) radians, got {yfov}")
    forward = world[:3, :3] @ np.array([0.0, 0.0, -1.0])
    up = world[:3, :3] @ np.array([0.0, 1.0, 0.0])
    if np.linalg.norm(forward) == 0 or np.linalg.norm(up) == 0:
        raise SceneError(f"{where}: the camera's node transform has zero scale")
    eye = world[:3, 3].copy()
    return Camera(eye=eye, target=eye + forward / np.linalg.norm(forward), up=up / np.linalg.norm(up),
                  fov_y=math.degrees(yfov), name=as_str(cam.get("name", ""), f"{cwhere}.name"))
