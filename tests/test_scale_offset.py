"""Issue 15: the same probe states, SH and receiver irradiance at any scale and any distance from
the world origin (a small case of bench/stability.py's sweep, through the same functions)."""

import numpy as np
import pytest

from bench.stability import bake_case, compare, panel_room_case, room_with_blocks_case, two_rooms_case

# panel_room reproduces godot_zdm2's root cause: coincident faces facing apart, of which the ray
# tracer reported one or the other by rounding (before the fix: 4.4e-2 SH, 8e-2 irradiance and a
# state flip at 1e-3x and at 1e3x)
CASES = {"room_with_blocks": room_with_blocks_case, "two_rooms": two_rooms_case, "panel_room": panel_room_case}
TRANSFORMS = [(1e-3, (0.0, 0.0, 0.0)), (1e3, (0.0, 0.0, 0.0)), (1.0, (8e3, -2e3, 6e3)), (1.0, (1e4, -3e3, 7e3))]


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    out = {}
    for name, make in CASES.items():
        case = make()
        out[name] = (case, bake_case(case, 1.0, (0.0, 0.0, 0.0), tmp_path_factory.mktemp(f"{name}_ref")))
    return out


@pytest.mark.parametrize("scale,offset", TRANSFORMS, ids=["scale_1e-3", "scale_1e3", "offset_8e3", "offset_1e4"])
@pytest.mark.parametrize("name", list(CASES))
def test_states_sh_and_irradiance_do_not_depend_on_scale_or_offset(references, tmp_path, name, scale, offset):
    case, ref = references[name]
    assert sum(int((s == 1).sum()) for s in ref["states"]) or name != "room_with_blocks", \
        "the room's lattice should relocate the probes inside its blocks"
    got = bake_case(case, scale, offset, tmp_path / "bake")
    r = compare(ref, got)
    assert r["nan"] == 0
    assert r["state_flips"] == 0, r["flipped"]
    sh_tol = 2e-3 if max(abs(o) for o in offset) >= 1e4 else 1e-3
    assert r["sh_rel_max"] < sh_tol, r
    assert r["irr_rel_max"] < 1e-3, r


def test_preview_far_from_the_origin(tmp_path):
    """The preview renders relative to the scene's centre: the Cornell room 1e5 m away looks the
    same as at the origin (float32 world positions there are 8 mm apart)."""
    from renderer.bake import bake_scene
    from renderer.preview import render_preview
    from renderer.preview.image_files import read_exr
    from tests import scenes

    shift = np.array([1e5, -3e4, 7e4])
    vol = {"min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [3, 3, 3]}
    camera = {"eye": [0.0, 1.0, 0.95], "target": [0.0, 0.7, -1.0], "up": [0, 1, 0], "fov_y": 60.0}
    images = []
    for k, t in enumerate((np.zeros(3), shift)):
        scene = scenes.transform_scene(scenes.cornell_room(), translation=t)
        v = {**vol, "min": (np.array(vol["min"]) + t).tolist(), "max": (np.array(vol["max"]) + t).tolist()}
        bake_scene(scene, [v], tmp_path / str(k), preset="draft")
        cam = {**camera, "eye": (np.array(camera["eye"]) + t).tolist(),
               "target": (np.array(camera["target"]) + t).tolist()}
        render_preview(tmp_path / str(k), cam, size=(96, 96), scene=scene, exposure=1.0,
                       out_hdr=tmp_path / f"{k}.exr")
        images.append(read_exr(tmp_path / f"{k}.exr").astype(np.float64))
    a, b = images
    assert np.isfinite(b).all()
    assert np.abs(a - b).mean() / a.mean() < 1e-3, np.abs(a - b).mean() / a.mean()
