"""The relight's GMRES bounce solve against a dense solve, and the per-column transfer matvec
against scipy's multi-vector product, on fresh random systems."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from renderer.krylov import solve_bounces_gmres
from renderer.transport import solve_bounces, transfer_matvec


def _system(seed: int, m: int = 300, density: float = 0.05, reach: float = 0.8):
    rng = np.random.default_rng(seed)
    t = sp.random(m, m, density=density, random_state=rng, format="csr", dtype=np.float64)
    t = sp.diags(reach / np.maximum(np.asarray(t.sum(axis=1)).ravel(), 1e-9)) @ t   # rows sum to `reach`
    t = t.tocsr().astype(np.float32)
    albedo = rng.uniform(0.2, 0.9, (m, 3))
    source = rng.uniform(0.0, 1.0, (m, 3)) * (rng.uniform(size=(m, 1)) < 0.3)
    return source, albedo, t


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_transfer_matvec_is_bit_identical_to_scipy(seed):
    _, _, t = _system(seed)
    x = np.random.default_rng(seed + 10).normal(size=(t.shape[0], 3)).astype(np.float32)
    got = transfer_matvec(t, x)
    np.testing.assert_array_equal(got, t @ x)
    np.testing.assert_array_equal(transfer_matvec(t, x[:, 0]), t @ x[:, 0])
    # one CSR matvec per column sums each row in the same order: bit for bit the same
    np.testing.assert_array_equal(got, np.stack([t @ np.ascontiguousarray(x[:, c]) for c in range(3)], axis=1))
    np.testing.assert_array_equal(transfer_matvec(t, np.asfortranarray(x)), got)   # any layout
    np.testing.assert_allclose(got, t.toarray().astype(np.float64) @ x.astype(np.float64), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("tol", [1e-3, 1e-5])
def test_gmres_solves_the_bounce_equation(seed, tol):
    source, albedo, t = _system(seed)
    dense = t.toarray().astype(np.float64)
    exact = np.stack([np.linalg.solve(np.eye(len(t.toarray())) - albedo[:, c:c + 1] * dense, source[:, c])
                      for c in range(3)], axis=1)
    x, stats = solve_bounces_gmres(source, albedo, t, tol, 500)
    assert stats["converged"] and stats["solver"] == "gmres"
    # the stopping rule: one more bounce would change no point by `tol` of its value (or the floor)
    floor = 1e-3 * np.abs(source).mean()
    nxt = source + albedo * (t.astype(np.float64) @ x) - x
    assert (np.abs(nxt) / np.maximum(np.abs(x), floor)).max() < tol * 1.01   # float32 matvec rounding
    assert np.linalg.norm(x - exact) <= 10 * tol * np.linalg.norm(exact)
    xj, sj = solve_bounces(source, albedo, t, tol, 500)
    assert stats["bounces"] <= sj["bounces"] + 2
    # a warm start from the answer stops at once
    _, warm = solve_bounces_gmres(source, albedo, t, tol, 500, x0=exact)
    assert warm["bounces"] == 1 and warm["warm_start"]


def test_gmres_without_light_is_zero():
    source, albedo, t = _system(3)
    x, stats = solve_bounces_gmres(np.zeros_like(source), albedo, t, 1e-4, 100)
    assert stats["bounces"] == 1 and not x.any()


def test_relight_tolerance_is_the_bakes_at_most_1e_4():
    from renderer.krylov import RELIGHT_TOLERANCE_MAX, relight_tolerance
    assert RELIGHT_TOLERANCE_MAX == 1e-4
    assert relight_tolerance(1e-3) == 1e-4 and relight_tolerance(1e-4) == 1e-4 and relight_tolerance(1e-5) == 1e-5
    # solved to it, the largest relative change one more bounce would make is below it
    source, albedo, t = _system(4)
    x, stats = solve_bounces_gmres(source, albedo, t, relight_tolerance(1e-3), 500)
    r = source + albedo * transfer_matvec(t, x.astype(np.float32)) - x
    floor = 1e-3 * np.abs(source).mean()
    assert stats["converged"] and (np.abs(r) / np.maximum(np.abs(x), floor)).max() < 1e-4
