"""The web page in a real browser: Debian's headless chromium driven by playwright-core
(tests/js/page_e2e.mjs) against a real `probebake serve` with the real renderer. Every request
outside the service is refused, so the page and /docs, /redoc must work offline.

Screenshots land in tests/artifacts/browser/ (docs/viewer.png and docs/viewer-390.png in the README
are copies of them: `PROBEBAKE_UPDATE_SCREENSHOTS=1` copies them there)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from service.webassets import vendored
from tests.js_tools import ROOT, need_chromium, run_node
from tests.test_service_process import Server
from tests.test_service_support import room_glb

ARTIFACTS = ROOT / "tests" / "artifacts" / "browser"


def _scene(tmp_path: Path) -> Path:
    shared = os.environ.get("PROBEBAKE_SCENES")
    if shared and (Path(shared) / "bevy_cornell_box" / "CornellBox.glb").is_file():
        return Path(shared) / "bevy_cornell_box" / "CornellBox.glb"
    path = tmp_path / "room.glb"
    path.write_bytes(room_glb())
    return path


@pytest.fixture(scope="module")
def page_report(tmp_path_factory):
    need_chromium()
    if not vendored("three/build/three.module.js"):
        pytest.skip("three.js is not vendored into service/static/vendor (make setup)")
    tmp = tmp_path_factory.mktemp("browser")
    server = Server(tmp / "data", tmp / "server.log").start()
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    try:
        report = run_node("page_e2e.mjs", server.base, _scene(tmp), ARTIFACTS, timeout=900)
    finally:
        server.stop()
    (ARTIFACTS / "report.json").write_text(json.dumps(report, indent=2))
    if report.get("error"):
        raise AssertionError(f"the page run stopped: {report['error']}\nchecks so far: {report['checks']}\n"
                             f"server log:\n{server.log()}")
    if os.environ.get("PROBEBAKE_UPDATE_SCREENSHOTS"):
        for name in ("viewer.png", "viewer-390.png"):
            shutil.copyfile(ARTIFACTS / name, ROOT / "docs" / name)
    return report


def test_page_loads_nothing_from_outside_and_logs_no_errors(page_report):
    assert page_report["external_requests"] == []
    assert page_report["console_errors"] == []
    assert page_report["page_errors"] == []
    assert page_report["failed_requests"] == []


def test_upload_and_first_render(page_report):
    c = page_report["checks"]
    assert c["bake_disabled_before_upload"] is True
    assert c["scene_status"] in ("stored", "already stored (same content)")
    assert "emissive material" in c["summary_light_row"]
    assert c["time_to_first_render_s"] > 0
    assert c["lit_fraction_unbaked"] > 0.02        # the scene shows, not a black canvas


def test_bake_uses_exactly_the_edited_volumes(page_report):
    c = page_report["checks"]
    (page,) = c["page_volumes"]
    (baked,) = c["baked_volumes"]
    assert baked["name"] == "edited" and baked["resolution"] == [3, 2, 3]
    assert baked["priority"] == 2 and baked["blend_distance"] == pytest.approx(0.05)
    for key in ("center", "half_extents", "rotation"):
        np.testing.assert_allclose(baked[key], page["box"][key], rtol=1e-9, atol=1e-9)
    assert c["gizmo_moved_m"] >= 0


def test_the_sky_controls_reach_the_bake_as_settings_environment(page_report):
    c = page_report["checks"]
    assert c["sky_fields_hidden_for_default"] is True and c["sky_color_field_shown"] is True
    # white picked, intensity 0.25: sRGB 1.0 is linear 1.0, so the radiance is 0.25 on every channel
    assert c["baked_settings"]["environment"] == {"color": [0.25, 0.25, 0.25]}


def test_progress_runs_to_the_end_with_stages_and_busy_buttons(page_report):
    c = page_report["checks"]
    lines = " ".join(c["progress_lines"])
    assert "running" in lines and "overall" in lines
    assert any(stage in lines for stage in ("capture", "transport", "cache", "direct"))
    assert c["bake_disabled_while_busy"] is True
    assert c["final_status"].startswith("bake succeeded")


def test_viewer_is_lit_by_the_probes(page_report):
    c = page_report["checks"]
    assert c["grids"] == 1 and "LightProbeGrid" in c["viewer_status"]
    assert c["probe_spheres"] == 3 * 2 * 3
    assert c["lit_fraction_baked"] > 0.02
    assert c["lit_fraction_irradiance_spheres"] > 0.02
    assert len(c["previews"]) == 2 and all(w > 0 and h > 0 for w, h in c["previews"])


def test_downloads(page_report):
    c = page_report["checks"]
    assert set(c["downloads"]) == {"manifest.json", "probes.bin", "probes.npz", "stats.json", "three.js (zip)",
                                   "Bevy (zip)", "glTF (zip)"}
    assert all(size > 0 for size in c["downloads"].values()), c["downloads"]
    name, size = c["downloaded_file"]
    assert name.endswith("-threejs.zip") and size > 100


def test_cache_hit_is_labelled_and_reload_keeps_the_bakes(page_report):
    c = page_report["checks"]
    assert c["cache_status"].startswith("cache hit")
    assert c["cache_badges"] >= 1
    # the same owner's identical request answers with the earlier bake itself: one record, shown again
    assert c["after_reload_bakes"] >= 1 and c["after_reload_shown"] == c["bake_id"]


def test_390px_layout(page_report):
    c = page_report["checks"]
    assert c["narrow_scroll_width"] <= 390
    assert c["narrow_overflowing"] == []
    left, right = c["narrow_hash_box"]
    assert 0 <= left and right <= 390


def test_docs_and_redoc_work_offline(page_report):
    c = page_report["checks"]
    assert c["docs_title"].startswith("probebake")
    assert c["docs_operations"] >= 10
    assert "probebake" in c["redoc_title"]
