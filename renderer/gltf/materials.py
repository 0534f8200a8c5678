"""glTF materials, textures and images -> `Material` / `Texture`.

Read: baseColor factor and texture, emissive factor x KHR_materials_emissive_strength and
texture, doubleSided, texCoord, KHR_texture_transform, EXT_texture_webp and sampler wrap
modes. Other texture slots are checked (so a broken file is reported) but not used.
Images are read (and hashed) in document order up front, decoded only when a material
uses them; colour images are sRGB-decoded to linear.
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np

from renderer.gltf.accessors import AccessorReader
from renderer.gltf.checks import as_bool, as_dict, as_float, as_floats, as_int, as_str, entry, section
from renderer.gltf.container import GltfFile
from renderer.scene_types import Material, SceneError, Texture

MAX_IMAGE_PIXELS = 8192 * 8192    # one decoded texture (float32 RGBA: 1 GiB)
WRAP_REPEAT, WRAP_CLAMP, WRAP_MIRROR = 10497, 33071, 33648


def texture_transform_matrix(offset=(0.0, 0.0), rotation: float = 0.0, scale=(1.0, 1.0)) -> np.ndarray:
    """(3, 3) KHR_texture_transform matrix on (u, v, 1): Translation * Rotation * Scale,
    with the rotation matrix exactly as the extension defines it."""
    c, s = math.cos(rotation), math.sin(rotation)
    translation_m = np.array([[1.0, 0.0, offset[0]], [0.0, 1.0, offset[1]], [0.0, 0.0, 1.0]])
    rotation_m = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    scale_m = np.diag([float(scale[0]), float(scale[1]), 1.0])
    return translation_m @ rotation_m @ scale_m


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The exact sRGB EOTF (IEC 61966-2-1), elementwise on values in [0, 1]."""
    c = np.asarray(c, dtype=np.float32)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def decode_image(data: bytes, where: str) -> np.ndarray:
    """Encoded PNG / JPEG / WebP bytes -> (H, W, 4) float32 in [0, 1] (no colour conversion)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
            if w * h > MAX_IMAGE_PIXELS:
                raise SceneError(f"{where} is {w}x{h}, over the {MAX_IMAGE_PIXELS} pixel limit")
            im.load()
            if im.mode in ("I;16", "I;16L", "I;16B", "I", "F"):
                grey = np.asarray(im, dtype=np.float64)
                grey = grey / (1.0 if im.mode == "F" else 65535.0)
                rgba = np.empty(grey.shape + (4,), np.float32)
                rgba[..., :3] = np.clip(grey, 0, 1)[..., None]
                rgba[..., 3] = 1.0
                return rgba
            return np.asarray(im.convert("RGBA"), dtype=np.float32) / np.float32(255.0)
    except SceneError:
        raise
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as exc:
        raise SceneError(f"{where} could not be decoded as an image ({exc})") from None


def read_image_bytes(file: GltfFile, accessors: AccessorReader) -> list[bytes | None]:
    """Encoded bytes of every image, in document order (None: a missing file, an error
    only if a material uses it)."""
    out: list[bytes | None] = []
    for i, raw in enumerate(section(file.gltf, "images")):
        where = f"images[{i}]"
        image = as_dict(raw, where)
        if "uri" in image:
            out.append(file.read_uri(image["uri"], where, missing_ok=True))
        elif "bufferView" in image:
            out.append(accessors.buffer_view_bytes(image["bufferView"], f"{where}.bufferView"))
        else:
            raise SceneError(f"{where} has neither a uri nor a bufferView")
    return out


class MaterialReader:
    """Builds the `Material` of each glTF material; decoded images are cached by index.
    Warnings go to the shared `warnings` list."""

    def __init__(self, file: GltfFile, image_bytes: list[bytes | None], warnings: list[str]) -> None:
        self.file = file
        self.gltf = file.gltf
        self.image_bytes = image_bytes
        self.warnings = warnings
        self._image_cache: dict[int, np.ndarray] = {}

    def all_materials(self) -> list[Material]:
        return [self.material(i) for i in range(len(section(self.gltf, "materials")))]

    def material(self, index: int) -> Material:
        where = f"materials[{index}]"
        mat = as_dict(section(self.gltf, "materials")[index], where)
        name = as_str(mat.get("name", f"material_{index}"), f"{where}.name")
        pbr = as_dict(mat.get("pbrMetallicRoughness", {}), f"{where}.pbrMetallicRoughness")
        base = as_floats(pbr.get("baseColorFactor", [1, 1, 1, 1]), 4, f"{where}.baseColorFactor")[:3]
        if np.any((base < 0) | (base > 1)):
            self.warnings.append(f"material {name!r}: baseColorFactor outside [0, 1], clipped")
            base = np.clip(base, 0.0, 1.0)
        for key in ("metallicFactor", "roughnessFactor"):
            if key in pbr:
                as_float(pbr[key], f"{where}.pbrMetallicRoughness.{key}")
        emissive = as_floats(mat.get("emissiveFactor", [0, 0, 0]), 3, f"{where}.emissiveFactor")
        if np.any(emissive < 0):
            raise SceneError(f"{where}.emissiveFactor must not be negative")
        extensions = as_dict(mat.get("extensions", {}), f"{where}.extensions")
        if "KHR_materials_emissive_strength" in extensions:
            ext = as_dict(extensions["KHR_materials_emissive_strength"],
                          f"{where}.extensions.KHR_materials_emissive_strength")
            strength = as_float(ext.get("emissiveStrength", 1.0), f"{where}.emissiveStrength")
            if strength < 0:
                raise SceneError(f"{where}.emissiveStrength must not be negative")
            emissive = emissive * strength
        double_sided = as_bool(mat.get("doubleSided", False), f"{where}.doubleSided")
        alpha_mode = as_str(mat.get("alphaMode", "OPAQUE"), f"{where}.alphaMode")
        if alpha_mode not in ("OPAQUE", "MASK", "BLEND"):
            raise SceneError(f"{where}.alphaMode {alpha_mode!r} is not OPAQUE, MASK or BLEND")
        if alpha_mode != "OPAQUE":
            self.warnings.append(f"material {name!r}: alphaMode {alpha_mode} treated as opaque")
        if "alphaCutoff" in mat:
            as_float(mat["alphaCutoff"], f"{where}.alphaCutoff")
        # Textures this loader does not use are still checked, so a broken file is reported.
        for key, factor in (("normalTexture", "scale"), ("occlusionTexture", "strength")):
            if key in mat:
                self._check_texture_info(mat[key], f"{where}.{key}", factor)
        if "metallicRoughnessTexture" in pbr:
            self._check_texture_info(pbr["metallicRoughnessTexture"], f"{where}.metallicRoughnessTexture")
        return Material(
            name=name,
            base_color=base,
            base_color_texture=self._texture(pbr.get("baseColorTexture"), f"{where}.baseColorTexture"),
            emissive=emissive,
            emissive_texture=self._texture(mat.get("emissiveTexture"), f"{where}.emissiveTexture"),
            double_sided=double_sided,
        )

    def _check_texture_info(self, info: Any, where: str, factor: str | None = None) -> dict:
        info = as_dict(info, where)
        if factor is not None and factor in info:
            as_float(info[factor], f"{where}.{factor}")
        if "index" not in info:
            raise SceneError(f"{where} has no texture index")
        entry(self.gltf, "textures", info["index"], f"{where}.index")
        as_int(info.get("texCoord", 0), f"{where}.texCoord")
        return info

    def _texture(self, info: Any, where: str) -> Texture | None:
        """A colour (sRGB) texture reference -> Texture, or None when absent or undecodable."""
        if info is None:
            return None
        info = self._check_texture_info(info, where)
        tex_index, tex = entry(self.gltf, "textures", info["index"], f"{where}.index")
        texcoord = as_int(info.get("texCoord", 0), f"{where}.texCoord")
        uv_transform = np.eye(3)
        extensions = as_dict(info.get("extensions", {}), f"{where}.extensions")
        if "KHR_texture_transform" in extensions:
            twhere = f"{where}.KHR_texture_transform"
            tt = as_dict(extensions["KHR_texture_transform"], twhere)
            uv_transform = texture_transform_matrix(
                as_floats(tt.get("offset", [0, 0]), 2, f"{twhere}.offset"),
                as_float(tt.get("rotation", 0.0), f"{twhere}.rotation"),
                as_floats(tt.get("scale", [1, 1]), 2, f"{twhere}.scale"))
            if "texCoord" in tt:
                texcoord = as_int(tt["texCoord"], f"{twhere}.texCoord")
        twhere = f"textures[{tex_index}]"
        source = tex.get("source")
        tex_ext = as_dict(tex.get("extensions", {}), f"{twhere}.extensions")
        if "EXT_texture_webp" in tex_ext:
            source = as_dict(tex_ext["EXT_texture_webp"], f"{twhere}.EXT_texture_webp").get("source", source)
        if source is None:
            kinds = ", ".join(tex_ext) or "no source"
            self.warnings.append(f"{twhere} has no image probebake can decode ({kinds}); "
                                 f"{where} is ignored and the material uses its factor alone")
            return None
        image_index, _ = entry(self.gltf, "images", source, f"{twhere}.source")
        wrap_s, wrap_t = WRAP_REPEAT, WRAP_REPEAT
        if "sampler" in tex:
            s_index, sampler = entry(self.gltf, "samplers", tex["sampler"], f"{twhere}.sampler")
            wrap_s = as_int(sampler.get("wrapS", WRAP_REPEAT), f"samplers[{s_index}].wrapS")
            wrap_t = as_int(sampler.get("wrapT", WRAP_REPEAT), f"samplers[{s_index}].wrapT")
            for value, key in ((wrap_s, "wrapS"), (wrap_t, "wrapT")):
                if value not in (WRAP_REPEAT, WRAP_CLAMP, WRAP_MIRROR):
                    raise SceneError(f"samplers[{s_index}].{key} = {value} is not a glTF wrap mode")
        return Texture(image=self._decoded_image(image_index), uv_transform=uv_transform,
                       texcoord=texcoord, wrap_s=wrap_s, wrap_t=wrap_t)

    def _decoded_image(self, index: int) -> np.ndarray:
        """(H, W, 4) float32 linear RGBA of a colour image (RGB sRGB-decoded, alpha linear)."""
        if index in self._image_cache:
            return self._image_cache[index]
        data = self.image_bytes[index]
        if data is None:
            self.file.read_uri(section(self.gltf, "images")[index]["uri"], f"images[{index}]")  # names the file
            raise SceneError(f"images[{index}] is missing")
        image = decode_image(data, f"images[{index}]")
        image[..., :3] = srgb_to_linear(image[..., :3])
        self._image_cache[index] = image
        return image
