"""EXT_lights_image_based: the scene's image-based light as an environment (issue 11).

Read: the light the default scene names (scenes[s].extensions.EXT_lights_image_based.light,
else the only light), its `rotation` (quaternion x y z w, default identity: it turns the light's
frame into the world), `intensity` (default 1) and `irradianceCoefficients` (9 x 3): irradiance
SH E_lm in DESIGN.md's basis and order on the light's axes, so the radiance sky is
L_lm = E_lm / A_l (A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4). The specular cube map
(`specularImages`) is not decoded: the sky is that L2 radiance, sampled into a 64 x 32
equirectangular image (clamped at 0) so that transport treats it like any image sky; a warning
says so. Bake with settings.environment {"from_scene": true} to use it.
"""

from __future__ import annotations

import numpy as np

from renderer.environment import Environment, equirect_directions
from renderer.gltf.checks import as_dict, as_float, as_floats, as_int, as_list
from renderer.scene_types import SceneError
from renderer.sh import sh_basis
from renderer.volumes import quaternion_matrix

NAME = "EXT_lights_image_based"
_LAMBERT = np.array([np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)
_WIDTH = 64


def read_image_based_light(gltf: dict, warnings: list[str]) -> Environment | None:
    """The document's image-based light as an Environment (source 'scene'), or None."""
    ext = as_dict(gltf.get("extensions", {}), "extensions").get(NAME)
    if ext is None:
        return None
    lights = as_list(as_dict(ext, f"extensions.{NAME}").get("lights", []), f"extensions.{NAME}.lights")
    if not lights:
        return None
    index = None
    scenes = gltf.get("scenes") or []
    s = gltf.get("scene", 0)
    if isinstance(s, int) and 0 <= s < len(scenes) and isinstance(scenes[s], dict):
        own = as_dict(scenes[s].get("extensions", {}), f"scenes[{s}].extensions").get(NAME)
        if own is not None:
            index = as_int(as_dict(own, f"scenes[{s}].extensions.{NAME}").get("light"),
                           f"scenes[{s}].extensions.{NAME}.light", 0, len(lights))
    if index is None:
        if len(lights) > 1:
            warnings.append(f"{NAME}: {len(lights)} lights and no scene names one: the first is used")
        index = 0
    where = f"extensions.{NAME}.lights[{index}]"
    light = as_dict(lights[index], where)
    if "irradianceCoefficients" not in light:
        raise SceneError(f"{where}: no irradianceCoefficients (the specular cube map alone is not read)")
    rows = as_list(light["irradianceCoefficients"], f"{where}.irradianceCoefficients")
    if len(rows) != 9:
        raise SceneError(f"{where}.irradianceCoefficients: expected 9 rows of [r, g, b], got {len(rows)}")
    irradiance = np.stack([as_floats(r, 3, f"{where}.irradianceCoefficients[{k}]") for k, r in enumerate(rows)])
    intensity = as_float(light.get("intensity", 1.0), f"{where}.intensity")
    if not np.isfinite(irradiance).all() or not np.isfinite(intensity) or intensity < 0:
        raise SceneError(f"{where}: irradianceCoefficients and intensity must be finite (intensity >= 0)")
    quat = as_floats(light.get("rotation", [0, 0, 0, 1]), 4, f"{where}.rotation")
    if not np.linalg.norm(quat) > 0:
        raise SceneError(f"{where}.rotation: a zero quaternion")
    rotation = quaternion_matrix(quat / np.linalg.norm(quat))
    radiance_sh = irradiance / _LAMBERT[:, None] * intensity
    if "specularImages" in light:
        warnings.append(f"{where}: the specular cube map is not read; the sky is the L2 radiance of its "
                        "irradianceCoefficients")
    return Environment(image=sh_sky_image(radiance_sh, rotation), source="scene", name=f"{NAME}[{index}]",
                       intensity=float(intensity))


def sh_sky_image(radiance_sh: np.ndarray, rotation: np.ndarray, width: int = _WIDTH) -> np.ndarray:
    """(width / 2, width, 3) float32 equirect image (renderer/environment.py's mapping, world
    axes) of the L2 radiance radiance_sh (9, 3) given on axes that `rotation` (3, 3) turns into
    the world's: pixel direction d shows the field at R^T d, clamped at 0."""
    h = width // 2
    u = (np.arange(width) + 0.5) / width
    z = np.cos(np.pi * (np.arange(h) + 0.5) / h)
    uu, zz = np.meshgrid(u, z)
    d = equirect_directions(uu.ravel(), zz.ravel())
    local = d @ np.asarray(rotation, np.float64)          # R^T d, row vectors
    values = sh_basis(local) @ np.asarray(radiance_sh, np.float64)
    return np.maximum(values, 0.0).reshape(h, width, 3).astype(np.float32)
