"""Real orthonormal L2 spherical harmonics in DESIGN.md's basis and order, in float64.

Order (l,m): (0,0) (1,-1) (1,0) (1,1) (2,-2) (2,-1) (2,0) (2,1) (2,2), with Y1-1 ~ y,
Y10 ~ z, Y11 ~ x on the world direction (x, y, z). Written here on purpose (not imported
from `renderer`) so that the benchmark's reference shares no code with the baker.
"""

from __future__ import annotations

import numpy as np

# Lambertian convolution per band: E(n) = sum_lm A_l L_lm Y_lm(n).
BAND_OF_COEFF = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
A_BAND = np.array([np.pi, 2.0 * np.pi / 3.0, np.pi / 4.0])

_C0 = 0.5 * np.sqrt(1.0 / np.pi)            # 0.282095
_C1 = np.sqrt(3.0 / (4.0 * np.pi))          # 0.488603
_C2 = 0.5 * np.sqrt(15.0 / np.pi)           # 1.092548
_C20 = 0.25 * np.sqrt(5.0 / np.pi)          # 0.315392
_C22 = 0.25 * np.sqrt(15.0 / np.pi)         # 0.546274


def sh_basis(d: np.ndarray) -> np.ndarray:
    """d : (..., 3) unit directions -> (..., 9) float64 basis values Y_lm(d)."""
    d = np.asarray(d, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([
        np.full_like(x, _C0),
        _C1 * y, _C1 * z, _C1 * x,
        _C2 * x * y, _C2 * y * z, _C20 * (3.0 * z * z - 1.0), _C2 * x * z, _C22 * (x * x - y * y),
    ], axis=-1)


def sh_basis_rows(d: np.ndarray) -> np.ndarray:
    """d : (3, B) unit directions, one row per axis -> (9, B) float64 basis values
    (the layout the reference's projection wants: one contiguous row per coefficient)."""
    x, y, z = (np.asarray(r, dtype=np.float64) for r in d)
    out = np.empty((9, x.size))
    out[0] = _C0
    np.multiply(y, _C1, out=out[1])
    np.multiply(z, _C1, out=out[2])
    np.multiply(x, _C1, out=out[3])
    np.multiply(x * y, _C2, out=out[4])
    np.multiply(y * z, _C2, out=out[5])
    np.multiply(z * z, 3.0 * _C20, out=out[6])
    out[6] -= _C20
    np.multiply(x * z, _C2, out=out[7])
    np.multiply(x * x - y * y, _C22, out=out[8])
    return out


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) float64 unit vectors on a spherical Fibonacci lattice (deterministic)."""
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def sh_irradiance(sh: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Irradiance from radiance SH.

    sh : (P, 9, C) radiance coefficients; normals : (K, 3) shared or (P, K, 3) per probe.
    Returns (P, K, C) float64: E(n) = sum_lm A_l L_lm Y_lm(n)."""
    sh = np.asarray(sh, dtype=np.float64)
    conv = sh * A_BAND[BAND_OF_COEFF][None, :, None]
    y = sh_basis(normals)
    if y.ndim == 2:
        return np.einsum("kc,pcj->pkj", y, conv)
    return np.einsum("pkc,pcj->pkj", y, conv)
