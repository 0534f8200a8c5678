"""Real L2 spherical harmonics in DESIGN.md's basis, plus the numpy references.

Basis (orthonormal over the sphere, world direction (x, y, z)), in this order:
(0,0) (1,-1) (1,0) (1,1) (2,-2) (2,-1) (2,0) (2,1) (2,2) with Y1-1 ~ y, Y10 ~ z, Y11 ~ x.
Coefficients are radiance L_lm; irradiance E(n) = sum_l A_l L_lm Y_lm(n), A = (pi, 2pi/3, pi/4).

Cube faces are OpenGL's order +X -X +Y -Y +Z -Z. In a face of R x R texels, texel
(column i, row j) has face coordinates s = 2 (i + 0.5) / R - 1, t = 2 (j + 0.5) / R - 1 and
looks along `cube_directions` (the OpenGL cube-map table: +X -> (1, -t, -s), ...).
"""

from __future__ import annotations

from typing import cast

import numpy as np

from .cancel import checkpoint

SH_COUNT = 9
BAND_OF = np.array([0, 1, 1, 1, 2, 2, 2, 2, 2])
# Lambert convolution per band (A_l) and the same per coefficient
LAMBERT_BAND = np.array([np.pi, 2.0 * np.pi / 3.0, np.pi / 4.0])
LAMBERT = LAMBERT_BAND[BAND_OF]

_C0 = 0.5 * np.sqrt(1.0 / np.pi)
_C1 = np.sqrt(3.0 / (4.0 * np.pi))
_C2 = 0.5 * np.sqrt(15.0 / np.pi)
_C20 = 0.25 * np.sqrt(5.0 / np.pi)
_C22 = 0.25 * np.sqrt(15.0 / np.pi)


def sh_basis(directions: np.ndarray) -> np.ndarray:
    """directions : (..., 3) unit vectors -> (..., 9) float64 basis values."""
    d = np.asarray(directions, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([
        np.full_like(x, _C0),
        _C1 * y, _C1 * z, _C1 * x,
        _C2 * x * y, _C2 * y * z, _C20 * (3.0 * z * z - 1.0), _C2 * x * z, _C22 * (x * x - y * y),
    ], axis=-1)


# (major axis, s axis, t axis) as signed components for the 6 faces: dir = ma*e_a + s*e_s + t*e_t
_FACE_AXES = [
    # +X: (1, -t, -s)
    (np.array([1, 0, 0]), np.array([0, 0, -1]), np.array([0, -1, 0])),
    # -X: (-1, -t, s)
    (np.array([-1, 0, 0]), np.array([0, 0, 1]), np.array([0, -1, 0])),
    # +Y: (s, 1, t)
    (np.array([0, 1, 0]), np.array([1, 0, 0]), np.array([0, 0, 1])),
    # -Y: (s, -1, -t)
    (np.array([0, -1, 0]), np.array([1, 0, 0]), np.array([0, 0, -1])),
    # +Z: (s, -t, 1)
    (np.array([0, 0, 1]), np.array([1, 0, 0]), np.array([0, -1, 0])),
    # -Z: (-s, -t, -1)
    (np.array([0, 0, -1]), np.array([-1, 0, 0]), np.array([0, -1, 0])),
]


def face_matrices() -> np.ndarray:
    """(6, 3, 3) float64 M_f with (s_c, t_c, ma) = M_f @ r for a direction r (OpenGL table)."""
    return np.stack([np.stack([s_axis, t_axis, major]).astype(np.float64)
                     for major, s_axis, t_axis in _FACE_AXES])


def cube_directions(resolution: int) -> np.ndarray:
    """(6, R, R, 3) unit directions of texel centres, indexed [face, row j, column i]."""
    c = (np.arange(resolution) + 0.5) / resolution * 2.0 - 1.0
    t, s = np.meshgrid(c, c, indexing="ij")  # t varies with the row, s with the column
    dirs = []
    for major, s_axis, t_axis in _FACE_AXES:
        d = major[None, None, :] + s[..., None] * s_axis + t[..., None] * t_axis
        dirs.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
    return np.stack(dirs)


def texel_solid_angles(resolution: int) -> np.ndarray:
    """(R, R) exact solid angle of each face texel (same for all faces); sums to 4 pi / 6."""
    edges = np.linspace(-1.0, 1.0, resolution + 1)

    def area(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))

    x0, x1 = edges[:-1][None, :], edges[1:][None, :]
    y0, y1 = edges[:-1][:, None], edges[1:][:, None]
    return area(x1, y1) - area(x0, y1) - area(x1, y0) + area(x0, y0)


def project_cube_numpy(radiance: np.ndarray) -> np.ndarray:
    """radiance : (P, 6, R, R, C) cube maps -> (P, 9, C) float64 SH (reference for the GPU)."""
    radiance = np.asarray(radiance, dtype=np.float64)
    res = radiance.shape[2]
    weights = sh_basis(cube_directions(res)) * texel_solid_angles(res)[None, :, :, None]  # (6,R,R,9)
    return np.einsum("fijk,pfijc->pkc", weights, radiance)


def sh_irradiance(sh: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """sh : (P, 9, C), normals : (P, K, 3) or (K, 3) -> (P, K, C) irradiance E(n)."""
    basis = sh_basis(normals)
    if basis.ndim == 2:
        basis = np.broadcast_to(basis, (sh.shape[0],) + basis.shape)
    return np.einsum("pkj,pjc->pkc", basis * LAMBERT, sh)


def fibonacci_sphere(count: int) -> np.ndarray:
    """(count, 3) nearly uniform unit vectors."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (1.0 + 5.0**0.5) * i
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def sh_rotation(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation R -> (9, 9) matrix M with sh(f o R^-1) = M @ sh(f) (rotating the field)."""
    dirs = fibonacci_sphere(64)
    basis = sh_basis(dirs)                      # Y(d)
    rotated = sh_basis(dirs @ np.asarray(rotation, float))  # Y(R^T d): field value at R^-1 d
    # the rotated field g(d) = f(R^-1 d): g's coefficients M c satisfy Y(d) M c = Y(R^-1 d) c
    m, *_ = np.linalg.lstsq(basis, rotated, rcond=None)
    return m


# ---------------------------------------------------------------------------------------------
# Emitter polygons seen from a point: exact solid angle, vector and second moments (every band exact).

def triangle_solid_angle(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(..., 3) vertices relative to the eye -> (...) solid angle (Van Oosterom & Strackee)."""
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    triple = np.einsum("...i,...i->...", a, np.cross(b, c))
    denom = (la * lb * lc + np.einsum("...i,...i->...", a, b) * lc
             + np.einsum("...i,...i->...", a, c) * lb + np.einsum("...i,...i->...", b, c) * la)
    return 2.0 * np.arctan2(np.abs(triple), denom)


def _polygon_edges(vertices: np.ndarray):
    """Great-arc edges of a spherical polygon (..., V, 3): unit vertices u, the next vertex,
    cos and angle theta (..., V) of each edge, and the unit normal of its plane (zero for a
    repeated vertex)."""
    u = vertices / np.maximum(np.linalg.norm(vertices, axis=-1, keepdims=True), 1e-300)
    nxt = np.roll(u, -1, axis=-2)
    cross = np.cross(u, nxt)
    sin = np.linalg.norm(cross, axis=-1)
    cos = np.einsum("...i,...i->...", u, nxt)
    theta = np.arctan2(sin, cos)
    normal = np.divide(cross, sin[..., None], out=np.zeros_like(cross), where=sin[..., None] > 1e-15)
    return u, nxt, cos, theta, normal


def polygon_vector_moment(vertices: np.ndarray) -> np.ndarray:
    """vertices : (..., V, 3) polygon relative to the eye (V >= 3, repeated vertices allowed)
    -> (..., 3) the first moment integral of w dw over the spherical polygon (Arvo 1995),
    pointing towards the polygon whichever its winding."""
    _, _, _, theta, unit = _polygon_edges(vertices)
    moment = -0.5 * np.einsum("...v,...vi->...i", theta, unit)
    # orientation: flip so that the moment points at the polygon (towards its centroid)
    centroid = vertices.mean(axis=-2)
    sign = np.where(np.einsum("...i,...i->...", moment, centroid) < 0, -1.0, 1.0)
    return moment * sign[..., None]


def clip_triangle_to_hemisphere(tri: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """tri : (N, 3, 3) relative to the eye, normal : (N, 3) -> (N, 4, 3) the part with
    n . x >= 0 (a quad; a triangle repeats its last vertex; nothing left: all zeros)."""
    d = np.einsum("nvi,ni->nv", tri, normal)
    out = np.zeros((len(tri), 4, 3))
    count = np.zeros(len(tri), dtype=np.int64)
    for k in range(3):
        cur, nxt = tri[:, k], tri[:, (k + 1) % 3]
        dc, dn = d[:, k], d[:, (k + 1) % 3]
        keep = dc >= 0
        rows = np.nonzero(keep)[0]
        out[rows, count[rows]] = cur[rows]
        count[rows] += 1
        crosses = (dc >= 0) != (dn >= 0)
        rows = np.nonzero(crosses)[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = dc[rows] / (dc[rows] - dn[rows])
        out[rows, count[rows]] = cur[rows] + s[:, None] * (nxt[rows] - cur[rows])
        count[rows] += 1
    # pad to 4 vertices by repeating the last one
    for k in range(1, 4):
        rows = np.nonzero(count == k)[0]
        out[rows, k:] = out[rows, k - 1:k]
    out[count == 0] = 0.0
    return out


def lambert_polygon_irradiance(tri: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Irradiance per unit radiance at the eye from triangles (N, 3, 3) relative to it,
    for surface normals (N, 3): the integral of max(0, n . w) over the triangle."""
    clipped = clip_triangle_to_hemisphere(tri, normal)
    moment = polygon_vector_moment(clipped)
    return np.maximum(0.0, np.einsum("ni,ni->n", moment, normal))


# Radon's 7-point degree-5 rule on the reference triangle (barycentrics, weights summing to 1).
_A1, _B1 = 0.0597158717, 0.4701420641
_A2, _B2 = 0.7974269853, 0.1012865073
TRIANGLE_RULE_BARY = np.array([
    [1 / 3, 1 / 3, 1 / 3],
    [_A1, _B1, _B1], [_B1, _A1, _B1], [_B1, _B1, _A1],
    [_A2, _B2, _B2], [_B2, _A2, _B2], [_B2, _B2, _A2],
])
TRIANGLE_RULE_WEIGHTS = np.array([0.225] + [0.1323941527] * 3 + [0.1259391805] * 3)
TRIANGLE_RULE_WEIGHTS /= TRIANGLE_RULE_WEIGHTS.sum()   # the 10-digit weights sum to 1 - 4e-10


def polygon_second_moment(vertices: np.ndarray) -> np.ndarray:
    """vertices : (..., V, 3) relative to the eye -> (..., 3, 3) T_ij = integral of w_i w_j dw
    over the spherical polygon, exact: T = (Omega I - sigma sum_e sym(n_e m_e^T)) / 3 with n_e
    the unit normal of edge e's plane, m_e the integral of w along the edge's great arc and
    sigma the winding's sign (Arvo 1995's recurrence for axial moments, polarised)."""
    u, nxt, cos, theta, normal = _polygon_edges(vertices)
    sin = np.sin(theta)
    perp = nxt - cos[..., None] * u
    perp = np.divide(perp, np.linalg.norm(perp, axis=-1, keepdims=True), out=np.zeros_like(perp),
                     where=sin[..., None] > 1e-15)
    arc = u * np.sin(theta)[..., None] + perp * (1.0 - np.cos(theta))[..., None]
    first = -0.5 * np.einsum("...v,...vi->...i", theta, normal)
    sigma = np.where(np.einsum("...i,...i->...", first, vertices.mean(axis=-2)) < 0, -1.0, 1.0)
    outer = np.einsum("...vi,...vj->...ij", normal, arc)
    outer = outer + np.swapaxes(outer, -1, -2)
    if vertices.shape[-2] == 3:
        omega = triangle_solid_angle(vertices[..., 0, :], vertices[..., 1, :], vertices[..., 2, :])
    else:
        omega = cast(np.ndarray, sum(  # >= 2 terms: never the start value 0
            triangle_solid_angle(vertices[..., 0, :], vertices[..., k, :], vertices[..., k + 1, :])
            for k in range(1, vertices.shape[-2] - 1)))
    eye = np.eye(3)
    return (omega[..., None, None] * eye - 0.5 * sigma[..., None, None] * outer) / 3.0


def triangle_sh(tri: np.ndarray) -> np.ndarray:
    """tri : (N, 3, 3) triangles relative to the eye -> (N, 9) integral of Y_lm over the
    solid angle each subtends, exact in every band (solid angle, first and second moments)."""
    tri = np.asarray(tri, dtype=np.float64)
    out = np.zeros((len(tri), SH_COUNT))
    if not len(tri):
        return out
    omega = triangle_solid_angle(tri[:, 0], tri[:, 1], tri[:, 2])
    moment = polygon_vector_moment(tri)
    t = polygon_second_moment(tri)
    out[:, 0] = _C0 * omega
    out[:, 1], out[:, 2], out[:, 3] = _C1 * moment[:, 1], _C1 * moment[:, 2], _C1 * moment[:, 0]
    out[:, 4] = _C2 * t[:, 0, 1]
    out[:, 5] = _C2 * t[:, 1, 2]
    out[:, 6] = _C20 * (3.0 * t[:, 2, 2] - omega)
    out[:, 7] = _C2 * t[:, 0, 2]
    out[:, 8] = _C22 * (t[:, 0, 0] - t[:, 1, 1])
    return out


# ---- deringing ---------------------------------------------------------------------------------------------

WINDOW_DIRECTIONS = 1024   # directions on which windowed irradiance is checked for negative values


def laplacian_window(lam: np.ndarray) -> np.ndarray:
    """Sloan's deringing window ("Deringing Spherical Harmonics", 2017): the minimiser of
    ||g - f||^2 + lam ||Laplacian g||^2 scales band l by 1 / (1 + lam l^2 (l+1)^2).
    lam : (P,) >= 0 -> (P, 9) per-coefficient factors."""
    l = BAND_OF.astype(np.float64)
    return 1.0 / (1.0 + np.asarray(lam, np.float64)[:, None] * (l * (l + 1)) ** 2)


DERING_CHUNK = 2048   # probes whose irradiance on WINDOW_DIRECTIONS is evaluated at once


def dering_irradiance(sh: np.ndarray, iterations: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Per probe, the smallest Laplacian-window lam (bisection on a log scale) that makes the
    irradiance E(n) = sum A_l w_l L_lm Y_lm(n) of every channel >= 0 on WINDOW_DIRECTIONS
    directions; probes whose irradiance is already >= 0 keep lam = 0 (unchanged).
    sh : (P, 9, 3) radiance -> (windowed (P, 9, 3), lam (P,)). A probe whose band 0 is negative
    in some channel cannot be made non-negative by a window: it gets the largest lam tried."""
    sh = np.asarray(sh, np.float64)
    yt = np.ascontiguousarray((sh_basis(fibonacci_sphere(WINDOW_DIRECTIONS)) * LAMBERT).T)   # (9, D)

    def min_irradiance(coeffs: np.ndarray, lam: np.ndarray) -> np.ndarray:
        out = np.empty(len(coeffs))
        for start in range(0, len(coeffs), DERING_CHUNK):   # (chunk, D, 3) at a time: bounded memory
            checkpoint()
            part = slice(start, start + DERING_CHUNK)
            windowed = coeffs[part] * laplacian_window(lam[part])[:, :, None]
            # (chunk, 3, 9) @ (9, D) by BLAS: 20x the einsum's speed (40 bisection steps per bake)
            out[part] = (windowed.transpose(0, 2, 1) @ yt).min(axis=(1, 2))
        return out

    lam = np.zeros(len(sh))
    scale = np.abs(sh[:, 0]).max(axis=1)
    need = np.nonzero(min_irradiance(sh, lam) < -1e-7 * scale)[0]
    if len(need):
        lo = np.full(len(need), -8.0)   # log10 lam
        hi = np.full(len(need), 4.0)
        sub = sh[need]
        for _ in range(iterations):
            mid = (lo + hi) / 2
            ok = min_irradiance(sub, 10.0**mid) >= -1e-7 * scale[need]
            hi = np.where(ok, mid, hi)
            lo = np.where(ok, lo, mid)
        lam[need] = 10.0**hi
    return sh * laplacian_window(lam)[:, :, None], lam
