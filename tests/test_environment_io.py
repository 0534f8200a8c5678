"""The sky through the CLI (--environment FILE|r,g,b) and the HTTP API (an image in the scene's zip)."""
# ruff: noqa: F811  (pytest fixtures imported from the CLI and service tests)

from __future__ import annotations

import json

import numpy as np

from renderer.environment import write_exr, write_hdr
from tests import scenes
from tests.test_cli import assert_one_line_error, inputs, run_main  # noqa: F401 (fixture)
from tests.test_service import (  # noqa: F401 (fixtures)
    ZIP,
    assert_error,
    bake_request,
    client,
    gltf_with_bin,
    make_client,
    upload,
    zip_bytes,
)


def _bake_args(inputs, *extra):
    return ["bake", inputs["scene"], "--volumes", inputs["volumes"], "--out", inputs["out"], "--preset", "draft",
            *extra]


def test_cli_environment_color_and_image(capsys, inputs):
    code, _, err = run_main(capsys, *_bake_args(inputs, "--environment", "0.2,0.3,0.4"))
    assert code == 0, err
    manifest = json.loads((inputs["out"] / "manifest.json").read_text())
    assert manifest["environment"]["color"] == [0.2, 0.3, 0.4]
    assert manifest["settings"]["environment"] == {"color": [0.2, 0.3, 0.4]}
    sky = inputs["tmp"] / "skies" / "noon.hdr"
    sky.parent.mkdir()
    write_hdr(sky, scenes.procedural_sky(32))
    code, _, err = run_main(capsys, *_bake_args(inputs, "--environment", sky))
    assert code == 0, err
    manifest = json.loads((inputs["out"] / "manifest.json").read_text())
    assert manifest["environment"]["image"] == "noon.hdr" and manifest["environment"]["width"] == 32
    assert len(manifest["environment"]["sh"]) == 9
    assert "v0_sky_visibility" in np.load(inputs["out"] / "probes.npz")


def test_cli_bad_environment_exits_2_naming_it(capsys, inputs):
    bad = inputs["tmp"] / "broken.exr"
    bad.write_bytes(b"garbage")
    code, _, err = run_main(capsys, *_bake_args(inputs, "--environment", bad))
    assert_one_line_error(code, err, "broken.exr")
    neg = inputs["tmp"] / "negative.exr"
    img = scenes.procedural_sky(32)
    img[0, 0, 0] = -2
    write_exr(neg, img)
    code, _, err = run_main(capsys, *_bake_args(inputs, "--environment", neg))
    assert_one_line_error(code, err, "negative.exr", "negative")
    code, _, err = run_main(capsys, *_bake_args(inputs, "--environment", "nothing-here.hdr"))
    assert_one_line_error(code, err, "nothing-here.hdr")
    code, _, err = run_main(capsys, *_bake_args(inputs, "--environment", "1,-1,0"))
    assert_one_line_error(code, err, "environment")


def test_api_environment_image_in_the_zip(client, tmp_path):
    gltf, blob = gltf_with_bin()
    write_exr(tmp_path / "sky.exr", scenes.procedural_sky(32))
    nan = scenes.procedural_sky(32)
    nan[2, 2] = np.nan
    write_exr(tmp_path / "nan.exr", nan)
    files = {"room/room.gltf": gltf, "room/room data.bin": blob,
             "room/env/sky.exr": (tmp_path / "sky.exr").read_bytes(),
             "room/env/nan.exr": (tmp_path / "nan.exr").read_bytes()}
    r = upload(client, zip_bytes(files), ZIP)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    ok = client.post("/v1/bakes", json=bake_request(sid, settings={"environment": {"image": "env/sky.exr",
                                                                                   "intensity": 2}}))
    assert ok.status_code == 202, ok.text
    for name, word in (("env/missing.hdr", "missing.hdr"), ("env/nan.exr", "NaN"), ("../x.exr", "..")):
        r = client.post("/v1/bakes", json=bake_request(sid, settings={"environment": {"image": name}}))
        detail = assert_error(r, 422)
        assert word in detail["message"], detail
    r = client.post("/v1/bakes", json=bake_request(sid, settings={"environment": {"color": [1, 2]}}))
    assert_error(r, 422, "settings_invalid")
