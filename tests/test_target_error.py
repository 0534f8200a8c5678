"""settings.target_error (renderer/target_error.py): the ladder of accuracy levels, its error
estimate against an exact reference, and what a ladder bake writes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.memory import estimate_bake_memory
from renderer.settings import BakeSettings, SettingsError
from renderer.target_error import ACCURACY_FIELDS, estimated_error, level_settings, sh_difference
from tests.test_presets import VOLUME, exact_sh, panel_over_floor

CHEAP = {"cache_density": 16.0}   # at every level, so that "high" is quick


def test_a_level_takes_its_accuracy_values_and_keeps_the_request_and_the_plan():
    s = level_settings("draft", {"target_error": 0.01, "gather_rays": 200, "seed": 5}, "high")
    high = BakeSettings.from_preset("high")
    assert "target_error" not in s
    assert s["gather_rays"] == 200 and s["seed"] == 5          # the request's own values win
    assert s["cube_resolution"] == high.cube_resolution and s["cache_density"] == high.cache_density
    baked = BakeSettings.from_preset("draft", s)
    # the plan stays the request preset's (draft): the same probes at every level
    assert baked.classify_rays == BakeSettings.from_preset("draft").classify_rays
    assert baked.auto_probes_per_axis == BakeSettings.from_preset("draft").auto_probes_per_axis
    assert set(ACCURACY_FIELDS) <= set(s)


def test_target_error_is_bounded_like_every_setting():
    with pytest.raises(SettingsError, match="target_error"):
        BakeSettings.from_preset("default", {"target_error": 0.0})
    with pytest.raises(SettingsError, match="target_error"):
        BakeSettings.from_preset("default", {"target_error": "1%"})


def test_the_estimate_of_independent_errors_recovers_the_finer_error():
    # two bakes of the truth T with independent errors of sizes e and r e: d gives r e back
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(4000, 9, 3))
    r, e = 0.46, 0.03
    def noisy(size):
        n = rng.normal(size=truth.shape)
        return truth + n * size * np.linalg.norm(truth) / np.linalg.norm(n)
    fine, coarse = noisy(r * e), noisy(e)
    d = np.linalg.norm(coarse - fine) / np.linalg.norm(fine)
    assert estimated_error(d, "default") == pytest.approx(r * e, rel=0.02)


def test_sh_difference_counts_only_probes_both_captured_at_the_same_place(tmp_path):
    def write(folder, sh, state, positions):
        folder.mkdir()
        np.savez(folder / "probes.npz", volume_count=np.array(1), v0_sh=sh.astype(np.float32), v0_state=state,
                 v0_positions=positions)
    sh = np.ones((3, 9, 3))
    other = sh.copy()
    other[0] *= 1.1            # counted: 10% on one probe of the two compared
    other[2] *= 50.0           # not counted: moved probe
    pos = np.zeros((3, 3))
    moved = pos.copy()
    moved[2] = 1.0
    write(tmp_path / "a", other, np.array([0, 1, 0], np.uint8), moved)
    write(tmp_path / "b", sh, np.array([0, 1, 0], np.uint8), pos)
    assert sh_difference(tmp_path / "a", tmp_path / "b") == pytest.approx(0.1 / np.sqrt(2), rel=1e-6)


def _exact_error(folder) -> float:
    data = np.load(folder / "probes.npz")
    sh = data["v0_sh"].astype(np.float64)
    exact = np.repeat(np.stack([exact_sh(p) for p in data["v0_positions"]])[..., None], 3, axis=-1)
    return float(np.linalg.norm(sh - exact) / np.linalg.norm(exact))


def test_a_ladder_bake_is_its_chosen_level_and_its_estimate_tracks_the_exact_error(tmp_path):
    scene = panel_over_floor()
    common = {"capture_empty_probes": True, "sh_windowing": "none"}
    out = tmp_path / "ladder"
    stats = bake_scene(scene, VOLUME, out, settings={**common, "target_error": 0.5})
    record = stats["target_error"]
    assert record["chosen_level"] == "draft" and record["reached"]        # two levels: the least it bakes
    assert [r["level"] for r in record["levels"]] == ["coarse", "draft"]
    assert not (out / ".levels").exists()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["settings"]["target_error"] is None                   # concrete: a relight bakes this level
    assert manifest["target_error"]["chosen_level"] == "draft"
    # the chosen level is exactly the plain bake of its settings
    plain = tmp_path / "plain"
    bake_scene(scene, VOLUME, plain, settings=level_settings("default", common, "draft"))
    a, b = np.load(out / "probes.npz"), np.load(plain / "probes.npz")
    assert set(a.files) == set(b.files)
    for key in a.files:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    # the estimate against the exact answer: within a factor of 3 either way
    measured = _exact_error(out)
    assert measured / 3 <= record["estimated_error"] <= 3 * measured, (record, measured)


def test_a_target_no_level_reaches_bakes_the_finest_and_says_so(tmp_path):
    out = tmp_path / "b"
    stats = bake_scene(panel_over_floor(), VOLUME, out, settings={**CHEAP, "target_error": 1e-4})
    record = stats["target_error"]
    assert [r["level"] for r in record["levels"]] == ["coarse", "draft", "default", "high"]
    assert record["chosen_level"] == "high" and not record["reached"]
    warned = [w for w in stats["warnings"] if w.get("setting") == "target_error"]
    assert warned and warned[0]["estimated"] == record["estimated_error"]
    assert json.loads((out / "stats.json").read_text())["target_error"]["chosen_level"] == "high"


def test_the_memory_estimate_of_a_ladder_covers_its_finest_level():
    ladder = BakeSettings.from_preset("draft", {"target_error": 0.01})
    high = BakeSettings.from_preset("high")
    assert estimate_bake_memory(1000, 500, ladder).bytes >= estimate_bake_memory(1000, 500, high).bytes
