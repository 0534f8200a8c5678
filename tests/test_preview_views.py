"""Preview views (lit, indirect, irradiance, probes, state, weights), the EXR output, the
several-modes-per-pass rendering and the bake's preview files (renderer/preview/)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from renderer.bake import bake_scene
from renderer.preview import (
    VIEWS,
    PreviewRenderer,
    load_preview_scene,
    preview_file_name,
    read_exr,
    render_preview,
    view_hdr,
)
from renderer.sampling import load_bake, sample_irradiance_blended
from tests import scenes

CAMERA = {"eye": [0.1, 1.3, 0.95], "target": [0.0, 0.8, -1.0], "fov_y": 75}
SIZE = (48, 40)


@pytest.fixture(scope="module")
def cornell_bake(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("views") / "bake"
    bake_scene(scenes.cornell_room(), [{"min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [3, 3, 3]}],
               out, preset="draft")
    return out


def _renderer(gpu, bake_dir: Path) -> PreviewRenderer:
    return PreviewRenderer(gpu, load_preview_scene(bake_dir), load_bake(bake_dir))


def test_every_view_renders_a_finite_image_of_its_own(gpu, cornell_bake, tmp_path):
    images, hdrs = {}, {}
    for view in VIEWS:
        stats = render_preview(cornell_bake, CAMERA, size=SIZE, out_png=tmp_path / f"{view}.png",
                               out_hdr=tmp_path / f"{view}.exr", view=view, gpu=gpu)
        assert stats["view"] == view and stats["hdr_file"] == f"{view}.exr"
        images[view] = np.asarray(Image.open(tmp_path / f"{view}.png"), np.int64)
        hdrs[view] = read_exr(tmp_path / f"{view}.exr")
        assert images[view].shape == (SIZE[1], SIZE[0], 3) and hdrs[view].shape == (SIZE[1], SIZE[0], 3)
        assert np.isfinite(hdrs[view]).all() and (hdrs[view] >= 0).all(), view
        assert hdrs[view].std() > 1e-3 and len(np.unique(images[view].reshape(-1, 3), axis=0)) > 20, view
    for a in VIEWS:
        for b in VIEWS:
            if a < b:
                assert np.abs(images[a] - images[b]).max() > 30, (a, b)   # each view shows something else


def test_indirect_and_irradiance_are_the_probes_part_of_lit(gpu, tmp_path):
    scene = scenes.cornell_room(point_light=False)   # lit = emission + albedo / pi * E_probes
    out = tmp_path / "b"
    bake_scene(scene, [{"min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [3, 3, 3]}], out,
               preset="draft")
    renderer = _renderer(gpu, out)
    try:
        frame = renderer.render(CAMERA, SIZE)
    finally:
        renderer.release()
    indirect, irradiance = view_hdr(frame, "indirect"), view_hdr(frame, "irradiance")
    surface = frame.mask & (frame.albedo.min(axis=-1) > 0.05)
    assert surface.mean() > 0.7
    emission = frame.radiance - indirect
    lit_non_emitting = surface & (emission.max(axis=-1) < 1e-4 * frame.radiance.max())
    assert lit_non_emitting.mean() > 0.6
    np.testing.assert_allclose(indirect[lit_non_emitting], frame.radiance[lit_non_emitting], rtol=1e-5, atol=1e-7)
    assert (indirect[~frame.mask] == 0).all() and (irradiance[~frame.mask] == 0).all()
    # the irradiance view is the sampler's value at the pixels' points (as probebake sample)
    pos, nrm = frame.position[surface], frame.normal[surface]
    view = np.asarray(CAMERA["eye"]) - pos
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    ref = sample_irradiance_blended(load_bake(out), pos, nrm, view)
    err = np.abs(irradiance[surface] - ref).max(axis=1) / np.maximum(ref.max(axis=1), 1e-3)
    assert np.percentile(err, 99) < 1e-3, np.percentile(err, 99)


def test_exr_round_trip_equals_the_hdr_frame(gpu, cornell_bake, tmp_path):
    renderer = _renderer(gpu, cornell_bake)
    try:
        frames = renderer.render_modes(CAMERA, SIZE, [None, "state"])
    finally:
        renderer.release()
    for view, mode in (("lit", None), ("irradiance", None), ("state", "state")):
        render_preview(cornell_bake, CAMERA, size=SIZE, out_hdr=tmp_path / f"{view}.exr", view=view, gpu=gpu)
        back = read_exr(tmp_path / f"{view}.exr")
        assert back.dtype == np.float32
        np.testing.assert_array_equal(back, view_hdr(frames[mode], view))
    assert not (tmp_path / "lit.png").exists()   # --hdr alone writes no PNG


def test_one_pass_for_several_modes_equals_one_pass_each(gpu, cornell_bake):
    renderer = _renderer(gpu, cornell_bake)
    try:
        together = renderer.render_modes(CAMERA, SIZE, [None, "probes", "state", "weights"])
        for mode in (None, "probes", "state", "weights"):
            alone = renderer.render(CAMERA, SIZE, mode)
            np.testing.assert_array_equal(together[mode].radiance, alone.radiance, err_msg=str(mode))
            np.testing.assert_array_equal(together[mode].overlay, alone.overlay, err_msg=str(mode))
        assert (together["state"].overlay[..., 3] > 0.5).sum() > 10
        assert not np.array_equal(together[None].radiance, together["probes"].radiance)
    finally:
        renderer.release()


def test_bad_view_names_the_value(gpu, cornell_bake):
    with pytest.raises(ValueError, match="'sideways'"):
        render_preview(cornell_bake, CAMERA, size=(8, 8), view="sideways", gpu=gpu)
    with pytest.raises(ValueError, match="disagree"):
        render_preview(cornell_bake, CAMERA, size=(8, 8), view="lit", debug="state", gpu=gpu)
    with pytest.raises(ValueError, match="format"):
        preview_file_name(0, "lit", "tiff")


def test_bake_writes_every_view(tmp_path):
    out = tmp_path / "b"
    stats = bake_scene(scenes.cornell_room(), "auto", out, preset="draft", cameras=[CAMERA])
    assert set(stats["previews"][0]["views"]) == set(VIEWS)
    for view in VIEWS:
        png = out / preview_file_name(0, view, "png")
        assert png.read_bytes().startswith(b"\x89PNG"), view
    lit = read_exr(out / preview_file_name(0, "lit", "exr"))
    assert np.isfinite(lit).all() and lit.max() > 0
    assert preview_file_name(0) == "preview-0.png" and preview_file_name(2, "state", "exr") == "preview-2-state.exr"


def test_a_resource_group_releases_what_it_made(gpu):
    before = len(gpu._resources)
    with gpu.resources() as group:
        tex = group.texture((4, 4), 4, dtype="f4")
        depth = group.depth_texture((4, 4))
        fbo = group.framebuffer([tex], depth)
        group.buffer(np.zeros(16, np.float32))
        prog = gpu.program("preview_fullscreen.vert", "preview_lighting.frag", MAX_CANDIDATES=8, DEBUG_WEIGHTS=0,
                           ALL_VOLUMES=0)
        group.vertex_array(prog)
        assert len(gpu._resources) == before + 5
        fbo.use()
        fbo.clear(1.0, 0.5, 0.25, 1.0)
        assert np.frombuffer(tex.read(), np.float32)[:4].tolist() == [1.0, 0.5, 0.25, 1.0]
    gpu.ctx.detect_framebuffer(0).use()
    assert len(gpu._resources) == before
    assert gpu.timer_query() is gpu.timer_query()   # one query per context, reused


def test_weights_view_is_black_where_no_volume_lights_the_point(gpu, tmp_path):
    """The weights view draws each volume's share of the light as the sampler weighs it
    (confidence included): the outer faces of a closed lit house, 0.2 m outside its room volume's
    box (within the volume's reach) but seen by none of its probes, are black there as in the lit
    image; the room's inner faces are coloured."""
    out = tmp_path / "closed"
    bake_scene(scenes.furnished_house(yard=False), [{"min": [0, 0, 0], "max": [6, 3, 5], "spacing": 1.0}], out,
               preset="draft")
    renderer = _renderer(gpu, out)
    try:
        outside = renderer.render({"eye": [9.5, 5.0, 9.0], "target": [3.0, 1.2, 2.5], "fov_y": 50}, SIZE,
                                  debug="weights")
        inside = renderer.render({"eye": [5.5, 2.0, 4.5], "target": [1.0, 1.0, 0.5], "fov_y": 70}, SIZE,
                                 debug="weights")
        lit = renderer.render({"eye": [9.5, 5.0, 9.0], "target": [3.0, 1.2, 2.5], "fov_y": 50}, SIZE)
    finally:
        renderer.release()
    assert outside.mask.mean() > 0.2 and inside.mask.mean() > 0.9
    assert (outside.overlay[outside.mask][:, 3] > 0).all()
    assert outside.overlay[outside.mask][:, :3].max() < 1e-6
    assert lit.radiance[lit.mask].max() < 1e-6
    coloured = inside.overlay[inside.mask][:, :3].max(axis=1)
    assert (coloured > 0.05).mean() > 0.9
