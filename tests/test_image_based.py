"""glTF EXT_lights_image_based's specular cube map as the sky (renderer/gltf/image_based.py and
renderer/environment.py's cube -> equirect resampling): face order and orientation against the
OpenGL table written out in tests/scenes.py, RGBD / LDR decoding, rotation and intensity, the
cube map preferred over the SH, malformed lights refused by name, and a bake from the cube map
equal to the bake of the same sky given as an explicit .hdr image."""

from __future__ import annotations

import json

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.environment import (
    Environment,
    cube_radiance,
    cube_to_equirect,
    read_environment_image,
    write_hdr,
)
from renderer.gltf.accessors import AccessorReader
from renderer.gltf.container import read_buffers, read_gltf_file
from renderer.gltf.image_based import GAMMA, read_specular_cube
from renderer.gltf.materials import read_image_bytes
from renderer.scene import load_scene
from renderer.scene_types import SceneError
from renderer.volumes import quaternion_matrix
from tests import scenes
from tests.test_service import (  # noqa: F401 (fixtures)
    assert_error,
    client,
    make_client,
    upload,
)

LAMBERT = np.array([np.pi] + [2 * np.pi / 3] * 3 + [np.pi / 4] * 5)[:, None]
# six distinct linear colours, +X "red", +Y "green", +Z "blue", -X, -Y, -Z their dimmer mixes
FACE_COLOURS = np.array([[2.0, 0.1, 0.1], [0.5, 0.5, 0.05], [0.1, 2.0, 0.1],
                         [0.05, 0.5, 0.5], [0.1, 0.1, 2.0], [0.5, 0.05, 0.5]])


def _decoded(rgbd: np.ndarray) -> np.ndarray:
    """What a uint8 RGBD (or RGB, alpha 255) texel array means: (rgb / 255) ^ 2.2 / (a / 255)."""
    x = rgbd.astype(np.float64) / 255
    alpha = x[..., 3:] if x.shape[-1] == 4 else 1.0
    return x[..., :3] ** GAMMA / alpha


def _write_light(tmp_path, light: dict, images: list[bytes], name: str = "room.glb", scene=None):
    path = tmp_path / name
    path.write_bytes(scenes.scene_glb(scene or scenes.window_room(ground=False), light, images=images))
    return path


def _solid_faces(n: int, colours=FACE_COLOURS) -> list[np.ndarray]:
    return [scenes.rgbd_encode(np.broadcast_to(c, (n, n, 3))) for c in colours]


def _cube_light(faces_rgbd: list[np.ndarray], **extra) -> tuple[dict, list[bytes]]:
    n = faces_rgbd[0].shape[0]
    return {"specularImages": [list(range(6))], "specularImageSize": n, **extra}, \
        [scenes.png_bytes(f) for f in faces_rgbd]


def _quat(axis, degrees) -> list[float]:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    h = np.radians(degrees) / 2
    return [*(a * np.sin(h)), float(np.cos(h))]


def _read_cube(path) -> np.ndarray:
    file = read_gltf_file(path)
    accessors = AccessorReader(file.gltf, read_buffers(file))
    light = file.gltf["extensions"]["EXT_lights_image_based"]["lights"][0]
    return read_specular_cube(file.gltf, light, "light", read_image_bytes(file, accessors), file, [])


# ------------------------------------------------------------------------------ orientation


def test_every_texel_is_seen_where_the_opengl_table_puts_it(tmp_path):
    """8 x 8 faces of random RGBD texels: looking up the cube read from the file at each texel
    centre's direction (the spec's table, tests/scenes.py) gives exactly that texel, decoded."""
    rng = np.random.default_rng(3)
    n = 8
    faces = [np.concatenate([rng.integers(0, 256, (n, n, 3)), rng.integers(8, 256, (n, n, 1))], axis=2)
             .astype(np.uint8) for _ in range(6)]
    light, images = _cube_light(faces)
    cube = _read_cube(_write_light(tmp_path, light, images))
    assert cube.shape == (6, n, n, 3)
    dirs = scenes.cube_texel_directions(n)
    expected = np.stack([_decoded(f) for f in faces])
    np.testing.assert_allclose(cube, expected, rtol=1e-6)
    got = cube_radiance(cube, dirs.reshape(-1, 3)).reshape(expected.shape)
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-12)
    # spelled out: the four side faces' first (top) row looks up; +Z's top-right texel looks
    # towards +x +y, -Z's towards -x +y; +X's left column towards +z, -X's towards -z; the top
    # face +Y's first row borders -Z, the bottom face -Y's first row +Z
    for f in (0, 1, 4, 5):
        assert (dirs[f, 0, :, 1] > 0).all() and (dirs[f, -1, :, 1] < 0).all()
    assert (dirs[4, 0, n - 1] > 0).all() and dirs[5, 0, n - 1][0] < 0 and dirs[5, 0, n - 1][2] < 0
    assert (dirs[0, :, 0, 2] > 0).all() and (dirs[1, :, 0, 2] < 0).all()
    assert (dirs[2, 0, :, 2] < 0).all() and (dirs[3, 0, :, 2] > 0).all()


@pytest.mark.parametrize("rotation", [None, ("y", 90.0), ("oblique", 70.0)])
def test_solid_faces_land_on_their_axes_after_the_rotation(tmp_path, rotation):
    """+X red, +Y green, +Z blue (and 3 other colours): the sky's radiance at world R a_f (a_f
    the face's axis, R the light's rotation) and at directions well inside face f is the face's
    colour times intensity; a direction on an edge blends its two faces."""
    n = 16
    faces = _solid_faces(n)
    extra = {"intensity": 2.5}
    if rotation is not None:
        axis = [0, 1, 0] if rotation[0] == "y" else [0.3, 1.0, -0.5]
        extra["rotation"] = _quat(axis, rotation[1])
    light, images = _cube_light(faces, **extra)
    env = load_scene(_write_light(tmp_path, light, images)).environment_map
    assert env.name == "EXT_lights_image_based[0].specularImages" and env.rotation_deg == 0
    r = np.eye(3) if rotation is None else quaternion_matrix(np.asarray(extra["rotation"]))
    colour = np.stack([_decoded(f[0, 0]) for f in faces]) * 2.5
    inside = []
    for major, s_axis, t_axis in scenes.CUBE_FACES_GL:
        m, sa, ta = (np.asarray(a, float) for a in (major, s_axis, t_axis))
        inside.append([m, m + 0.5 * sa - 0.4 * ta, m - 0.45 * sa + 0.5 * ta])
    local = np.asarray(inside)                                       # (6, 3, 3) light-frame directions
    local /= np.linalg.norm(local, axis=2, keepdims=True)
    got = env.radiance((local @ r.T).reshape(-1, 3)).reshape(6, 3, 3)
    np.testing.assert_allclose(got, np.repeat(colour[:, None], 3, axis=1), rtol=1e-5)
    if rotation == ("y", 90.0):                                      # +X's red is at world -Z
        np.testing.assert_allclose(env.radiance(np.array([[0, 0, -1.0]]))[0], colour[0], rtol=1e-5)
    edge = env.radiance((np.array([[1.0, 1.0, 0.0]]) / np.sqrt(2)) @ r.T)[0]   # +X / +Y edge
    lo, hi = np.minimum(colour[0], colour[2])[:2], np.maximum(colour[0], colour[2])[:2]   # red, green differ
    assert (edge[:2] > lo + 0.2 * (hi - lo)).all() and (edge[:2] < hi - 0.2 * (hi - lo)).all()
    np.testing.assert_allclose(edge[2], colour[0, 2], rtol=1e-5)                         # blue the same


def test_a_smooth_cube_map_resamples_to_the_same_function(tmp_path):
    """Faces sampled from an asymmetric smooth f (linear RGB, no quantisation: cube_to_equirect
    directly, and through RGBD PNGs in the file): the sky at world d is f(R^T d) x intensity."""
    def f(d):
        return np.stack([1.2 + 0.6 * d[:, 0] + 0.2 * d[:, 1] * d[:, 2], 1.0 + 0.5 * d[:, 1] - 0.1 * d[:, 0],
                         0.9 - 0.4 * d[:, 2] + 0.3 * d[:, 0] * d[:, 1]], axis=1)
    n = 32
    faces = f(scenes.cube_texel_directions(n).reshape(-1, 3)).reshape(6, n, n, 3)
    q = _quat([1.0, 0.4, 0.2], 50.0)
    r = quaternion_matrix(np.asarray(q))
    rng = np.random.default_rng(5)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    expected = f(d @ r)                                              # R^T d, row vectors
    direct = Environment(image=cube_to_equirect(faces, r), source="scene").radiance(d)
    np.testing.assert_allclose(direct, expected, rtol=0, atol=0.01)
    light, images = _cube_light([scenes.rgbd_encode(x) for x in faces], rotation=q, intensity=0.5)
    env = load_scene(_write_light(tmp_path, light, images)).environment_map
    np.testing.assert_allclose(env.radiance(d), 0.5 * expected, rtol=0.02, atol=0.005)
    # the mirror image (a face flipped left-right) would be far off: the test can tell
    assert np.abs(f(d @ r * np.array([-1, 1, 1])) - expected).max() > 0.5


def test_constant_cube_map_is_a_constant_sky_with_its_mean():
    faces = np.full((6, 8, 8, 3), 0.7, np.float32)
    img = cube_to_equirect(faces, quaternion_matrix(np.asarray(_quat([1, 2, 3], 33.0))))
    assert img.shape == (32, 64, 3)
    np.testing.assert_allclose(img, 0.7, rtol=1e-6)


def test_ldr_faces_png_without_alpha_and_jpeg(tmp_path):
    """A PNG without alpha and a JPEG are LDR: rgb ^ 2.2 (alpha 1)."""
    import io

    from PIL import Image

    n = 8
    rgb = [np.broadcast_to(np.array([40 * k + 20, 200 - 30 * k, 128], np.uint8), (n, n, 3)).copy() for k in range(6)]
    images = [scenes.png_bytes(x) for x in rgb[:5]]
    buf = io.BytesIO()
    Image.fromarray(rgb[5], "RGB").save(buf, "JPEG", quality=100)
    images.append(buf.getvalue())
    cube = _read_cube(_write_light(tmp_path, {"specularImages": [list(range(6))], "specularImageSize": n}, images))
    expected = np.stack([_decoded(x) for x in rgb])
    np.testing.assert_allclose(cube[:5], expected[:5], rtol=1e-6)
    np.testing.assert_allclose(cube[5], expected[5], rtol=0.05)      # JPEG is lossy


# ------------------------------------------------------------------------------ which part is used


def test_cube_map_is_preferred_over_sh_and_sh_is_the_fallback(tmp_path):
    n = 16
    faces = _solid_faces(n)
    cube = np.stack([np.broadcast_to(_decoded(f[0, 0]), (n, n, 3)) for f in faces])
    from renderer.sh import project_cube_numpy

    radiance_sh = project_cube_numpy(cube[None])[0]
    light, images = _cube_light(faces, irradianceCoefficients=(radiance_sh * LAMBERT).tolist())
    scene = load_scene(_write_light(tmp_path, light, images, "both.glb"))
    env = scene.environment_map
    assert env.name.endswith(".specularImages")
    np.testing.assert_allclose(env.radiance(np.array([[1.0, 0, 0]]))[0], cube[0, 0, 0], rtol=1e-5)
    assert not any("differ" in w or "apart" in w for w in scene.warnings)
    # the same light without its cube map: the L2 sky of the coefficients
    sh_only = load_scene(_write_light(tmp_path, {"irradianceCoefficients": light["irradianceCoefficients"]}, [],
                                      "sh.glb")).environment_map
    assert sh_only.name == "EXT_lights_image_based[0].irradianceCoefficients"
    np.testing.assert_allclose(sh_only.sh()[0], radiance_sh[0], rtol=0.05)   # (its image is clamped at 0)
    assert sh_only.describe()["image"] == sh_only.name and env.describe()["image"] == env.name
    # coefficients that disagree with the cube map (4x brighter): a warning, the cube map still wins
    light["irradianceCoefficients"] = (4 * radiance_sh * LAMBERT).tolist()
    scene = load_scene(_write_light(tmp_path, light, images, "disagree.glb"))
    assert scene.environment_map.name.endswith(".specularImages")
    assert any("differ by more than 25%" in w for w in scene.warnings)
    # coefficients of the sky turned inside out (band 1 negated): a warning on the direction
    flipped = radiance_sh.copy()
    flipped[1:4] *= -1
    light["irradianceCoefficients"] = (flipped * LAMBERT).tolist()
    scene = load_scene(_write_light(tmp_path, light, images, "flipped.glb"))
    assert scene.environment_map.name.endswith(".specularImages")
    assert any("180 degrees apart" in w for w in scene.warnings), scene.warnings


@pytest.mark.parametrize("case, words", [
    ("five_faces", "6 cube faces"),
    ("no_levels", "no mip level"),
    ("bad_index", "specularImages[0][2]"),
    ("missing_file", "missing"),
    ("non_square", "must be square"),
    ("sizes_differ", "one size"),
    ("size_field", "specularImageSize is 32"),
    ("ktx2", "KTX2"),
    ("webp", "WebP"),
    ("alpha_zero", "alpha 0"),
    ("neither", "neither specularImages nor irradianceCoefficients"),
    ("corrupt_png", "could not be decoded"),
])
def test_malformed_cube_maps_are_refused_by_name(tmp_path, case, words):
    n = 8
    faces = _solid_faces(n)
    light, images = _cube_light(faces)
    if case == "five_faces":
        light["specularImages"] = [[0, 1, 2, 3, 4]]
    elif case == "no_levels":
        light["specularImages"] = []
    elif case == "bad_index":
        light["specularImages"] = [[0, 1, 9, 3, 4, 5]]
    elif case == "missing_file":
        images = images[:5]
        light["specularImages"] = [[0, 1, 2, 3, 4, 5]]
    elif case == "non_square":
        images[3] = scenes.png_bytes(faces[3][:, :4])
    elif case == "sizes_differ":
        images[4] = scenes.png_bytes(faces[4][:4, :4])
    elif case == "size_field":
        light["specularImageSize"] = 32
    elif case == "ktx2":
        images[1] = b"\xabKTX 20\xbb\r\n\x1a\n" + bytes(64)
    elif case == "webp":
        images[1] = b"RIFF\x10\x00\x00\x00WEBPVP8 " + bytes(16)
    elif case == "alpha_zero":
        bad = faces[2].copy()
        bad[3, 5, 3] = 0
        images[2] = scenes.png_bytes(bad)
    elif case == "neither":
        light = {"intensity": 1.0}
    elif case == "corrupt_png":
        images[0] = images[0][:40]
    path = tmp_path / "bad.glb"
    path.write_bytes(scenes.scene_glb(scenes.window_room(ground=False), light, images=images))
    if case == "missing_file":
        doc_fix = json.loads(path.read_bytes()[20:20 + int.from_bytes(path.read_bytes()[12:16], "little")])
        assert len(doc_fix["images"]) == 5
        path = _with_external_image(tmp_path, path, "sky_nz.png")
    with pytest.raises(SceneError, match=words.replace("[", r"\[").replace("]", r"\]")) as info:
        load_scene(path)
    if case not in ("neither", "missing_file"):
        assert "specularImages" in str(info.value) or "specularImageSize" in str(info.value)
    if case == "missing_file":
        assert "sky_nz.png" in str(info.value) and "specularImages[0][5]" in str(info.value)


def _with_external_image(tmp_path, glb, name: str):
    """The GLB with a 6th image that names a file beside it which does not exist."""
    import struct

    data = glb.read_bytes()
    json_len = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + json_len])
    doc["images"].append({"uri": name})
    raw = json.dumps(doc, separators=(",", ":")).encode()
    while len(raw) % 4:
        raw += b" "
    body = struct.pack("<II", len(raw), 0x4E4F534A) + raw + data[20 + json_len:]
    out = tmp_path / "external.glb"
    out.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)
    return out


# ------------------------------------------------------------------------------ the bake


def test_cube_map_bake_equals_the_explicit_hdr_image(tmp_path):
    """Issue 11's check for the cube-map path: a window room lit by `from_scene` from a cube map
    (64 x 64 RGBD faces sampled from an .hdr sky, a 30 degree turn about +Y, intensity 1.5)
    gives the probes of the same .hdr given as the explicit image (rotation_deg 30, intensity
    1.5) within 1e-3 of the largest SH coefficient (resampling and 8-bit RGBD quantisation).
    The sky's horizon is soft (8 degrees): a hard edge is blurred by a pixel by any resampling,
    which the window's view of the horizon shows (measured: 6e-3 with a hard horizon, with 64 or
    128 texel faces alike; 4e-4 here, 5e-4 with 128 texel faces)."""
    write_hdr(tmp_path / "sky.hdr", scenes.procedural_sky(256, sun_radiance=3.0, sun_radius_deg=30.0, horizon_deg=8.0))
    sky = Environment(image=read_environment_image(tmp_path / "sky.hdr"), source="image")
    n = 64
    faces = sky.radiance(scenes.cube_texel_directions(n).reshape(-1, 3)).reshape(6, n, n, 3)
    light, images = _cube_light([scenes.rgbd_encode(x) for x in faces], rotation=_quat([0, 1, 0], 30.0),
                                intensity=1.5)
    scene = load_scene(_write_light(tmp_path, light, images, scene=scenes.window_room(ground=True)))
    vols = [{"min": [0.5, 0.5, 0.5], "max": [3.5, 2.5, 3.5], "resolution": [2, 2, 2]}]
    out = {}
    for name, env in (("cube", {"from_scene": True}),
                      ("hdr", {"image": "sky.hdr", "rotation_deg": 30.0, "intensity": 1.5})):
        # 64 gather rays (draft's before issue 12's 32): at 32 the two skies' sampling noise alone
        # reaches 1.05e-3 of the largest coefficient, which this check of the image path is not about
        bake_scene(scene, vols, tmp_path / name, preset="draft", settings={"environment": env, "gather_rays": 64},
                   asset_dir=tmp_path)
        out[name] = np.load(tmp_path / name / "probes.npz")
    a, b = out["cube"]["v0_sh"], out["hdr"]["v0_sh"]
    assert np.abs(b).max() > 0
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-3 * np.abs(b).max())
    manifest = json.loads((tmp_path / "cube" / "manifest.json").read_text())
    assert manifest["environment"]["source"] == "scene"
    assert manifest["environment"]["image"] == "EXT_lights_image_based[0].specularImages"


def test_http_upload_of_a_malformed_cube_map_is_a_422_naming_it(client):  # noqa: F811 (the fixture)
    """The service runs the loader on upload: a cube map of 5 faces is refused there, named."""
    light, images = _cube_light(_solid_faces(8))
    light["specularImages"] = [[0, 1, 2, 3, 4]]
    data = scenes.scene_glb(scenes.window_room(ground=False), light, images=images)
    detail = assert_error(upload(client, data), 422, "scene_invalid")
    assert "specularImages[0]" in detail["message"] and "6 cube faces" in detail["message"]
    light["specularImages"] = [list(range(6))]
    ok = upload(client, scenes.scene_glb(scenes.window_room(ground=False), light, images=images))
    assert ok.status_code in (200, 201), ok.text


def test_loading_a_cube_map_defers_its_resampling_until_a_bake_reads_it(tmp_path, monkeypatch):
    """load_scene checks the faces but does not resample them (the costly part); the image made
    on first use is cube_to_equirect of the faces, rotation and intensity, made once; the
    scene's content hash needs no image; a huge intensity is still refused at load."""
    import renderer.gltf.image_based as ib

    calls = []
    real = ib.cube_to_equirect

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)
    monkeypatch.setattr(ib, "cube_to_equirect", counted)
    q = _quat([0.0, 1.0, 0.0], 30.0)
    light, images = _cube_light(_solid_faces(8), rotation=q, intensity=1.5)
    path = _write_light(tmp_path, light, images)
    scene = load_scene(path)
    env = scene.environment_map
    assert not env.is_made and not calls
    first_hash = scene.content_hash()
    assert not env.is_made and load_scene(path).content_hash() == first_hash
    expected = real(_read_cube(path), quaternion_matrix(np.asarray(q))) * np.float32(1.5)
    np.testing.assert_array_equal(env.image, expected)
    assert env.is_made and len(calls) == 1
    env.radiance(np.array([[0.0, 1.0, 0.0]]))
    assert len(calls) == 1 and scene.content_hash() == first_hash
    light["intensity"] = 1e12
    with pytest.raises(SceneError, match="larger than"):
        load_scene(_write_light(tmp_path, light, images, name="bright.glb"))
    import pickle

    again = pickle.loads(pickle.dumps(load_scene(path).environment_map))   # a scene can cross processes
    np.testing.assert_array_equal(again.image, expected)
