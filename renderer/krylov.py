"""GMRES for the bounce equation X = S + albedo * (T X): the relight's solve (issue 12).

Design note: a full bake iterates Jacobi bounces (`transport.solve_bounces`, ~20-40 CSR matvecs
at tolerance 1e-4) and adds a geometric tail; its outputs stay as they were. A relight has the
same gather matrix and a new source, and solves (I - diag(albedo) T) X = S by restarted GMRES
over the three colour channels at once (one Krylov vector of M x 3 values; each operator
application is one `transfer_matvec`), about half the matvecs. The stopping rule keeps the
tolerance's meaning: the largest relative change one more bounce would make, max_i |r_i| /
max(|X_i|, floor) with r = S + albedo T X - X (exactly the next Jacobi delta), found from the
Arnoldi relation (r = V (beta e1 - H y), exact but for the float32 products' rounding, ~1e-7 of
X) and checked on the true residual (one extra matvec) before it stops only when that found it
within SETTLED of the tolerance; the relight passes the bake's tolerance, at most
`RELIGHT_TOLERANCE_MAX` (`relight_tolerance`). Arnoldi runs on albedo T, whose Krylov space is
that of I - albedo T (H = [I; 0] - its H), with a second Gram-Schmidt pass only where the first
cancelled most of the new vector (DGKS). `x0` warm-starts from an earlier solution (measured: it
saves 1-2 matvecs of 12-21 after a moved light, so the relight does not keep one).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .cancel import checkpoint
from .transport import transfer_matvec

RESTART = 30   # Krylov vectors kept before a restart (M x 3 float64 each: 30 x 24 MB at a million points)
# Jacobi's geometric tail leaves an error ~1e-2 of its tolerance (bench scenes at 1e-4: 7e-7 cornell_room,
# 7e-8 godot_occlusion_room), GMRES stops without one at ~its tolerance. Measured on the bench scenes
# (bench.relight, default preset, probe SH of the relight against the full bake, per probe at most):
# a tenth of the tolerance 14 / 9 / 23 matvecs (cornell_room / bevy_pccm_room / godot_occlusion_room),
# 1.4e-6 / 5.9e-8 / 1.0e-6; the tolerance itself 12 / 8 / 21 matvecs, 6.9e-6 / 4.3e-7 / 9.3e-7; ten
# times it 10 / 7 / 17, 9.6e-5 / 3.6e-6 / 2.4e-6 (the 1e-4 of issue 12's "equal" gone on cornell_room).
# The relight solves to the bake's tolerance, at most 1e-4 (draft's 1e-3 would leave the relight
# 1e-4-equal to its full bake no more)
RELIGHT_TOLERANCE_MAX = 1e-4
REORTHOGONALISE = 0.5 ** 0.5   # Gram-Schmidt runs a second pass when it left less than this of |w|
SETTLED = 0.5                  # an Arnoldi residual under this x the tolerance stops without the explicit check


def relight_tolerance(bounce_tolerance: float) -> float:
    """The relight's GMRES tolerance for a bake's `bounce_tolerance` (see RELIGHT_TOLERANCE_MAX)."""
    return min(float(bounce_tolerance), RELIGHT_TOLERANCE_MAX)


def _rows_dot(rows: np.ndarray, w: np.ndarray) -> np.ndarray:
    """rows (k, n) . w (n,) -> (k,), in numpy's own single-threaded loops: BLAS gemv's threads
    stall beside Embree's and llvmpipe's in a bake (measured 5 ms a product there, 0.3 ms alone)."""
    return np.einsum("ij,j->i", rows, w)


def _norm(v: np.ndarray) -> float:
    """The 2-norm, single-threaded as `_rows_dot` (np.linalg.norm calls BLAS dot)."""
    flat = v.ravel()
    return float(np.sqrt(np.einsum("i,i->", flat, flat)))


def _combine(coef: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """sum_i coef[i] rows[i] (n,), single-threaded as `_rows_dot`."""
    return np.einsum("i,ij->j", coef, rows)


def solve_bounces_gmres(source: np.ndarray, albedo: np.ndarray, transfer: sp.csr_matrix, tolerance: float,
                        max_matvecs: int, x0: np.ndarray | None = None,
                        restart: int = RESTART) -> tuple[np.ndarray, dict]:
    """source, albedo (M, 3), transfer (M, M) CSR -> X (M, 3) with the largest relative change of
    one more bounce below `tolerance` (or `max_matvecs` spent), and stats: bounces (= matvecs,
    the Jacobi solve's unit of cost), last_relative_change, converged, restarts, warm_start."""
    vector_dtype = np.float32 if transfer.dtype == np.float32 else np.float64
    shape = source.shape
    b = np.asarray(source, np.float64)
    floor = 1e-3 * max(float(np.abs(b).mean()), 1e-300) if b.size else 1.0
    matvecs = 0

    def bounce(v: np.ndarray) -> np.ndarray:   # albedo T v, v (M, 3)
        nonlocal matvecs
        matvecs += 1
        return albedo * transfer_matvec(transfer, v.astype(vector_dtype))

    def apply(v: np.ndarray) -> np.ndarray:   # (I - albedo T) v
        return v - bounce(v)

    def change(x: np.ndarray, r: np.ndarray) -> float:
        return float((np.abs(r) / np.maximum(np.abs(x), floor)).max()) if r.size else 0.0

    x = b.copy() if x0 is None else np.asarray(x0, np.float64).copy()
    n = b.size
    rel, restarts = 0.0, 0
    settled = False   # the last cycle's Arnoldi residual was well under the tolerance
    while True:
        checkpoint()
        r = b - apply(x)
        rel = change(x, r)
        beta = float(_norm(r))
        if rel < tolerance or beta == 0.0 or matvecs >= max_matvecs:
            break
        restarts += 1
        m = max(1, min(restart, max_matvecs - matvecs))
        basis = np.empty((m + 1, n))      # Krylov vectors, rows
        basis[0] = (r / beta).ravel()
        h = np.zeros((m + 1, m))          # the Hessenberg matrix as built (for the explicit residual)
        rot = np.zeros((m + 1, m))        # ... and Givens-rotated to upper triangular
        cs, sn = np.zeros(m), np.zeros(m)
        g = np.zeros(m + 1)
        g[0] = beta
        # when to form the residual explicitly: its 2-norm |g| must fall below the last check's
        # |g| x tolerance / the relative change found then (first: tolerance x |x|)
        check_below = tolerance * (float(_norm(x)) + floor * np.sqrt(n))
        k_used = 0
        for k in range(m):
            checkpoint()
            # Arnoldi on albedo T (the Krylov space of I - albedo T is its: H = [I; 0] - its H), so that
            # w is not mostly v_k; classical Gram-Schmidt, again when the first pass cancelled most
            # of w (the DGKS test: as stable as twice always, at one pass's cost when it did not)
            w = bounce(basis[k].reshape(shape)).ravel()
            before = float(_norm(w))
            for _ in range(2):
                c = _rows_dot(basis[:k + 1], w)
                w -= _combine(c, basis[:k + 1])
                h[:k + 1, k] -= c
                after = float(_norm(w))
                if after > REORTHOGONALISE * before:
                    break
                before = after
            h[k, k] += 1.0
            h[k + 1, k] = -after
            col = h[:k + 2, k].copy()
            for j in range(k):
                col[j], col[j + 1] = cs[j] * col[j] + sn[j] * col[j + 1], -sn[j] * col[j] + cs[j] * col[j + 1]
            denom = float(np.hypot(col[k], col[k + 1]))
            cs[k], sn[k] = (col[k] / denom, col[k + 1] / denom) if denom > 0 else (1.0, 0.0)
            col[k], col[k + 1] = denom, 0.0
            rot[:k + 2, k] = col
            g[k + 1] = -sn[k] * g[k]
            g[k] = cs[k] * g[k]
            k_used = k + 1
            breakdown = after <= 1e-14 * beta
            if not breakdown:
                basis[k + 1] = w / after
            if abs(g[k + 1]) < check_below or breakdown:   # r = V (beta e1 - H y), the Arnoldi relation
                y = np.linalg.solve(np.triu(rot[:k_used, :k_used]), g[:k_used])
                coef = -h[:k_used + 1, :k_used] @ y
                coef[0] += beta
                found = change((x.ravel() + _combine(y, basis[:k_used])).reshape(shape),
                               _combine(coef[:k_used + 1], basis[:k_used + 1]).reshape(shape)) if not breakdown else 0.0
                if found < tolerance:
                    settled, rel = found < SETTLED * tolerance, found
                    break
                check_below = abs(g[k + 1]) * tolerance / found
            if matvecs >= max_matvecs:
                break
        y = np.linalg.solve(np.triu(rot[:k_used, :k_used]), g[:k_used])
        x = x + _combine(y, basis[:k_used]).reshape(shape)
        if settled:
            break
    stats = {"bounces": matvecs, "solver": "gmres", "last_relative_change": rel, "convergence_ratio": 0.0,
             "tail_added": False, "converged": bool(rel < tolerance or not b.size), "restarts": restarts,
             "warm_start": x0 is not None}
    return x.reshape(shape), stats
