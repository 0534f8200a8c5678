"""Translational SH gradients of the probes: dSH/dx (N, 3, 9, 3) = probe, axis, coefficient, rgb.

The sampling pass extrapolates each probe's irradiance towards the receiver with it (hermite-damped
and ratio-clamped, renderer/sampling.py and shaders/include/probe_sampling.glsl). Two parts:

- the capture's texels (Annen et al. 2004, "Spherical harmonic gradients for mid-range
  illumination"): every cube texel's radiance L, direction w, hit distance r and the hit's normal
  n facing the probe (cos = -n.w), the seen surfaces held fixed:
  d c_k / dp = sum L dOmega [2 Y_k w - (I - w w^T) grad Y_k + Y_k (I - w w^T) n / cos] / r;
  texels that see nothing (sky) add nothing;
- the analytic emitters (renderer/emitters.py emitter_sh_gradient): central differences of their
  SH (exact triangle SH times shadow rays) at +-1 mm with the same seed.

Sky (`probe_sky_sh`) and punctual lights' direct SH (`include_punctual_direct`) get no gradient.
Measured in bench/sh_gradients.py (it bakes with these gradients and samples with renderer.sampling).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .cancel import checkpoint
from .parallel import map_rows
from .sampling import GRADIENT_CLAMP
from .sh import cube_directions, sh_basis, texel_solid_angles

COS_MIN = 1e-3          # the 1/cos term's floor at grazing texels (a silhouette's side; a plane's sum stays exact)
GRADIENT_PARTS = ("capture texels (Annen 2004)", "analytic emitters")
PROBE_CHUNK = 16        # probes per matrix product (bounded memory: chunk x 27 x 6 R^2 float64)


def sh_gradient_convention(stored: bool) -> dict | None:
    """The manifest's record of probes.npz v{i}_sh_gradient (None: the bake stored none)."""
    if not stored:
        return None
    return {"array": "probes.npz v{i}_sh_gradient (N, 3, 9, 3) float32: d(radiance SH)/d(world x, y, z) per "
                     "probe, [probe, axis, coefficient, rgb], in 1/m; dilated like v{i}_sh",
            "parts": list(GRADIENT_PARTS), "missing": "sky (probe_sky_sh) and punctual direct SH: no gradient",
            "sampling": "E_i = clamp(max(0, Y(n).W(SH_i + G_i.d_i)), E0_i / c, E0_i c), d_i = (x - p_i) x the "
                        "probe's trilinear weight, E0_i = max(0, Y(n).W SH_i), c = clamp_ratio",
            "clamp_ratio": GRADIENT_CLAMP}


@lru_cache(maxsize=4)
def texel_terms(resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per cube texel (T = 6 R^2, CubeAtlas.read_cubes' order): directions w (T, 3), Y(w) dOmega
    (T, 9) and the direction-only part [2 Y w - (I - w w^T) grad Y] dOmega as (T, 27) [axis, coeff]."""
    w = cube_directions(resolution).reshape(-1, 3)
    y = sh_basis(w)
    eps = 1e-5   # the basis is a quadratic polynomial: central differences are exact up to rounding
    grad = np.stack([(sh_basis(w + eps * e) - sh_basis(w - eps * e)) / (2 * eps) for e in np.eye(3)], axis=1)
    tangential = grad - w[:, :, None] * np.einsum("tj,tjk->tk", w, grad)[:, None, :]
    solid = np.broadcast_to(texel_solid_angles(resolution)[None], (6, resolution, resolution)).reshape(-1)
    part = (2.0 * w[:, :, None] * y[:, None, :] - tangential) * solid[:, None, None]
    return w, y * solid[:, None], np.ascontiguousarray(part.reshape(-1, 27))


def texel_gradients(color: np.ndarray, code: np.ndarray, face_normals: np.ndarray) -> np.ndarray:
    """color (B, T, 4) texel radiance rgb and radial hit distance (< 0 or 0: a miss), code (B, T)
    the hit's triangle (-2 - triangle: its back face, -1: a miss), face_normals (F, 3) ->
    (B, 3, 9, 3) the capture gradient (module note), T = 6 R^2 in read_cubes' order."""
    b_count, t_count = code.shape
    resolution = int(round(np.sqrt(t_count / 6)))
    if 6 * resolution * resolution != t_count or color.shape != (b_count, t_count, 4):
        raise ValueError(f"texel arrays {color.shape}, {code.shape} are not (B, 6 R^2, 4), (B, 6 R^2)")
    # float32 products (the stored gradient is float32; sums over 6 R^2 texels keep ~1e-5 relative)
    w, y, direction_part = (a.astype(np.float32) for a in texel_terms(resolution))
    out = np.zeros((b_count, 3, 9, 3))
    fn_all = np.asarray(face_normals, np.float32)

    def chunks(part: slice) -> None:   # chunks of probes alone: ranges of them in parallel (renderer/parallel.py)
        for i in range(part.start, part.stop):
            checkpoint()
            _chunk_gradient(slice(i * PROBE_CHUNK, min((i + 1) * PROBE_CHUNK, b_count)), color, code, fn_all, w, y,
                            direction_part, out)

    map_rows(chunks, -(-b_count // PROBE_CHUNK), 1)   # the same chunks whatever the split: the same products
    return out


def _chunk_gradient(sl: slice, color: np.ndarray, code: np.ndarray, fn_all: np.ndarray, w: np.ndarray,
                    y: np.ndarray, direction_part: np.ndarray, out: np.ndarray) -> None:
    """`texel_gradients` of the probes sl into out[sl]."""
    t_count = code.shape[1]
    c = np.asarray(color[sl], np.float32)
    k = code[sl]
    radiance, r = c[..., :3], c[..., 3]
    hit = (r > 0) & (k != -1) & np.isfinite(r)
    if not hit.any():
        return
    fn = fn_all[np.clip(np.where(k >= 0, k, -2 - k), 0, len(fn_all) - 1)]
    side = np.einsum("btj,tj->bt", fn, w)
    n_dot_w = -np.abs(side)                                                  # n = -sign(side) fn faces the probe
    n = fn * np.where(side > 0, np.float32(-1.0), np.float32(1.0))[..., None]
    cos = np.maximum(-n_dot_w, np.float32(COS_MIN))
    tangent = n - w[None] * n_dot_w[..., None]                               # (b, T, 3)
    scale = np.where(hit, np.float32(1.0) / np.where(hit, r, np.float32(1.0)), np.float32(0.0))  # (b, T)
    lr = np.where(hit[..., None], radiance, np.float32(0.0)) * scale[..., None]   # (b, T, 3) L / r
    nb = len(k)
    first = (lr.transpose(0, 2, 1).reshape(nb * 3, -1) @ direction_part).reshape(nb, 3, 3, 9)  # b c j k
    weighted = (lr / cos[..., None])[:, :, :, None] * tangent[:, :, None, :]  # (b, T, c, j)
    second = (weighted.reshape(nb, t_count, 9).transpose(0, 2, 1) @ y).reshape(nb, 3, 3, 9)   # b c j k
    out[sl] = (first + second).transpose(0, 2, 3, 1)


def atlas_gradients(atlas, count: int, face_normals: np.ndarray) -> np.ndarray:
    """(count, 3, 9, 3) the capture gradient of a CubeAtlas's first `count` probes (radiance and
    distance in its colour target, the hit code in aux's alpha), face_normals (F, 3)."""
    if count == 0:
        return np.zeros((0, 3, 9, 3))
    color = atlas.read_cubes(count).reshape(count, -1, 4)
    code = np.rint(atlas.read_cubes(count, atlas.aux).reshape(count, -1, 4)[..., 3]).astype(np.int64)
    return texel_gradients(color, code, face_normals)
