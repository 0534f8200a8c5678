"""The sky (issue 11): probes and receivers lit by an environment, against Mitsuba 3.

`python -m bench.sky [--quick]` bakes procedural scenes (tests/scenes.py) under a sky
(`settings.environment`) and compares them with the path tracer (bench/reference.py: Mitsuba's
`constant` emitter for a constant sky, `envmap` for an image, its rows resampled so that its
bilinear lookup is ours):

- `open field`: a black 40 x 40 m ground under a constant sky. Exact: band 0 of every probe is
  L x (4 pi - the ground's solid angle) x Y00 (furnace-style, no reference needed); the sky
  visibility output against the same closed form. A grey ground with a block beside it against
  the reference (sh_rel_err);
- `window room`: a closed 4 x 3 x 4 m room with one 1.2 x 1 m window and a grass ground outside,
  under a constant sky and under a procedural HDR image (a blue gradient and a sun lobe, written
  to a .hdr file and read back, as a user's image would be): sh_rel_err of the probes at the
  default preset against 2^20-ray reference SH, split into the directly seen sky (v0_sky_sh
  against Mitsuba at max_depth 1) and the rest (bounced light); variants that show what the
  rest is made of (sky_guide_rays 0, more sky or gather rays, another seed, a finer cache, a finer cube);
  receiver irradiance (bench/receivers.py's receivers, 2 mm off the room's surfaces, one set
  per sky shared by its cases) against path-traced irradiance, beside the L2 floor, on
  lattices that cover the room (4 x 3 x 4 and 8 x 6 x 8, as bench/receivers.py's rooms), and
  with `auto` (no volume given: the room's own lattice and the yard's), and
  on the probe cases' inset lattice, whose box every receiver lies outside (its figure is the
  nearest probe plane's extrapolation, not the lattice's interpolation); under the image sky
  split into receivers the image's sun lobe reaches through the window (a ray to the sun's
  centre escapes) and the rest: a sun patch is sharper than any lattice resolves;
- `relight`: the sky occlusion output (v{i}_sky_visibility) relit with a second constant sky
  against a full re-bake with that sky (another seed, so independent rays): the directly seen
  sky, and the whole probe (the sky is the only light there, so bounces scale with it), and in a
  room with a sun as well, where relighting keeps the bounced light as baked;
- `time`: the window room lit by a sun alone, by the sun and a constant sky, and by the sun and
  the image sky, each baked three times (best of three), same preset: wall and CPU seconds
  (all threads) and their ratios.

Writes bench/results/sky.json (bench/provenance.py's header) and prints a table.
"""

from __future__ import annotations

import json
import resource
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench.metrics import irr_rel_rms, max_probe_err, sh_rel_err
from bench.provenance import provenance, quick_bench_main
from bench.receivers import HIDDEN_FRACTION, covered, in_lattice, reference_at, rel_rms, surface_receivers, timed_bake
from renderer.environment import Environment, _rotate_y, read_environment_image, relight_constant_sky, write_hdr
from renderer.sampling import load_bake, sample_irradiance
from tests import scenes

RESULTS = Path(__file__).resolve().parent / "results"
Y00 = 0.28209479177387814
ROOM_VOLUME = {"min": [0.35, 0.35, 0.35], "max": [3.65, 2.65, 3.65], "resolution": [4, 3, 4]}
ROOM_REGION = ([0.0, 0.0, 0.0], [4.0, 3.0, 4.0])
# the receivers' lattices cover the room, walls included (bench/receivers.py's rooms do the same):
# ROOM_VOLUME's box stops 0.35 m short of every wall, so every receiver (2 mm off a wall, the
# floor or the ceiling) lies outside it and its irradiance is the nearest probe plane's, extrapolated
ROOM_BOX = {"min": [0.0, 0.0, 0.0], "max": [4.0, 3.0, 4.0]}
SKY_SUN = (0.55, 0.45, 0.2)          # scenes.procedural_sky's default sun direction (image frame)
SKY_COLOR = [0.8, 0.9, 1.1]


def _captured(out: Path):
    data = np.load(out / "probes.npz")
    keep = data["v0_state"] <= 1
    return data, keep


def _rect_solid_angle(x0, x1, z0, z1, h):
    def f(x, z):
        return np.arctan2(x * z, h * np.sqrt(x * x + z * z + h * h))
    return f(x1, z1) - f(x0, z1) - f(x1, z0) + f(x0, z0)


def open_field(work: Path, preset: str, gt_rays: int) -> list[dict]:
    from bench.reference import ground_truth_sh

    rows = []
    vol = [{"min": [-2, 0.25, -2], "max": [2, 2.25, 2], "resolution": [4, 3, 4]}]
    black = scenes.open_field(half=20.0, ground_albedo=0.0, sky=SKY_COLOR)
    out, stats, seconds = timed_bake(black, vol, work, preset, {"environment": {"color": SKY_COLOR}})
    data, keep = _captured(out)
    pos = data["v0_positions"][keep]
    omega = 4 * np.pi - _rect_solid_angle(-20 - pos[:, 0], 20 - pos[:, 0], -20 - pos[:, 2], 20 - pos[:, 2], pos[:, 1])
    exact = omega[:, None] * Y00 * np.asarray(SKY_COLOR)
    band0 = data["v0_sh"][keep][:, 0]
    vis0 = data["v0_sky_visibility"][keep][:, 0]
    rows.append({"case": "open field, black ground, constant sky", "preset": preset, "probes": int(keep.sum()),
                 "bake_seconds": round(seconds, 2),
                 "band0_max_rel_err": float(np.abs(band0 / exact - 1).max()),
                 "visibility_max_rel_err": float(np.abs(vis0 / (omega * Y00) - 1).max()),
                 "higher_bands_over_band0": float(np.abs(data["v0_sh"][keep][:, 1:]).max() / np.abs(band0).max())})
    grey = scenes.open_field(half=20.0, ground_albedo=0.5, block=True, sky=SKY_COLOR)
    out, stats, seconds = timed_bake(grey, vol, work, preset, {"environment": {"color": SKY_COLOR}})
    data, keep = _captured(out)
    gt = ground_truth_sh(grey, data["v0_positions"][keep], gt_rays)
    sh = data["v0_sh"][keep]
    rows.append({"case": "open field, grey ground and a block, constant sky", "preset": preset,
                 "probes": int(keep.sum()), "bake_seconds": round(seconds, 2),
                 "sh_rel_err": sh_rel_err(sh, gt.sh), "irr_rel_rms": irr_rel_rms(sh, gt.sh),
                 "max_probe_err": max_probe_err(sh, gt.sh), "gt_rel_noise": gt.rel_noise, "gt_rays": gt_rays})
    return rows


def _sky_image(work: Path) -> tuple[Path, np.ndarray]:
    """The procedural sky written as a Radiance .hdr and read back (RGBE-quantised, as baked)."""
    path = work / "sky" / "noon.hdr"
    path.parent.mkdir(exist_ok=True)
    write_hdr(path, scenes.procedural_sky(512, sun_radiance=30.0, sun_radius_deg=8.0))
    return path, read_environment_image(path)


def window_room(name: str, env_settings: dict, env: Environment, work: Path, preset: str, gt_rays: int,
                receivers: tuple | None = None, asset_dir=None, volume: dict | str = ROOM_VOLUME,
                extra: dict | None = None, sun_dir=None) -> dict:
    from bench.reference import ground_truth_sh

    scene = scenes.window_room(ground=True)
    scene.environment_map = env          # what the reference renders (the bake reads the settings)
    out, stats, seconds = timed_bake(scene, volume if isinstance(volume, str) else [volume], work, preset,
                                     {"environment": env_settings, **(extra or {})}, asset_dir)
    data, keep = _captured(out)
    pos = data["v0_positions"][keep]
    sh = data["v0_sh"][keep]
    row = {"case": name, "preset": preset, "probes": int(keep.sum()), "bake_seconds": round(seconds, 2),
           "timings": stats["timings"]}
    if gt_rays:
        gt = ground_truth_sh(scene, pos, gt_rays)
        # the reference's directly seen sky (Mitsuba max_depth 1: camera rays that reach the emitter)
        gt_direct = ground_truth_sh(scene, pos, min(gt_rays, 1 << 18), max_depth=1)
        direct = data["v0_sky_sh"][keep]
        norm = np.linalg.norm(gt.sh)
        row.update({"sh_rel_err": sh_rel_err(sh, gt.sh), "irr_rel_rms": irr_rel_rms(sh, gt.sh),
                    "max_probe_err": max_probe_err(sh, gt.sh), "gt_rel_noise": gt.rel_noise, "gt_rays": gt_rays,
                    "direct_sky_share": float(np.linalg.norm(direct) / np.linalg.norm(sh)),
                    # the error split: directly seen sky (v0_sky_sh) and the rest (bounced light), over ||gt||
                    "direct_sky_err": float(np.linalg.norm(direct - gt_direct.sh) / norm),
                    "bounced_err": float(np.linalg.norm((sh - direct) - (gt.sh - gt_direct.sh)) / norm)})
    if receivers is None:
        return row
    pts, nrm, e_ref, e_l2, hidden = receivers
    bake = load_bake(out)
    e = sample_irradiance(bake, pts, nrm)
    inside = in_lattice(bake, pts)
    row.update({"receivers": int(len(pts)), "hidden_receivers": hidden,
                "receivers_inside_lattice_box": int(inside.sum()),
                "receiver_rel_rms": rel_rms(e, e_ref), "receiver_bias": float(np.mean(e - e_ref) / np.mean(e_ref)),
                "receiver_l2_floor": rel_rms(e_l2, e_ref), "receiver_min": float(e.min())})
    if sun_dir is not None:   # the image's sun lobe seen through the window: a sharp patch no lattice resolves
        lit = sun_share(scene, pts, nrm, sun_dir) > SUNLIT_SHARE
        for label, m in (("sunlit", lit), ("not_sunlit", ~lit)):
            if m.sum() >= 4:
                row[f"receivers_{label}"] = int(m.sum())
                row[f"receiver_rel_rms_{label}"] = rel_rms(e[m], e_ref[m])
                row[f"receiver_l2_floor_{label}"] = rel_rms(e_l2[m], e_ref[m])
    return row


SUN_LOBE_DEG = 4.0       # procedural_sky's sun: radiance ~ exp(-0.5 (angle / 4 deg)^2) at sun_radius_deg 8
SUNLIT_SHARE = 0.01      # receivers that see more than this share of the sun lobe count as in its patch


def sun_share(scene, points: np.ndarray, normals: np.ndarray, sun_dir, count: int = 64) -> np.ndarray:
    """(P,) the lobe-weighted share of the image's sun (a Gaussian of SUN_LOBE_DEG around the unit
    sun_dir) that each receiver sees above its horizon: `count` fixed directions drawn from the lobe,
    each tested for an occluder (bench.receivers.covered, 50 m)."""
    rng = np.random.default_rng(5)
    s = np.asarray(sun_dir, float)
    t = np.cross(s, [0.0, 1.0, 0.0] if abs(s[1]) < 0.9 else [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t)
    b = np.cross(s, t)
    ang = np.radians(SUN_LOBE_DEG) * rng.standard_normal((count, 2))
    dirs = s + ang[:, :1] * t + ang[:, 1:] * b
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    seen = np.zeros(len(points))
    for d in dirs:
        up = normals @ d > 0
        seen += up & ~covered(scene.triangles, points, np.broadcast_to(d, points.shape), 50.0)
    return seen / count


def room_receivers(env: Environment, receiver_rays: int, count: int, rng) -> tuple:
    """The window room's receivers under `env`, drawn once per sky and shared by its cases (so
    that cases differ by the bake alone): (points, normals, E_ref, E_L2, hidden), those under
    furniture (reference below HIDDEN_FRACTION of the mean) left out and counted in hidden."""
    scene = scenes.window_room(ground=True)
    scene.environment_map = env
    pts, nrm = surface_receivers(scene, count, ROOM_REGION, rng)
    e_ref, e_l2 = reference_at(scene, pts, nrm, receiver_rays)
    hidden = e_ref.mean(axis=1) <= HIDDEN_FRACTION * e_ref.mean()
    return pts[~hidden], nrm[~hidden], e_ref[~hidden], e_l2[~hidden], int(hidden.sum())


def image_based_light(work: Path, preset: str) -> dict:
    """glTF EXT_lights_image_based (irradiance SH, a 30 degree turn, intensity 1.5) with
    from_scene against the same L2 sky as an explicit .exr with rotation_deg 30."""
    from renderer.environment import write_exr
    from renderer.gltf.image_based import sh_sky_image
    from renderer.scene import load_scene

    radiance_sh = Environment(image=scenes.procedural_sky(256, sun_radiance=3.0, sun_radius_deg=30.0),
                              source="image").sh()
    lam = np.array([np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)[:, None]
    angle = 30.0
    quat = [0.0, float(np.sin(np.radians(angle) / 2)), 0.0, float(np.cos(np.radians(angle) / 2))]
    glb = work / "ibl" / "room.glb"
    glb.parent.mkdir(exist_ok=True)
    glb.write_bytes(scenes.scene_glb(scenes.window_room(ground=True), {
        "irradianceCoefficients": (radiance_sh * lam).tolist(), "rotation": quat, "intensity": 1.5}))
    write_exr(glb.parent / "l2.exr", sh_sky_image(radiance_sh * 1.5, np.eye(3), width=256))
    scene = load_scene(glb)
    a, _, sa = timed_bake(scene, [ROOM_VOLUME], work, preset, {"environment": {"from_scene": True}})
    b, _, sb = timed_bake(scene, [ROOM_VOLUME], work, preset,
                         {"environment": {"image": "l2.exr", "rotation_deg": angle}})
    da, keep = _captured(a)
    db, _ = _captured(b)
    return {"case": "window room, EXT_lights_image_based vs the explicit image", "preset": preset,
            "probes": int(keep.sum()), "sh_rel_diff": sh_rel_err(da["v0_sh"][keep], db["v0_sh"][keep]),
            "bake_seconds": [round(sa, 2), round(sb, 2)]}


def image_based_cube_light(work: Path, preset: str) -> dict:
    """glTF EXT_lights_image_based with a specular cube map (64 x 64 RGBD PNG faces sampled from
    an .hdr sky with a soft horizon, a 30 degree turn, intensity 1.5) with from_scene against
    the same .hdr as the explicit image with rotation_deg 30 (tests/test_image_based.py does
    the same at the draft preset)."""
    from renderer.environment import read_environment_image, write_hdr
    from renderer.scene import load_scene

    folder = work / "ibl_cube"
    folder.mkdir(exist_ok=True)
    write_hdr(folder / "sky.hdr", scenes.procedural_sky(256, sun_radiance=3.0, sun_radius_deg=30.0, horizon_deg=8.0))
    sky = Environment(image=read_environment_image(folder / "sky.hdr"), source="image")
    n, angle = 64, 30.0
    faces = sky.radiance(scenes.cube_texel_directions(n).reshape(-1, 3)).reshape(6, n, n, 3)
    quat = [0.0, float(np.sin(np.radians(angle) / 2)), 0.0, float(np.cos(np.radians(angle) / 2))]
    glb = folder / "room.glb"
    glb.write_bytes(scenes.scene_glb(scenes.window_room(ground=True), {
        "specularImages": [list(range(6))], "specularImageSize": n, "rotation": quat, "intensity": 1.5},
        images=[scenes.png_bytes(scenes.rgbd_encode(f)) for f in faces]))
    scene = load_scene(glb)
    a, _, sa = timed_bake(scene, [ROOM_VOLUME], work, preset, {"environment": {"from_scene": True}})
    b, _, sb = timed_bake(scene, [ROOM_VOLUME], work, preset,
                         {"environment": {"image": "sky.hdr", "rotation_deg": angle, "intensity": 1.5}}, folder)
    da, keep = _captured(a)
    db, _ = _captured(b)
    return {"case": "window room, EXT_lights_image_based cube map vs the explicit .hdr", "preset": preset,
            "probes": int(keep.sum()), "sh_rel_diff": sh_rel_err(da["v0_sh"][keep], db["v0_sh"][keep]),
            "bake_seconds": [round(sa, 2), round(sb, 2)]}


def relight(work: Path, preset: str) -> list[dict]:
    rows = []
    vol = [ROOM_VOLUME]
    first, second = [1.0, 1.0, 1.0], [0.4, 0.7, 1.3]
    for label, sun in (("sky only", 0.0), ("sky and a 30 lux sun", 30.0)):
        scene = scenes.window_room(ground=True, sun=sun)
        a, _, _ = timed_bake(scene, vol, work, preset, {"environment": {"color": first}})
        b, _, _ = timed_bake(scene, vol, work, preset, {"environment": {"color": second}, "seed": 1})
        da, keep = _captured(a)
        db, _ = _captured(b)
        sky_only = json.loads((a / "manifest.json").read_text())["environment"]["sky_only_light"]
        relit = relight_constant_sky(da["v0_sh"], da["v0_sky_sh"], da["v0_sky_visibility"], first, second,
                                     sky_only=sky_only)[keep]
        direct = (da["v0_sky_visibility"][..., None] * np.asarray(second))[keep]
        rows.append({"case": f"window room, {label}", "preset": preset, "probes": int(keep.sum()),
                     "sky_only_light": sky_only,
                     "direct_sky_rel_err": sh_rel_err(direct, db["v0_sky_sh"][keep]),
                     "whole_probe_rel_err": sh_rel_err(relit, db["v0_sh"][keep]),
                     "bounced_share_of_rebake": float(np.linalg.norm(db["v0_sh"][keep] - db["v0_sky_sh"][keep])
                                                      / np.linalg.norm(db["v0_sh"][keep]))})
    return rows


def _cpu_seconds() -> float:
    """User + system CPU seconds of this process, all threads (llvmpipe's, Embree's) included."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def timing(env_settings_image: dict, work: Path, preset: str, asset_dir, volume: dict) -> dict:
    """Wall and CPU seconds, best of 3 each: on a shared machine the CPU seconds move less with
    the other processes' load than the wall seconds do."""
    scene = scenes.window_room(ground=True, sun=30.0)
    vol = [volume]
    cases = {"sun only": {}, "sun + constant sky": {"environment": {"color": SKY_COLOR}},
             "sun + image sky": {"environment": env_settings_image}}
    seconds, cpu, stages = {}, {}, {}
    for _ in range(3):
        for name, settings in cases.items():
            c = _cpu_seconds()
            _, stats, s = timed_bake(scene, vol, work, preset, settings, asset_dir)
            c = _cpu_seconds() - c
            if s < seconds.get(name, np.inf):
                seconds[name], stages[name] = s, stats["timings"]
            cpu[name] = min(c, cpu.get(name, np.inf))
    base, cpu_base = seconds["sun only"], cpu["sun only"]
    res = volume["resolution"]
    return {"case": f"window room with a sun, {res[0]}x{res[1]}x{res[2]} probes", "preset": preset,
            "seconds": {k: round(v, 3) for k, v in seconds.items()},
            "ratio": {k: round(v / base, 3) for k, v in seconds.items()},
            "cpu_seconds": {k: round(v, 3) for k, v in cpu.items()},
            "cpu_ratio": {k: round(v / cpu_base, 3) for k, v in cpu.items()}, "timings": stages}


def run(quick: bool) -> dict:
    rng = np.random.default_rng(11)
    gt_rays = 1 << 16 if quick else 1 << 18
    room_gt_rays = 1 << 16 if quick else 1 << 20   # the window room: reference noise 0.32% (0.70% at 2^18)
    receiver_rays = 1 << 13 if quick else 1 << 15
    receivers = 96 if quick else 256
    preset = "default"
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        hdr_path, image = _sky_image(work)
        image_settings = {"image": hdr_path.name, "intensity": 1.0, "rotation_deg": 25.0}
        image_env = Environment(image=image, rotation_deg=25.0, source="image", name=hdr_path.name)
        rows = open_field(work, preset, gt_rays)
        constant = Environment.constant(SKY_COLOR)
        rows.append(window_room("window room, constant sky", {"color": SKY_COLOR}, constant,
                                work, preset, room_gt_rays))
        rows.append(window_room("window room, HDR image sky", image_settings, image_env, work, preset, room_gt_rays,
                                asset_dir=hdr_path.parent))
        rows.append(window_room("window room, HDR image sky, sky_guide_rays 0", image_settings, image_env, work,
                                preset, room_gt_rays, asset_dir=hdr_path.parent,
                                extra={"sky_guide_rays": 0}))
        # what the remaining probe error is made of: the cache's sky noise (guided or not, more rays,
        # strata), bounce noise, another seed, the cache's spacing (the room's, from the probes' focus
        # region: renderer.bake.probe_focus_diagonal), the cube's resolution (the bounced part's floor)
        for label, extra in (("sky_guide_rays 0", {"sky_guide_rays": 0}),
                             ("sky_cache_rays 192", {"sky_cache_rays": 192}),
                             ("gather_rays 256", {"gather_rays": 256}),
                             ("sky_cache strata 2048", {"sky_cache": "strata", "sky_cache_strata": 2048}),
                             ("sky_probe_strata 8192", {"sky_probe_strata": 8192}),
                             ("sky_probe_strata 2048", {"sky_probe_strata": 2048}),
                             ("seed 1", {"seed": 1}),
                             ("cache_density 128", {"cache_density": 128}),
                             ("cube_resolution 48", {"cube_resolution": 48}),
                             ("cube_resolution 64", {"cube_resolution": 64})):
            rows.append(window_room(f"window room, constant sky, {label}", {"color": SKY_COLOR},
                                    constant, work, preset, room_gt_rays, extra=extra))
        # receivers: what a player sees, on lattices over the whole room (one receiver set per sky)
        sun = _rotate_y(np.asarray(SKY_SUN, float) / np.linalg.norm(SKY_SUN), 25.0)
        at_constant = room_receivers(constant, receiver_rays, receivers, rng)
        at_image = room_receivers(image_env, receiver_rays, receivers, rng)
        for res in ([4, 3, 4], [8, 6, 8]):
            box = {**ROOM_BOX, "resolution": res}
            label = f"room lattice {res[0]}x{res[1]}x{res[2]} (receivers)"
            rows.append(window_room(f"window room, constant sky, {label}", {"color": SKY_COLOR}, constant, work,
                                    preset, 0, at_constant, volume=box))
            rows.append(window_room(f"window room, HDR image sky, {label}", image_settings, image_env, work,
                                    preset, 0, at_image, asset_dir=hdr_path.parent, volume=box, sun_dir=sun))
        # what a user gets without placing a volume: `auto` finds the room (renderer/auto_volumes.py)
        rows.append(window_room("window room, constant sky, auto (receivers)", {"color": SKY_COLOR}, constant, work,
                                preset, 0, at_constant, volume="auto"))
        rows.append(window_room("window room, HDR image sky, auto (receivers)", image_settings, image_env, work,
                                preset, 0, at_image, asset_dir=hdr_path.parent, volume="auto", sun_dir=sun))
        # the probe cases' inset lattice: every receiver lies outside its box (extrapolated)
        for res in ([4, 3, 4], [8, 6, 8]):
            rows.append(window_room(f"window room, constant sky, inset lattice {res[0]}x{res[1]}x{res[2]} (receivers)",
                                    {"color": SKY_COLOR}, constant, work, preset, 0, at_constant,
                                    volume={**ROOM_VOLUME, "resolution": res}))
        dense = {**ROOM_VOLUME, "resolution": [8, 6, 8]}
        ibl = image_based_light(work, preset)
        ibl_cube = image_based_cube_light(work, preset)
        relit = relight(work, preset)
        timed = [timing(image_settings, work, preset, hdr_path.parent, v) for v in (ROOM_VOLUME, dense)]
    return {"script": "bench/sky.py", **provenance(), "quick": quick, "rows": rows, "image_based": ibl,
            "image_based_cube": ibl_cube, "relight": relit, "time": timed}


def format_table(result: dict) -> str:
    lines = ["| case | preset | probes | bake s | probe sh_rel_err | direct sky / bounced part | irr_rel_rms |"
             " max probe | reference noise | receivers rel_rms | bias | L2 floor |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    notes = []
    for r in result["rows"]:
        if "band0_max_rel_err" in r:
            notes.append(f"- {r['case']} ({r['preset']}, {r['probes']} probes): band 0 against L x visible solid "
                         f"angle, worst probe {100 * r['band0_max_rel_err']:.3f}%; sky visibility output "
                         f"{100 * r['visibility_max_rel_err']:.3f}% (exact: 0)")
            continue
        rec = (f"{100 * r['receiver_rel_rms']:.1f}% | {100 * r['receiver_bias']:+.1f}% | "
               f"{100 * r['receiver_l2_floor']:.1f}%" if "receiver_rel_rms" in r else "- | - | -")
        split = (f"{100 * r['direct_sky_err']:.2f}% / {100 * r['bounced_err']:.2f}%" if "bounced_err" in r else "-")
        probe = (f"{100 * r['sh_rel_err']:.2f}% | {split} | {100 * r['irr_rel_rms']:.2f}% | "
                 f"{100 * r['max_probe_err']:.1f}% | {100 * r['gt_rel_noise']:.2f}%" if "sh_rel_err" in r
                 else "- | - | - | - | -")
        lines.append(f"| {r['case']} | {r['preset']} | {r['probes']} | {r['bake_seconds']} | {probe} | {rec} |")
        if "receiver_rel_rms_sunlit" in r:
            notes.append(f"- {r['case']}: {r['receivers_sunlit']} receivers in the image's sun patch "
                         f"{100 * r['receiver_rel_rms_sunlit']:.1f}% (L2 floor "
                         f"{100 * r['receiver_l2_floor_sunlit']:.1f}%), the other {r['receivers_not_sunlit']} "
                         f"{100 * r['receiver_rel_rms_not_sunlit']:.1f}% (L2 floor "
                         f"{100 * r['receiver_l2_floor_not_sunlit']:.1f}%)")
    for ibl in (result.get("image_based"), result.get("image_based_cube")):
        if ibl:
            notes.append(f"- {ibl['case']} ({ibl['preset']}): probe SH differ by {100 * ibl['sh_rel_diff']:.2f}%")
    for r in result["relight"]:
        notes.append(f"- relight, {r['case']}: directly seen sky vs re-bake {100 * r['direct_sky_rel_err']:.2f}%, "
                     f"whole probe {100 * r['whole_probe_rel_err']:.2f}% (bounced light is "
                     f"{100 * r['bounced_share_of_rebake']:.0f}% of the probe; "
                     + ("scaled with the sky, the only light)" if r["sky_only_light"] else "kept as baked)"))
    for t in result["time"]:
        notes.append(f"- time, {t['case']} ({t['preset']}, best of 3): " + ", ".join(
            f"{k} {v:.2f} s ({t['ratio'][k]:.2f}x" + (f", CPU {t['cpu_ratio'][k]:.2f}x)" if "cpu_ratio" in t else ")")
            for k, v in t["seconds"].items()))
    return "\n".join(lines + [""] + notes)


def main(argv: list[str] | None = None) -> int:
    return quick_bench_main(argv, __doc__, run, format_table, RESULTS / "sky.json",
                            "fewer reference rays and receivers")


if __name__ == "__main__":
    sys.exit(main())
