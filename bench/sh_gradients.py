"""Experiment (issue 9): does interpolating with per-probe translational SH gradients help receivers?

`python -m bench.sh_gradients [--cases c8,b8] [--sources fd,nb,capture] [--step 0.25]` gives every
probe of each case's lattice a translational gradient dSH/dx_k (N, 3, 9, 3) from one of three sources:

- `fd`: finite differences of captures: the lattice baked again shifted by +-h along x, y, z
  (h = step x the smallest cell; central where both shifted captures moved by ~h along k only,
  one-sided where one did, 0 where none did: probes whose relocation differs); 6 extra bakes;
- `nb`: least squares over the probe's captured lattice neighbours that it sees (no extra capture);
- `capture`: Annen et al. 2004's gradient from the one capture: every cube texel's radiance L,
  direction w, hit distance r and hit normal n (facing the probe, cos = -n.w), the seen surfaces
  held fixed, d c_k / dp = sum L dOmega [2 Y_k w - (I - w w^T) grad Y_k + Y_k (I - w w^T) n / cos] / r,
  plus the analytic emitters' SH (renderer/emitters.py, added outside the capture) by central
  differences at +-1 mm (same seed); sky and punctual terms get none (the bench scenes have neither).
  Read from the atlas through a hook on renderer.capture.light_refine_project; with --validate D
  the texel part is also differenced from two real captures at +-D m per axis and compared,

and samples the receivers of bench/receivers.py with

    E_i = max(0, Y(n) . (SH_i + sum_k G_ik d_k)),  d = (x - p_i) x min(1, reach x r_i / |x - p_i|)

in place of each probe's Y(n) . SH_i, with the sampling pass's own weights, visibility and
confidence (renderer.sampling's numpy twin, patched for the run; nothing in renderer/ changes).
r_i is the probe's nearest hit distance (the minimum of its octahedral mean depth): a gradient
holds over about that distance (Annen et al. 2004's mid-range assumption); reach None leaves d
unlimited. `hermite` scales d by the probe's trilinear weight (a cubic-Hermite-like damping);
`clamp` r keeps each E_i within [E0_i / r, E0_i r], E0_i = max(0, Y(n) . SH_i) (0 where E0_i is).
Each variant runs with both gradients: `fd_*` the shifted captures', `nb_*` least-squares
differences of the probe's seen lattice neighbours (no extra capture; `neighbour_gradients`).

Measured on wip-grad (3acba1f + this file; receivers' 512 points per scene, 2^15-ray references):
receiver rel_rms % (all; up / down / side) with the capture gradient, variants none | reach1 |
hermite | hermite clamp 1.25 | hermite half clamp 1.25:

    Cornell 4x3x4     24.05 | 23.92 | 13.78 | 18.85 | 19.63
                      19.0/15.5/25.6 | 29.3/15.2/22.2 | 19.1/12.7/11.5 | 19.3/12.7/18.8 | 17.6/13.4/20.3
    Cornell 8x6x8      5.55 |  4.74 |  4.24 |  4.38 |  4.49
                      5.9/5.8/5.3 | 4.7/4.8/4.7 | 5.2/3.7/3.9 | 5.0/3.7/4.2 | 5.2/4.5/4.2
    Cornell 12x9x12    4.02 |  3.38 |  4.31 |  3.63 |  3.69
                      6.4/2.9/2.9 | 4.5/2.7/2.9 | 5.9/2.1/3.8 | 5.3/2.1/3.0 | 5.8/2.2/2.8
    furnished 4x3x4   30.07 | 26.48 | 16.14 | 23.66 | 25.07
                      17.6/11.1/33.9 | 13.2/17.2/29.8 | 14.0/15.9/16.5 | 14.1/8.4/26.7 | 15.7/9.2/28.2
    furnished 8x6x8    8.43 |  8.25 |  6.90 |  7.38 |  7.41
                      5.4/5.6/9.3 | 5.3/9.7/8.6 | 4.0/9.5/7.1 | 4.3/6.3/8.1 | 4.6/5.9/8.1

Unclamped variants each regress somewhere (reach1: up-facing at 4x3x4, down-facing in the
furnished box; hermite: 12x9x12, then worse than 8x6x8). The clamped hermite variants improve
every case's total and nearly every orientation (hermite half clamp 1.25: only the furnished
box's down-facing receivers, 5.6 -> 5.9). Closed-room outside / inside stays 0.0000% and
sampled irradiance >= 0 in every variant. Gradient sources: `fd` with step 0.25 cell is about
the capture gradient (reach1 4.80 at 8x6x8) and shrinks with the step (0.05 and 0.1: 5.17);
`nb` (neighbours) does less (best 8x6x8: 5.12).

The `hermite clamp 1.25` variant with the capture gradient is what the renderer now bakes and
samples (settings `probe_gradients`, renderer/sh_gradient.py, probes.npz v{i}_sh_gradient); this
experiment bakes with it off and keeps its own hooks.

Prints receiver rel_rms (bench/receivers.py's metric, its receivers and cached references) per
variant and the closed room's outside / inside ratio; writes nothing unless --out is given.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from unittest import mock

import numpy as np

import renderer.bake as bake_module
import renderer.capture as capture_module
import renderer.ray_capture as ray_capture_module
import renderer.sampling as sampling
from bench.receivers import HIDDEN_FRACTION, OFFSET, receiver_set, rel_rms
from renderer.bake import bake_scene
from renderer.sh import LAMBERT, laplacian_window, sh_basis
from renderer.sh_gradient import texel_terms
from tests import scenes

# name -> (scene builder, box min, box max, resolution, receiver region, receiver seed): as bench/receivers.py
CASES = {
    "c4": ("cornell", [-1, 0, -1], [1, 2, 1], [4, 3, 4]),
    "c8": ("cornell", [-1, 0, -1], [1, 2, 1], [8, 6, 8]),
    "c12": ("cornell", [-1, 0, -1], [1, 2, 1], [12, 9, 12]),
    "b4": ("box", [0, 0, 0], [2.4, 2.2, 2.0], [4, 3, 4]),
    "b8": ("box", [0, 0, 0], [2.4, 2.2, 2.0], [8, 6, 8]),
}
# (name, gradient scale, reach in nearest-hit distances or None, hermite damping, clamp ratio or None)
VARIANTS = [("none", 0.0, None, False, None), ("full", 1.0, None, False, None), ("reach0.5", 1.0, 0.5, False, None),
            ("reach1", 1.0, 1.0, False, None), ("reach2", 1.0, 2.0, False, None), ("hermite", 1.0, None, True, None),
            ("hermite_reach1", 1.0, 1.0, True, None), ("hermite_clamp1.25", 1.0, None, True, 1.25),
            ("hermite_half_clamp1.25", 0.5, None, True, 1.25)]


def _receivers(kind: str) -> tuple:
    """bench/receivers.py's receivers of the scene (same generators, so its cached references)."""
    rays, count = 1 << 15, 512
    if kind == "cornell":
        scene = scenes.cornell_room(point_light=False)
        rec = receiver_set(scene, ([-0.999, 0.0, -0.999], [0.999, 2.0, 0.999]), rays, count,
                           np.random.default_rng(7))
    else:
        scene = scenes.furnished_box()
        rec = receiver_set(scene, ([0.001, 0.0, 0.001], [2.399, 2.2, 1.999]), rays, count,
                           np.random.default_rng(5))
    pts, nrm, e_ref, _ = rec
    keep = e_ref.mean(axis=1) > HIDDEN_FRACTION * e_ref.mean()
    return scene, pts[keep], nrm[keep], e_ref[keep]


def _bake(scene, lo, hi, res, work: Path) -> sampling.BakeData:
    out = Path(tempfile.mkdtemp(dir=work))
    # the bake's own gradients off: this experiment hooks the capture and patches the sampling itself
    bake_scene(scene, [{"min": list(lo), "max": list(hi), "resolution": list(res)}], out, preset="default",
               settings={"probe_gradients": False})
    return sampling.load_bake(out)


def finite_difference_gradients(scene, lo, hi, res, step: float, work: Path) -> tuple[sampling.BakeData, np.ndarray]:
    """The bake and (N, 3, 9, 3) dSH/dx_k of its probes from captures of lattices shifted by +-h e_k."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    h = step * float(((hi - lo) / (np.asarray(res) - 1)).min())
    base = _bake(scene, lo, hi, res, work)
    v0 = base.volumes[0]
    grad = np.zeros((len(v0.sh), 3, 9, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        slopes, moved = [], []
        for sign in (1.0, -1.0):
            v = _bake(scene, lo + sign * e, hi + sign * e, res, work).volumes[0]
            d = v.positions - v0.positions
            ok = (np.abs(np.abs(d[:, k]) - h) < 0.2 * h) & (np.linalg.norm(np.delete(d, k, 1), axis=1) < 0.2 * h) \
                & (v.state <= 1) & (v0.state <= 1)
            slopes.append((v.sh - v0.sh) / np.where(ok, d[:, k], 1.0)[:, None, None])
            moved.append(ok[:, None, None])
        grad[:, k] = np.where(moved[0] & moved[1], 0.5 * (slopes[0] + slopes[1]),
                              np.where(moved[0], slopes[0], np.where(moved[1], slopes[1], 0.0)))
    return base, grad


COS_MIN = 1e-3   # the 1/cos term's floor at grazing texels (a silhouette's side; a plane's sum stays exact)


def atlas_gradients(atlas, count: int, face_normals: np.ndarray) -> np.ndarray:
    """(count, 3, 9, 3) the capture gradient of the atlas's first `count` probes (module note);
    face_normals (T, 3) of the scene's triangles (the aux target's hit codes index them)."""
    w, y_solid, part = texel_terms(atlas.resolution)   # the bake's own terms, dOmega included
    direction_part = part.reshape(-1, 3, 9)
    color = atlas.read_cubes(count).reshape(count, -1, 4).astype(np.float64)
    code = np.rint(atlas.read_cubes(count, atlas.aux).reshape(count, -1, 4)[..., 3]).astype(np.int64)
    radiance, r = color[..., :3], color[..., 3]
    hit = (r > 0) & (code != -1)
    fn = face_normals[np.clip(np.where(code >= 0, code, -2 - code), 0, len(face_normals) - 1)]
    side = np.einsum("btj,tj->bt", fn, w)
    n = -np.where(side > 0, 1.0, -1.0)[..., None] * fn
    cos = np.maximum(-np.einsum("btj,tj->bt", n, w), COS_MIN)
    tangent = n - w[None] * np.einsum("btj,tj->bt", n, w)[..., None]
    scale = np.where(hit, 1.0 / np.where(hit, r, 1.0), 0.0)
    g = np.einsum("bt,btc,tjk->bjkc", scale, radiance, direction_part)
    return g + np.einsum("bt,btc,tk,btj->bjkc", scale / cos, radiance, y_solid, tangent)


def capture_gradients(scene, lo, hi, res, work: Path, validate: float = 0.0):
    """Bake the lattice and take each captured probe's capture gradient (module note) -> (bake,
    (N, 3, 9, 3) gradient, validation dict: with validate > 0 the texel part against central
    differences of two captures at +-validate m, by probe state)."""
    parts: dict[str, list] = {"texel": [], "emitter": [], "fd": []}
    normals = np.asarray(scene.face_normals, np.float64)
    original_project, original_emitters = capture_module.light_refine_project, bake_module.probe_emitter_sh

    def project(capture, positions, edge_hits=None):
        out = original_project(capture, positions, edge_hits)
        parts["texel"].append((np.array(positions, float), atlas_gradients(capture.atlas, len(positions), normals)))
        if validate > 0:
            kept = capture.last_hits
            g = np.zeros((len(positions), 3, 9, 3))
            for j in range(3):
                e = np.eye(3)[j] * validate
                sh = []
                for sign in (1.0, -1.0):
                    capture.render(positions + sign * e)
                    sh.append(original_project(capture, positions + sign * e, None)[0])
                g[:, j] = (sh[0] - sh[1]) / (2 * validate)
            capture.last_hits = kept   # the bake keeps the unshifted capture's hit records
            parts["fd"].append((np.array(positions, float), g))
        return out

    def emitter_sh(positions, emitters, caster, samples, seed, eps):
        g = np.zeros((len(positions), 3, 9, 3))
        for j in range(3):
            e = np.eye(3)[j] * 1e-3
            g[:, j] = (original_emitters(positions + e, emitters, caster, samples, seed, eps)
                       - original_emitters(positions - e, emitters, caster, samples, seed, eps)) / 2e-3
        parts["emitter"].append((np.array(positions, float), g))
        return original_emitters(positions, emitters, caster, samples, seed, eps)

    with mock.patch.object(capture_module, "light_refine_project", project), \
            mock.patch.object(ray_capture_module, "light_refine_project", project), \
            mock.patch.object(bake_module, "probe_emitter_sh", emitter_sh):
        bake = _bake(scene, lo, hi, res, work)
    vol = bake.volumes[0]
    origin = (scene.bounds[0] + scene.bounds[1]) / 2   # the bake's local frame
    captured = np.nonzero(vol.state <= 1)[0]
    found = {}
    for key, rows in parts.items():
        if not rows:
            continue
        at = np.concatenate([p for p, _ in rows]) + origin
        g = np.concatenate([g for _, g in rows])
        gap = np.linalg.norm(vol.positions[captured, None, :] - at[None], axis=2)
        match = gap.argmin(axis=1)
        if gap[np.arange(len(captured)), match].max() > 1e-6:
            raise RuntimeError(f"{key}: a captured probe has no hooked capture")
        full = np.zeros((len(vol.sh), 3, 9, 3))
        full[captured] = g[match]
        found[key] = full
    grad = found["texel"] + found.get("emitter", 0.0)
    check = {}
    if "fd" in found:
        y = sh_basis(np.concatenate([np.eye(3), -np.eye(3)])) * LAMBERT
        a, f = (np.einsum("dk,njkc->ndjc", y, found[k]) for k in ("texel", "fd"))
        for name, m in (("valid", vol.state == 0), ("relocated", vol.state == 1)):
            if m.any():
                check[name] = {"probes": int(m.sum()),
                               "rel_rms_diff": float(np.sqrt(np.mean((a[m] - f[m]) ** 2) / np.mean(f[m] ** 2))),
                               "correlation": float(np.corrcoef(a[m].ravel(), f[m].ravel())[0, 1])}
    return bake, grad, check


def neighbour_gradients(vol: sampling.VolumeData, visible_fraction: float = 0.9) -> np.ndarray:
    """(N, 3, 9, 3) least-squares dSH/dx of each captured probe from its captured lattice neighbours
    (+-1 along each axis) that it sees: the octahedral mean depth towards the neighbour's capture point
    is at least visible_fraction of its distance. Central differences on a regular lattice (Catmull-Rom
    tangents); the minimum-norm solution (0 along directions no seen neighbour spans)."""
    assert vol.depth is not None
    res = np.asarray(vol.resolution, np.int64)
    n = len(vol.sh)
    ijk = np.stack(np.unravel_index(np.arange(n), tuple(res[::-1])), axis=1)[:, ::-1]   # x fastest
    ok = vol.state <= 1
    rows, cols = [], []
    for k in range(3):
        for sign in (-1, 1):
            nb = ijk.copy()
            nb[:, k] += sign
            inside = (nb[:, k] >= 0) & (nb[:, k] < res[k])
            j = nb[:, 0] + res[0] * (nb[:, 1] + res[1] * nb[:, 2])
            i = np.nonzero(inside & ok)[0]
            j = j[i]
            keep = ok[j]
            rows.append(i[keep])
            cols.append(j[keep])
    i, j = np.concatenate(rows), np.concatenate(cols)
    d = vol.positions[j] - vol.positions[i]
    dist = np.linalg.norm(d, axis=1)
    mean = sampling.depth_moments_octahedral(vol.depth, i, d / np.maximum(dist, 1e-30)[:, None])[:, 0]
    seen = mean >= visible_fraction * dist
    i, j, d = i[seen], j[seen], d[seen]
    ata = np.zeros((n, 3, 3))
    atb = np.zeros((n, 3, 9, 3))
    np.add.at(ata, i, d[:, :, None] * d[:, None, :])
    np.add.at(atb, i, d[:, :, None, None] * (vol.sh[j] - vol.sh[i])[:, None])
    pinv = np.linalg.pinv(ata, rcond=1e-6)
    return np.einsum("nij,njkc->nikc", pinv, atb)


def gradient_volume_irradiance(vol: sampling.VolumeData, grad: np.ndarray, reach: float | None, hermite: bool,
                               clamp: float | None, bake, volume, points, normals, view_dirs=None, depth=None,
                               params=None, with_confidence=False):
    """renderer.sampling.sample_volume_irradiance with each probe's irradiance extrapolated by its
    gradient (module note); other volumes go to the original function."""
    if bake.volumes[volume] is not vol:
        return _ORIGINAL(bake, volume, points, normals, view_dirs, depth, params, with_confidence)
    params = params or sampling.SamplingParams()
    mode = sampling.DEPTH_MODES[sampling._resolve_depth(bake, depth)]
    k = sampling.volume_constants(vol, params)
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
    assert vol.depth is not None
    nearest = vol.depth[:, 1:-1, 1:-1, 0].reshape(len(vol.sh), -1).min(axis=1)
    total, wsum, seen, open_say, wsum_open = (np.zeros((len(pos), 3)), *(np.zeros(len(pos)) for _ in range(4)))
    for i in range(8):
        off = np.array([i & 1, (i >> 1) & 1, (i >> 2) & 1])
        idx = base + off
        tri = np.prod(np.where(off == 1, alpha, 1.0 - alpha), axis=1)
        probe = idx[:, 0] + res[0] * (idx[:, 1] + res[1] * idx[:, 2])
        win = laplacian_window(vol.sh_window[probe])[:, :, None] if vol.sh_window is not None else 1.0
        x = vol.positions[probe]
        d = pos - x
        if reach is not None:
            d = d * np.minimum(1.0, reach * nearest[probe] / np.maximum(np.linalg.norm(d, axis=1), 1e-12))[:, None]
        if hermite:
            d = d * tri[:, None]
        e0 = np.maximum(np.einsum("nk,nkc->nc", y_n, vol.sh[probe] * win), 0.0)
        e = np.maximum(np.einsum("nk,nkc->nc", y_n, (vol.sh[probe] + np.einsum("nj,njkc->nkc", d, grad[probe])) * win),
                       0.0)
        if clamp is not None:
            e = np.clip(e, e0 / clamp, e0 * clamp)
        captured = vol.state[probe] <= 1
        dir_to_probe, d_capture = sampling._normalize(x - pos, n)
        grid = vol.center + (idx * vol.cell_size - vol.half_extents) @ vol.rotation.T
        tri = tri * sampling.relocation_factor(np.linalg.norm(grid - pos, axis=1), d_capture, cell_min)
        wrap = (np.einsum("ij,ij->i", dir_to_probe, n) + 1.0) * 0.5
        w = wrap * wrap + sampling.BACKFACE_FLOOR
        wsum_open += np.where(captured, sampling.crush(w) * tri, 0.0)
        visible = np.ones(len(pos))
        if mode:
            scale = np.minimum(1.0, sampling.BIAS_REACH * d_capture / np.maximum(bias_length, 1e-30))
            u, dist = sampling._normalize(pos + bias * scale[:, None] - x, n)
            visible = sampling.visibility_octahedral(vol.depth, probe, u, dist, k["variance_floor"])
            w = w * np.maximum(visible, k["chebyshev_min"])
        w = np.where(captured, sampling.crush(w) * tri, 0.0)
        total += w[:, None] * e
        wsum += w
        front = np.maximum(np.einsum("ij,ij->i", dir_to_probe, n), 0.0) ** 2
        say = np.where(captured, np.sqrt(np.sqrt(tri)), 0.0)
        seen += say * front * visible
        open_say += say * (front + sampling.CONFIDENCE_FLOOR)

    def share(part, whole, fraction):
        return np.where(whole > 0, np.clip(part / (fraction * np.where(whole > 0, whole, 1.0)), 0, 1), 0)
    confidence = sampling.crush(np.maximum(share(seen, open_say, sampling.CONFIDENCE_FRACTION),
                                           share(wsum, wsum_open, sampling.CELL_CONFIDENCE_FRACTION)))
    out = np.where((wsum > sampling.WEIGHT_EPS)[:, None],
                   confidence[:, None] * total / np.maximum(wsum, sampling.WEIGHT_EPS)[:, None], 0.0)
    return (out, wsum, confidence) if with_confidence else (out, wsum)


_ORIGINAL = sampling.sample_volume_irradiance


@contextmanager
def gradient_sampling(vol: sampling.VolumeData, grad: np.ndarray, reach: float | None, hermite: bool,
                      clamp: float | None = None):
    """renderer.sampling's blend with `vol`'s probes extrapolated by `grad` (N, 3, 9, 3), for the block."""
    def patched(*args, **kwargs):
        return gradient_volume_irradiance(vol, grad, reach, hermite, clamp, *args, **kwargs)
    with mock.patch.object(sampling, "sample_volume_irradiance", patched):
        yield


def shell_points(lo, hi, rng) -> tuple[np.ndarray, ...]:
    """(outer points, normals, inner points, normals) OFFSET off a closed box's walls (bench/receivers.py)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    po, no, pi, ni = [], [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = rng.uniform(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo), (60, 3))
            p[:, axis] = hi[axis] if sign > 0 else lo[axis]
            nn = np.zeros((60, 3))
            nn[:, axis] = sign
            po.append(p + OFFSET * nn)
            no.append(nn)
            pi.append(p - OFFSET * nn)
            ni.append(-nn)
    return tuple(np.concatenate(a) for a in (po, no, pi, ni))


def run(cases: list[str], step: float, sources: list[str], validate: float) -> dict:
    out: dict = {"step_cells": step, "cases": {}, "validation": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for key in cases:
            kind, lo, hi, res = CASES[key]
            scene, pts, nrm, e_ref = _receivers(kind)
            bake, grad_capture, check = capture_gradients(scene, lo, hi, res, Path(tmp), validate)
            vol = bake.volumes[0]
            grads = {"capture": grad_capture, "nb": neighbour_gradients(vol)}
            if "fd" in sources:
                fd_bake, grads["fd"] = finite_difference_gradients(scene, lo, hi, res, step, Path(tmp))
                if not np.array_equal(fd_bake.volumes[0].sh, vol.sh):
                    raise RuntimeError("the hooked bake differs from the plain one")
            grads = {k: grads[k] for k in sources}
            if check:
                out["validation"][key] = check
                print(f"{key}: capture gradient (texels) against captures at +-{validate} m: {check}")
            groups = {"all": np.ones(len(pts), bool), "up": nrm[:, 1] > 0.7, "down": nrm[:, 1] < -0.7,
                      "side": np.abs(nrm[:, 1]) <= 0.7}
            shell = shell_points(lo, hi, np.random.default_rng(1)) if kind == "cornell" else None
            rows = {}
            for (name, scale, reach, hermite, clamp), source in [(v, g) for g in grads for v in VARIANTS]:
                if name == "none" and source != sources[0]:
                    continue
                name = name if name == "none" else f"{source}_{name}"
                with gradient_sampling(vol, grads[source] * scale, reach, hermite, clamp):
                    e = sampling.sample_irradiance(bake, pts, nrm, use_gpu=False)
                    row = {g: rel_rms(e[m], e_ref[m]) for g, m in groups.items()}
                    row["min_irradiance"] = float(e.min())
                    if shell is not None:
                        e_out = sampling.sample_irradiance(bake, shell[0], shell[1], use_gpu=False)
                        e_in = sampling.sample_irradiance(bake, shell[2], shell[3], use_gpu=False)
                        row["outside_over_inside"] = float(e_out.mean() / e_in.mean())
                rows[name] = row
                print(f"{key} step {step}: {name:30s} " + " ".join(
                    f"{g}={100 * v:.2f}%" for g, v in row.items() if g in groups)
                    + f" min={row['min_irradiance']:.3g}"
                    + (f" out/in={100 * row['outside_over_inside']:.4f}%" if shell is not None else ""), flush=True)
            out["cases"][key] = rows
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="c4,c8,c12,b8", help=f"comma list of {', '.join(CASES)}")
    ap.add_argument("--step", type=float, default=0.25, help="finite-difference step, in smallest cells")
    ap.add_argument("--sources", default="capture,nb,fd", help="comma list of capture, nb, fd")
    ap.add_argument("--validate", type=float, default=0.0,
                    help="also difference two captures at +-this many metres per axis (0: no)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"unknown cases {unknown}; known: {', '.join(CASES)}")
    if not args.step > 0:
        ap.error("--step must be > 0")
    sources = [c for c in args.sources.split(",") if c]
    if not sources or set(sources) - {"capture", "nb", "fd"}:
        ap.error("--sources takes capture, nb, fd")
    result = run(cases, args.step, sources, args.validate)
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
