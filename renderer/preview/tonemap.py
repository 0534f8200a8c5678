"""Tonemapping on the CPU: auto exposure (log-average luminance), Stephen Hill's ACES fit, the
sRGB transfer function. Arrays are (..., 3) linear RGB unless stated."""

from __future__ import annotations

import numpy as np

TONEMAP = "aces_fitted"   # Stephen Hill's fit of the ACES RRT + sRGB ODT
KEY_VALUE = 0.18
AUTO_EXPOSURE_RANGE = (1e-6, 1e4)   # auto exposure is clamped: a black scene is not amplified into noise

_ACES_IN = np.array([[0.59719, 0.35458, 0.04823], [0.07600, 0.90834, 0.01566], [0.02840, 0.13383, 0.83777]])
_ACES_OUT = np.array([[1.60475, -0.53108, -0.07367], [-0.10208, 1.10813, -0.00605], [-0.00327, -0.07276, 1.07602]])


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance of (..., 3) linear RGB."""
    return rgb @ np.array([0.2126, 0.7152, 0.0722])


def auto_exposure(hdr: np.ndarray, mask: np.ndarray | None = None, key: float = KEY_VALUE) -> float:
    """key / log-average luminance (Reinhard et al. 2002) of (H, W, 3) linear radiance over `mask`
    (the surface pixels; all pixels when the mask is empty), clamped to AUTO_EXPOSURE_RANGE.
    1.0 for a black image."""
    lum = luminance(np.asarray(hdr, np.float64).reshape(-1, 3))
    if mask is not None and np.asarray(mask).any():
        lum = lum[np.asarray(mask).reshape(-1)]
    lum = lum[np.isfinite(lum)]
    if not len(lum) or lum.max() <= 0:
        return 1.0
    delta = 1e-6 * float(lum.max())
    average = float(np.exp(np.mean(np.log(delta + np.maximum(lum, 0.0)))))
    return float(np.clip(key / average, *AUTO_EXPOSURE_RANGE))


def aces_fitted(rgb: np.ndarray) -> np.ndarray:
    """Stephen Hill's ACES fit (BakingLab, MIT): linear sRGB (..., 3) -> display-linear [0, 1]."""
    v = np.asarray(rgb, np.float64) @ _ACES_IN.T
    a = v * (v + 0.0245786) - 0.000090537
    b = v * (0.983729 * v + 0.4329510) + 0.238081
    return np.clip((a / b) @ _ACES_OUT.T, 0.0, 1.0)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Display-linear [0, 1] (...) -> sRGB-encoded [0, 1] (...) float64 (values clipped first)."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def tonemap(hdr: np.ndarray, exposure: float) -> np.ndarray:
    """(H, W, 3) linear radiance -> (H, W, 3) uint8 sRGB: exposure, ACES fitted, sRGB encode."""
    display = linear_to_srgb(aces_fitted(np.nan_to_num(hdr, nan=0.0, posinf=1e6) * exposure))
    return np.round(display * 255.0).astype(np.uint8)

