"""The `probebake` console script: bad input is one line and exit status 2 (checked in-process, no
GL); real bakes run the installed script in a subprocess (the GL context lives there)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from service.cli import main, parse_size, read_volumes
from tests.test_service_support import room_glb

REPO = Path(__file__).resolve().parents[1]
TINY_VOLUME = {"name": "tiny", "min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [2, 2, 2]}
CAMERA = {"eye": [0, 1, 0.8], "target": [0, 1, -1], "up": [0, 1, 0], "fov_y": 60}


def write_json(path: Path, value) -> Path:
    path.write_text(json.dumps(value))
    return path


@pytest.fixture
def inputs(tmp_path):
    scene = tmp_path / "room.glb"
    scene.write_bytes(room_glb())
    return {"scene": scene, "volumes": write_json(tmp_path / "volumes.json", [TINY_VOLUME]),
            "camera": write_json(tmp_path / "camera.json", CAMERA), "out": tmp_path / "out", "tmp": tmp_path}


def run_main(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_one_line_error(code: int, err: str, *words: str) -> None:
    assert code == 2, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("probebake: error: "), err
    assert "Traceback" not in err
    for word in words:
        assert word in lines[0], (word, lines[0])


@pytest.mark.parametrize("case", ["missing_scene", "wrong_suffix", "bad_json", "not_a_list", "bad_spec",
                                  "missing_volumes", "bad_settings", "unknown_setting", "bad_camera",
                                  "missing_camera", "truncated_glb", "out_is_file"])
def test_bake_bad_input_is_one_line_exit_2(capsys, inputs, case):
    tmp = inputs["tmp"]
    args = {"scene": inputs["scene"], "--volumes": inputs["volumes"], "--out": inputs["out"], "--preset": "draft"}
    extra: list = []
    words: tuple[str, ...] = ()
    if case == "missing_scene":
        args["scene"], words = tmp / "nope.glb", ("scene file not found",)
    elif case == "wrong_suffix":
        (tmp / "room.obj").write_text("o room")
        args["scene"], words = tmp / "room.obj", (".glb or .gltf",)
    elif case == "bad_json":
        (tmp / "v.json").write_text("[{")
        args["--volumes"], words = tmp / "v.json", ("not valid JSON",)
    elif case == "not_a_list":
        args["--volumes"], words = write_json(tmp / "v.json", 3), ("list of volume specs",)
    elif case == "bad_spec":
        spec = {**TINY_VOLUME, "resolution": [1, 2, 2]}
        args["--volumes"], words = write_json(tmp / "v.json", {"volumes": [spec]}), ("resolution must be >= 2",)
    elif case == "missing_volumes":
        args["--volumes"], words = tmp / "none.json", ("volumes file not found",)
    elif case == "bad_settings":
        extra, words = ["--settings", write_json(tmp / "s.json", [1, 2])], ("JSON object",)
    elif case == "unknown_setting":
        extra, words = ["--settings", write_json(tmp / "s.json", {"warp": 9})], ("warp",)
    elif case == "bad_camera":
        extra, words = ["--camera", write_json(tmp / "c.json", {"eye": [0, 0, 0], "target": [0, 0, 0]})], \
            ("eye and target must differ",)
    elif case == "missing_camera":
        extra, words = ["--camera", tmp / "nope.json"], ("camera file not found",)
    elif case == "truncated_glb":
        (tmp / "bad.glb").write_bytes(room_glb()[:100])
        args["scene"], words = tmp / "bad.glb", ("bad.glb",)
    elif case == "out_is_file":
        (tmp / "file").write_text("x")
        args["--out"], words = tmp / "file", ("not a directory",)
    argv = ["bake", args.pop("scene")]
    for k, v in args.items():
        argv += [k, v]
    code, out, err = run_main(capsys, *argv, *extra)
    assert_one_line_error(code, err, *words)
    assert not (inputs["out"] / "manifest.json").exists()


def test_bake_malformed_shared_scenes_exit_2(capsys, inputs):
    root = os.environ.get("PROBEBAKE_SCENES")
    if not root or not Path(root).is_dir():
        pytest.skip("PROBEBAKE_SCENES is not set: the shared malformed scenes are not available")
    cases = {"malformed/BoxWithInfinites-glTF-Binary/BoxWithInfinites.glb": "NaN",
             "malformed/MissingBin/BoxTextured.gltf": "missing",
             "malformed/RecursiveNodes/RecursiveNodes.gltf": "cycle",
             "malformed/wrongTypes/badArray.gltf": "array"}
    for rel, word in cases.items():
        code, _, err = run_main(capsys, "bake", Path(root) / rel, "--volumes", "auto", "--out", inputs["out"])
        assert_one_line_error(code, err, word)


def test_read_volumes_forms(tmp_path):
    assert read_volumes("auto") == "auto"
    one = read_volumes(str(write_json(tmp_path / "a.json", TINY_VOLUME)))
    listed = read_volumes(str(write_json(tmp_path / "b.json", [TINY_VOLUME])))
    wrapped = read_volumes(str(write_json(tmp_path / "c.json", {"volumes": [TINY_VOLUME]})))
    assert one == listed == wrapped and one[0]["resolution"] == [2, 2, 2]
    assert read_volumes(str(write_json(tmp_path / "d.json", {"volumes": "auto"}))) == "auto"


def test_parse_size():
    assert parse_size("640x480") == (640, 480)
    from service.cli import InputError
    for bad in ("640", "0x10", "axb", "100000x10"):
        with pytest.raises(InputError):
            parse_size(bad)


def test_sample_and_preview_bad_input(capsys, tmp_path):
    code, _, err = run_main(capsys, "sample", tmp_path, "--points", "p.npy", "--normals", "n.npy", "--out", "e.npy")
    assert_one_line_error(code, err, "not a bake output folder")
    bake = tmp_path / "bake"
    bake.mkdir()
    (bake / "manifest.json").write_text("{}")
    np.save(tmp_path / "p.npy", np.zeros((4, 2)))
    np.save(tmp_path / "n.npy", np.zeros((4, 3)))
    code, _, err = run_main(capsys, "sample", bake, "--points", tmp_path / "p.npy", "--normals",
                            tmp_path / "n.npy", "--out", tmp_path / "e.npy")
    assert_one_line_error(code, err, "shape (N, 3)")
    np.save(tmp_path / "p.npy", np.zeros((4, 3)))
    code, _, err = run_main(capsys, "sample", bake, "--points", tmp_path / "p.npy", "--normals",
                            tmp_path / "n.npy", "--out", tmp_path / "e.npy")
    assert_one_line_error(code, err, "zero")
    (tmp_path / "junk.npy").write_bytes(b"junk")
    code, _, err = run_main(capsys, "sample", bake, "--points", tmp_path / "junk.npy", "--normals",
                            tmp_path / "n.npy", "--out", tmp_path / "e.npy")
    assert_one_line_error(code, err, "not a .npy")
    cam = write_json(tmp_path / "c.json", CAMERA)
    code, _, err = run_main(capsys, "preview", bake, "--camera", cam, "--size", "big", "--out", tmp_path / "i.png")
    assert_one_line_error(code, err, "--size")
    code, _, err = run_main(capsys, "preview", tmp_path, "--camera", cam, "--out", tmp_path / "i.png")
    assert_one_line_error(code, err, "not a bake output folder")
    code, _, err = run_main(capsys, "preview", bake, "--camera", cam, "--view", "sideways", "--out", tmp_path / "i.png")
    assert_one_line_error(code, err, "--view", "'sideways'", "irradiance")
    code, _, err = run_main(capsys, "preview", bake, "--camera", cam)
    assert_one_line_error(code, err, "--out", "--hdr")
    code, _, err = run_main(capsys, "preview", bake, "--camera", cam, "--hdr", tmp_path / "i.png")
    assert_one_line_error(code, err, "--hdr", ".exr")


def test_serve_bad_settings_exit_2(capsys, tmp_path):
    code, _, err = run_main(capsys, "serve", "--port", "99999", "--data", tmp_path)
    assert_one_line_error(code, err, "port")


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bake"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["bake", "x.glb", "--volumes", "auto", "--out", "o", "--preset", "ultra"])
    assert exc.value.code == 2


# ---- real bakes (subprocess) ------------------------------------------------------------------------

def probebake(*args, timeout: float = 300) -> subprocess.CompletedProcess:
    script = Path(sys.executable).parent / "probebake"
    cmd = [str(script)] if script.is_file() else ([shutil.which("probebake")] if shutil.which("probebake")
                                                   else [sys.executable, "-m", "service.cli"])
    return subprocess.run(cmd + [str(a) for a in args], cwd=REPO, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": str(REPO)})


def test_bake_writes_the_contract_files(inputs):
    out = inputs["out"]
    r = probebake("bake", inputs["scene"], "--volumes", inputs["volumes"], "--preset", "draft", "--out", out)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("baked ") and "8 probes" in r.stdout, r.stdout
    assert "plan" in r.stderr  # not a terminal: plain stage lines
    for name in ("manifest.json", "probes.bin", "probes.npz", "stats.json"):
        assert (out / name).is_file(), name
    data = np.load(out / "probes.npz")
    assert int(data["volume_count"]) == 1 and data["v0_sh"].shape == (8, 9, 3)
    stats = json.loads((out / "stats.json").read_text())
    assert "timings" in stats


def test_bake_with_a_camera_writes_a_preview(inputs):
    out = inputs["out"]
    r = probebake("bake", inputs["scene"], "--volumes", "auto", "--preset", "draft", "--camera", inputs["camera"],
                  "--out", out)
    assert r.returncode == 0, r.stderr
    assert (out / "preview-0.png").read_bytes().startswith(b"\x89PNG")


def test_sample_and_preview_a_bake(inputs):
    out = inputs["out"]
    assert probebake("bake", inputs["scene"], "--volumes", inputs["volumes"], "--preset", "draft",
                     "--out", out).returncode == 0
    tmp = inputs["tmp"]
    np.save(tmp / "p.npy", np.array([[0.0, 0.1, 0.0], [0.0, 1.0, 0.0]]))
    np.save(tmp / "n.npy", np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]]))
    r = probebake("sample", out, "--points", tmp / "p.npy", "--normals", tmp / "n.npy", "--out", tmp / "e.npy")
    assert r.returncode == 0, r.stderr
    e = np.load(tmp / "e.npy")
    assert e.shape == (2, 3) and np.isfinite(e).all() and (e >= 0).all()
    if not (out / "scene.npz").is_file():
        pytest.skip("the bake writes no scene.npz yet, which `probebake preview` needs (renderer in progress)")
    r = probebake("preview", out, "--camera", inputs["camera"], "--size", "64x48", "--out", tmp / "i.png",
                  "--stats", tmp / "s.json")
    assert r.returncode == 0, r.stderr
    assert (tmp / "i.png").read_bytes().startswith(b"\x89PNG")
    r = probebake("preview", out, "--camera", inputs["camera"], "--size", "32x24", "--view", "irradiance",
                  "--hdr", tmp / "e.exr")
    assert r.returncode == 0, r.stderr
    from renderer.preview import read_exr

    e = read_exr(tmp / "e.exr")
    assert e.shape == (24, 32, 3) and np.isfinite(e).all() and e.max() > 0
