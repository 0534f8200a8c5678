"""One GpuContext across bakes and previews (issue 10 point 2): two bakes on one context are
bit-identical to two bakes on fresh contexts, and everything a bake makes is released."""

from __future__ import annotations

import numpy as np

from renderer.bake import bake_scene
from tests import scenes

_MAKERS = ("buffer", "texture", "depth_texture", "framebuffer", "vertex_array", "program", "compute_shader",
           "query")


class _ObjectCounter:
    """Counts the moderngl objects a context makes and how many of them are released (wraps the
    context's factory methods on the instance and each object's release)."""

    def __init__(self, ctx) -> None:
        self.made = 0
        self.released = 0
        for name in _MAKERS:
            original = getattr(ctx, name)
            setattr(ctx, name, self._counting(original))

    def _counting(self, make):
        def wrapper(*args, **kwargs):
            obj = make(*args, **kwargs)
            self.made += 1
            release = getattr(obj, "release", None)
            if release is not None:
                def counted_release(release=release):
                    self.released += 1
                    release()
                obj.release = counted_release
            return obj
        return wrapper

    @property
    def live(self) -> int:
        return self.made - self.released


def _bake(out, gpu=None):
    scene = scenes.cornell_room()
    vol = [{"min": [-0.8, 0.3, -0.8], "max": [0.8, 1.7, 0.8], "resolution": [3, 2, 3]}]
    cam = {"eye": [0, 1, 2.5], "target": [0, 1, 0], "up": [0, 1, 0], "fov_y": 60}
    bake_scene(scene, vol, out, preset="draft", cameras=[cam], gpu=gpu)
    return dict(np.load(out / "probes.npz")), (out / "preview-0.png").read_bytes()


def test_two_bakes_on_one_context_equal_two_fresh_bakes_and_release_everything(tmp_path, new_gpu_context):
    fresh = [_bake(tmp_path / f"fresh{k}") for k in range(2)]
    gpu = new_gpu_context()
    counter = _ObjectCounter(gpu.ctx)
    shared = []
    live_after = []
    for k in range(2):
        shared.append(_bake(tmp_path / f"shared{k}", gpu=gpu))
        # what stays alive is the program cache only (kept for the next bake)
        live_after.append(counter.live)
        assert gpu.live_objects() == 0
        assert counter.live == len(gpu._programs) + (gpu._timer_query is not None)
    assert counter.made > 20
    assert live_after[1] == live_after[0]          # the second bake compiled nothing new
    for (a, png_a), (b, png_b) in zip(fresh, shared, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        assert png_a == png_b
    queries = int(gpu._timer_query is not None)   # moderngl 5 queries have no release(): freed with the context
    gpu.release()
    assert counter.live == queries
