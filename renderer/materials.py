"""Material evaluation on the CPU: texture lookups, albedo and emission at surface points.

Conventions (glTF): UV (0, 0) is the top-left corner of the image, u grows to
the right and v downwards; texel (i, j) has its centre at ((i + 0.5) / W,
(j + 0.5) / H). Filtering is bilinear without mipmaps. Texture images are
linear already (the loader decoded sRGB colour textures).
"""

from __future__ import annotations

import numpy as np

from renderer.scene_types import Scene, Texture

WRAP_REPEAT, WRAP_CLAMP, WRAP_MIRROR = 10497, 33071, 33648


def _as_rgba(image: np.ndarray) -> np.ndarray:
    """(H, W), (H, W, 1..4) -> (H, W, 4) float32 (grey replicated, alpha 1 when absent)."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 2:
        img = img[..., None]
    channels = img.shape[2]
    if channels == 4:
        return img
    rgba = np.ones(img.shape[:2] + (4,), np.float32)
    if channels in (1, 2):
        rgba[..., :3] = img[..., :1]
        if channels == 2:
            rgba[..., 3] = img[..., 1]
    else:
        rgba[..., :3] = img[..., :3]
    return rgba


def _wrap(index: np.ndarray, size: int, mode: int) -> np.ndarray:
    """Integer-valued float texel indices -> valid indices in [0, size) for a glTF wrap mode."""
    if mode == WRAP_CLAMP:
        wrapped = np.clip(index, 0, size - 1)
    elif mode == WRAP_MIRROR:
        m = np.mod(index, 2 * size)
        wrapped = np.where(m < size, m, 2 * size - 1 - m)
    else:
        wrapped = np.mod(index, size)
    return wrapped.astype(np.intp)


def transform_uv(tex: Texture, uv: np.ndarray) -> np.ndarray:
    """(N, 2) UVs -> (N, 2) float64 after the texture's KHR_texture_transform matrix."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    m = np.asarray(tex.uv_transform, dtype=np.float64)
    return uv @ m[:2, :2].T + m[:2, 2]


def sample_texture(tex: Texture, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of `tex` at (N, 2) glTF UVs -> (N, 4) float32 RGBA.

    The texture's uv_transform is applied first, then its wrap modes per axis.
    Non-finite UVs read the texel at (0, 0)."""
    img = _as_rgba(tex.image)
    height, width = img.shape[:2]
    uv = np.nan_to_num(np.asarray(uv, dtype=np.float64).reshape(-1, 2), nan=0.0, posinf=0.0, neginf=0.0)
    if height == 0 or width == 0 or not len(uv):
        return np.zeros((len(uv), 4), np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # absurd transforms are sanitised below
        uv = np.nan_to_num(transform_uv(tex, uv), nan=0.0, posinf=0.0, neginf=0.0)
    uv = np.clip(uv, -1e12, 1e12)  # beyond this float64 has no sub-texel precision anyway
    x = uv[:, 0] * width - 0.5
    y = uv[:, 1] * height - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx = (x - x0)[:, None].astype(np.float32)
    fy = (y - y0)[:, None].astype(np.float32)
    ix0, ix1 = _wrap(x0, width, tex.wrap_s), _wrap(x0 + 1, width, tex.wrap_s)
    iy0, iy1 = _wrap(y0, height, tex.wrap_t), _wrap(y0 + 1, height, tex.wrap_t)
    top = img[iy0, ix0] * (1 - fx) + img[iy0, ix1] * fx
    bottom = img[iy1, ix0] * (1 - fx) + img[iy1, ix1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def interpolate_uv(scene: Scene, texcoord: int, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(N,) triangle ids and (N, 3) barycentrics -> (N, 2) UVs of set `texcoord` (zeros if absent)."""
    if texcoord >= len(scene.uv_sets):
        return np.zeros((len(tri), 2))
    corners = np.asarray(scene.uv_sets[texcoord][tri], dtype=np.float64)  # (N, 3, 2)
    return np.einsum("nk,nkc->nc", bary, corners)


def _surface_term(scene: Scene, tri, bary, factor_of, texture_of) -> np.ndarray:
    """factor x texture RGB at (N,) triangles / (N, 3) barycentrics, grouped by material -> (N, 3)."""
    tri = np.asarray(tri, dtype=np.intp).reshape(-1)
    bary = np.asarray(bary, dtype=np.float64).reshape(-1, 3)
    if len(bary) != len(tri):
        raise ValueError("tri and bary must have the same length")
    out = np.zeros((len(tri), 3))
    if not len(tri):
        return out
    mats = scene.material_index[tri]
    order = np.argsort(mats, kind="stable")
    unique, starts = np.unique(mats[order], return_index=True)
    for m, rows in zip(unique, np.split(order, starts[1:]), strict=True):
        material = scene.materials[m]
        value = np.broadcast_to(np.asarray(factor_of(material), np.float64).reshape(3), (len(rows), 3)).copy()
        tex = texture_of(material)
        if tex is not None:
            uv = interpolate_uv(scene, tex.texcoord, tri[rows], bary[rows])
            value *= sample_texture(tex, uv)[:, :3]
        out[rows] = value
    return out


def surface_albedo(scene: Scene, tri, bary) -> np.ndarray:
    """(N,) triangle ids, (N, 3) barycentrics -> (N, 3) float64 linear Lambert albedo in [0, 1]:
    baseColorFactor x baseColorTexture RGB."""
    albedo = _surface_term(scene, tri, bary, lambda m: m.base_color, lambda m: m.base_color_texture)
    return np.clip(albedo, 0.0, 1.0)


def surface_emission(scene: Scene, tri, bary) -> np.ndarray:
    """(N,) triangle ids, (N, 3) barycentrics -> (N, 3) float64 emitted radiance:
    emissiveFactor (already x KHR_materials_emissive_strength) x emissiveTexture RGB."""
    emission = _surface_term(scene, tri, bary, lambda m: m.emissive, lambda m: m.emissive_texture)
    return np.maximum(emission, 0.0)
