"""More probes never worse (issue 9): receiver irradiance against a path-traced reference on a
small furnished room (tests/scenes.py `furnished_box`: furniture near the walls, an off-centre
ceiling panel; no sampling or placement constant was tuned on it) at three lattice densities.

The reference is stored in tests/golden/furnished_box_receivers.npz: receivers 2 mm off the
room's visible surfaces (bench/receivers.py `surface_receivers`) and Mitsuba 3's irradiance there
(bench/reference.py `irradiance_reference`, 2^14 cosine-stratified rays each, punctual direct
left out as in the bakes). Regenerate it with PROBEBAKE_REGENERATE_GOLDEN=1 where mitsuba is
installed (`make bench-deps`); the test fails, naming that, when the scene no longer matches.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.sampling import load_bake, sample_irradiance
from tests import scenes

GOLDEN = Path(__file__).resolve().parent / "golden" / "furnished_box_receivers.npz"
RECEIVERS = 512
RAYS = 1 << 14
REGION = ([0.001, 0.0, 0.001], [2.399, 2.2, 1.999])   # inside the room's walls (x 0..2.4, y 0..2.2, z 0..2)
LATTICES = ([4, 3, 4], [8, 6, 8], [12, 9, 12])
# a denser lattice may tie a sparser one within this share of its error (the receivers' own
# sampling noise), never be worse. Before placement.clear_emitters, 12x9x12 was 1.36x worse than
# 8x6x8 here (11.9% against 8.8%): its probes 9 mm under the panel, read by the ceiling's receivers
# beside it (a few receivers carry it: a 200-receiver draw missed them, hence 512)
TIE = 0.05


def _regenerate(scene) -> None:
    from bench.receivers import HIDDEN_FRACTION, surface_receivers
    from bench.reference import irradiance_reference

    pts, nrm = surface_receivers(scene, RECEIVERS, REGION, np.random.default_rng(5))
    e_ref = irradiance_reference(scene, pts, nrm[:, None, :], RAYS, seed=11)[:, 0]
    keep = e_ref.mean(axis=1) > HIDDEN_FRACTION * e_ref.mean()   # under furniture: no light to compare
    GOLDEN.parent.mkdir(exist_ok=True)
    np.savez_compressed(GOLDEN, points=pts[keep], normals=nrm[keep], irradiance=e_ref[keep],
                        scene_hash=np.array(scene.content_hash()), rays=np.array(RAYS))


def _reference(scene):
    if os.environ.get("PROBEBAKE_REGENERATE_GOLDEN") == "1":
        pytest.importorskip("mitsuba")
        _regenerate(scene)
    if not GOLDEN.exists():
        pytest.fail(f"no reference {GOLDEN}: run with PROBEBAKE_REGENERATE_GOLDEN=1 (needs mitsuba)")
    with np.load(GOLDEN) as z:
        if str(z["scene_hash"]) != scene.content_hash():
            pytest.fail("tests/scenes.py furnished_box changed: regenerate the reference with "
                        "PROBEBAKE_REGENERATE_GOLDEN=1 (needs mitsuba)")
        return z["points"], z["normals"], z["irradiance"]


def _rel_rms(e: np.ndarray, e_ref: np.ndarray) -> float:
    return float(np.sqrt(np.mean((e - e_ref) ** 2)) / np.mean(e_ref))


def test_receiver_error_falls_with_probe_count(tmp_path):
    scene = scenes.furnished_box()
    pts, nrm, e_ref = _reference(scene)
    assert len(pts) >= 0.8 * RECEIVERS
    errors = []
    for res in LATTICES:
        out = tmp_path / "x".join(map(str, res))
        bake_scene(scene, [{"min": [0, 0, 0], "max": [2.4, 2.2, 2.0], "resolution": res}], out, preset="draft")
        e = sample_irradiance(load_bake(out), pts, nrm)
        assert e.min() >= 0.0
        errors.append(_rel_rms(e, e_ref))
    coarse, middle, fine = errors
    assert middle < coarse, errors
    assert fine <= middle * (1.0 + TIE), errors
    # and the finest lattice is a usable one on a scene nothing was tuned on
    assert fine < 0.10, errors
