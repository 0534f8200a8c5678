"""What a player sees: irradiance sampled at surface receivers against the path tracer.

`python -m bench.receivers [--quick]` bakes procedural scenes (tests/scenes.py: the Cornell room,
the furnished house, an open field, and `furnished_box`, a room no constant was tuned on), samples
irradiance at receivers 2 mm off their surfaces (`renderer.sampling.sample_irradiance`, the
preview's function) and compares it with Mitsuba 3's path-traced irradiance at the same points
and normals (cosine-weighted stratified rays; bench/reference.py). Beside it, the L2 floor: the
reference's own L2 projection of the radiance AT each receiver, evaluated for its normal (no
probe method can beat it). Reports, per case:

- `rel_rms`: RMS over receivers and channels of (E - E_ref), over mean(E_ref); `bias`: the mean
  difference over mean(E_ref); split by orientation (up / down / side) and by inside / outside
  the lattice's box; `l2_floor` the same metric for the L2 projection;
- `median_abs`, `worst_5pct_share`, `rel_rms_ci90`: the median receiver's error, the share of the
  squared error that the worst 5% of receivers carry, and the 5-95% range of rel_rms over
  bootstrap resamplings of the receivers (how much the figure depends on which were drawn);
  every case of a scene uses the same receivers, so cases differ by their bake alone;
- `min_irradiance`: the smallest sampled value (never negative). Receivers lie on visible
  surfaces: a surface point that another surface covers within 1.5x the offset (the ceiling
  behind a ceiling panel) is not drawn;
- closed rooms: `outside_over_inside`, irradiance on the walls' outer faces over their inner
  faces (exact: 0); the sun case: what a sun above a closed roof adds inside (exact: 0);
- probe counts by state and bake seconds.

Writes bench/results/receivers.json (with bench/provenance.py's header) and prints a table.
"""

from __future__ import annotations

import hashlib
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.provenance import provenance, quick_bench_main
from renderer.bake import bake_scene
from renderer.sampling import load_bake, sample_irradiance
from tests import scenes

RESULTS = Path(__file__).resolve().parent / "results"
CACHE = RESULTS / "cache"
OFFSET = 0.002
HIDDEN_FRACTION = 0.02   # receivers under furniture (reference below 2% of the mean) are left out and counted
RUN_SEED = 7             # run()'s generator: the Cornell room's receivers are its first draw
BOX_SEED = 5             # the furnished box's own generator
CORNELL_ROOM = ([-0.999, 0.0, -0.999], [0.999, 2.0, 0.999])   # receiver regions: inside the rooms' walls
BOX_ROOM = ([0.001, 0.0, 0.001], [2.399, 2.2, 1.999])


def surface_receivers(scene, count: int, region: tuple, rng) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) points OFFSET off the scene's non-emissive triangles (area-weighted, on their
    front side) inside the box region = (lo, hi), with their (count, 3) front normals."""
    tri = scene.triangles
    emissive = np.array([np.any(m.emissive > 0) for m in scene.materials])[scene.material_index]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normal = cross / np.maximum(2 * area, 1e-30)[:, None]
    lo, hi = (np.asarray(r, float) for r in region)
    pts, nrm = [], []
    while sum(len(p) for p in pts) < count:
        k = rng.choice(len(tri), size=4 * count, p=np.where(emissive, 0.0, area) / area[~emissive].sum())
        u, v = rng.random((2, len(k)))
        flip = u + v > 1
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        p = tri[k, 0] + u[:, None] * (tri[k, 1] - tri[k, 0]) + v[:, None] * (tri[k, 2] - tri[k, 0])
        # a point of a surface that another surface covers closer than the offset (the ceiling behind a
        # ceiling panel) is no receiver: its offset point lies in front of the cover, not of the surface
        keep = ((p + OFFSET * normal[k] > lo) & (p + OFFSET * normal[k] < hi)).all(axis=1)
        keep[keep] = ~covered(tri, p[keep], normal[k][keep], 1.5 * OFFSET)
        p = p + OFFSET * normal[k]
        pts.append(p[keep])
        nrm.append(normal[k][keep])
    return np.concatenate(pts)[:count], np.concatenate(nrm)[:count]


def covered(triangles: np.ndarray, points: np.ndarray, normals: np.ndarray, reach: float) -> np.ndarray:
    """(N,) True where the segment from each of the (N, 3) points along its unit normal, `reach`
    long, crosses one of the (T, 3, 3) triangles (Moller-Trumbore, brute force: procedural scenes)."""
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    out = np.zeros(len(points), bool)
    for s in range(0, len(points), 256):
        o = points[s:s + 256, None, :]
        d = np.broadcast_to(normals[s:s + 256, None, :] * reach, (len(o), len(v0), 3))
        pv = np.cross(d, e2[None])
        det = np.einsum("ntk,tk->nt", pv, e1)
        ok = np.abs(det) > 1e-12 * reach
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = o - v0[None]
        u = np.einsum("ntk,ntk->nt", tv, pv) * inv
        qv = np.cross(tv, np.broadcast_to(e1[None], tv.shape))
        v = np.einsum("ntk,ntk->nt", d, qv) * inv
        t = np.einsum("ntk,tk->nt", qv, e2) * inv
        out[s:s + 256] = (ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6) & (t < 1)).any(axis=1)
    return out


def _cached(kind: str, scene, arrays, rays: int, compute):
    h = hashlib.sha256(f"{kind}|{scene.content_hash()}|{rays}".encode())
    for a in arrays:
        h.update(np.ascontiguousarray(a, np.float64).tobytes())
    path = CACHE / f"receivers_{kind}_{h.hexdigest()[:24]}.npy"
    if path.exists():
        return np.load(path)
    value = compute()
    CACHE.mkdir(parents=True, exist_ok=True)
    np.save(path, value)
    return value


def reference_at(scene, points, normals, rays: int) -> tuple[np.ndarray, np.ndarray]:
    """Path-traced irradiance (P, 3) and the L2 floor (P, 3) at the receivers."""
    from bench.reference import incident_radiance_sh, irradiance_reference
    from renderer.sh import LAMBERT, sh_basis

    e_ref = _cached("irr", scene, [points, normals], rays, lambda: irradiance_reference(
        scene, points, normals[:, None, :], rays, seed=11)[:, 0])
    sh = _cached("sh", scene, [points], rays, lambda: incident_radiance_sh(scene, points, rays, seed=12))
    e_l2 = np.einsum("pk,pkc->pc", sh_basis(normals) * LAMBERT, sh)
    return e_ref, e_l2


def rel_rms(e, e_ref) -> float:
    return float(np.sqrt(np.mean((e - e_ref) ** 2)) / max(float(np.mean(e_ref)), 1e-30))


def bootstrap_ci(e, e_ref, draws: int = 400, seed: int = 3) -> list[float]:
    """The 5th and 95th percentiles of rel_rms over `draws` resamplings of the receivers (with
    replacement): how much the figure depends on which receivers were drawn."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(e), (draws, len(e)))
    values = [rel_rms(e[i], e_ref[i]) for i in idx]
    return [float(np.percentile(values, 5)), float(np.percentile(values, 95))]


def errors(e, e_ref, e_l2, normals, inside_box) -> dict:
    groups = {"all": np.ones(len(e), bool), "up": normals[:, 1] > 0.7, "down": normals[:, 1] < -0.7,
              "side": np.abs(normals[:, 1]) <= 0.7, "inside_lattice": inside_box, "outside_lattice": ~inside_box}
    out = {}
    for name, m in groups.items():
        if m.sum() < 4:
            continue
        scale = max(float(np.mean(e_ref[m])), 1e-30)
        out[name] = {"receivers": int(m.sum()), "rel_rms": rel_rms(e[m], e_ref[m]),
                     "bias": float(np.mean(e[m] - e_ref[m]) / scale), "l2_floor": rel_rms(e_l2[m], e_ref[m])}
    # the RMS is carried by a few receivers (contact shadows, narrow gaps): how many, and the typical one
    sq = np.sort(((e - e_ref) ** 2).sum(axis=1))[::-1]
    out["all"]["worst_5pct_share"] = float(sq[:max(len(sq) // 20, 1)].sum() / max(sq.sum(), 1e-30))
    out["all"]["median_abs"] = float(np.median(np.abs(e - e_ref).mean(axis=1)) / max(float(np.mean(e_ref)), 1e-30))
    out["all"]["rel_rms_ci90"] = bootstrap_ci(e, e_ref)
    return out


def timed_bake(scene, volumes, work: Path, preset: str = "default", settings: dict | None = None,
               asset_dir: Path | None = None) -> tuple[Path, dict, float]:
    """Bake into a fresh folder under `work`: (that folder, stats, seconds)."""
    out = Path(tempfile.mkdtemp(dir=work))
    t = time.perf_counter()
    stats = bake_scene(scene, volumes, out, preset=preset, settings=settings, asset_dir=asset_dir)
    return out, stats, time.perf_counter() - t


def in_lattice(bake, points) -> np.ndarray:
    inside = np.zeros(len(points), bool)
    for v in bake.volumes:
        inside |= (np.abs(v.to_local(points)) <= v.half_extents + 1e-9).all(axis=1)
    return inside


def receiver_set(scene, region, rays: int, count: int, rng) -> tuple:
    """One scene's receivers, drawn once and shared by every case of that scene (so that cases
    differ by the bake alone): (points, normals, E_ref, E_L2)."""
    pts, nrm = surface_receivers(scene, count, region, rng)
    return (pts, nrm, *reference_at(scene, pts, nrm, rays))


def budget(quick: bool) -> tuple[int, int]:
    """(reference rays per receiver, receivers per scene) of a run."""
    return (1 << 13, 96) if quick else (1 << 15, 512)


def cornell_receivers(rays: int, count: int, rng=None) -> tuple:
    """The Cornell room without its point light and its receiver_set: run()'s, the first draw of
    its generator (rng None: a fresh one of RUN_SEED, the same draw)."""
    scene = scenes.cornell_room(point_light=False)
    rng = np.random.default_rng(RUN_SEED) if rng is None else rng
    return scene, receiver_set(scene, CORNELL_ROOM, rays, count, rng)


def box_receivers(rays: int, count: int) -> tuple:
    """scenes.furnished_box and its receiver_set (its own generator: the other scenes keep theirs)."""
    scene = scenes.furnished_box()
    return scene, receiver_set(scene, BOX_ROOM, rays, count, np.random.default_rng(BOX_SEED))


def visible_receivers(receivers: tuple) -> tuple[tuple, np.ndarray]:
    """A receiver_set without the receivers whose reference is under HIDDEN_FRACTION of the mean
    (under furniture), and the (P,) mask of those left out."""
    e_ref = receivers[2]
    # rays never hit a point or spot light: the reference leaves punctual direct light out, as
    # the probes do (DESIGN.md conventions), and keeps its bounced light
    hidden = e_ref.mean(axis=1) <= HIDDEN_FRACTION * e_ref.mean()
    return tuple(a[~hidden] for a in receivers), hidden


def receiver_case(name, scene, volumes, receivers: tuple, preset, work, settings=None) -> dict:
    (pts, nrm, e_ref, e_l2), hidden = visible_receivers(receivers)
    out, stats, seconds = timed_bake(scene, volumes, work, preset, settings)
    bake = load_bake(out)
    e = sample_irradiance(bake, pts, nrm)
    row = {"case": name, "preset": preset, "volumes": volumes if isinstance(volumes, str) else "user",
           "bake_seconds": round(seconds, 2), "probes": stats.get("probes"),
           "captured": int(sum(v.captured_count for v in bake.volumes)), "hidden_receivers": int(hidden.sum()),
           "min_irradiance": float(e.min()), "errors": errors(e, e_ref, e_l2, nrm, in_lattice(bake, pts))}
    return row


def shell_points(lo, hi, rng) -> tuple[np.ndarray, ...]:
    """(outer points, their normals, inner points, their normals), each (360, 3): 60 points per
    face of the closed box (lo, hi), OFFSET off it on either side."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts_o, nrm_o, pts_i, nrm_i = [], [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = rng.uniform(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo), (60, 3))
            p[:, axis] = hi[axis] if sign > 0 else lo[axis]
            n = np.zeros((60, 3))
            n[:, axis] = sign
            pts_o.append(p + OFFSET * n)
            nrm_o.append(n)
            pts_i.append(p - OFFSET * n)
            nrm_i.append(-n)
    return tuple(np.concatenate(a) for a in (pts_o, nrm_o, pts_i, nrm_i))


def outside_over_inside(bake, shell: tuple, **sample) -> float:
    """Mean irradiance at shell_points' outer points over their inner points (exact 0 for a closed
    room); `sample`: sample_irradiance's keywords."""
    e_out = sample_irradiance(bake, shell[0], shell[1], **sample)
    e_in = sample_irradiance(bake, shell[2], shell[3], **sample)
    return float(e_out.mean() / e_in.mean())


def shell_ratio(name, scene, volumes, lo, hi, preset, work, rng) -> dict:
    """Mean irradiance on a closed box's outer faces over its inner faces (exact 0)."""
    shell = shell_points(lo, hi, rng)
    out, stats, seconds = timed_bake(scene, volumes, work, preset)
    return {"case": name, "preset": preset, "volumes": volumes if isinstance(volumes, str) else "user",
            "outside_over_inside": outside_over_inside(out, shell), "bake_seconds": round(seconds, 2)}


def sun_case(preset, work, rng) -> dict:
    """What a sun above a closed roof adds to the room's inside with `auto` (exact: 0)."""
    lit, dark = scenes.sun_over_closed_room(sun=True), scenes.sun_over_closed_room(sun=False)
    pts, nrm = surface_receivers(dark, 300, ([-0.999, 0.001, -0.999], [0.999, 1.999, 0.999]), rng)
    e = {}
    for label, scene in (("sun", lit), ("no_sun", dark)):
        out, _, _ = timed_bake(scene, "auto", work, preset)
        e[label] = sample_irradiance(out, pts, nrm)
    added = float((e["sun"] - e["no_sun"]).mean() / e["no_sun"].mean())
    roof = nrm[:, 1] < -0.7
    return {"case": "sun_over_closed_roof", "preset": preset, "volumes": "auto", "sun_adds_inside": added,
            "sun_adds_under_roof": float((e["sun"][roof] - e["no_sun"][roof]).mean() / e["no_sun"][roof].mean())}


def visibility_sweep(rays: int, count: int, work: Path, rng) -> list[dict]:
    """The octahedral depth resolution and the sampling biases against receivers: Cornell room
    (point light), 8 x 6 x 8 lattice, default preset; receiver error and the closed room's
    outside / inside ratio for each choice, one at a time around the defaults."""
    from renderer.sampling import SamplingParams

    scene = scenes.cornell_room()
    pts, nrm = surface_receivers(scene, count, CORNELL_ROOM, rng)
    e_ref, e_l2 = reference_at(scene, pts, nrm, rays)
    keep = e_ref.mean(axis=1) > HIDDEN_FRACTION * e_ref.mean()
    pts, nrm, e_ref = pts[keep], nrm[keep], e_ref[keep]
    shell_o, shell_i = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = rng.uniform([-0.95, 0.1, -0.95], [0.95, 1.9, 0.95], (40, 3))
            p[:, axis] = (1.0 if axis != 1 else 2.0) if sign > 0 else (-1.0 if axis != 1 else 0.0)
            n = np.zeros((40, 3))
            n[:, axis] = sign
            shell_o.append((p + OFFSET * n, n))
            shell_i.append((p - OFFSET * n, -n))
    po, no = (np.concatenate(a) for a in zip(*shell_o, strict=True))
    pi, ni = (np.concatenate(a) for a in zip(*shell_i, strict=True))
    vol = [{"min": [-1, 0, -1], "max": [1, 2, 1], "resolution": [8, 6, 8]}]
    rows = []
    for depth_res in (8, 16, 32):
        out, _, seconds = timed_bake(scene, vol, work, settings={"depth_resolution": depth_res})
        bake = load_bake(out)
        biases = (0.05, 0.1, 0.2) if depth_res == 16 else (0.2,)
        for bias in biases:
            params = SamplingParams(normal_bias=bias, view_bias=bias)
            e = sample_irradiance(bake, pts, nrm, params=params)
            ratio = sample_irradiance(bake, po, no, params=params).mean() / \
                sample_irradiance(bake, pi, ni, params=params).mean()
            rows.append({"depth_resolution": depth_res, "bias_cells": bias, "rel_rms": rel_rms(e, e_ref),
                         "bias": float(np.mean(e - e_ref) / np.mean(e_ref)), "outside_over_inside": float(ratio),
                         "bake_seconds": round(seconds, 2)})
    return rows


def run(quick: bool) -> dict:
    rng = np.random.default_rng(RUN_SEED)
    rays, count = budget(quick)
    presets = ("default",) if quick else ("draft", "default")
    house = scenes.furnished_house()
    house_room = ([0.0, 0.0, 0.0], [6.0, 3.0, 5.0])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        cornell, cornell_set = cornell_receivers(rays, count, rng)   # the generator's first draw
        house_receivers = receiver_set(house, house_room, rays, count, rng)
        # a large open space: a 40 x 40 m grey ground and a 1 m block under a constant sky, around the block
        field = scenes.open_field(half=20.0, ground_albedo=0.5, block=True, sky=(0.6, 0.7, 0.9))
        field_receivers = receiver_set(field, ([-1.0, 0.0, -2.0], [8.0, 1.5, 3.0]), rays, count, rng)
        # a room nothing was tuned on (furniture near the walls, an off-centre panel); its own generator,
        # so that the other scenes keep their receivers
        box, box_set = box_receivers(rays, count)
        for preset in presets:
            for res in ([4, 3, 4], [8, 6, 8], [12, 9, 12], [16, 12, 16]):
                vol = [{"min": [-1, 0, -1], "max": [1, 2, 1], "resolution": res}]
                rows.append(receiver_case(f"cornell {res[0]}x{res[1]}x{res[2]}", cornell, vol, cornell_set,
                                          preset, work))
            rows.append(receiver_case("cornell auto", cornell, "auto", cornell_set, preset, work))
            for res in ([4, 3, 4], [8, 6, 8], [12, 9, 12]):
                vol = [{"min": [0, 0, 0], "max": [2.4, 2.2, 2.0], "resolution": res}]
                rows.append(receiver_case(f"furnished box {res[0]}x{res[1]}x{res[2]}", box, vol, box_set,
                                          preset, work))
            rows.append(receiver_case("furnished box auto", box, "auto", box_set, preset, work))
            rows.append(receiver_case("house, room volume 0.5 m", house,
                                      [{"min": [0, 0, 0], "max": [6, 3, 5], "spacing": 0.5}],
                                      house_receivers, preset, work))
            rows.append(receiver_case("house auto", house, "auto", house_receivers, preset, work))
            rows.append(receiver_case("house auto, no detail lattices", house, "auto", house_receivers, preset, work,
                                      settings={"auto_detail": False}))
            rows.append(receiver_case("open field + block, sky, auto", field, "auto", field_receivers, preset, work))
            rows.append(shell_ratio("cornell closed, room volume", cornell,
                                    [{"min": [-1, 0, -1], "max": [1, 2, 1], "resolution": [4, 4, 4]}],
                                    [-1, 0, -1], [1, 2, 1], preset, work, rng))
            rows.append(shell_ratio("cornell closed, auto", cornell, "auto", [-1, 0, -1], [1, 2, 1], preset, work, rng))
            rows.append(sun_case(preset, work, rng))
        sweep = visibility_sweep(rays, count, work, rng)
    return {"script": "bench/receivers.py", **provenance(), "quick": quick, "reference_rays_per_receiver": rays,
            "receivers_per_case": count, "offset_m": OFFSET, "rows": rows, "visibility_sweep": sweep}


def format_table(result: dict) -> str:
    lines = ["| case | preset | captured probes | bake s | rel_rms (90% interval) | median abs | worst 5% share |"
             " bias | L2 floor | up | down | side | inside / outside lattice | min E |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    extra = []
    for r in result["rows"]:
        if "errors" in r:
            e = r["errors"]

            def pct(key, field="rel_rms", e=e):
                return f"{100 * e[key][field]:.1f}%" if key in e else "-"
            a = e["all"]
            lo_hi = a.get("rel_rms_ci90")
            ci = "-" if lo_hi is None else f"{100 * lo_hi[0]:.1f}-{100 * lo_hi[1]:.1f}%"
            tail = "-" if "worst_5pct_share" not in a else f"{100 * a['worst_5pct_share']:.0f}%"
            med = "-" if "median_abs" not in a else f"{100 * a['median_abs']:.1f}%"
            lines.append(f"| {r['case']} | {r['preset']} | {r['captured']} | {r['bake_seconds']} | "
                         f"{pct('all')} ({ci}) | {med} | {tail} | {100 * e['all']['bias']:+.1f}% | "
                         f"{pct('all', 'l2_floor')} | {pct('up')} | {pct('down')} | "
                         f"{pct('side')} | {pct('inside_lattice')} / {pct('outside_lattice')} | "
                         f"{r['min_irradiance']:.3g} |")
        elif "outside_over_inside" in r:
            extra.append(f"- {r['case']} ({r['preset']}): outside / inside = {100 * r['outside_over_inside']:.3f}%")
        else:
            extra.append(f"- {r['case']} ({r['preset']}, auto): the sun adds {100 * r['sun_adds_inside']:+.3f}% "
                         f"inside ({100 * r['sun_adds_under_roof']:+.3f}% under the roof)")
    sweep = result.get("visibility_sweep", [])
    if sweep:
        extra += ["", "Visibility choices (Cornell room with its point light, 8 x 6 x 8, default preset; one "
                  "change at a time around the defaults, depth 16 and bias 0.2 cell):", "",
                  "| octahedral depth texels | normal + view bias (cells) | rel_rms | bias | outside / inside |",
                  "|---|---|---|---|---|"]
        extra += [f"| {r['depth_resolution']} | {r['bias_cells']} | {100 * r['rel_rms']:.1f}% | "
                  f"{100 * r['bias']:+.1f}% | {100 * r['outside_over_inside']:.3f}% |" for r in sweep]
    return "\n".join(lines + [""] + extra)


def main(argv: list[str] | None = None) -> int:
    return quick_bench_main(argv, __doc__, run, format_table, RESULTS / "receivers.json",
                            "fewer receivers and rays, default preset only")


if __name__ == "__main__":
    sys.exit(main())
