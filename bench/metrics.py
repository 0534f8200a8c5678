"""Error metrics of DESIGN.md ("What accurate means here"), pure numpy, float64.

All take SH arrays of shape (P, 9, C): P probes, 9 radiance coefficients in DESIGN.md's
basis and order, C colour channels (3). Because the basis is orthonormal, the norm of a
coefficient difference is the L2 norm of the radiance difference over the sphere.
"""

from __future__ import annotations

import numpy as np

from bench.sh import fibonacci_sphere, sh_irradiance

IRR_NORMALS = 64


def _as64(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def sh_rel_err(sh: np.ndarray, sh_ref: np.ndarray) -> float:
    """||L_sh - L_ref|| / ||L_ref|| over all probes, coefficients and channels."""
    sh, sh_ref = _as64(sh), _as64(sh_ref)
    return float(np.linalg.norm(sh - sh_ref) / np.linalg.norm(sh_ref))


PROBE_NORM_FLOOR = 0.01


def per_probe_err(sh: np.ndarray, sh_ref: np.ndarray) -> np.ndarray:
    """(P,) relative SH error of each probe: ||L_p - L_ref,p|| / max(||L_ref,p||, f * mean_p
    ||L_ref,p||), f = PROBE_NORM_FLOOR (1%): a probe that is black in the reference (inside
    geometry) but lit in ours gives a large finite number instead of inf; 0 if all are black."""
    sh, sh_ref = _as64(sh), _as64(sh_ref)
    num = np.linalg.norm((sh - sh_ref).reshape(len(sh), -1), axis=1)
    den = np.linalg.norm(sh_ref.reshape(len(sh_ref), -1), axis=1)
    den = np.maximum(den, PROBE_NORM_FLOOR * den.mean())
    return np.divide(num, den, out=np.zeros_like(num), where=den > 0)


def max_probe_err(sh: np.ndarray, sh_ref: np.ndarray) -> float:
    """The largest per-probe relative SH error (see `per_probe_err`)."""
    return float(per_probe_err(sh, sh_ref).max())


def irr_rel_rms(sh: np.ndarray, sh_ref: np.ndarray, n_normals: int = IRR_NORMALS) -> float:
    """RMS over probes, 64 Fibonacci normals and channels of (E(n) - E_ref(n)) / mean(E_ref),
    both irradiances from SH (band-limited); mean(E_ref) is one scalar over probes, normals
    and channels (a per-channel mean would blow up on a nearly black channel)."""
    normals = fibonacci_sphere(n_normals)
    e = sh_irradiance(sh, normals)
    e_ref = sh_irradiance(sh_ref, normals)
    return float(np.sqrt(np.mean((e - e_ref) ** 2)) / np.mean(e_ref))


def irr_true_rms(sh: np.ndarray, e_true: np.ndarray, normals: np.ndarray) -> float:
    """RMS of (E_sh(n) - E_true(n)) / mean(E_true) against path-traced irradiance.

    sh : (P, 9, C); e_true : (P, K, C) irradiance at `normals` (K, 3) or (P, K, 3)."""
    e = sh_irradiance(sh, normals)
    e_true = _as64(e_true)
    return float(np.sqrt(np.mean((e - e_true) ** 2)) / np.mean(e_true))
