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
from .transport import EmitterSet, emitter_visibility, punctual_irradiance

PAIR_CHUNK_RAYS = 1 << 19   # (probe, emitter) pairs x shadow samples traced at once
GRADIENT_STEP = 1e-3        # m: emitter_sh_gradient's central-difference step


def probe_emitter_sh(positions: np.ndarray, emitters: EmitterSet, caster: RayCaster, samples: int,
                     seed: int, eps: float) -> np.ndarray:
    """positions : (P, 3) local frame -> (P, 9, 3) radiance SH of the analytic emitters."""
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
    return out


def emitter_sh_gradient(positions: np.ndarray, emitters: EmitterSet, caster: RayCaster, samples: int,
                        seed: int, eps: float, step: float | None = None) -> np.ndarray:
    """positions (P, 3) local frame -> (P, 3, 9, 3) d/dx of probe_emitter_sh by central differences
    at +-step with the same seed (the same shadow-ray pattern: a penumbra's gradient is kept);
    6 calls of probe_emitter_sh (renderer/sh_gradient.py; bench/sh_gradients.py measured it against
    holding the visible fraction fixed: Cornell 8x6x8 receivers 4.4% against 4.6%)."""
    out = np.zeros((len(positions), 3, 9, 3))
    if not emitters.count or not len(positions):
        return out
    step = GRADIENT_STEP if step is None else step
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = step
        out[:, axis] = (probe_emitter_sh(positions + e, emitters, caster, samples, seed, eps)
                        - probe_emitter_sh(positions - e, emitters, caster, samples, seed, eps)) / (2 * step)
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
