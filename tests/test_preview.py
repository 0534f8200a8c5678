"""The preview renderer (renderer/preview/): furnace uniformity, 64 volumes = 1 volume,
the lighting pass against the numpy sampling twin, the punctual lights' falloff against the
transport's, golden images, cameras, tonemap, grid.

Golden images live in tests/golden/*.png. Regenerate them with PROBEBAKE_REGENERATE_GOLDEN=1
(or `--regenerate-golden` once tests/conftest.py registers that option); a failing comparison
writes the actual image, the expected one and a diff into tests/artifacts/.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from bench.preview_volumes import split_bake
from renderer.bake import bake_scene
from renderer.preview import (
    PREVIEW_SCENE_FILE,
    PreviewRenderer,
    aces_fitted,
    auto_exposure,
    build_volume_grid,
    default_camera,
    linear_to_srgb,
    load_preview_scene,
    render_preview,
    render_previews,
    save_preview_scene,
    select_candidates_from_grid,
    tonemap,
    validate_camera,
)
from renderer.sampling import BakeData, VolumeData, load_bake, sample_irradiance_blended, select_candidates
from renderer.scene_types import Light, Material, Texture
from tests import scenes

HERE = Path(__file__).parent
GOLDEN = HERE / "golden"
ARTIFACTS = HERE / "artifacts"


def _bake(scene, volumes, out: Path, **settings) -> Path:
    bake_scene(scene, volumes, out, preset="draft", settings=settings or None)
    save_preview_scene(out, scene)
    return out


def _frame(gpu, bake_dir: Path, camera: dict, size=(64, 64), scene=None, debug=None):
    renderer = PreviewRenderer(gpu, scene or load_preview_scene(bake_dir), load_bake(bake_dir))
    try:
        return renderer.render(camera, size, debug)
    finally:
        renderer.release()


# ---- furnace -------------------------------------------------------------------------------------

def test_furnace_preview_is_uniform(gpu, tmp_path):
    scene = scenes.furnace_box(size=2.0, emission=1.0, albedo=0.5)
    out = _bake(scene, [{"min": [-0.7] * 3, "max": [0.7] * 3, "resolution": [3, 3, 3]}], tmp_path / "furnace")
    camera = {"eye": [0.1, 0.05, 0.2], "target": [-1.0, -0.6, -0.8], "fov_y": 100}
    frame = _frame(gpu, out, camera, size=(64, 48))
    assert frame.mask.all()  # inside the closed box every pixel sees a wall
    rad = frame.radiance.astype(np.float64)
    spread = (rad.max(axis=(0, 1)) - rad.min(axis=(0, 1))) / rad.mean(axis=(0, 1))
    assert (spread < 0.01).all(), spread
    np.testing.assert_allclose(rad.mean(axis=(0, 1)), 2.0, rtol=0.02)  # emission / (1 - albedo)
    stats = render_preview(out, camera, size=(64, 48), out_png=tmp_path / "f.png", gpu=gpu)
    png = np.asarray(Image.open(tmp_path / "f.png"), np.int64)
    assert png.shape == (48, 64, 3) and int(png.max() - png.min()) <= 1
    assert stats["file"] == "f.png" and stats["size"] == [64, 48]
    for key in ("gbuffer_ms", "lighting_ms", "total_ms"):
        assert stats[key] > 0


# ---- 64 volumes against one -----------------------------------------------------------------------

SPLIT_BOX = np.array([[-0.9, 0.1, -0.9], [0.9, 1.9, 0.9]])
SPLIT_RES = 9     # probes per axis of the one volume
SPLIT_TILES = 4   # per axis: 64 volumes of 3 x 3 x 3 probes sharing their border probes


def test_64_volumes_give_the_image_of_one(gpu, tmp_path):
    scene = scenes.cornell_room()
    one = _bake(scene, [{"min": SPLIT_BOX[0].tolist(), "max": SPLIT_BOX[1].tolist(),
                         "resolution": [SPLIT_RES] * 3}], tmp_path / "one")
    split = tmp_path / "split"
    split_bake(one, split, (SPLIT_TILES,) * 3)
    assert len(load_bake(split).volumes) == 64
    camera = {"eye": [0.3, 1.2, 0.95], "target": [-0.3, 0.6, -1.0], "fov_y": 75}
    a = _frame(gpu, one, camera, size=(96, 96), scene=scene)
    b = _frame(gpu, split, camera, size=(96, 96), scene=scene)
    assert np.array_equal(a.mask, b.mask)
    # away from the tiles' borders: the point's clamp onto the box (the lattice coordinate the
    # sampler uses) lies at least 2 cm from every inner tile plane
    q = np.clip(a.position, SPLIT_BOX[0], SPLIT_BOX[1])
    planes = [np.linspace(SPLIT_BOX[0, i], SPLIT_BOX[1, i], SPLIT_TILES + 1)[1:-1] for i in range(3)]
    gap = np.min([np.abs(q[..., i, None] - planes[i]).min(-1) for i in range(3)], axis=0)
    away = a.mask & (gap > 0.02)
    assert away.mean() > 0.5
    ra, rb = a.radiance[away].astype(np.float64), b.radiance[away].astype(np.float64)
    rel = np.abs(ra - rb).max(axis=1) / np.maximum(ra.max(axis=1), 1e-6)
    assert np.percentile(rel, 99.5) < 1e-3 and rel.max() < 1e-2, (np.percentile(rel, 99.5), rel.max())
    # near the borders the two still agree closely (shared border probes, same lattice)
    whole = np.abs(a.radiance - b.radiance)[a.mask].max(axis=1) / np.maximum(a.radiance[a.mask].max(axis=1), 1e-6)
    assert np.median(whole) < 1e-3


# ---- the lighting pass is the sampler -------------------------------------------------------------

@pytest.mark.parametrize("gradients", [False, True])   # probes.npz v{i}_sh_gradient: binding 16 read too
def test_lighting_pass_equals_the_numpy_sampler(gpu, tmp_path, gradients):
    scene = scenes.cornell_room(point_light=False)
    out = _bake(scene, [{"min": [-0.9, 0.1, -0.9], "max": [0.1, 1.9, 0.9], "resolution": [3, 4, 4]},
                        {"min": [-0.2, 0.1, -0.9], "max": [0.9, 1.2, 0.9], "resolution": [3, 3, 3],
                         "priority": 1, "blend_distance": 0.3},
                        {"min": [-0.5, 0.8, -0.5], "max": [0.5, 1.9, 0.5], "resolution": [2, 2, 2],
                         "blend_distance": 0.2},
                        {"min": [0.3, 1.0, -0.9], "max": [0.9, 1.9, 0.0], "resolution": [2, 2, 2],
                         "priority": 2}], tmp_path / "b", probe_gradients=gradients)
    camera = {"eye": [0.0, 1.0, 0.95], "target": [0.0, 0.9, -1.0], "fov_y": 80}
    frame = _frame(gpu, out, camera, size=(48, 48))
    bake = load_bake(out)
    assert all((v.sh_gradient is not None) == gradients for v in bake.volumes)
    albedo_px = _albedo_image(scene, frame)
    lit = frame.mask & (albedo_px.min(axis=-1) > 0.05) & (_emission_image(scene, frame) == 0)
    assert lit.mean() > 0.8
    pos, nrm = frame.position[lit], frame.normal[lit]
    view = np.asarray(camera["eye"]) - pos
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    e_gpu = frame.radiance[lit] * np.pi / albedo_px[lit]
    e_ref = sample_irradiance_blended(bake, pos, nrm, view)
    err = np.abs(e_gpu - e_ref).max(axis=1) / np.maximum(e_ref.max(axis=1), 1e-3)
    assert np.percentile(err, 99) < 1e-3 and np.median(err) < 1e-4, (np.percentile(err, 99), np.median(err))


# ---- punctual lights: the preview's GLSL falloff is the transport's numpy one ---------------------

def _random_light(kind: str, rng) -> Light:
    color = rng.uniform(0.3, 1.0, 3)
    if kind == "directional":
        d = np.array([rng.uniform(-0.6, 0.6), -1.0, rng.uniform(-0.6, 0.6)])
        return Light("directional", color, float(rng.uniform(1, 5)), direction=d / np.linalg.norm(d))
    position = np.array([rng.uniform(-1, 1), rng.uniform(0.4, 1.2), rng.uniform(-1, 1)])
    if kind == "point":   # a finite range ending inside the view: the smooth window goes to 0 on the floor
        return Light("point", color, float(rng.uniform(1, 5)), position=position, range=float(rng.uniform(1.5, 2.5)))
    d = np.array([rng.uniform(-0.5, 0.5), -1.0, rng.uniform(-0.5, 0.5)])
    inner = float(rng.uniform(0.15, 0.35))
    return Light("spot", color, float(rng.uniform(1, 5)), position=position, direction=d / np.linalg.norm(d),
                 range=float("inf"), inner_cone=inner, outer_cone=inner + float(rng.uniform(0.2, 0.4)))


@pytest.mark.parametrize("kind", ["point", "spot", "directional"])
def test_preview_punctual_light_equals_the_transport(gpu, rng, kind):
    """preview_lighting.frag's punctual_irradiance_shadowed (inverse square, KHR range window,
    spot cone) against renderer/transport.py's numpy punctual_irradiance, on a floor lit by one
    random light, at every pixel: black probes, so the lit image is albedo / pi x the light."""
    from renderer.raycast import RayCaster
    from renderer.transport import punctual_irradiance

    floor = scenes.quad_triangles(np.array([[-3, 0, -3], [-3, 0, 3], [3, 0, 3], [3, 0, -3]], float))  # faces +Y
    light = _random_light(kind, rng)
    scene = scenes.make_scene([(floor, Material("floor", base_color=np.full(3, 0.6)))], lights=[light])
    bake = BakeData([_volume([-3, 0, -3], [3, 1, 3], (2, 2, 2))], depth_mode="none")   # zero SH: black probes
    renderer = PreviewRenderer(gpu, scene, bake)
    try:
        frame = renderer.render({"eye": [0.0, 3.0, 1.0], "target": [0.0, 0.0, -0.2], "fov_y": 75}, (64, 64))
    finally:
        renderer.release()
    m = frame.mask
    assert m.mean() > 0.8
    e_gpu = frame.radiance[m].astype(np.float64) * np.pi / frame.albedo[m]
    origin = (scene.bounds[0] + scene.bounds[1]) / 2   # the preview's frame (and the bake's)
    eps = 2e-5 * float(np.linalg.norm(scene.bounds[1] - scene.bounds[0]))
    e_ref = punctual_irradiance(frame.position[m].astype(np.float64) - origin, frame.normal[m].astype(np.float64),
                                [light], origin, RayCaster(gpu, scene.triangles - origin), eps)
    lit = e_ref.max(axis=1) > 0
    assert lit.any() and (kind == "directional" or not lit.all())   # range / cone edges fall in the view
    err = np.abs(e_gpu - e_ref).max() / e_ref.max()
    assert err < 1e-4, err


def _triangle_lookup(scene, frame):
    """Per pixel, the material's albedo / emission for the flat-coloured procedural scenes."""
    mats = scene.material_index
    # identify each pixel's triangle by the plane it lies on (procedural scenes: axis planes)
    tris = scene.triangles
    n = scene.face_normals
    d = np.einsum("tj,tj->t", n, tris[:, 0])
    pos = frame.position.reshape(-1, 3)
    nrm = frame.normal.reshape(-1, 3)
    dist = np.abs(pos @ n.T - d)                       # (P, T)
    facing = np.abs(nrm @ n.T) > 0.99
    lo, hi = tris.min(axis=1), tris.max(axis=1)
    inside = ((pos[:, None] >= lo - 1e-4) & (pos[:, None] <= hi + 1e-4)).all(-1)
    score = np.where(facing & inside, dist, np.inf)
    return mats[np.argmin(score, axis=1)].reshape(frame.mask.shape)


def _albedo_image(scene, frame):
    idx = _triangle_lookup(scene, frame)
    return np.stack([scene.materials[i].base_color for i in range(len(scene.materials))])[idx]


def _emission_image(scene, frame):
    idx = _triangle_lookup(scene, frame)
    return np.stack([scene.materials[i].emissive for i in range(len(scene.materials))])[idx].max(-1)


# ---- golden images -------------------------------------------------------------------------------------

def _textured_yard():
    """An open yard: a checker-textured floor (KHR_texture_transform, repeat), a block, a sky,
    a spot light and a low directional light."""
    checker = np.ones((16, 16, 4), np.float32)
    odd = (np.add.outer(np.arange(16) // 4, np.arange(16) // 4) % 2) == 1
    checker[~odd, :3] = [0.8, 0.75, 0.6]
    checker[odd, :3] = [0.15, 0.2, 0.3]
    tex = Texture(checker, uv_transform=np.array([[2.0, 0, 0], [0, 2.0, 0], [0, 0, 1]]))
    floor = Material("floor", base_color=np.ones(3), base_color_texture=tex)
    block = Material("block", base_color=np.array([0.7, 0.3, 0.2]))
    quad = np.array([[-2, 0, 2], [2, 0, 2], [2, 0, -2], [-2, 0, -2]], float)  # CCW from above
    scene = scenes.make_scene([(scenes.quad_triangles(quad), floor),
                               (scenes.box_triangles([-0.5, 0, -0.5], [0.5, 1.0, 0.5]), block)],
                              lights=[Light("spot", np.array([1.0, 0.9, 0.7]), 30.0, position=np.array([1.5, 2.5, 1.0]),
                                            direction=-np.array([1.5, 2.5, 1.0]) / np.linalg.norm([1.5, 2.5, 1.0]),
                                            inner_cone=0.3, outer_cone=0.6),
                                      Light("directional", np.array([0.6, 0.7, 1.0]), 3.0,
                                            direction=np.array([0.6, -0.5, -0.62]) / np.linalg.norm([0.6, 0.5, 0.62]))],
                              environment=(0.25, 0.3, 0.4))
    uv = np.zeros((scene.triangle_count, 3, 2), np.float32)
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    uv[0], uv[1] = corners[[0, 1, 2]], corners[[0, 2, 3]]
    scene.uv_sets = [uv]
    return scene


GOLDEN_CASES = {
    "cornell_room": (lambda: scenes.cornell_room(), "auto",
                     {"eye": [0.1, 1.35, 0.97], "target": [0.0, 0.75, -1.0], "fov_y": 78}),
    "textured_yard": (_textured_yard, [{"min": [-1.8, 0.1, -1.8], "max": [1.8, 1.5, 1.8], "resolution": [5, 3, 5]}],
                      {"eye": [2.6, 2.2, 3.0], "target": [0.0, 0.3, 0.0], "fov_y": 55}),
}


def _regenerate(request) -> bool:
    return os.environ.get("PROBEBAKE_REGENERATE_GOLDEN") == "1" or bool(
        request.config.getoption("--regenerate-golden", default=False))


@pytest.mark.parametrize("name", sorted(GOLDEN_CASES))
def test_golden_image(gpu, tmp_path, request, name):
    build, volumes, camera = GOLDEN_CASES[name]
    out = _bake(build(), volumes, tmp_path / name)
    png = tmp_path / f"{name}.png"
    render_preview(out, camera, size=(128, 128), out_png=png, gpu=gpu)
    golden = GOLDEN / f"{name}.png"
    if _regenerate(request) or not golden.is_file():
        if not _regenerate(request):
            pytest.fail(f"no golden image {golden}: run with PROBEBAKE_REGENERATE_GOLDEN=1")
        GOLDEN.mkdir(exist_ok=True)
        shutil.copy(png, golden)
        return
    actual = np.asarray(Image.open(png), np.int64)
    expected = np.asarray(Image.open(golden), np.int64)
    diff = np.abs(actual - expected) if actual.shape == expected.shape else None
    ok = diff is not None and diff.mean() < 1.5 and (diff.max(axis=2) > 24).mean() < 0.01
    if not ok:
        ARTIFACTS.mkdir(exist_ok=True)
        shutil.copy(png, ARTIFACTS / f"{name}-actual.png")
        shutil.copy(golden, ARTIFACTS / f"{name}-expected.png")
        if diff is not None:
            Image.fromarray(np.clip(diff * 4, 0, 255).astype(np.uint8), "RGB").save(ARTIFACTS / f"{name}-diff.png")
        detail = "shape differs" if diff is None else f"mean |diff| {diff.mean():.2f}, " \
            f"{100 * (diff.max(axis=2) > 24).mean():.2f}% of pixels off by > 24"
        pytest.fail(f"{name}: preview differs from {golden.name} ({detail}); see {ARTIFACTS}")


# ---- debug views, stats, scene.npz, CLI-style use ---------------------------------------------------------

def test_debug_views_and_stats_file(gpu, tmp_path):
    scene = scenes.cornell_room()
    out = _bake(scene, "auto", tmp_path / "b")
    camera = {"eye": [0.0, 1.0, 0.98], "target": [0.0, 0.9, -1.0], "fov_y": 70}
    render_preview(out, camera, size=(64, 64), out_png=tmp_path / "p.png", gpu=gpu)
    plain = np.asarray(Image.open(tmp_path / "p.png"), np.int64)
    for view in ("probes", "state", "weights"):
        stats = render_preview(out, camera, size=(64, 64), out_png=tmp_path / f"{view}.png",
                               stats_path=tmp_path / f"{view}.json", debug=view, gpu=gpu)
        img = np.asarray(Image.open(tmp_path / f"{view}.png"), np.int64)
        assert np.abs(img - plain).max() > 50, view  # the view draws something
        written = json.loads((tmp_path / f"{view}.json").read_text())
        assert written["debug"] == view and set(written) >= {"gbuffer_ms", "lighting_ms", "total_ms"}
        assert stats["tonemap"] == "aces_fitted"
    state = np.asarray(Image.open(tmp_path / "state.png"), np.int64)
    green = (state[..., 1] > 150) & (state[..., 0] < 100) & (state[..., 2] < 120)
    assert green.sum() > 10  # valid probes drawn green
    with pytest.raises(ValueError, match="debug"):
        render_preview(out, camera, size=(8, 8), debug="nope", gpu=gpu)


def test_preview_scene_round_trip(tmp_path):
    scene = _textured_yard()
    scene.materials[1].double_sided = True
    scene.materials[1].emissive = np.array([0.5, 0.0, 0.25])
    path = save_preview_scene(tmp_path, scene)
    back = load_preview_scene(tmp_path)
    assert path.name == PREVIEW_SCENE_FILE
    np.testing.assert_array_equal(back.triangles, scene.triangles)
    np.testing.assert_array_equal(back.material_index, scene.material_index)
    assert [m.double_sided for m in back.materials] == [m.double_sided for m in scene.materials]
    np.testing.assert_allclose(back.materials[1].emissive, [0.5, 0.0, 0.25])
    tex, ref = back.materials[0].base_color_texture, scene.materials[0].base_color_texture
    np.testing.assert_allclose(tex.image, ref.image, atol=1e-3)
    np.testing.assert_allclose(tex.uv_transform, ref.uv_transform)
    assert [(li.kind, li.intensity) for li in back.lights] == [(li.kind, li.intensity) for li in scene.lights]
    np.testing.assert_allclose(back.lights[0].outer_cone, 0.6)
    assert back.lights[0].range == float("inf")
    np.testing.assert_allclose(back.environment, scene.environment)
    np.testing.assert_array_equal(back.uv_sets[0], scene.uv_sets[0])
    with pytest.raises(ValueError, match="scene.npz"):
        load_preview_scene(tmp_path / "missing")


def test_default_and_gltf_cameras(gpu, tmp_path):
    scene = scenes.cornell_room()
    out = _bake(scene, "auto", tmp_path / "b")
    cam = default_camera(scene.bounds)
    assert validate_camera(cam)["name"] == "default"
    eye = np.asarray(cam["eye"])
    assert not ((eye >= scene.bounds[0]) & (eye <= scene.bounds[1])).all()  # outside, looking in
    stats = render_preview(out, None, size=(32, 32), out_png=tmp_path / "d.png", gpu=gpu)
    assert stats["camera"]["name"] == "default"
    from renderer.scene_types import Camera
    scene.cameras = [Camera(np.array([0.0, 1.0, 0.9]), np.array([0.0, 1.0, 0.0]), name="inside")]
    save_preview_scene(out, scene)
    assert render_preview(out, None, size=(32, 32), gpu=gpu)["camera"]["name"] == "inside"
    many = render_previews(out, [None, cam], (32, 24), [tmp_path / "a.png", None], gpu=gpu)
    assert [m["camera"]["name"] for m in many] == ["inside", "default"]
    assert many[0]["file"] == "a.png" and many[1]["file"] is None and (tmp_path / "a.png").is_file()
    with pytest.raises(ValueError, match="exposure"):
        render_preview(out, None, size=(8, 8), exposure=0.0, gpu=gpu)


# ---- pure functions (no GL) ----------------------------------------------------------------------------

@pytest.mark.parametrize("camera, message", [
    ({"target": [0, 0, 0]}, "eye"),
    ({"eye": [0, 0, 1], "target": [0, 0, 1]}, "differ"),
    ({"eye": [0, 0, 1], "target": [0, 0, 0], "up": [0, 0, 2]}, "parallel"),
    ({"eye": [0, 0, 1], "target": [0, 0, 0], "fov_y": 0.5}, "fov_y"),
    ({"eye": [0, 0, 1], "target": [0, 0, 0], "fov_y": 171}, "fov_y"),
    ({"eye": [0, float("nan"), 1], "target": [0, 0, 0]}, "finite"),
    ({"eye": [0, 1], "target": [0, 0, 0]}, "3"),
    ({"eye": [0, 0, 1], "target": [0, 0, 0], "zoom": 2}, "unknown"),
    ("camera.json", "JSON object"),
])
def test_validate_camera_rejects(camera, message):
    with pytest.raises(ValueError, match=message):
        validate_camera(camera)


def test_validate_camera_normalises():
    cam = validate_camera({"eye": [0, 1, 2], "target": [0, 1, 0], "fov_y": 45, "name": "front"})
    assert cam == {"eye": [0.0, 1.0, 2.0], "target": [0.0, 1.0, 0.0], "up": [0.0, 1.0, 0.0], "fov_y": 45.0,
                   "name": "front"}


def test_tonemap_curve_and_exposure():
    x = np.linspace(0, 20, 200)[:, None].repeat(3, axis=1)
    y = aces_fitted(x)
    assert y[0].max() < 1e-3 and (np.diff(y[:, 1]) >= 0).all() and y[-1].min() > 0.98
    np.testing.assert_allclose(linear_to_srgb(np.array([0.0, 1.0])), [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(linear_to_srgb(np.array([0.5])), 0.7354, atol=1e-3)
    hdr = np.full((4, 4, 3), 7.0)
    assert auto_exposure(hdr) == pytest.approx(0.18 / 7.0, rel=1e-4)
    assert auto_exposure(np.zeros((4, 4, 3))) == 1.0
    img = tonemap(hdr, auto_exposure(hdr))
    assert img.dtype == np.uint8 and len(np.unique(img)) <= 3


def _volume(lo, hi, res, priority=0.0, blend=0.0, rotation=None):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    n = int(np.prod(res))
    rot = np.eye(3) if rotation is None else rotation
    return VolumeData("v", (lo + hi) / 2, (hi - lo) / 2, rot, np.asarray(res), np.zeros((n, 3)), np.zeros((n, 3)),
                      np.zeros((n, 9, 3)), np.zeros(n, np.uint8), priority=priority, blend_distance=blend)


def test_grid_lists_every_volume_that_matters(rng):
    vols = [_volume([x, y, z], [x + 1, y + 1, z + 1], (3, 3, 3)) for x in range(-4, 4) for y in range(0, 2)
            for z in range(-2, 2)]                                  # 64 tiles
    vols.append(_volume([-1.5, 0.2, -1.0], [1.5, 1.8, 1.0], (4, 4, 4), priority=2, blend=0.4))
    c, s = np.cos(0.5), np.sin(0.5)
    vols.append(_volume([-0.6, 0.1, -0.6], [0.6, 0.9, 0.6], (2, 2, 2), priority=1, blend=0.2,
                        rotation=np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])))
    bake = BakeData(vols)
    grid = build_volume_grid(vols)
    assert grid.stats["truncated_cells"] == 0 and grid.stats["max_listed"] <= 8
    pts = rng.uniform([-4.5, -0.5, -2.5], [4.5, 2.5, 2.5], (4000, 3))
    nrm = rng.normal(size=(4000, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    mine = select_candidates_from_grid(grid, bake, pts, nrm)
    ref = select_candidates(bake, pts, nrm)
    from renderer.sampling import volume_weight
    w = np.stack([volume_weight(bake, v, pts, nrm) for v in range(len(vols))], axis=1)
    for i in range(len(pts)):
        weighted_ref = {int(v) for v in ref[i] if v >= 0 and w[i, v] > 0}
        weighted_mine = {int(v) for v in mine[i] if v >= 0 and w[i, v] > 0}
        assert weighted_mine == weighted_ref, (pts[i], mine[i], ref[i])
    # and the blended irradiance agrees with the all-volumes selection wherever some weight is non-zero
    for v in vols:
        v.sh[:] = rng.uniform(0, 1, v.sh.shape)
        v.positions[:] = v.center
    has_weight = (w > 0).any(axis=1)
    p, n = pts[has_weight], nrm[has_weight]
    e_mine = sample_irradiance_blended(bake, p, n, candidates=mine[has_weight], depth="none")
    e_ref = sample_irradiance_blended(bake, p, n, candidates=ref[has_weight], depth="none")
    np.testing.assert_allclose(e_mine, e_ref, rtol=1e-9, atol=1e-12)


def test_grid_cost_is_a_short_list():
    one = build_volume_grid([_volume([-4, 0, -4], [4, 3, 4], (9, 4, 9))])
    many = build_volume_grid([_volume([x, y, z], [x + 1, y + 1.5, z + 1], (3, 3, 3)) for x in range(-4, 4)
                              for y in (0.0, 1.5) for z in range(-4, 4)])
    assert one.stats["max_listed"] == 1
    assert many.stats["max_listed"] <= 8 and many.stats["mean_listed"] < 8
