"""Plain, numpy-backed scene data (no GPU state). `renderer.scene` fills these from glTF.

Conventions: world space is glTF's (right-handed, +Y up, metres). A triangle's
front face is counter-clockwise seen from the front (negative-determinant node
transforms already had their winding flipped by the loader).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .environment import Environment


class SceneError(ValueError):
    """Bad scene input, with a message a person can act on."""

    code = "scene_invalid"


class TooManyTriangles(SceneError):
    """The scene has more triangles than the loader's `max_triangles`."""

    code = "too_many_triangles"


@dataclass
class Texture:
    """image : (H, W, 4) float32, linear (sRGB decoded for colour textures).
    uv_transform : (3, 3) float64, KHR_texture_transform as a matrix on (u, v, 1).
    texcoord : which UV set of the triangles this texture reads.
    wrap_s, wrap_t : glTF sampler wrap modes (10497 repeat, 33071 clamp, 33648 mirror)."""

    image: np.ndarray
    uv_transform: np.ndarray = field(default_factory=lambda: np.eye(3))
    texcoord: int = 0
    wrap_s: int = 10497
    wrap_t: int = 10497


@dataclass
class Material:
    """Lambert material for light transport.
    base_color : (3,) linear albedo factor; emissive : (3,) linear radiance factor,
    already multiplied by KHR_materials_emissive_strength."""

    name: str = "default"
    base_color: np.ndarray = field(default_factory=lambda: np.full(3, 0.8))
    base_color_texture: Texture | None = None
    emissive: np.ndarray = field(default_factory=lambda: np.zeros(3))
    emissive_texture: Texture | None = None
    double_sided: bool = False


@dataclass
class Light:
    """KHR_lights_punctual in world space. kind: 'point' | 'spot' | 'directional'.
    intensity : candela (point, spot) or lux (directional), used as given.
    direction : (3,) unit vector the light travels along (node's -Z), for spot and directional.
    range : metres, inf when unset. Cone angles in radians."""

    kind: str
    color: np.ndarray
    intensity: float
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    range: float = float("inf")
    inner_cone: float = 0.0
    outer_cone: float = float(np.pi / 4)
    name: str = ""


@dataclass
class Camera:
    """A perspective camera: eye, target, up (3,) and vertical field of view in degrees."""

    eye: np.ndarray
    target: np.ndarray
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))
    fov_y: float = 60.0
    name: str = ""


@dataclass
class Scene:
    """triangles : (T, 3, 3) float64 world positions, CCW = front.
    material_index : (T,) int32 into `materials`.
    uv_sets : list of (T, 3, 2) float32, one per glTF TEXCOORD_n (zeros where a primitive has none).
    environment : (3,) constant radiance of the sky seen where rays escape (zeros: black).
    environment_map : a renderer.environment.Environment (EXT_lights_image_based, or set in code),
    used instead of `environment` when set. source_dir : the scene file's folder (image names)."""

    triangles: np.ndarray
    material_index: np.ndarray
    materials: list[Material]
    lights: list[Light] = field(default_factory=list)
    uv_sets: list[np.ndarray] = field(default_factory=list)
    environment: np.ndarray = field(default_factory=lambda: np.zeros(3))
    cameras: list[Camera] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    source_hash: str = ""
    environment_map: Environment | None = None
    source_dir: str = ""

    def __post_init__(self) -> None:
        self.triangles = np.ascontiguousarray(self.triangles, dtype=np.float64).reshape(-1, 3, 3)
        self.material_index = np.ascontiguousarray(self.material_index, dtype=np.int32).reshape(-1)
        if len(self.material_index) != len(self.triangles):
            raise SceneError("material_index must have one entry per triangle")
        if not self.materials:
            self.materials = [Material()]
        if len(self.material_index) and (
            self.material_index.min() < 0 or self.material_index.max() >= len(self.materials)
        ):
            raise SceneError("material_index refers to a material that does not exist")
        if not np.isfinite(self.triangles).all():
            raise SceneError("triangle positions hold NaN or Inf")
        self.environment = np.asarray(self.environment, dtype=np.float64).reshape(3)

    @property
    def triangle_count(self) -> int:
        return int(len(self.triangles))

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) min and max corner; zeros for an empty scene."""
        if not len(self.triangles):
            return np.zeros((2, 3))
        pts = self.triangles.reshape(-1, 3)
        return np.stack([pts.min(axis=0), pts.max(axis=0)])

    @property
    def face_normals(self) -> np.ndarray:
        """(T, 3) unit geometric normals by winding (zero for degenerate triangles)."""
        t = self.triangles
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, length, out=np.zeros_like(n), where=length > 0)

    @property
    def triangle_areas(self) -> np.ndarray:
        t = self.triangles
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)

    def triangle_double_sided(self) -> np.ndarray:
        """(T,) bool: the triangle's material reflects and emits on both sides."""
        flags = np.array([m.double_sided for m in self.materials], dtype=bool)
        return flags[self.material_index]

    def content_hash(self) -> str:
        """SHA-256 over everything that changes a bake's result."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.triangles).data)   # buffers, as tobytes() without its copy
        h.update(self.material_index.tobytes())
        for m in self.materials:
            h.update(np.asarray(m.base_color, np.float64).tobytes())
            h.update(np.asarray(m.emissive, np.float64).tobytes())
            h.update(bytes([m.double_sided]))
            for tex in (m.base_color_texture, m.emissive_texture):
                if tex is not None:
                    h.update(np.ascontiguousarray(tex.image).data)
                    h.update(np.asarray(tex.uv_transform, np.float64).tobytes())
                    h.update(bytes([tex.texcoord]))
        for uv in self.uv_sets:
            h.update(np.ascontiguousarray(uv).data)
        for light in self.lights:
            h.update(repr((light.kind, list(light.color), light.intensity, list(light.position),
                           list(light.direction), light.range, light.inner_cone,
                           light.outer_cone)).encode())
        h.update(self.environment.tobytes())
        if self.environment_map is not None:
            h.update(self.environment_map.hash_bytes())
        return h.hexdigest()
