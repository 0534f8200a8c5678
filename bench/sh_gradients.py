"""Experiment (issue 9): does interpolating with per-probe translational SH gradients help receivers?

`python -m bench.sh_gradients [--cases c8,b8] [--sources capture,nb,fd] [--step 0.25] [--quick]`
bakes each case's lattice (default preset, `probe_gradients` on: the renderer's gradients) and
samples bench/receivers.py's receivers of its scene (`cornell_receivers`, `box_receivers`, their
cached references and its `errors` metric) with each probe's irradiance extrapolated by a
translational gradient dSH/dx_k (N, 3, 9, 3) from one of three sources:

- `capture`: the bake's own (renderer/sh_gradient.py: Annen et al. 2004's gradient of the capture's
  texels plus the analytic emitters' by central differences; probes.npz v{i}_sh_gradient);
- `fd`: finite differences of captures: the lattice baked again shifted by +-h along x, y, z
  (h = step x the smallest cell; central where both shifted captures moved by ~h along k only,
  one-sided where one did, 0 where none did: probes whose relocation differs); 6 extra bakes;
  with `capture` also run, the two are compared per probe state (`gradient_agreement`);
- `nb`: least squares over the probe's captured lattice neighbours that it sees (no extra capture),

and the variants of renderer.sampling's gradient step (`GradientStep`, numpy twin; the renderer's
is the default, the GLSL implements only it):

    E_i = max(0, Y(n) . (SH_i + s G_i d_i)),  d_i = (x - p_i) x min(1, reach x r_i / |x - p_i|)

in place of each probe's Y(n) . SH_i, with the sampling pass's own weights, visibility and
confidence. r_i is the probe's nearest hit distance (renderer.sampling.nearest_hit: the minimum of
its octahedral mean depth): a gradient holds over about that distance (Annen et al. 2004's
mid-range assumption); reach None leaves d unlimited. `hermite` scales d by the probe's trilinear
weight (a cubic-Hermite-like damping); `clamp` c keeps each E_i within [E0_i / c, E0_i c],
E0_i = max(0, Y(n) . SH_i); s (`half`: 0.5) scales the gradient. `none` samples the bake without
its gradients (the renderer with `probe_gradients` off).

Measured on wip-grad (3acba1f + this file's first form, its own copy of the sampler, whose `none`
clamped each probe's E_i at 0; receivers' 512 points per scene, 2^15-ray references):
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

Rerun on 99a9f78 with this form (same receivers and references; every variant's figure equals
the first form's run on the same commit within 4e-8): all % none | capture hermite clamp 1.25 |
fd hermite clamp 1.25: Cornell 4x3x4 24.18 | 18.96 | 17.57, 8x6x8 5.66 | 4.44 | -, furnished
8x6x8 8.57 | 7.47 | 7.37; the 8x6x8 capture figures are bench/receivers.py's rows (4.4388, 7.4678%).

The `hermite clamp 1.25` variant with the capture gradient is what the renderer bakes and samples
(settings `probe_gradients`, renderer/sh_gradient.py, probes.npz v{i}_sh_gradient); here it is
the bake sampled with the default SamplingParams, i.e. bench/receivers.py's figure for the case.
Until this bench's refactor it carried its own capture hook, a `--validate D` check of the texel
part against two captures at +-D m per probe (now tests/test_sh_gradient.py's shifted-bake test)
and a copy of the sampler's corner loop.

Prints receiver rel_rms (bench/receivers.py's metric, its receivers and cached references) per
variant and the closed room's outside / inside ratio; writes nothing unless --out is given.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.receivers import (
    box_receivers,
    budget,
    cornell_receivers,
    errors,
    in_lattice,
    outside_over_inside,
    shell_points,
    timed_bake,
    visible_receivers,
)
from renderer import sampling
from renderer.sampling import GradientStep, SamplingParams
from renderer.sh import LAMBERT, sh_basis

# name -> (scene: bench/receivers.py's cornell_receivers or box_receivers, box min, box max, resolution)
CASES = {
    "c4": ("cornell", [-1, 0, -1], [1, 2, 1], [4, 3, 4]),
    "c8": ("cornell", [-1, 0, -1], [1, 2, 1], [8, 6, 8]),
    "c12": ("cornell", [-1, 0, -1], [1, 2, 1], [12, 9, 12]),
    "b4": ("box", [0, 0, 0], [2.4, 2.2, 2.0], [4, 3, 4]),
    "b8": ("box", [0, 0, 0], [2.4, 2.2, 2.0], [8, 6, 8]),
}
UNCLAMPED = GradientStep(hermite=False, clamp=None)
# (name, gradient scale, the sampler's gradient step); GradientStep() is the renderer's
VARIANTS = [("full", 1.0, UNCLAMPED), ("reach0.5", 1.0, replace(UNCLAMPED, reach=0.5)),
            ("reach1", 1.0, replace(UNCLAMPED, reach=1.0)), ("reach2", 1.0, replace(UNCLAMPED, reach=2.0)),
            ("hermite", 1.0, GradientStep(clamp=None)), ("hermite_reach1", 1.0, GradientStep(clamp=None, reach=1.0)),
            ("hermite_clamp1.25", 1.0, GradientStep()), ("hermite_half_clamp1.25", 0.5, GradientStep())]
SOURCES = ("capture", "nb", "fd")


def _volumes(lo, hi, res) -> list[dict]:
    return [{"min": list(map(float, lo)), "max": list(map(float, hi)), "resolution": list(res)}]


def finite_difference_gradients(scene, lo, hi, res, step: float, base: sampling.VolumeData, work: Path) -> np.ndarray:
    """(N, 3, 9, 3) dSH/dx_k of the probes of `base` (the case's bake) from bakes of its lattice
    shifted by +-h e_k (module note)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    h = step * float(((hi - lo) / (np.asarray(res) - 1)).min())
    grad = np.zeros((len(base.sh), 3, 9, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        slopes, moved = [], []
        for sign in (1.0, -1.0):
            # without their own gradients (probe_gradients leaves sh and positions bit-identical: checked)
            out, _, _ = timed_bake(scene, _volumes(lo + sign * e, hi + sign * e, res), work, "default",
                                   {"probe_gradients": False})
            v = sampling.load_bake(out).volumes[0]
            d = v.positions - base.positions
            ok = (np.abs(np.abs(d[:, k]) - h) < 0.2 * h) & (np.linalg.norm(np.delete(d, k, 1), axis=1) < 0.2 * h) \
                & (v.state <= 1) & (base.state <= 1)
            slopes.append((v.sh - base.sh) / np.where(ok, d[:, k], 1.0)[:, None, None])
            moved.append(ok[:, None, None])
        grad[:, k] = np.where(moved[0] & moved[1], 0.5 * (slopes[0] + slopes[1]),
                              np.where(moved[0], slopes[0], np.where(moved[1], slopes[1], 0.0)))
    return grad


def gradient_agreement(vol: sampling.VolumeData, grad: np.ndarray, reference: np.ndarray) -> dict:
    """grad against reference (N, 3, 9, 3) in irradiance along +-x, +-y, +-z, per probe state
    (valid, relocated): rel_rms of the difference and the correlation."""
    y = sh_basis(np.concatenate([np.eye(3), -np.eye(3)])) * LAMBERT
    a, f = (np.einsum("dk,njkc->ndjc", y, g) for g in (grad, reference))
    out = {}
    for name, m in (("valid", vol.state == 0), ("relocated", vol.state == 1)):
        if m.any():
            out[name] = {"probes": int(m.sum()),
                         "rel_rms_diff": float(np.sqrt(np.mean((a[m] - f[m]) ** 2) / np.mean(f[m] ** 2))),
                         "correlation": float(np.corrcoef(a[m].ravel(), f[m].ravel())[0, 1])}
    return out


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


def with_gradient(bake: sampling.BakeData, grad: np.ndarray | None) -> sampling.BakeData:
    """The one-volume bake with its probes' gradient replaced by grad (N, 3, 9, 3) or None."""
    return replace(bake, volumes=[replace(bake.volumes[0], sh_gradient=grad)])


def run(cases: list[str], step: float, sources: list[str], quick: bool = False) -> dict:
    rays, count = budget(quick)
    out: dict = {"step_cells": step, "reference_rays_per_receiver": rays, "receivers_per_scene": count,
                 "cases": {}, "validation": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for key in cases:
            kind, lo, hi, res = CASES[key]
            scene, receivers = cornell_receivers(rays, count) if kind == "cornell" else box_receivers(rays, count)
            (pts, nrm, e_ref, e_l2), _ = visible_receivers(receivers)
            bake_dir, _, _ = timed_bake(scene, _volumes(lo, hi, res), Path(tmp), "default",
                                        {"probe_gradients": True})
            bake = sampling.load_bake(bake_dir)
            vol = bake.volumes[0]
            assert vol.sh_gradient is not None
            grads = {"capture": vol.sh_gradient}
            if "nb" in sources:
                grads["nb"] = neighbour_gradients(vol)
            if "fd" in sources:
                grads["fd"] = finite_difference_gradients(scene, lo, hi, res, step, vol, Path(tmp))
                if "capture" in sources:
                    out["validation"][key] = check = gradient_agreement(vol, grads["capture"], grads["fd"])
                    print(f"{key}: capture gradient against fd at step {step}: {check}")
            inside = in_lattice(bake, pts)
            shell = shell_points(lo, hi, np.random.default_rng(1)) if kind == "cornell" else None
            runs = [("none", with_gradient(bake, None), SamplingParams())]
            for source in sources:
                for name, scale, gradient_step in VARIANTS:
                    # the renderer's variant: the bake as baked, the sampler's defaults (bench/receivers.py's case)
                    b = bake if source == "capture" and scale == 1.0 else with_gradient(bake, grads[source] * scale)
                    runs.append((f"{source}_{name}", b, SamplingParams(gradient=gradient_step)))
            rows = {}
            for name, b, params in runs:
                e = sampling.sample_irradiance(b, pts, nrm, use_gpu=False, params=params)
                row = {"errors": errors(e, e_ref, e_l2, nrm, inside), "min_irradiance": float(e.min())}
                if shell is not None:
                    row["outside_over_inside"] = outside_over_inside(b, shell, use_gpu=False, params=params)
                rows[name] = row
                print(f"{key} step {step}: {name:30s} " + " ".join(
                    f"{g}={100 * row['errors'][g]['rel_rms']:.2f}%" for g in ("all", "up", "down", "side")
                    if g in row["errors"]) + f" min={row['min_irradiance']:.3g}"
                    + (f" out/in={100 * row['outside_over_inside']:.4f}%" if shell is not None else ""), flush=True)
            out["cases"][key] = rows
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="c4,c8,c12,b8", help=f"comma list of {', '.join(CASES)}")
    ap.add_argument("--step", type=float, default=0.25, help="finite-difference step, in smallest cells")
    ap.add_argument("--sources", default="capture,nb,fd", help=f"comma list of {', '.join(SOURCES)}")
    ap.add_argument("--quick", action="store_true", help="bench/receivers.py --quick's receivers and rays")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"unknown cases {unknown}; known: {', '.join(CASES)}")
    if not args.step > 0:
        ap.error("--step must be > 0")
    sources = [c for c in args.sources.split(",") if c]
    if not sources or set(sources) - set(SOURCES):
        ap.error(f"--sources takes {', '.join(SOURCES)}")
    result = run(cases, args.step, sources, args.quick)
    if args.out:
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
