"""Closed-form answers used to validate the reference: polygon solid angle and vector
irradiance (Lambert's polygon formula). Pure numpy, float64."""

from __future__ import annotations

import numpy as np


def polygon_solid_angle(p: np.ndarray, poly: np.ndarray) -> float:
    """Solid angle of the convex planar polygon `poly` (V, 3) seen from point p (3,)
    (Van Oosterom & Strackee, fanned from vertex 0)."""
    v = np.asarray(poly, np.float64) - np.asarray(p, np.float64)
    total = 0.0
    for i in range(1, len(v) - 1):
        a, b, c = v[0], v[i], v[i + 1]
        la, lb, lc = np.linalg.norm(a), np.linalg.norm(b), np.linalg.norm(c)
        num = abs(np.dot(a, np.cross(b, c)))
        den = la * lb * lc + np.dot(a, b) * lc + np.dot(a, c) * lb + np.dot(b, c) * la
        total += 2.0 * np.arctan2(num, den)
    return float(total)


def polygon_vector_irradiance(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """(3,) vector Phi = integral over the polygon's solid angle of w dw, seen from p.

    Lambert: Phi = 1/2 sum_edges gamma_i u_i (gamma_i the angle an edge subtends, u_i the
    unit normal of the plane through p and the edge), oriented towards the polygon. For a
    polygon of uniform radiance L entirely above the tangent plane of n, E(n) = L n . Phi;
    its band-1 SH coefficients are L sqrt(3 / 4 pi) (Phi_y, Phi_z, Phi_x)."""
    v = np.asarray(poly, np.float64) - np.asarray(p, np.float64)
    a = v / np.linalg.norm(v, axis=1, keepdims=True)
    phi = np.zeros(3)
    for i in range(len(a)):
        u, w = a[i], a[(i + 1) % len(a)]
        c = np.cross(u, w)
        gamma = np.arctan2(np.linalg.norm(c), np.dot(u, w))
        phi += 0.5 * gamma * c / np.linalg.norm(c)
    return phi if np.dot(phi, a.mean(axis=0)) >= 0 else -phi
