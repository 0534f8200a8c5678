"""A worker keeps one GL context for its life (issue #10 point 2): bakes made through one long-lived
GpuContext (renderer.bake.bake_scene(gpu=...)) give byte-identical outputs to bakes that make their own,
leave no GPU object and no GL error behind, and keep the program cache."""

from __future__ import annotations

from renderer.bake import bake_scene
from renderer.scene import load_scene
from tests.test_service_support import room_glb

VOLUME = [{"name": "tiny", "min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [2, 2, 2]}]
CAMERA = [{"eye": [0, 1, 0.8], "target": [0, 1, -1], "up": [0, 1, 0], "fov_y": 60}]
OUTPUTS = ("probes.bin", "probes.npz", "preview-0.png")


def test_bakes_through_one_kept_context_equal_bakes_with_their_own(tmp_path, new_gpu_context):
    (tmp_path / "room.glb").write_bytes(room_glb())
    scene = load_scene(tmp_path / "room.glb")
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    bake_scene(scene, VOLUME, fresh, preset="draft", cameras=CAMERA)
    gpu = new_gpu_context()
    try:
        for i in range(2):
            out = tmp_path / f"kept{i}"
            out.mkdir()
            bake_scene(scene, VOLUME, out, preset="draft", cameras=CAMERA, gpu=gpu)
            assert gpu.ctx.error == "GL_NO_ERROR"
            assert gpu._resources == [], "a bake left GPU objects in the worker's context"
            for name in OUTPUTS:
                assert (out / name).read_bytes() == (fresh / name).read_bytes(), name
            if i == 0:
                programs = dict(gpu._programs)
        assert gpu._programs == programs and programs, "the second bake compiled its programs again"
    finally:
        gpu.release()
