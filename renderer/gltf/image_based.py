"""EXT_lights_image_based: the scene's image-based light as an environment (issue 11).

Read: the light the default scene names (scenes[s].extensions.EXT_lights_image_based.light,
else the only light), its `rotation` (quaternion x y z w, default identity: it turns the light's
frame into the world: world direction d sees the light at R^T d) and `intensity` (default 1).
The sky is, in this order of preference:

- `specularImages` (the specular cube map): mip level 0's six faces, images in the order
  +X -X +Y -Y +Z -Z with the OpenGL cube-map orientation (renderer/sh.py `face_matrices`):
  column = s N, row = t N with the image's first (top) row at t = 0, which is glTF's texture
  space (v = 0 at the top; the spec's "flipped" note is against the figure's upward v). The
  lower mips are prefiltered for rough specular and not used. Pixels are decoded as the
  extension's reference runtime (Babylon.js) decodes them: a PNG with alpha is RGBD,
  linear = (rgb ^ 2.2) / alpha; a PNG without alpha or a JPEG is LDR, linear = rgb ^ 2.2.
  Other encodings (KTX2, WebP, .hdr, .exr, ...) are refused with their name. The faces are
  resampled into an equirect image (renderer/environment.py `cube_to_equirect`).
- else `irradianceCoefficients` (9 x 3): irradiance SH E_lm in DESIGN.md's basis and order on
  the light's axes, so the radiance sky is L_lm = E_lm / A_l (A_0 = pi, A_1 = 2 pi / 3,
  A_2 = pi / 4), sampled into a 64 x 32 equirect image (clamped at 0).

Either way the image (light intensity applied) is an Environment of source 'scene' whose
name says which part was used (`EXT_lights_image_based[i].specularImages` or
`.irradianceCoefficients`; the manifest's environment.image). Bake with
settings.environment {"from_scene": true} to use it.
"""

from __future__ import annotations

import hashlib
from functools import partial

import numpy as np

from renderer.environment import (
    MAX_RADIANCE,
    DeferredEnvironment,
    Environment,
    check_pixels,
    cube_to_equirect,
    equirect_directions,
    reduce_cube,
)
from renderer.gltf.checks import as_dict, as_float, as_floats, as_int, as_list, section
from renderer.gltf.container import GltfFile
from renderer.gltf.materials import decode_image
from renderer.scene_types import SceneError
from renderer.sh import sh_basis, texel_solid_angles
from renderer.volumes import quaternion_matrix

NAME = "EXT_lights_image_based"
_LAMBERT = np.array([np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)
_WIDTH = 64
GAMMA = 2.2                    # Babylon.js toLinearSpace, applied to RGBD and LDR faces alike
MAX_FACE_SIZE = 4096           # larger faces are refused (6 faces of 4096^2: 400 M float values)
FACE_ORDER = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")
_MAGIC = [(b"\x89PNG\r\n\x1a\n", "PNG"), (b"\xff\xd8\xff", "JPEG"), (b"\xabKTX 20\xbb", "KTX2"),
          (b"\xabKTX 11\xbb", "KTX"), (b"DDS ", "DDS"), (b"#?RADIANCE", "Radiance HDR"), (b"#?RGBE", "Radiance HDR"),
          (b"\x76\x2f\x31\x01", "OpenEXR"), (b"GIF8", "GIF"), (b"BM", "BMP")]


def read_image_based_light(gltf: dict, warnings: list[str], image_bytes: list[bytes | None] | None = None,
                           file: GltfFile | None = None) -> Environment | None:
    """The document's image-based light as an Environment (source 'scene'), or None.
    image_bytes : every image's encoded bytes in document order (renderer/gltf/materials.py
    `read_image_bytes`; None for a missing file, which `file` then names)."""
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
    intensity = as_float(light.get("intensity", 1.0), f"{where}.intensity")
    if intensity < 0:
        raise SceneError(f"{where}.intensity must be >= 0, got {intensity!r}")
    quat = as_floats(light.get("rotation", [0, 0, 0, 1]), 4, f"{where}.rotation")
    if not np.linalg.norm(quat) > 0:
        raise SceneError(f"{where}.rotation: a zero quaternion")
    rotation = quaternion_matrix(quat / np.linalg.norm(quat))
    radiance_sh = None
    if "irradianceCoefficients" in light:
        radiance_sh = _irradiance_coefficients(light["irradianceCoefficients"], where) / _LAMBERT[:, None]
    if "specularImages" in light:
        faces = read_specular_cube(gltf, light, where, image_bytes, file, warnings)
        if radiance_sh is not None:
            _compare_with_sh(faces, radiance_sh, where, warnings)
        faces = reduce_cube(faces)
        label = f"{NAME}[{index}].specularImages"
        # resampling is the costly part of loading (seconds for 512^2 faces): done when a bake reads the
        # image. Its pixels are means of texels, so the texels' check here is at least as strict.
        check_pixels(faces.reshape(-1, faces.shape[2], 3) * np.float32(intensity), label)
        key = hashlib.sha256(np.ascontiguousarray(faces).tobytes() + rotation.tobytes()
                             + np.float64(intensity).tobytes()).digest()
        return DeferredEnvironment(partial(_resampled, faces, rotation, float(intensity)), key,
                                   source="scene", name=label, intensity=float(intensity))
    elif radiance_sh is not None:
        image = sh_sky_image(radiance_sh * intensity, rotation)
        label = f"{NAME}[{index}].irradianceCoefficients"
    else:
        raise SceneError(f"{where}: neither specularImages nor irradianceCoefficients")
    check_pixels(image, label)
    return Environment(image=image, source="scene", name=label, intensity=float(intensity))


def _resampled(faces: np.ndarray, rotation: np.ndarray, intensity: float) -> np.ndarray:
    """The deferred sky of a cube-map light: its faces resampled to equirect, times intensity."""
    return cube_to_equirect(faces, rotation) * np.float32(intensity)


def _irradiance_coefficients(value, where: str) -> np.ndarray:
    rows = as_list(value, f"{where}.irradianceCoefficients")
    if len(rows) != 9:
        raise SceneError(f"{where}.irradianceCoefficients: expected 9 rows of [r, g, b], got {len(rows)}")
    return np.stack([as_floats(r, 3, f"{where}.irradianceCoefficients[{k}]") for k, r in enumerate(rows)])


def image_format(data: bytes) -> str:
    """The encoding of image bytes by their signature ('PNG', 'JPEG', 'KTX2', ...; 'WebP';
    'unknown')."""
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "WebP"
    for magic, name in _MAGIC:
        if data.startswith(magic):
            return name
    return "unknown"


def decode_face(data: bytes, where: str) -> np.ndarray:
    """A PNG / JPEG face -> (H, W, 3) float32 linear radiance: rgb ^ 2.2 / alpha (RGBD when
    the PNG has alpha; alpha 1 otherwise). Refuses other encodings and alpha-0 texels."""
    fmt = image_format(data)
    if fmt not in ("PNG", "JPEG"):
        raise SceneError(f"{where} is {'an image of unknown encoding' if fmt == 'unknown' else fmt}: "
                         f"{NAME} faces are PNG (RGBD, or LDR without alpha) or JPEG (LDR); {fmt} is not decoded")
    rgba = decode_image(data, where).astype(np.float64)
    alpha = rgba[..., 3]
    if (alpha <= 0).any():
        j, i = np.argwhere(alpha <= 0)[0]
        raise SceneError(f"{where}: {int((alpha <= 0).sum())} RGBD texels have alpha 0 (first at row {j}, "
                         f"column {i}): RGBD divides by alpha")
    return (rgba[..., :3] ** GAMMA / alpha[..., None]).astype(np.float32)


def read_specular_cube(gltf: dict, light: dict, where: str, image_bytes: list[bytes | None] | None,
                       file: GltfFile | None, warnings: list[str]) -> np.ndarray:
    """(6, N, N, 3) float32 linear radiance of mip level 0 of a light's specularImages, faces
    +X -X +Y -Y +Z -Z, rows top to bottom. Refuses, naming it: no mip level, a level without
    6 valid image indices, a missing or undecodable image, a non-square face, faces of
    different sizes, a size other than specularImageSize."""
    key = f"{where}.specularImages"
    levels = as_list(light["specularImages"], key)
    if not levels:
        raise SceneError(f"{key}: no mip level")
    images = section(gltf, "images")
    for m, level in enumerate(levels):
        level = as_list(level, f"{key}[{m}]")
        if len(level) != 6:
            raise SceneError(f"{key}[{m}]: a mip level is 6 cube faces (+X -X +Y -Y +Z -Z), got {len(level)}")
        for f, idx in enumerate(level):
            if not images:
                raise SceneError(f"{key}[{m}][{f}] = {idx!r} refers to `images`, which is empty or missing")
            as_int(idx, f"{key}[{m}][{f}]", 0, len(images))
    if image_bytes is None:
        raise SceneError(f"{key}: the images were not read")   # a caller error, not the file's
    faces: list[np.ndarray] = []
    for f, idx in enumerate(levels[0]):
        idx = int(idx)
        what = f"{key}[0][{f}] ({FACE_ORDER[f]} face, images[{idx}])"
        data = image_bytes[idx]
        if data is None:
            try:
                if file is not None:   # names the file
                    file.read_uri(as_dict(images[idx], f"images[{idx}]").get("uri"), f"images[{idx}]")
            except SceneError as exc:
                raise SceneError(f"{what}: {exc}") from None
            raise SceneError(f"{what}: the image is missing")
        face = decode_face(data, what)
        h, w = face.shape[:2]
        if h != w:
            raise SceneError(f"{what} is {w} x {h}: cube faces must be square")
        if w > MAX_FACE_SIZE:
            raise SceneError(f"{what} is {w} x {h}, over the {MAX_FACE_SIZE} pixel face limit")
        if faces and w != faces[0].shape[1]:
            raise SceneError(f"{what} is {w} x {h} but the +X face is {faces[0].shape[1]} x {faces[0].shape[0]}: "
                             "the 6 faces of a mip level must have one size")
        faces.append(face)
    n = faces[0].shape[0]
    if "specularImageSize" in light:
        size = as_int(light["specularImageSize"], f"{where}.specularImageSize", 1)
        if size != n:
            raise SceneError(f"{where}.specularImageSize is {size} but mip level 0's faces are {n} x {n}")
    else:
        warnings.append(f"{where}: no specularImageSize (required by {NAME}); mip level 0's faces are {n} x {n}")
    if n & (n - 1):
        warnings.append(f"{key}[0]: faces of {n} x {n} are not a power of two (the extension requires one); "
                        "used as they are")
    cube = np.stack(faces)
    if not np.isfinite(cube).all() or cube.max() > MAX_RADIANCE:
        raise SceneError(f"{key}[0]: texels beyond {MAX_RADIANCE:g}")
    return cube


def cube_mean_radiance(faces: np.ndarray) -> np.ndarray:
    """(3,) mean radiance over the sphere of a (6, N, N, 3) cube map (exact texel solid angles)."""
    omega = texel_solid_angles(faces.shape[1])
    return np.einsum("ij,fijc->c", omega, np.asarray(faces, np.float64)) / (4 * np.pi)


def _compare_with_sh(faces: np.ndarray, radiance_sh: np.ndarray, where: str, warnings: list[str]) -> None:
    """Warn when the cube map and irradianceCoefficients disagree (the file's two parts then
    describe different skies, or use another encoding or orientation than read here): on the
    mean radiance by more than 25%, or on the direction of the band-1 (linear) part, summed
    over r g b, by more than 60 degrees where both have one (|L1| >= 10% of L0)."""
    from renderer.sh import project_cube_numpy

    cube = float(cube_mean_radiance(faces).sum())
    sh = float(radiance_sh[0].sum()) / np.sqrt(4 * np.pi)          # L_00 Y_00
    if max(cube, sh) > 0 and abs(cube - sh) > 0.25 * max(cube, sh):
        warnings.append(f"{where}: the specular cube map's mean radiance ({cube:.4g}, summed over r g b) and that "
                        f"of irradianceCoefficients ({sh:.4g}) differ by more than 25%; the cube map is used")
        return
    cube_sh = project_cube_numpy(np.asarray(faces, np.float64)[None])[0]
    a, b = cube_sh[1:4].sum(axis=1), radiance_sh[1:4].sum(axis=1)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na >= 0.1 * abs(cube_sh[0].sum()) and nb >= 0.1 * abs(radiance_sh[0].sum()):
        angle = float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))
        if angle > 60:
            warnings.append(f"{where}: the specular cube map's brightest side and that of irradianceCoefficients "
                            f"are {angle:.0f} degrees apart (band 1 of their SH); the cube map is used")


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
