"""Exact SH of emitters seen from probes (DESIGN step 3: sharp emitters apart).

Rasterised cube texels alias sharp emitter edges (CALIBRATION.md: ~9% at 64^2), so the
capture shows analytic emitters without their mean emission and this module adds, per
probe, the SH integral of each emitter triangle (renderer.sh.triangle_sh: exact in every
band, from the solid angle and the first and second moments) times its mean radiance, times its visible
fraction from shadow rays. Punctual lights' direct light (a delta in direction) is added
only when `include_punctual_direct` is set.
"""

from __future__ import annotations

import numpy as np

from .cancel import checkpoint
from .raycast import RayCaster
from .sh import sh_basis, triangle_sh
from .sh_gradient import triangle_sh_gradient
from .transport import EmitterSet, emitter_visibility, punctual_irradiance

PAIR_CHUNK_RAYS = 1 << 19   # (probe, emitter) pairs x shadow samples traced at once


def probe_emitter_sh(positions: np.ndarray, emitters: EmitterSet, caster: RayCaster, samples: int,
                     seed: int, eps: float, gradient: np.ndarray | None = None) -> np.ndarray:
    """positions : (P, 3) local frame -> (P, 9, 3) radiance SH of the analytic emitters; with
    `gradient` (P, 3, 9, 3) their SH gradient d/dx (renderer/sh_gradient.py: the visible fraction
    held fixed) is added into it from the same shadow rays."""
    out = np.zeros((len(positions), 9, 3))
    for j in range(emitters.count):
        tri = emitters.triangles[j]
        n_e = np.cross(tri[1] - tri[0], tri[2] - tri[0])
        side = (positions - tri[0]) @ n_e
        facing = np.abs(side) > 0 if emitters.double_sided[j] else side > 0
        facing_rows = np.nonzero(facing)[0]
        step = max(1, PAIR_CHUNK_RAYS // samples)   # pairs x samples at once: bounded memory
        for start in range(0, len(facing_rows), step):
            checkpoint()
            rows = facing_rows[start:start + step]
            vis = emitter_visibility(caster, positions, None, emitters, rows, np.full(len(rows), j),
                                     samples, seed, eps)
            lit = vis > 0
            rows, vis = rows[lit], vis[lit]
            coeffs = triangle_sh(tri[None] - positions[rows, None, :])          # (n, 9)
            out[rows] += (coeffs * vis[:, None])[:, :, None] * emitters.radiance[j][None, None, :]
            if gradient is not None:
                g = triangle_sh_gradient(tri[None] - positions[rows, None, :])      # (n, 3, 9)
                gradient[rows] += (g * vis[:, None, None])[..., None] * emitters.radiance[j][None, None, None, :]
    return out


def emitter_sh_gradient(positions: np.ndarray, emitters: EmitterSet, caster: RayCaster, samples: int,
                        seed: int, eps: float) -> np.ndarray:
    """positions (P, 3) local frame -> (P, 3, 9, 3) the analytic emitters' SH gradient alone (a
    relight that reuses the emitters' SH): probe_emitter_sh's shadow rays again."""
    out = np.zeros((len(positions), 3, 9, 3))
    probe_emitter_sh(positions, emitters, caster, samples, seed, eps, gradient=out)
    return out


def probe_punctual_sh(positions: np.ndarray, lights, origin: np.ndarray, caster: RayCaster,
                      eps: float) -> np.ndarray:
    """(P, 9, 3) SH of punctual lights' direct light as deltas towards each light."""
    out = np.zeros((len(positions), 9, 3))
    for light in lights:
        if light.kind == "directional":
            direction = np.broadcast_to(-np.asarray(light.direction, float), positions.shape)
        else:
            delta = (np.asarray(light.position, float) - origin) - positions
            direction = delta / np.maximum(np.linalg.norm(delta, axis=1, keepdims=True), 1e-30)
        irradiance = punctual_irradiance(positions, None, [light], origin, caster, eps)   # (P, 3)
        out += sh_basis(direction)[:, :, None] * irradiance[:, None, :]
    return out
