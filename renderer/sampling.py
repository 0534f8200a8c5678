"""Probe sampling: irradiance at world points from a bake (CONTRACT.md `probebake sample`).

Design note: `shaders/include/probe_sampling.glsl` is the one sampling function (the 8
lattice probes around the point, trilinear x backface x Chebyshev visibility, crush, a
confidence that lets no light through where no probe sees the point; then the blend of up to 3
volumes by distance, occlusion and priority, and each volume's reach just outside its box);
its header states every formula. This module holds

- `BakeData` / `VolumeData`: a bake as plain numpy (`load_bake` reads probes.npz and
  manifest.json; tests build one directly), no GPU state;
- the numpy twin of every GLSL function (`chebyshev_visibility`, `octahedral_encode`,
  `depth_moments_octahedral`, `depth_moments_sh`, `sample_volume_irradiance`,
  `volume_weight`, `sample_irradiance_blended`), float64, the reference for tests;
- `ProbeVolumesGpu`: uploads a BakeData into the SSBOs the GLSL reads, through a GpuContext,
  and binds them (the preview and `sample_irradiance` use it);
- `sample_irradiance`: `probebake sample` and `POST /v1/bakes/{id}/sample`.

`depth` selects the visibility test: "octahedral" (moments maps), "sh" (the seed's SH depth,
present when the bake ran with settings `depth: "sh"`), "none" (no visibility test, for the
leak comparison) or None (the bake's own setting).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .sh import LAMBERT, laplacian_window, sh_basis, sh_irradiance
from .volumes import quaternion_matrix

DEPTH_MODES = {"none": 0, "octahedral": 1, "sh": 2}
WEIGHT_EPS = 1e-9            # PROBE_WEIGHT_EPS
CRUSH_THRESHOLD = 0.2        # PROBE_CRUSH_THRESHOLD
BACKFACE_FLOOR = 0.2         # PROBE_BACKFACE_FLOOR
CONFIDENCE_FRACTION = 0.1    # PROBE_CONFIDENCE_FRACTION: visible share of a cell's say that counts as fully seen
CELL_CONFIDENCE_FRACTION = 0.5  # PROBE_CELL_CONFIDENCE_FRACTION: visible share of the cell's DDGI weight
CONFIDENCE_FLOOR = 0.05      # PROBE_CONFIDENCE_FLOOR: say of a probe behind the surface (it sees none of it)
REACH_CELLS = 1.0            # PROBE_REACH_CELLS: full reach beyond the box, in the volume's largest cell side
SKIN_CELLS = 0.05            # PROBE_SKIN_CELLS: full weight this far outside the box (x smallest cell)
BIAS_REACH = 0.5             # PROBE_BIAS_REACH: the biases move the point at most this share of the way to a probe
OFFSET_EPS_CELLS = 0.05      # PROBE_OFFSET_EPS_CELLS: distance floor of the relocation factor (x smallest cell)
OFFSET_FACTOR_MAX = 4.0      # PROBE_OFFSET_FACTOR_MAX: the relocation factor's ratio lies in [1/this, this]
TIE_FRACTION = 1e-5          # PROBE_TIE_FRACTION: box distances this close tie (the first candidate wins)
# probes.npz v{i}_sh_gradient: each probe's extrapolated irradiance is kept within [E0 / this, E0 x this]
# of its own E0 = max(0, Y(n).W SH) (bench/sh_gradients.py: unclamped, 12x9x12 and 4x3x4 regress)
GRADIENT_CLAMP = 1.25
HEADER_VEC4S = 9             # vec4s per ProbeVolume in the GLSL struct
_CHUNK = 1 << 18             # points per compute dispatch


@dataclass(frozen=True)
class GradientStep:
    """How a probe's irradiance E_i is extrapolated by its SH gradient G_i (probes.npz
    v{i}_sh_gradient): E_i = max(0, Y(n).W (SH_i + G_i.d_i)), with the offset
    d_i = (x - p_i) x min(1, reach r_i / |x - p_i|) (reach None: unlimited; r_i the probe's nearest
    hit, the minimum of its octahedral mean depth, `nearest_hit`), times the probe's trilinear weight
    when `hermite`; then kept within [E0_i / clamp, E0_i clamp], E0_i = max(0, Y(n).W SH_i) (clamp
    None: no such bound). The defaults are the renderer's and the only step the GLSL implements
    (ProbeVolumesGpu refuses others); bench/sh_gradients.py samples its other variants through the
    numpy twin with them."""

    hermite: bool = True
    clamp: float | None = GRADIENT_CLAMP
    reach: float | None = None


@dataclass
class SamplingParams:
    """Per-volume constants of the sampling function. Biases are fractions of the volume's
    smallest cell size (DDGI's self-shadow bias is of that order; bench.receivers' visibility
    sweep: 0.2 against 0.1 cut the closed Cornell room's outside / inside from 0.42% to 0.001%
    at equal receiver error); the variance floor keeps the
    Chebyshev test defined where the depth map holds no variance (a flat wall seen head-on)."""

    normal_bias: float = 0.2          # x min cell: along the surface normal
    view_bias: float = 0.2            # x min cell: towards the viewer (`sample` uses the normal)
    variance_floor: float = 1e-3      # (x min cell)^2
    chebyshev_min: float = 0.01       # lower clamp of the cubed Chebyshev weight (DDGI: 0.05, see below)
    gradient: GradientStep = field(default_factory=GradientStep)   # numpy twin only where not the default


@dataclass
class VolumeData:
    """One baked volume. center, half_extents : (3,); rotation : (3, 3) local -> world;
    quaternion : (4,) x y z w; resolution : (3,) int; grid_positions, positions : (N, 3)
    world (positions = capture points after relocation); sh : (N, 9, 3) radiance SH (raw);
    sh_window : (N,) its deringing lambda, applied on use, or None; state : (N,) uint8;
    depth : (N, S, S, 2) octahedral (mean, mean^2) radial distance with
    a one-texel border, or None; depth_sh : (N, 9, 2) SH of distance and distance^2, or None."""

    name: str
    center: np.ndarray
    half_extents: np.ndarray
    rotation: np.ndarray
    resolution: np.ndarray
    grid_positions: np.ndarray
    positions: np.ndarray
    sh: np.ndarray
    state: np.ndarray
    depth: np.ndarray | None = None
    depth_sh: np.ndarray | None = None
    priority: float = 0.0
    blend_distance: float = 0.0
    quaternion: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    sh_window: np.ndarray | None = None   # (N,) deringing lambda per probe (None or 0: none)
    # (N, 3, 9, 3) dSH/dx [probe, axis, coeff, rgb] (probes.npz v{i}_sh_gradient), or None: no extrapolation
    sh_gradient: np.ndarray | None = None

    @property
    def probe_count(self) -> int:
        return int(np.prod(self.resolution))

    @property
    def captured_count(self) -> int:
        """Probes in state 0 or 1; 0 for a volume the bake skipped (it takes no part in blends)."""
        return int((np.asarray(self.state) <= 1).sum())

    @property
    def cell_size(self) -> np.ndarray:
        return 2.0 * np.asarray(self.half_extents, float) / np.maximum(np.asarray(self.resolution) - 1, 1)

    def to_local(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, float) - self.center) @ self.rotation


@dataclass
class BakeData:
    """A whole bake as plain numpy: volumes, the bake's depth mode and far distance."""

    volumes: list[VolumeData]
    depth_mode: str = "octahedral"
    depth_far: float = 1e4
    manifest: dict = field(default_factory=dict)
    # (9, 3) radiance SH of the sky (probes.npz `environment_sh`, deringed): the irradiance of a
    # point outside every volume's reach (zeros: black)
    environment_sh: np.ndarray = field(default_factory=lambda: np.zeros((9, 3)))


def load_bake(bake_dir: Path | str) -> BakeData:
    """probes.npz + manifest.json of a bake folder -> BakeData (float64 arrays)."""
    bake_dir = Path(bake_dir)
    manifest = json.loads((bake_dir / "manifest.json").read_text())
    with np.load(bake_dir / "probes.npz") as npz:
        data = {k: npz[k] for k in npz.files}
    volumes = []
    meta = manifest.get("volumes", [])
    for i in range(int(data["volume_count"])):
        def get(key, default=None, i=i):
            return data.get(f"v{i}_{key}", default)
        res = np.asarray(get("resolution"), np.int64)
        grid = np.asarray(get("grid_positions"), np.float64)
        if get("center") is not None:
            center = np.asarray(get("center"), np.float64)
            half = np.asarray(get("half_extents"), np.float64)
            quat = np.asarray(get("rotation"), np.float64)
        else:  # an axis-aligned lattice without the box keys
            center = (grid.min(axis=0) + grid.max(axis=0)) / 2
            half = (grid.max(axis=0) - grid.min(axis=0)) / 2
            quat = np.array([0.0, 0.0, 0.0, 1.0])
        quat = quat / np.linalg.norm(quat)
        depth = get("depth")
        depth_sh = get("depth_sh")
        volumes.append(VolumeData(
            name=str(meta[i].get("name", f"volume{i}")) if i < len(meta) else f"volume{i}",
            center=center, half_extents=half, rotation=quaternion_matrix(quat), resolution=res,
            grid_positions=grid, positions=np.asarray(get("positions"), np.float64),
            sh=np.asarray(get("sh"), np.float64), state=np.asarray(get("state"), np.uint8),
            depth=None if depth is None else np.asarray(depth, np.float64),
            depth_sh=None if depth_sh is None else np.asarray(depth_sh, np.float64),
            sh_window=None if get("sh_window") is None else np.asarray(get("sh_window"), np.float64),
            sh_gradient=None if get("sh_gradient") is None else np.asarray(get("sh_gradient"), np.float64),
            priority=float(get("priority", 0.0)), blend_distance=float(get("blend_distance", 0.0)),
            quaternion=quat))
    depth_mode = str(manifest.get("settings", {}).get("depth", "octahedral"))
    env_sh = np.asarray(data.get("environment_sh", np.zeros((9, 3))), np.float64).reshape(9, 3)
    return BakeData(volumes, depth_mode, float(manifest.get("depth_far", 1e4)), manifest, env_sh)


def _resolve_depth(bake: BakeData, depth: str | None) -> str:
    mode = bake.depth_mode if depth is None else depth
    if mode not in DEPTH_MODES:
        raise ValueError(f"depth must be one of {', '.join(DEPTH_MODES)}, got {mode!r}")
    for i, vol in enumerate(bake.volumes):
        if mode == "sh" and vol.depth_sh is None:
            raise ValueError(f"volume {i} has no SH depth (bake with settings depth: \"sh\")")
        if mode == "octahedral" and vol.depth is None:
            raise ValueError(f"volume {i} has no octahedral depth maps")
    return mode


def volume_constants(vol: VolumeData, params: SamplingParams) -> dict[str, float]:
    """The per-volume numbers of the GLSL header derived from SamplingParams (metres)."""
    cell = float(vol.cell_size.min())
    return {"normal_bias": params.normal_bias * cell, "view_bias": params.view_bias * cell,
            "variance_floor": (params.variance_floor * cell) ** 2, "chebyshev_min": params.chebyshev_min}


# ------------------------------------------------------------------------------ numpy twin

def chebyshev_visibility(mean: np.ndarray, mean2: np.ndarray, dist: np.ndarray,
                         variance_floor: float = 0.0, min_weight: float = 0.0) -> np.ndarray:
    """Chebyshev's one-sided bound: 1 where dist <= mean, else (s / (s + (dist - mean)^2))^3
    clamped below at min_weight, s = max(mean2 - mean^2, variance_floor). Never NaN."""
    mean, mean2, dist = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (mean, mean2, dist)))
    variance = np.maximum(mean2 - mean * mean, variance_floor)
    excess = dist - mean
    w = variance / np.maximum(variance + excess * excess, 1e-30)
    return np.where(dist <= mean, 1.0, np.maximum(w * w * w, min_weight))


def octahedral_encode(d: np.ndarray) -> np.ndarray:
    """(..., 3) directions -> (..., 2) in [-1, 1]^2 (include/octahedral.glsl; z is the pole)."""
    d = np.asarray(d, np.float64)
    p = d[..., :2] / np.sum(np.abs(d), axis=-1, keepdims=True)
    sign = np.where(p >= 0.0, 1.0, -1.0)
    folded = (1.0 - np.abs(p[..., ::-1])) * sign
    return np.where(d[..., 2:3] < 0.0, folded, p)


def octahedral_decode(p: np.ndarray) -> np.ndarray:
    """(..., 2) in [-1, 1]^2 -> (..., 3) unit directions."""
    p = np.asarray(p, np.float64)
    z = 1.0 - np.abs(p[..., 0]) - np.abs(p[..., 1])
    sign = np.where(p >= 0.0, 1.0, -1.0)
    xy = np.where((z < 0.0)[..., None], (1.0 - np.abs(p[..., ::-1])) * sign, p)
    d = np.concatenate([xy, z[..., None]], axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def _octahedral_taps(side: int, dirs: np.ndarray):
    """The 4 bilinear taps of a bordered S x S octahedral map in each direction (M, 3):
    -> row (M,), column (M,) of the top-left tap and the fractions fx, fy (M,) towards the others."""
    p = octahedral_encode(dirs)
    x = (p * 0.5 + 0.5) * (side - 2) + 0.5
    x0 = np.clip(np.floor(x), 0, side - 2)
    f = np.clip(x - x0, 0.0, 1.0)
    return x0[:, 1].astype(np.int64), x0[:, 0].astype(np.int64), f[:, 0], f[:, 1]


def _bilinear(t00, t10, t01, t11, fx, fy):
    """Bilinear mix of four taps (t10 is +x of t00, t01 is +y) with fractions fx, fy."""
    return (t00 * (1 - fx) + t10 * fx) * (1 - fy) + (t01 * (1 - fx) + t11 * fx) * fy


def depth_moments_octahedral(depth: np.ndarray, probes: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """depth : (N, S, S, 2) bordered maps; probes : (M,) rows of depth; dirs : (M, 3)
    -> (M, 2) bilinear (mean, mean^2) in each direction."""
    r, c, fx, fy = _octahedral_taps(depth.shape[1], dirs)
    return _bilinear(depth[probes, r, c], depth[probes, r, c + 1], depth[probes, r + 1, c],
                     depth[probes, r + 1, c + 1], fx[:, None], fy[:, None])


def visibility_octahedral(depth: np.ndarray, probes: np.ndarray, dirs: np.ndarray, dist: np.ndarray,
                          variance_floor: float) -> np.ndarray:
    """The GLSL function: (M,) Chebyshev visibility of `dist` in each direction, bilinear over
    the 4 nearest texels' own tests (depth : (N, S, S, 2) bordered; probes : (M,); dirs : (M, 3))."""
    r, c, fx, fy = _octahedral_taps(depth.shape[1], dirs)

    def vis(rr, cc):
        m = depth[probes, rr, cc]
        return chebyshev_visibility(m[:, 0], m[:, 1], dist, variance_floor, 0.0)
    return _bilinear(vis(r, c), vis(r, c + 1), vis(r + 1, c), vis(r + 1, c + 1), fx, fy)


def depth_moments_sh(depth_sh: np.ndarray, probes: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """depth_sh : (N, 9, 2); -> (M, 2) (mean, mean^2) evaluated in each direction."""
    return np.einsum("mk,mkc->mc", sh_basis(dirs), depth_sh[probes])


def _normalize(v: np.ndarray, fallback: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    length = np.linalg.norm(v, axis=-1)
    safe = np.where(length > 0, length, 1.0)
    return np.where((length > 0)[:, None], v / safe[:, None], fallback), length


def crush(w: np.ndarray) -> np.ndarray:
    """DDGI's crush: weights under CRUSH_THRESHOLD fall as w^3 (continuous at the threshold)."""
    return np.where(w < CRUSH_THRESHOLD, w * w * w / CRUSH_THRESHOLD**2, w)


def relocation_factor(d_grid: np.ndarray, d_capture: np.ndarray, cell_min: float) -> np.ndarray:
    """(N,) factor on a probe's trilinear weight: ((d_grid + eps) / (d_capture + eps))^2 clamped to
    [1 / OFFSET_FACTOR_MAX^2, OFFSET_FACTOR_MAX^2], d_grid / d_capture (N,) the point's distances from
    the probe's lattice point and from its capture point, eps = OFFSET_EPS_CELLS x cell_min. 1 for a
    probe that did not move; continuous (the trilinear weight still vanishes at the cell's border)."""
    eps = OFFSET_EPS_CELLS * cell_min
    ratio = np.clip((d_grid + eps) / (d_capture + eps), 1.0 / OFFSET_FACTOR_MAX, OFFSET_FACTOR_MAX)
    return ratio * ratio


def sample_volume_irradiance(bake: BakeData, volume: int, points: np.ndarray, normals: np.ndarray,
                             view_dirs: np.ndarray | None = None, depth: str | None = None,
                             params: SamplingParams | None = None,
                             with_confidence: bool = False):
    """The GLSL function of the same name for (N, 3) points, unit normals and unit view
    directions (towards the viewer; None: the normals). Returns irradiance c * Ê (N, 3) float64
    and the visibility-weighted sum W (N,); with `with_confidence` also c (N,) (whether any
    captured probe sees the point; see the GLSL header)."""
    params = params or SamplingParams()
    mode = DEPTH_MODES[_resolve_depth(bake, depth)]
    vol = bake.volumes[volume]
    k = volume_constants(vol, params)
    pos = np.asarray(points, np.float64).reshape(-1, 3)
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    view = n if view_dirs is None else np.asarray(view_dirs, np.float64).reshape(-1, 3)
    res = np.asarray(vol.resolution, np.int64)
    g = np.clip((vol.to_local(pos) + vol.half_extents) / vol.cell_size, 0, res - 1)
    base = np.clip(np.floor(g).astype(np.int64), 0, res - 2)
    alpha = g - base
    bias = n * k["normal_bias"] + view * k["view_bias"]
    bias_length = np.linalg.norm(bias, axis=1)
    y_n = sh_basis(n) * LAMBERT
    cell_min = float(vol.cell_size.min())
    step = params.gradient
    nearest = nearest_hit(vol) if vol.sh_gradient is not None and step.reach is not None else None

    total = np.zeros((len(pos), 3))
    wsum = np.zeros(len(pos))
    seen = np.zeros(len(pos))
    open_say = np.zeros(len(pos))
    wsum_open = np.zeros(len(pos))
    for i in range(8):
        off = np.array([i & 1, (i >> 1) & 1, (i >> 2) & 1])
        idx = base + off
        tri = np.prod(np.where(off == 1, alpha, 1.0 - alpha), axis=1)
        probe = idx[:, 0] + res[0] * (idx[:, 1] + res[1] * idx[:, 2])
        coeffs = vol.sh[probe]
        win = laplacian_window(vol.sh_window[probe])[:, :, None] if vol.sh_window is not None else None
        e = np.einsum("nk,nkc->nc", y_n, coeffs if win is None else coeffs * win)
        captured = vol.state[probe] <= 1

        x = vol.positions[probe]
        if vol.sh_gradient is not None:
            e = gradient_irradiance(e, y_n, vol.sh_gradient[probe],
                                    gradient_offset(pos - x, tri, step, None if nearest is None else nearest[probe]),
                                    win, step.clamp)
        dir_to_probe, d_capture = _normalize(x - pos, n)
        # relocation factor: a probe captured nearer the point than its lattice point counts more
        grid = vol.center + (idx * vol.cell_size - vol.half_extents) @ vol.rotation.T
        tri = tri * relocation_factor(np.linalg.norm(grid - pos, axis=1), d_capture, cell_min)
        wrap = (np.einsum("ij,ij->i", dir_to_probe, n) + 1.0) * 0.5
        w = wrap * wrap + BACKFACE_FLOOR
        wsum_open += np.where(captured, crush(w) * tri, 0.0)
        visible = np.ones(len(pos))
        if mode:
            # the biases move the point at most BIAS_REACH of the way to the probe: a probe 5 cm away
            # in the gap behind a sofa sees the gap's wall, not the sofa 11 cm out along the normal
            scale = np.minimum(1.0, BIAS_REACH * d_capture / np.maximum(bias_length, 1e-30))
            u, dist = _normalize(pos + bias * scale[:, None] - x, n)
            if mode == DEPTH_MODES["sh"]:
                assert vol.depth_sh is not None  # _resolve_depth checked the mode's maps exist
                m = depth_moments_sh(vol.depth_sh, probe, u)
                visible = chebyshev_visibility(m[:, 0], m[:, 1], dist, k["variance_floor"], 0.0)
            else:
                assert vol.depth is not None
                visible = visibility_octahedral(vol.depth, probe, u, dist, k["variance_floor"])
            w = w * np.maximum(visible, k["chebyshev_min"])
        w = np.where(captured, crush(w) * tri, 0.0)
        total += w[:, None] * e
        wsum += w
        front = np.maximum(np.einsum("ij,ij->i", dir_to_probe, n), 0.0) ** 2
        say = np.where(captured, np.sqrt(np.sqrt(tri)), 0.0)
        seen += say * front * visible
        open_say += say * (front + CONFIDENCE_FLOOR)
    def share(part, whole, fraction):
        return np.where(whole > 0, np.clip(part / (fraction * np.where(whole > 0, whole, 1.0)), 0, 1), 0)

    confidence = crush(np.maximum(share(seen, open_say, CONFIDENCE_FRACTION),
                                  share(wsum, wsum_open, CELL_CONFIDENCE_FRACTION)))
    out = np.where((wsum > WEIGHT_EPS)[:, None],
                   confidence[:, None] * total / np.maximum(wsum, WEIGHT_EPS)[:, None], 0.0)
    if with_confidence:
        return out, wsum, confidence
    return out, wsum


def nearest_hit(vol: VolumeData) -> np.ndarray:
    """(N,) each probe's nearest hit distance: the minimum of its octahedral mean depth (inside the
    maps' one-texel border); GradientStep's reach is counted in it."""
    if vol.depth is None:
        raise ValueError("a gradient reach needs the volume's octahedral depth maps")
    return vol.depth[:, 1:-1, 1:-1, 0].reshape(len(vol.depth), -1).min(axis=1)


def gradient_offset(d: np.ndarray, tri: np.ndarray, step: GradientStep, nearest: np.ndarray | None) -> np.ndarray:
    """d (M, 3) the offsets x - p of the points from their probes, tri (M,) the probes' trilinear
    weights, nearest (M,) their nearest hit distances (needed only with a reach) -> (M, 3) the
    offset d_i that GradientStep `step` extrapolates over (default: d x tri)."""
    if step.reach is not None:
        assert nearest is not None
        d = d * np.minimum(1.0, step.reach * nearest / np.maximum(np.linalg.norm(d, axis=1), 1e-12))[:, None]
    return d * tri[:, None] if step.hermite else d


def gradient_irradiance(e0: np.ndarray, y_n: np.ndarray, grad: np.ndarray, d: np.ndarray,
                        window: np.ndarray | None, clamp: float | None = GRADIENT_CLAMP) -> np.ndarray:
    """A probe's irradiance extrapolated by its SH gradient (renderer/sh_gradient.py): e0 (M, 3)
    its own Y(n).W SH, y_n (M, 9) Lambert-scaled basis, grad (M, 3, 9, 3), d (M, 3) the offset
    x - p already damped (`gradient_offset`), window (M, 9, 1) or None -> (M, 3)
    clamp(max(0, e0 + Y(n).W (G.d)), E0 / c, E0 c), E0 = max(0, e0), c = clamp (None: no clamp)."""
    delta = np.einsum("mj,mjkc->mkc", d, grad)
    if window is not None:
        delta = delta * window
    base = np.maximum(e0, 0.0)
    e = np.maximum(e0 + np.einsum("mk,mkc->mc", y_n, delta), 0.0)
    if clamp is None:
        return e
    return np.clip(e, base / clamp, base * clamp)


def volume_outside(vol: VolumeData, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) distance from the box (0 inside) and (N, 3) world direction from the box's
    closest point to the point (zero inside)."""
    local = vol.to_local(points)
    o = local - np.clip(local, -vol.half_extents, vol.half_extents)
    e = np.linalg.norm(o, axis=1)
    o = np.where((e > 0)[:, None], o / np.where(e > 0, e, 1.0)[:, None], 0.0)
    return e, o @ vol.rotation.T


def volume_weight(bake: BakeData, volume: int, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The GLSL function: 1 inside the box and its skin (SKIN_CELLS smallest cells); beyond,
    fade x mix(occlusion, 1, fade) with fade = clamp(1 - e / blend_distance), e the distance past
    the skin, and occlusion = clamp((1 - n . u) / 2), u the direction from the box's closest
    point. (N,) float64."""
    vol = bake.volumes[volume]
    pos = np.asarray(points, np.float64).reshape(-1, 3)
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    if vol.captured_count == 0:
        return np.zeros(len(pos))
    e, u = volume_outside(vol, pos)
    e = np.maximum(e - SKIN_CELLS * float(vol.cell_size.min()), 0.0)
    fade = np.clip(1.0 - e / vol.blend_distance, 0.0, 1.0) if vol.blend_distance > 0 else np.zeros(len(pos))
    occlusion = np.clip(0.5 - 0.5 * np.einsum("ij,ij->i", n, u), 0.0, 1.0)
    return np.where(e <= 0, 1.0, fade * (occlusion + (1.0 - occlusion) * fade))


def volume_reach_weight(bake: BakeData, volume: int, points: np.ndarray) -> np.ndarray:
    """The GLSL function: (N,) 1 within REACH_CELLS of the box (in the volume's largest cell
    side), falling linearly to 0 at one cell more; 0 for a volume without captured probes."""
    vol = bake.volumes[volume]
    pos = np.asarray(points, np.float64).reshape(-1, 3)
    if vol.captured_count == 0:
        return np.zeros(len(pos))
    e, _ = volume_outside(vol, pos)
    return np.clip(1.0 + REACH_CELLS - e / float(vol.cell_size.max()), 0.0, 1.0)


def volume_reach_distance(vol: VolumeData) -> float:
    """Metres beyond the box within which a volume can still light a point: its blend distance
    or its reach (REACH_CELLS + 1 largest cells), whichever is larger."""
    return max(float(vol.blend_distance), (REACH_CELLS + 1.0) * float(vol.cell_size.max()))


def select_candidates(bake: BakeData, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N, 3) int32 the 3 volumes that matter most at each point (-1 pads): volumes with weight
    first, by priority, then weight, then distance from the box (the reach's choice)."""
    pos = np.asarray(points, np.float64).reshape(-1, 3)
    count = len(bake.volumes)
    out = np.full((len(pos), 3), -1, np.int32)
    if count <= 3:
        out[:, :count] = np.arange(count)
        return out
    w = np.stack([volume_weight(bake, v, pos, normals) for v in range(count)], axis=1)
    e = np.stack([volume_outside(bake.volumes[v], pos)[0] if bake.volumes[v].captured_count
                  else np.full(len(pos), np.inf) for v in range(count)], axis=1)
    pr = np.broadcast_to(np.array([v.priority for v in bake.volumes]), w.shape)
    order = np.lexsort((e, -w, -pr, -(w > 0).astype(np.int64)), axis=1)  # the last key is the primary one
    out[:] = order[:, :3]
    return out


def sample_irradiance_blended(bake: BakeData, points: np.ndarray, normals: np.ndarray,
                              view_dirs: np.ndarray | None = None, candidates: np.ndarray | None = None,
                              depth: str | None = None, params: SamplingParams | None = None) -> np.ndarray:
    """The GLSL function: irradiance (N, 3) float64 blended over up to 3 candidate volumes per
    point ((N, 3) int, -1 = none; None: `select_candidates`). See the GLSL header for the formula:
    the blend normalised by max(1, seen weight), the nearest volume's reach where the blend fades
    out, black beyond, clamped at 0."""
    pos = np.asarray(points, np.float64).reshape(-1, 3)
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    cand = select_candidates(bake, pos, n) if candidates is None else np.asarray(candidates, np.int64).reshape(-1, 3)
    count = len(bake.volumes)
    ok = (cand >= 0) & (cand < count)
    w = np.zeros(cand.shape)
    pr = np.zeros(cand.shape)
    dist = np.full(cand.shape, np.inf)
    for v in range(count):
        rows, cols = np.nonzero(ok & (cand == v))
        if len(rows):
            w[rows, cols] = volume_weight(bake, v, pos[rows], n[rows])
            pr[rows, cols] = bake.volumes[v].priority
            if bake.volumes[v].captured_count:
                dist[rows, cols] = volume_outside(bake.volumes[v], pos[rows])[0]
    views = None if view_dirs is None else np.asarray(view_dirs, np.float64).reshape(-1, 3)
    est = np.zeros(cand.shape + (3,))
    conf = np.zeros(cand.shape)
    for v in range(count):
        for k in range(3):
            rows = np.nonzero((cand[:, k] == v) & ok[:, k] & (w[:, k] > 0))[0]
            if len(rows):
                est[rows, k], _, conf[rows, k] = sample_volume_irradiance(
                    bake, v, pos[rows], n[rows], None if views is None else views[rows], depth, params,
                    with_confidence=True)
    a = w.copy()
    for k in range(3):
        for j in range(3):
            if j != k:
                suppress = ok[:, j] & ok[:, k] & (pr[:, j] > pr[:, k])
                a[:, k] = np.where(suppress, a[:, k] * (1.0 - w[:, j] * conf[:, j]), a[:, k])
    a = np.where(ok & (w > 0), a, 0.0)
    inner = np.einsum("nk,nkc->nc", a, est)
    blend_seen = (a * conf).sum(axis=1)
    blend_total = a.sum(axis=1)
    best = np.full(len(pos), np.inf)
    nearest_vol = np.full(len(pos), -1, np.int64)
    for k in range(3):   # the first candidate wins ties within TIE_FRACTION, as in the GLSL loop
        closer = ok[:, k] & (dist[:, k] < best * (1.0 - TIE_FRACTION))
        best = np.where(closer, dist[:, k], best)
        nearest_vol = np.where(closer, cand[:, k], nearest_vol)
    rest = np.zeros((len(pos), 3))
    reach = np.zeros(len(pos))
    for v in range(count):
        rows = np.nonzero((blend_total < 1.0) & (nearest_vol == v))[0]
        if len(rows):
            f = volume_reach_weight(bake, v, pos[rows])
            rows, f = rows[f > 0], f[f > 0]
            reach[rows] = f
            if len(rows):
                e, _ = sample_volume_irradiance(bake, v, pos[rows], n[rows],
                                                None if views is None else views[rows], depth, params)
                rest[rows] = ((1.0 - blend_total[rows]) * f)[:, None] * e
    # what neither the blend nor the nearest reach covers sees the sky (issue 11)
    outside = np.where(blend_total < 1.0, (1.0 - blend_total) * (1.0 - reach), 0.0)
    if np.any(bake.environment_sh != 0):
        rest += outside[:, None] * environment_irradiance(bake.environment_sh, n)
    return np.maximum(inner / np.maximum(1.0, blend_seen)[:, None] + rest, 0.0)


def environment_irradiance(env_sh: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N, 3) irradiance of the unoccluded sky of radiance SH env_sh (9, 3) for unit normals (N, 3)."""
    return sh_irradiance(np.asarray(env_sh, np.float64)[None], np.asarray(normals, np.float64))[0]


# ------------------------------------------------------------------------------ GPU upload

def volume_headers(bake: BakeData, depth: str | None = None, params: SamplingParams | None = None,
                   origin: np.ndarray | None = None) -> np.ndarray:
    """The ProbeVolumes SSBO contents: one ivec4 (volume count) then 8 vec4 per volume,
    as (1 + 8 V, 4) float32 (int fields stored bit-for-bit). Centres are relative to `origin`
    (3,) (None: the world origin), subtracted in float64 before the float32 cast."""
    params = params or SamplingParams()
    origin = np.zeros(3) if origin is None else np.asarray(origin, np.float64)
    mode = DEPTH_MODES[_resolve_depth(bake, depth)]
    out = np.zeros((1 + HEADER_VEC4S * len(bake.volumes), 4), np.float32)
    ints = out.view(np.int32)
    ints[0, 0] = len(bake.volumes)
    first = 0
    first_texel = 0
    for i, vol in enumerate(bake.volumes):
        k = volume_constants(vol, params)
        h = 1 + HEADER_VEC4S * i
        side = vol.depth.shape[1] if vol.depth is not None else 2
        out[h + 0] = [*(np.asarray(vol.center, np.float64) - origin), vol.blend_distance]
        out[h + 1] = [*vol.half_extents, vol.priority]
        out[h + 2] = [*vol.rotation[:, 0], k["normal_bias"]]
        out[h + 3] = [*vol.rotation[:, 1], k["view_bias"]]
        out[h + 4] = [*vol.rotation[:, 2], k["variance_floor"]]
        ints[h + 5] = [*vol.resolution, first]
        ints[h + 6] = [side, mode, vol.captured_count, first_texel]
        out[h + 7] = [*vol.cell_size, k["chebyshev_min"]]
        out[h + 8] = [1.0 if vol.sh_gradient is not None else 0.0, GRADIENT_CLAMP, 0.0, 0.0]
        first += vol.probe_count
        if vol.depth is not None:
            first_texel += vol.probe_count * side * side
    return out


class ProbeVolumesGpu:
    """A BakeData in the SSBOs of include/probe_sampling.glsl, made through a GpuContext.

    Positions and centres are uploaded relative to `origin` (3,) (None: the world origin), in
    float64 before the float32 cast, and the shader must be given points in the same frame
    (`run_sampling_shader` subtracts it): 1e5 m from the world origin float32 world coordinates
    are 8 mm apart, relative to a nearby origin they keep ~6e-8 of the distance to it.
    `bind()` binds them to the GLSL's default bindings (10..16) or to the given ones;
    `release()` frees them (the GpuContext frees them anyway when it ends)."""

    BINDINGS = {"volumes": 10, "positions": 11, "sh": 12, "depth": 13, "depth_sh": 14, "environment": 15,
                "gradient": 16}

    def __init__(self, gpu, bake: BakeData, depth: str | None = None, params: SamplingParams | None = None,
                 origin: np.ndarray | None = None) -> None:
        self.gpu = gpu
        self.bake = bake
        self.origin = np.zeros(3) if origin is None else np.asarray(origin, np.float64).reshape(3)
        self.depth = _resolve_depth(bake, depth)
        self.params = params or SamplingParams()
        _check_gpu_gradient(self.params)
        vols = bake.volumes
        pos = np.zeros((max(sum(v.probe_count for v in vols), 1), 4), np.float32)
        sh = np.zeros((len(pos), 9, 4), np.float32)
        depth_sh = np.zeros((len(pos), 9, 2), np.float32)
        # (probe, coeff, axis, rgb + pad): only when a volume carries gradients (its header says so)
        with_gradient = any(v.sh_gradient is not None for v in vols)
        gradient = np.zeros((len(pos) if with_gradient else 1, 9, 3, 4), np.float32)
        maps = []
        row = 0
        for v in vols:
            n = v.probe_count
            pos[row:row + n, :3] = np.asarray(v.positions, np.float64) - self.origin
            pos[row:row + n, 3] = v.state
            sh[row:row + n, :, :3] = v.sh
            if v.sh_window is not None:
                sh[row:row + n, 0, 3] = v.sh_window
            if v.depth_sh is not None:
                depth_sh[row:row + n] = v.depth_sh
            if v.sh_gradient is not None:
                gradient[row:row + n, :, :, :3] = np.asarray(v.sh_gradient).transpose(0, 2, 1, 3)
            if v.depth is not None:
                maps.append(np.asarray(v.depth, np.float32).reshape(-1, 2))
            row += n
        depth_maps = np.concatenate(maps) if maps else np.zeros((1, 2), np.float32)
        self.buffers = {
            "volumes": gpu.buffer(np.ascontiguousarray(volume_headers(bake, self.depth, self.params, self.origin))),
            "positions": gpu.buffer(np.ascontiguousarray(pos)),
            "sh": gpu.buffer(np.ascontiguousarray(sh)),
            "depth": gpu.buffer(np.ascontiguousarray(depth_maps)),
            "depth_sh": gpu.buffer(np.ascontiguousarray(depth_sh)),
            "environment": gpu.buffer(np.ascontiguousarray(environment_sh_rows(bake.environment_sh))),
            "gradient": gpu.buffer(np.ascontiguousarray(gradient)),
        }

    def bind(self, bindings: dict[str, int] | None = None) -> None:
        where = {**self.BINDINGS, **(bindings or {})}
        for key, buf in self.buffers.items():
            buf.bind_to_storage_buffer(where[key])

    def release(self) -> None:
        self.gpu.free(*self.buffers.values())
        self.buffers = {}


def _check_gpu_gradient(params: SamplingParams | None) -> None:
    if params is not None and params.gradient != GradientStep():
        raise ValueError("the GLSL extrapolates with the renderer's gradient step only (GradientStep's defaults); "
                         "sample other steps with use_gpu=False")


def environment_sh_rows(env_sh: np.ndarray) -> np.ndarray:
    """The ProbeEnvironment SSBO: (9, 4) float32, rgb radiance SH of the sky, w unused."""
    out = np.zeros((9, 4), np.float32)
    out[:, :3] = np.asarray(env_sh, np.float64).reshape(9, 3)
    return out


def run_sampling_shader(gpu, volumes: ProbeVolumesGpu, points: np.ndarray, normals: np.ndarray,
                        view_dirs: np.ndarray | None = None, candidates: np.ndarray | None = None,
                        mode: int = 0) -> np.ndarray:
    """shaders/sample_irradiance.comp over (N, 3) world points -> (N, 4) float32: MODE 0 blended
    irradiance, 1 sample_volume_irradiance of candidates[:, 0] (w = weight sum),
    2 volume_weight of candidates[:, 0] (in x). Points go up relative to `volumes.origin`."""
    pos = np.asarray(points, np.float64).reshape(-1, 3)
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    view = n if view_dirs is None else np.asarray(view_dirs, np.float64).reshape(-1, 3)
    cand = (select_candidates(volumes.bake, pos, n) if candidates is None
            else np.asarray(candidates, np.int32).reshape(len(pos), -1))
    prog = gpu.compute("sample_irradiance.comp", MODE=int(mode))
    volumes.bind()
    out = np.zeros((len(pos), 4), np.float32)
    size = min(max(len(pos), 1), _CHUNK)
    inputs_buf = gpu.buffer(reserve=size * 48)
    cand_buf = gpu.buffer(reserve=size * 16)
    result_buf = gpu.buffer(reserve=size * 16)
    try:
        for start in range(0, len(pos), _CHUNK):
            stop = min(len(pos), start + _CHUNK)
            m = stop - start
            packed = np.zeros((m, 3, 4), np.float32)
            packed[:, 0, :3] = pos[start:stop] - volumes.origin
            packed[:, 1, :3], packed[:, 2, :3] = n[start:stop], view[start:stop]
            c = np.full((m, 4), -1, np.int32)
            c[:, :cand.shape[1]] = cand[start:stop, :4]
            inputs_buf.write(packed.tobytes())
            cand_buf.write(c.tobytes())
            inputs_buf.bind_to_storage_buffer(0)
            cand_buf.bind_to_storage_buffer(1)
            result_buf.bind_to_storage_buffer(2)
            prog["point_count"] = m
            prog.run(group_x=(m + 63) // 64)
            out[start:stop] = np.frombuffer(result_buf.read(size=m * 16), np.float32).reshape(m, 4)
    finally:
        gpu.free(inputs_buf, cand_buf, result_buf)
    return out


def sample_irradiance(bake_dir: Path | str | BakeData, points: np.ndarray, normals: np.ndarray,
                      use_gpu: bool = True, depth: str | None = None, view_dirs: np.ndarray | None = None,
                      params: SamplingParams | None = None, gpu=None) -> np.ndarray:
    """Irradiance E (N, 3) float64 at world points (N, 3) with normals (N, 3) (normalised here),
    through the three-volume blend and the probe sampling function (CONTRACT.md `probebake
    sample`). Raises ValueError for mismatched shapes, non-finite input, zero normals, an
    unknown / missing depth kind or, with use_gpu, a gradient step (params.gradient) other than
    the renderer's.

    use_gpu runs shaders/sample_irradiance.comp (on `gpu`, or a GpuContext made and released
    here); without a GL context it falls back to the numpy twin. depth: see the module note."""
    bake = bake_dir if isinstance(bake_dir, BakeData) else load_bake(bake_dir)
    pos = np.asarray(points, np.float64).reshape(-1, 3)
    n = np.asarray(normals, np.float64).reshape(-1, 3)
    if pos.shape != n.shape:
        raise ValueError(f"points {pos.shape} and normals {n.shape} differ in shape")
    if not (np.isfinite(pos).all() and np.isfinite(n).all()):
        raise ValueError("points and normals must be finite numbers")
    length = np.linalg.norm(n, axis=1, keepdims=True)
    if (length < 1e-12).any():
        raise ValueError("normals hold zero-length vectors")
    n = n / length
    if view_dirs is not None:
        view_dirs = np.asarray(view_dirs, np.float64).reshape(-1, 3)
        view_dirs = view_dirs / np.maximum(np.linalg.norm(view_dirs, axis=1, keepdims=True), 1e-300)
    _resolve_depth(bake, depth)
    if len(pos) == 0 or not bake.volumes:
        return np.zeros((len(pos), 3))
    if use_gpu:   # ProbeVolumesGpu refuses a gradient step the GLSL lacks; the numpy twin takes any
        if gpu is not None:
            return _sample_on(gpu, bake, pos, n, view_dirs, depth, params)
        from .gpu import GpuContext
        try:
            ctx = GpuContext()
        except RuntimeError:
            ctx = None
        if ctx is not None:
            with ctx:
                return _sample_on(ctx, bake, pos, n, view_dirs, depth, params)
    return sample_irradiance_blended(bake, pos, n, view_dirs, None, depth, params)


def sampling_origin(bake: BakeData) -> np.ndarray:
    """(3,) float64 the mean of the volumes' centres: the frame `sample_irradiance` samples in."""
    if not bake.volumes:
        return np.zeros(3)
    return np.mean([np.asarray(v.center, np.float64) for v in bake.volumes], axis=0)


def _sample_on(gpu, bake, pos, n, view_dirs, depth, params) -> np.ndarray:
    # relative to the volumes' mean centre (float32 precision far from the world origin)
    volumes = ProbeVolumesGpu(gpu, bake, depth, params, sampling_origin(bake))
    try:
        return run_sampling_shader(gpu, volumes, pos, n, view_dirs)[:, :3].astype(np.float64)
    finally:
        volumes.release()
