"""The scene packed into the preview's GPU buffers, in numpy (no GL here).

`pack_scene` turns a Scene into the arrays the G-buffer pass (shaders/preview_gbuffer.*) and
the lighting pass's shadow rays (shaders/preview_lighting.frag) read: per-vertex position and
transformed UVs, per-triangle face normal and material, material factors and texture
descriptors, one texel array of half floats for every texture (textures over 1024 x 1024 texels
box-filtered down: no mipmaps), the lights, and the scene's BVH. All positions are
relative to `origin` (the bounds' centre) to keep float32 precision far from the world origin."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..bvh import build_bvh
from ..materials import WRAP_CLAMP, WRAP_MIRROR, WRAP_REPEAT, transform_uv
from ..scene_types import Scene, Texture

MAX_TEXTURE_TEXELS = 1 << 20        # larger textures are box-filtered by 2 until they fit (1024 x 1024)
MAX_TOTAL_TEXELS = 1 << 24          # all textures together
_WRAP_CODE = {WRAP_REPEAT: 0, WRAP_CLAMP: 1, WRAP_MIRROR: 2}   # as preview_gbuffer.frag numbers them
_LIGHT_KIND = {"point": 0, "spot": 1, "directional": 2}


@dataclass
class SceneBuffers:
    """vertices (3T, 7) float32: position, base-colour UV, emissive UV; vertex_triangle (3T,) int32;
    triangles (T, 4) float32: face normal, material index; factors (M, 2, 4) float32: base colour
    + double_sided, emissive; descriptors (M, 2, 4) int32: (first texel or -1, width, height,
    wrap_s | wrap_t << 4) of the base-colour and emissive textures; texels (N,) uint32: RGBA half
    floats, two per word; lights (max(L, 1), 4, 4) float32 (preview_lighting.frag PunctualLight);
    bvh_nodes, bvh_tris, bvh_leaf_count: renderer/bvh.py's layout, relative to origin (3,)."""

    vertices: np.ndarray
    vertex_triangle: np.ndarray
    triangles: np.ndarray
    factors: np.ndarray
    descriptors: np.ndarray
    texels: np.ndarray
    lights: np.ndarray
    bvh_nodes: np.ndarray
    bvh_tris: np.ndarray
    bvh_leaf_count: int
    origin: np.ndarray


def halve_texture(img: np.ndarray) -> np.ndarray:
    """(H, W, C) -> (ceil(H / 2), ceil(W / 2), C): 2 x 2 box filter (odd edges replicated)."""
    if img.shape[0] % 2:
        img = np.concatenate([img, img[-1:]], axis=0)
    if img.shape[1] % 2:
        img = np.concatenate([img, img[:, -1:]], axis=1)
    h, w = img.shape[0] // 2, img.shape[1] // 2
    return img.reshape(h, 2, w, 2, -1).mean(axis=(1, 3))


class _TexelPacker:
    """Collects textures (each once, by identity) into one RGBA half-float texel array."""

    def __init__(self) -> None:
        self.offset: dict[int, int] = {}             # id(texture) -> first texel
        self.size: dict[int, tuple[int, int]] = {}
        self.chunks: list[np.ndarray] = []
        self.total = 0

    def descriptor(self, tex: Texture | None) -> list[int]:
        """(first texel or -1, width, height, wrap_s | wrap_t << 4) of the texel SSBO."""
        if tex is None:
            return [-1, 1, 1, 0]
        img = np.asarray(tex.image, np.float32)
        if img.ndim == 2:
            img = img[..., None]
        h, w = img.shape[:2]
        if h == 0 or w == 0:
            return [-1, 1, 1, 0]
        if id(tex) not in self.offset:
            rgba = np.ones((h, w, 4), np.float32)   # as materials.py: grey replicated, alpha 1
            ch = img.shape[2]
            if ch in (1, 2):
                rgba[..., :3] = img[..., :1]
                if ch == 2:
                    rgba[..., 3] = img[..., 1]
            else:
                rgba[..., :min(ch, 4)] = img[..., :min(ch, 4)]
            while rgba.shape[0] * rgba.shape[1] > MAX_TEXTURE_TEXELS:
                rgba = halve_texture(rgba)
            h, w = rgba.shape[:2]
            self.offset[id(tex)] = self.total
            self.size[id(tex)] = (w, h)
            self.chunks.append(rgba.astype(np.float16).reshape(-1, 4))
            self.total += h * w
        w, h = self.size[id(tex)]
        wrap = _WRAP_CODE.get(int(tex.wrap_s), 0) | (_WRAP_CODE.get(int(tex.wrap_t), 0) << 4)
        return [self.offset[id(tex)], int(w), int(h), wrap]

    def texels(self) -> np.ndarray:
        if self.total >= MAX_TOTAL_TEXELS:
            raise ValueError(f"textures hold {self.total} texels in all; the preview takes at most {MAX_TOTAL_TEXELS}")
        texels = np.concatenate(self.chunks) if self.chunks else np.zeros((1, 4), np.float16)
        return texels.view(np.uint32)


def pack_lights(scene: Scene, origin: np.ndarray | None = None) -> np.ndarray:
    """(max(L, 1), 4, 4) float32 PunctualLight records: position (relative to `origin`, None: the
    world origin) + kind, direction + range (-1: infinite), colour x intensity, (cos outer,
    1 / (cos inner - cos outer))."""
    lights = np.zeros((max(len(scene.lights), 1), 4, 4), np.float32)
    shift = np.zeros(3) if origin is None else np.asarray(origin, np.float64)
    for i, light in enumerate(scene.lights):
        lights[i, 0, :3] = np.asarray(light.position, np.float64) - shift
        lights[i, 0, 3] = _LIGHT_KIND[light.kind]
        lights[i, 1, :3] = light.direction
        lights[i, 1, 3] = light.range if math.isfinite(light.range) and light.range > 0 else -1.0
        lights[i, 2, :3] = np.asarray(light.color, float) * float(light.intensity)
        cos_outer, cos_inner = math.cos(light.outer_cone), math.cos(light.inner_cone)
        lights[i, 3, 0] = cos_outer
        lights[i, 3, 1] = 1.0 / max(cos_inner - cos_outer, 1e-4)
    return lights


def pack_scene(scene: Scene, origin: np.ndarray) -> SceneBuffers:
    """The preview's buffers of `scene`, every position relative to `origin` (3,) (the G-buffer's
    vertices, the BVH, the lights): float32 keeps ~6e-8 of the scene's size wherever it sits."""
    t_count = scene.triangle_count
    packer = _TexelPacker()
    factors = np.zeros((len(scene.materials), 2, 4), np.float32)
    descs = np.zeros((len(scene.materials), 2, 4), np.int32)
    uv_base = np.zeros((t_count, 3, 2), np.float32)
    uv_emissive = np.zeros((t_count, 3, 2), np.float32)
    for m, mat in enumerate(scene.materials):
        factors[m, 0, :3] = np.asarray(mat.base_color, float)
        factors[m, 0, 3] = 1.0 if mat.double_sided else 0.0
        factors[m, 1, :3] = np.asarray(mat.emissive, float)
        descs[m, 0] = packer.descriptor(mat.base_color_texture)
        descs[m, 1] = packer.descriptor(mat.emissive_texture)
        rows = np.nonzero(scene.material_index == m)[0]
        for tex, target in ((mat.base_color_texture, uv_base), (mat.emissive_texture, uv_emissive)):
            if tex is None or not len(rows) or tex.texcoord >= len(scene.uv_sets):
                continue
            uv = np.asarray(scene.uv_sets[tex.texcoord][rows], np.float64).reshape(-1, 2)
            with np.errstate(over="ignore", invalid="ignore"):
                mapped = np.nan_to_num(transform_uv(tex, uv), nan=0.0, posinf=0.0, neginf=0.0)
            target[rows] = np.clip(mapped, -1e6, 1e6).reshape(-1, 3, 2)
    texels = packer.texels()
    vertices = np.concatenate([(scene.triangles - origin).astype(np.float32), uv_base, uv_emissive], axis=2)
    triangles = np.zeros((t_count, 4), np.float32)
    triangles[:, :3] = scene.face_normals
    triangles[:, 3] = scene.material_index
    bvh = build_bvh(scene.triangles - origin)
    return SceneBuffers(vertices.astype(np.float32).reshape(-1, 7), np.repeat(np.arange(t_count, dtype=np.int32), 3),
                        triangles, factors, descs, texels, pack_lights(scene, origin), bvh.node_bounds,
                        bvh.leaf_triangles, bvh.leaf_count, origin)
