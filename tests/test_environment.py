"""The sky (renderer/environment.py): settings spec, image files, the equirect mapping, the
sky's SH, transport (open field against its closed form), sky occlusion and relighting, and the
sampling pass's outside-every-volume term (numpy twin and GLSL on the same inputs)."""

from __future__ import annotations

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.environment import (
    Environment,
    EnvironmentImageError,
    environment_spec,
    equirect_directions,
    read_environment_image,
    relight_constant_sky,
    resolve_environment,
    sky_strata,
    write_exr,
    write_hdr,
)
from renderer.sampling import load_bake, sample_irradiance, sample_irradiance_blended
from renderer.settings import BakeSettings
from renderer.sh import fibonacci_sphere, sh_basis, sh_irradiance
from tests import scenes

Y00 = 0.28209479177387814


def _rect_solid_angle(x0, x1, z0, z1, h):
    """Solid angle of the rectangle [x0, x1] x [z0, z1] (relative to the point) at distance h below."""
    def f(x, z):
        return np.arctan2(x * z, h * np.sqrt(x * x + z * z + h * h))
    return f(x1, z1) - f(x0, z1) - f(x1, z0) + f(x0, z0)


# ------------------------------------------------------------------------------ spec and files


def test_spec_normal_forms_and_errors():
    assert environment_spec(None) is None
    assert environment_spec({"color": [1, 2, 3]}) == {"color": [1.0, 2.0, 3.0]}
    assert environment_spec({"image": "sky.hdr"}) == {"image": "sky.hdr", "intensity": 1.0, "rotation_deg": 0.0}
    assert environment_spec({"from_scene": True, "intensity": 2}) == {"from_scene": True, "intensity": 2.0,
                                                                      "rotation_deg": 0.0}
    for bad, word in [({"color": [1, 2]}, "3 numbers"), ({"color": [1, -1, 0]}, ">= 0"),
                      ({"color": [float("nan"), 0, 0]}, "finite"), ({"image": "../x.hdr"}, ".."),
                      ({"image": "/abs/x.hdr"}, "absolute"), ({"image": "sky.png"}, ".hdr"),
                      ({"image": "a.hdr", "intensity": -1}, "intensity"), ({"color": [1, 1, 1], "image": "a.hdr"},
                                                                         "exactly one"),
                      ({"image": "a.hdr", "gamma": 2}, "gamma"), ("white", "object"),
                      ({"from_scene": False}, "true")]:
        with pytest.raises(ValueError, match=word):
            environment_spec(bad)
    with pytest.raises(ValueError, match="environment"):
        BakeSettings.from_preset("default", {"environment": {"color": "red"}})
    assert BakeSettings.from_preset("draft", {"environment": {"color": [1, 1, 1]}}).environment == {"color": [1.0] * 3}


def test_hdr_and_exr_round_trip(tmp_path):
    img = scenes.procedural_sky(64)
    write_hdr(tmp_path / "sky.hdr", img)
    write_exr(tmp_path / "sky.exr", img)
    hdr = read_environment_image(tmp_path / "sky.hdr")
    exr = read_environment_image(tmp_path / "sky.exr")
    assert hdr.shape == exr.shape == img.shape
    np.testing.assert_allclose(exr, img, rtol=0, atol=0)
    # RGBE: 8 mantissa bits per channel under the pixel's shared exponent
    assert (np.abs(hdr - img) <= img.max(axis=2, keepdims=True) / 128).all()


@pytest.mark.parametrize("case", ["corrupt", "truncated", "nan", "negative", "huge", "aspect", "missing",
                                  "exr_corrupt"])
def test_bad_images_name_the_file(tmp_path, case):
    img = scenes.procedural_sky(32)
    path = tmp_path / ("bad.exr" if case.startswith("exr") else "bad.hdr")
    if case == "corrupt":
        path.write_bytes(b"not an image at all")
    elif case == "truncated":
        write_hdr(path, img)
        path.write_bytes(path.read_bytes()[:80])
    elif case in ("nan", "negative"):
        img[3, 4, 1] = np.nan if case == "nan" else -1.0
        write_exr(path := tmp_path / "bad.exr", img)
    elif case == "huge":   # the header claims 100k x 50k: refused before any decoding
        path.write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 50000 +X 100000\n" + b"\0" * 64)
    elif case == "aspect":
        write_hdr(path, np.ones((16, 16, 3), np.float32))
    elif case == "exr_corrupt":
        path.write_bytes(b"v/1\x01" + b"\0" * 100)
    with pytest.raises(EnvironmentImageError, match="bad"):
        read_environment_image(path)


def test_resolve_image_inside_the_scene_folder(tmp_path):
    write_hdr(tmp_path / "sky.hdr", scenes.procedural_sky(32))
    scene = scenes.open_field()
    scene.source_dir = str(tmp_path)
    env = resolve_environment(environment_spec({"image": "sky.hdr", "intensity": 2.0}), scene)
    assert env.image is not None and env.describe()["intensity"] == 2.0
    with pytest.raises(EnvironmentImageError, match="nope.hdr"):
        resolve_environment(environment_spec({"image": "nope.hdr"}), scene)
    # no spec: the scene's own constant
    assert np.allclose(resolve_environment(None, scene).color, 1.0)


# ------------------------------------------------------------------------------ mapping and SH


def test_equirect_mapping_and_rotation():
    h, w = 32, 64
    img = np.zeros((h, w, 3), np.float32)
    img[:, :, 0] = ((np.arange(w) + 0.5) / w)[None, :]      # u ramp
    img[:, :, 1] = ((np.arange(h) + 0.5) / h)[:, None]      # v ramp
    env = Environment(image=img, source="image")
    dirs = np.array([[1, 0, 0], [0, 0, 1], [-1, 0, 0], [0.6, 0.8, 0]], float)
    rad = env.radiance(dirs)
    np.testing.assert_allclose(rad[:3, 0], [0.25, 0.5, 0.75], atol=1e-9)       # +X, +Z, -X
    assert rad[3, 1] == pytest.approx(np.arccos(0.8) / np.pi, abs=1e-9)
    turned = Environment(image=img, rotation_deg=90.0, source="image")
    # a right-handed quarter turn about +Y brings what the image shows at +Z to +X
    assert turned.radiance(np.array([[1.0, 0, 0]]))[0, 0] == pytest.approx(0.5, abs=1e-9)


def test_sky_sh_constant_and_image_against_brute_force():
    np.testing.assert_allclose(Environment.constant([1, 2, 3]).sh()[0], np.array([1, 2, 3]) / Y00 / 1.0 * Y00**2
                               * 4 * np.pi, rtol=1e-12)
    env = Environment(image=scenes.procedural_sky(128), rotation_deg=30.0, source="image")
    d = fibonacci_sphere(400_000)
    brute = sh_basis(d).T @ env.radiance(d) * (4 * np.pi / len(d))
    np.testing.assert_allclose(env.sh(), brute, rtol=0, atol=2e-3 * np.abs(brute).max())
    # the separable sum is the per-pixel midpoint sum (each pixel's centre, turned, x its solid angle)
    for width, turn in ((64, 30.0), (16, -200.0)):
        img = scenes.procedural_sky(width, sun_radiance=5.0, sun_radius_deg=20.0)
        h = width // 2
        uu, zz = np.meshgrid((np.arange(width) + 0.5) / width, np.cos(np.pi * (np.arange(h) + 0.5) / h))
        a = np.radians(turn)
        e = equirect_directions(uu.ravel(), zz.ravel())
        c, s = np.cos(a), np.sin(a)
        d = np.stack([c * e[:, 0] + s * e[:, 2], e[:, 1], -s * e[:, 0] + c * e[:, 2]], axis=1)
        edges = np.cos(np.pi * np.arange(h + 1) / h)
        omega = np.repeat((edges[:-1] - edges[1:]) * 2 * np.pi / width, width)
        pixel_sum = (sh_basis(d) * omega[:, None]).T @ img.reshape(-1, 3).astype(np.float64)
        got = Environment(image=img, rotation_deg=turn, source="image").sh()
        np.testing.assert_allclose(got, pixel_sum, rtol=0, atol=1e-12 * np.abs(pixel_sum).max())
    # the strata's exact integrals add up to the same SH and to the sky's vector irradiance
    strata = sky_strata(env, 512)
    np.testing.assert_allclose(strata.ly.sum(axis=0), brute, atol=3e-3 * np.abs(brute).max())
    np.testing.assert_allclose(strata.y.sum(axis=0)[0], 4 * np.pi * Y00, rtol=1e-12)


# ------------------------------------------------------------------------------ bakes


def _bake(tmp_path, scene, volumes, name="bake", preset="draft", **settings):
    out = tmp_path / name
    stats = bake_scene(scene, volumes, out, preset=preset, settings=settings)
    return np.load(out / "probes.npz"), stats, out


def test_open_field_matches_visible_solid_angle(tmp_path):
    """Black ground under a constant sky: band 0 = L x (4 pi - the ground's solid angle) x Y00."""
    scene = scenes.open_field(half=20.0, ground_albedo=0.0)
    data, stats, out = _bake(tmp_path, scene, [{"min": [-2, 0.5, -2], "max": [2, 2.5, 2], "resolution": [3, 3, 3]}],
                             preset="default", environment={"color": [0.5, 1.0, 2.0]})
    pos = data["v0_positions"]
    omega = 4 * np.pi - _rect_solid_angle(-20 - pos[:, 0], 20 - pos[:, 0], -20 - pos[:, 2], 20 - pos[:, 2],
                                          pos[:, 1])
    np.testing.assert_allclose(data["v0_sh"][:, 0] / (omega[:, None] * Y00), [[0.5, 1.0, 2.0]] * len(pos),
                               rtol=5e-3)
    np.testing.assert_allclose(data["v0_sky_visibility"][:, 0], omega * Y00, rtol=5e-3)
    manifest = load_bake(out).manifest
    assert manifest["environment"]["type"] == "constant" and manifest["environment"]["sky_only_light"]
    assert manifest["conventions"]["environment"]["up"] == "+Y"
    assert stats["environment"]["probe_strata"] > 0


def test_relight_constant_sky_matches_rebake(tmp_path):
    """The sky is the only light: relight from the stored occlusion equals a re-bake (linearity)."""
    scene = scenes.window_room(ground=True)
    vols = [{"min": [0.5, 0.5, 0.5], "max": [3.5, 2.5, 3.5], "resolution": [3, 2, 3]}]
    a, _, _ = _bake(tmp_path, scene, vols, "a", environment={"color": [1.0, 1.0, 1.0]})
    b, _, _ = _bake(tmp_path, scene, vols, "b", environment={"color": [0.3, 0.6, 1.2]})
    relit = relight_constant_sky(a["v0_sh"], a["v0_sky_sh"], a["v0_sky_visibility"], [1, 1, 1], [0.3, 0.6, 1.2],
                                 sky_only=True)
    np.testing.assert_allclose(relit, b["v0_sh"], rtol=0, atol=1e-5 * np.abs(b["v0_sh"]).max())
    direct = a["v0_sky_visibility"][..., None] * np.array([0.3, 0.6, 1.2])
    np.testing.assert_allclose(direct, b["v0_sky_sh"], rtol=0, atol=1e-6 * np.abs(direct).max())
    low = a["v0_positions"][:, 1] < 1.0      # probes below the window see the sky (above: the ground)
    assert (a["v0_sky_visibility"][low, 0] > 0).all() and a["v0_sky_visibility"][~low, 0].max() < 1e-3


def test_sky_lights_the_room_through_the_window_only(tmp_path):
    closed = scenes.window_room(window=(1.4, 1.4001, 1.0, 1.0001), ground=False)   # a pinhole: ~closed
    data, _, _ = _bake(tmp_path, closed, [{"min": [0.5, 0.5, 0.5], "max": [3.5, 2.5, 3.5],
                                           "resolution": [2, 2, 2]}], environment={"color": [1, 1, 1]})
    assert np.abs(data["v0_sh"]).max() < 1e-3


# ------------------------------------------------------------------------------ sampling


def _outside_bake(tmp_path):
    scene = scenes.open_field(half=20.0, ground_albedo=0.3)
    env = {"image": "sky.exr", "intensity": 0.5, "rotation_deg": 40.0}
    scene.source_dir = str(tmp_path)
    write_exr(tmp_path / "sky.exr", scenes.procedural_sky(64, sun_radiance=5.0, sun_radius_deg=20.0))
    _, _, out = _bake(tmp_path, scene, [{"min": [-1, 0.5, -1], "max": [1, 1.5, 1], "resolution": [2, 2, 2]}],
                      environment=env)
    return load_bake(out)


def test_receivers_outside_every_volume_see_the_sky(tmp_path, rng):
    bake = _outside_bake(tmp_path)
    env_sh = bake.environment_sh
    far = rng.uniform(-15, 15, (64, 3)) + np.array([0, 40.0, 0])    # far outside the volume's reach
    normals = rng.normal(size=(64, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    expected = np.maximum(sh_irradiance(env_sh[None], normals)[0], 0)
    cpu = sample_irradiance_blended(bake, far, normals)
    np.testing.assert_allclose(cpu, expected, rtol=1e-9, atol=1e-12)
    # random points near and across the border: the GLSL twin agrees with numpy
    pts = rng.uniform(-3, 3, (256, 3)) + np.array([0, 1.0, 0])
    nn = rng.normal(size=(256, 3))
    nn /= np.linalg.norm(nn, axis=1, keepdims=True)
    gpu = sample_irradiance(bake, np.concatenate([far, pts]), np.concatenate([normals, nn]), use_gpu=True)
    ref = sample_irradiance_blended(bake, np.concatenate([far, pts]), np.concatenate([normals, nn]))
    np.testing.assert_allclose(gpu, ref, rtol=2e-4, atol=2e-5 * np.abs(ref).max())


def test_preview_shows_the_sky_behind_openings(tmp_path):
    from renderer.environment import camera_view_directions
    from renderer.preview.image_files import read_exr

    scene = scenes.window_room(ground=False)
    scene.source_dir = str(tmp_path)
    sky = scenes.procedural_sky(64, sun_radiance=3.0, sun_radius_deg=30.0)
    write_exr(tmp_path / "sky.exr", sky)
    camera = {"eye": [1.0, 1.5, 2.0], "target": [4.0, 1.5, 2.0], "up": [0, 1, 0], "fov_y": 60}
    out = tmp_path / "bake"
    bake_scene(scene, [{"min": [0.5, 0.5, 0.5], "max": [3.5, 2.5, 3.5], "resolution": [2, 2, 2]}], out,
               preset="draft", settings={"environment": {"image": "sky.exr", "rotation_deg": 10.0}},
               cameras=[camera])
    image = read_exr(out / "preview-0.exr")
    h, w = image.shape[:2]
    env = Environment(image=sky, rotation_deg=10.0, source="image")
    expected = env.radiance(camera_view_directions(camera, w, h).reshape(-1, 3)).reshape(h, w, 3)
    # the window (z 1.4..2.6, y 1..2 at x = 4) seen from 3 m: its centre pixels are sky
    centre = image[h // 2 - 5:h // 2 + 5, w // 2 - 5:w // 2 + 5]
    np.testing.assert_allclose(centre, expected[h // 2 - 5:h // 2 + 5, w // 2 - 5:w // 2 + 5], rtol=1e-5)
    assert (image[5, 5] != expected[5, 5]).any()     # the wall's corner is not the sky


def test_ext_lights_image_based_equals_the_explicit_image(tmp_path):
    """A glTF EXT_lights_image_based light (irradiance SH, a quarter turn about +Y) baked with
    from_scene gives the probes of the same L2 sky given as an image with rotation_deg."""
    from renderer.gltf.image_based import sh_sky_image
    from renderer.scene import load_scene

    radiance_sh = Environment(image=scenes.procedural_sky(64, sun_radiance=2.0, sun_radius_deg=40.0),
                              source="image").sh()
    lam = np.array([np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)[:, None]
    angle = 30.0
    quat = [0.0, np.sin(np.radians(angle) / 2), 0.0, np.cos(np.radians(angle) / 2)]
    room = scenes.window_room(ground=True)
    glb = tmp_path / "room.glb"
    glb.write_bytes(scenes.scene_glb(room, {"irradianceCoefficients": (radiance_sh * lam).tolist(),
                                            "rotation": quat, "intensity": 1.5}))
    scene = load_scene(glb)
    assert scene.environment_map is not None and scene.environment_map.source == "scene"
    write_exr(tmp_path / "l2.exr", sh_sky_image(radiance_sh * 1.5, np.eye(3), width=256))
    vols = [{"min": [0.5, 0.5, 0.5], "max": [3.5, 2.5, 3.5], "resolution": [2, 2, 2]}]
    a, _, _ = _bake(tmp_path, scene, vols, "a", environment={"from_scene": True})
    b, _, _ = _bake(tmp_path, scene, vols, "b", environment={"image": "l2.exr", "rotation_deg": angle})
    np.testing.assert_allclose(a["v0_sh"], b["v0_sh"], rtol=0, atol=3e-3 * np.abs(b["v0_sh"]).max())
    # without from_scene the file's light is not used (black)
    c, _, _ = _bake(tmp_path, scene, vols, "c")
    assert np.abs(c["v0_sh"]).max() == 0


def test_cache_sky_variants_agree_on_open_ground(tmp_path):
    """The three ways the surface cache finds its sky (the gather's escaping rays, plus extra
    any-hit rays, or the strata) agree where nothing is smaller than a stratum: open ground."""
    scene = scenes.open_field(half=10.0, ground_albedo=0.6, block=True)
    vols = [{"min": [-2, 0.3, -2], "max": [2, 1.3, 2], "resolution": [3, 2, 3]}]
    base = {"environment": {"color": [1.0, 1.0, 1.0]}}
    a, _, _ = _bake(tmp_path, scene, vols, "gather", **base)
    b, stats, _ = _bake(tmp_path, scene, vols, "extra", **base, sky_cache_rays=64)
    c, _, _ = _bake(tmp_path, scene, vols, "strata", **base, sky_cache="strata", sky_cache_strata=256)
    assert "sky" in stats["timings"]
    ref = np.abs(a["v0_sh"]).max()
    for other in (b, c):
        np.testing.assert_allclose(other["v0_sh"], a["v0_sh"], rtol=0, atol=0.01 * ref)


def _window_floor_case():
    """The window room's floor points (normal +Y) and their exact sky irradiance under a unit
    constant sky: all that they see through the window is sky, so E = the Lambert polygon
    integral over the window (renderer.sh, exact)."""
    from renderer.raycast import EmbreeRayCaster
    from renderer.sh import lambert_polygon_irradiance

    scene = scenes.window_room(ground=True)
    caster = EmbreeRayCaster(scene.triangles)
    g = np.arange(0.1, 4.0, 0.2)
    x, z = np.meshgrid(g, g, indexing="ij")
    pos = np.stack([x.ravel(), np.zeros(x.size), z.ravel()], axis=1)
    nrm = np.tile([0.0, 1.0, 0.0], (len(pos), 1))
    quad = np.array([[4.0, 1.0, 1.4], [4.0, 2.0, 1.4], [4.0, 2.0, 2.6], [4.0, 1.0, 2.6]])
    tris = quad[[[0, 1, 2], [0, 2, 3]]]
    exact = sum(lambert_polygon_irradiance(tris[k][None] - pos[:, None], nrm) for k in range(2))
    return caster, pos, nrm, exact


def test_guided_cache_sky_is_unbiased_and_less_noisy():
    """guided_cache_sky (balance-heuristic MIS of the gather's cosine rays and rays guided by the
    neighbours' escapes) against the exact irradiance through the window: the mean over seeds
    stays on the exact value, and each point's noise is lower than the cosine rays' alone."""
    from renderer.environment import cache_sky_extra_rays, guided_cache_sky

    caster, pos, nrm, exact = _window_floor_case()
    env = Environment.constant([1.0, 1.0, 1.0])
    eps = 1e-4
    seen = exact > 0.02 * exact.max()
    cos_runs, guided_runs = [], []
    for seed in range(8):
        esc: list = []
        cos = cache_sky_extra_rays(env, pos, nrm, caster, 64, eps, seed, escapes=esc)
        rows = np.concatenate([e[0] for e in esc])
        dirs = np.concatenate([e[1] for e in esc])
        value, use = guided_cache_sky(env, pos, nrm, 0.4, np.ones(len(pos), bool), np.full(len(pos), 64), rows, dirs,
                                      caster, 32, eps, seed)
        assert use[seen].mean() > 0.9
        cos_runs.append(np.pi * cos[:, 1])
        guided_runs.append(np.pi * np.where(use, value[:, 1], cos[:, 1]))
    cos_runs, guided_runs = np.array(cos_runs), np.array(guided_runs)
    for runs in (cos_runs, guided_runs):   # unbiased: the mean over points and seeds
        assert abs(runs.mean() / exact.mean() - 1) < 0.02
    rms = [np.sqrt(np.mean((r - exact) ** 2, axis=0))[seen].mean() for r in (cos_runs, guided_runs)]
    assert rms[1] < 0.6 * rms[0]


def test_open_ground_under_an_image_sky_traces_a_quarter_of_the_guided_rays_unbiased(monkeypatch):
    """An open ground (every cell open) under an image sky with a sun: guided_cache_sky traces
    sky_guide_rays / _GUIDE_OPEN_DIVISOR rays per point (not sky_guide_rays), stays unbiased
    against the image's exact irradiance on the ground, and is no noisier than with every guided
    ray (in the open the neighbours' guide is broad, the cosine rays near-optimal)."""
    from renderer import environment as envmod
    from renderer.environment import cache_sky_extra_rays, guided_cache_sky
    from renderer.raycast import EmbreeRayCaster

    ground = scenes.make_scene([(scenes.quad_triangles(np.array(
        [[-20, 0, -20], [-20, 0, 20], [20, 0, 20], [20, 0, -20]], float)), scenes.Material("grey"))])
    caster = EmbreeRayCaster(ground.triangles)
    traced = []

    class Counting:
        def trace(self, origins, dirs, **kw):
            traced.append(len(dirs))
            return caster.trace(origins, dirs, **kw)
    g = np.arange(-1.9, 2.0, 0.2)
    x, z = np.meshgrid(g, g, indexing="ij")
    pos = np.stack([x.ravel(), np.full(x.size, 1e-3), z.ravel()], axis=1)
    nrm = np.tile([0.0, 1.0, 0.0], (len(pos), 1))
    env = Environment(image=scenes.procedural_sky(256, sun_radiance=20.0, sun_radius_deg=12.0),
                      rotation_deg=20.0, source="image")
    d = fibonacci_sphere(1 << 19)
    up = d[:, 1] > 0
    exact = ((env.radiance(d[up]) * d[up, 1:2]).sum(axis=0) * 4 * np.pi / len(d))[1]   # E on the ground
    rms = {}
    for divisor in (1, envmod._GUIDE_OPEN_DIVISOR):
        monkeypatch.setattr(envmod, "_GUIDE_OPEN_DIVISOR", divisor)
        runs = []
        for seed in range(8):
            esc: list = []
            cache_sky_extra_rays(env, pos, nrm, caster, 64, 1e-4, seed, escapes=esc)
            traced.clear()
            value, use = guided_cache_sky(env, pos, nrm, 0.4, np.ones(len(pos), bool), np.full(len(pos), 64),
                                          np.concatenate([e[0] for e in esc]), np.concatenate([e[1] for e in esc]),
                                          Counting(), 32, 1e-4, seed)
            assert use.all() and sum(traced) == len(pos) * (32 // divisor)
            runs.append(np.pi * value[:, 1])
        runs = np.array(runs)
        assert abs(runs.mean() / exact - 1) < 0.01
        rms[divisor] = np.sqrt(np.mean((runs - exact) ** 2))
    assert envmod._GUIDE_OPEN_DIVISOR > 1 and rms[envmod._GUIDE_OPEN_DIVISOR] <= 1.02 * rms[1]


def test_memory_estimate_counts_the_sky_guide():
    """The guide keeps the gather's escaped rays beside the gather matrix: a sky bake's estimate
    holds that term (at most every gather ray escapes), a bake without a sky none; it adds to the
    gather stage (without relight's state, where the matrix is freed after the bounces)."""
    from renderer.memory import SKY_ESCAPE_BYTES_PER_RAY, estimate_bake_memory

    sky_on = {"environment": {"color": [1.0, 1.0, 1.0]}}
    plain = BakeSettings.from_preset("default", {"keep_transport_state": False})
    sky = BakeSettings.from_preset("default", {**sky_on, "keep_transport_state": False})
    unguided = BakeSettings.from_preset("default", {**sky_on, "keep_transport_state": False, "sky_guide_rays": 0})
    a, b, c = (estimate_bake_memory(1000, 64, s, cache_points=50_000) for s in (plain, sky, unguided))
    term = "sky guide (escaped gather rays)"
    assert a.parts[term] == 0 and c.parts[term] == 0
    assert b.parts[term] == 50_000 * sky.gather_rays * SKY_ESCAPE_BYTES_PER_RAY
    assert b.bytes - a.bytes == b.parts[term] and c.bytes == a.bytes


def test_bright_edge_strata_are_refined(monkeypatch):
    """Probes that see a sun through the window's edge: the directly seen sky (probe_sky_sh)
    against brute force (400k traced directions per probe). Bright edge strata get a finer
    sub-grid, which lowers the error against the uniform sub-grid."""
    import renderer.environment as env_mod
    from renderer.environment import probe_sky_sh
    from renderer.raycast import EmbreeRayCaster

    scene = scenes.window_room(ground=True)
    caster = EmbreeRayCaster(scene.triangles)
    sun = np.array([0.55, 0.45, 0.2]) / np.linalg.norm([0.55, 0.45, 0.2])
    env = Environment(image=scenes.procedural_sky(256, sun_radiance=30.0, sun_radius_deg=8.0), source="image")
    rng = np.random.default_rng(3)
    edge = np.array([[4.0, 1.5, 1.4], [4.0, 1.0, 2.0], [4.0, 2.0, 2.2], [4.0, 1.3, 2.6]])
    pos = np.concatenate([e - np.outer(rng.uniform(1.0, 2.5, 3), sun) + rng.normal(0, 0.02, (3, 3)) for e in edge])
    d = fibonacci_sphere(400_000)
    basis, rad = sh_basis(d), env.radiance(d)
    brute = np.zeros((len(pos), 9, 3))
    for i, p in enumerate(pos):
        seen = ~caster.trace(np.repeat(p[None], len(d), axis=0), d, t_min=1e-4, any_hit=True).hit
        brute[i] = basis[seen].T @ rad[seen] * (4 * np.pi / len(d))
    strata = sky_strata(env, 2048)
    errs = {}
    for kb in (1, env_mod._BRIGHT_K):
        monkeypatch.setattr(env_mod, "_BRIGHT_K", kb)
        sh, _ = probe_sky_sh(env, strata, pos, np.arange(len(pos)), caster, 1e-4, 16, 0)
        errs[kb] = float(np.linalg.norm(sh - brute) / np.linalg.norm(brute))
    assert errs[env_mod._BRIGHT_K] < 0.7 * errs[1]
    assert errs[env_mod._BRIGHT_K] < 0.01
