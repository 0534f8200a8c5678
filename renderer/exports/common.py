"""What every export needs: the windowed SH engines should see, the cell-centred box of a
volume (three.js and Bevy put each probe at the centre of a cell), and the plain trilinear
irradiance that an engine's own sampler computes (the reference the consumer checks use)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..sampling import BakeData, VolumeData, load_bake
from ..sh import LAMBERT, laplacian_window, sh_basis


@dataclass
class ExportResult:
    """files : written paths (relative to the export folder); skipped : (volume index, reason)."""

    format: str
    files: list[str]
    skipped: list[dict] = field(default_factory=list)
    notes: dict = field(default_factory=dict)


def load_export_input(bake_dir: Path) -> BakeData:
    if not (bake_dir / "manifest.json").is_file() or not (bake_dir / "probes.npz").is_file():
        raise ValueError(f"{bake_dir} is not a bake output folder (manifest.json and probes.npz needed)")
    return load_bake(bake_dir)


def engine_sh(vol: VolumeData) -> np.ndarray:
    """(N, 9, 3) float64 radiance SH as our sampler uses them: the deringing window applied."""
    sh = np.asarray(vol.sh, np.float64)
    if vol.sh_window is not None:
        sh = sh * laplacian_window(vol.sh_window)[:, :, None]
    return sh


def is_axis_aligned(vol: VolumeData, tol: float = 1e-6) -> bool:
    return bool(np.abs(np.asarray(vol.rotation) - np.eye(3)).max() < tol)


def cell_centred_half_extents(vol: VolumeData) -> np.ndarray:
    """(3,) half size of the box whose n cells per axis have the probes at their centres:
    the lattice (n - 1 cells corner to corner) grown by half a cell on each side."""
    res = np.asarray(vol.resolution, np.float64)
    return np.asarray(vol.half_extents, np.float64) * res / np.maximum(res - 1.0, 1.0)


def lattice_sh(vol: VolumeData, sh: np.ndarray) -> np.ndarray:
    """(N, 9, 3) probe-ordered (x fastest) -> (nz, ny, nx, 9, 3)."""
    nx, ny, nz = (int(v) for v in vol.resolution)
    return np.asarray(sh).reshape(nz, ny, nx, *np.asarray(sh).shape[1:])


def trilinear_irradiance(vol: VolumeData, points: np.ndarray, normals: np.ndarray,
                         sh: np.ndarray | None = None) -> np.ndarray:
    """Plain trilinear irradiance (N, 3) float64 at world points (N, 3) with unit normals:
    the 8 lattice probes around the point (clamped to the lattice), trilinear weights only (no
    backface, visibility or confidence weights), E = sum A_l L_lm Y_lm(n), clamped at 0. This is
    what an engine's hardware-filtered probe texture computes; `sample_volume_irradiance` is the
    same lattice walk with our weights on top."""
    sh = engine_sh(vol) if sh is None else np.asarray(sh, np.float64)
    pos = np.asarray(points, np.float64).reshape(-1, 3)
    res = np.asarray(vol.resolution, np.int64)
    g = np.clip((vol.to_local(pos) + vol.half_extents) / vol.cell_size, 0, res - 1)
    base = np.clip(np.floor(g).astype(np.int64), 0, res - 2)
    alpha = g - base
    y_n = sh_basis(np.asarray(normals, np.float64).reshape(-1, 3)) * LAMBERT
    total = np.zeros((len(pos), 3))
    for i in range(8):
        off = np.array([i & 1, (i >> 1) & 1, (i >> 2) & 1])
        idx = base + off
        tri = np.prod(np.where(off == 1, alpha, 1.0 - alpha), axis=1)
        probe = idx[:, 0] + res[0] * (idx[:, 1] + res[1] * idx[:, 2])
        total += tri[:, None] * np.einsum("nk,nkc->nc", y_n, sh[probe])
    return np.maximum(total, 0.0)
