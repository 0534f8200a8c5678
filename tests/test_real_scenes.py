"""Bakes of the public scenes in ../shared/scenes (through PROBEBAKE_SCENES): every one that
loads bakes to finite output; malformed files give a SceneError or a correct, finite bake."""

from pathlib import Path

import numpy as np
import pytest

from renderer.bake import bake_scene
from renderer.scene import load_scene
from renderer.scene_types import SceneError

SMALL_SCENES = [
    "bevy_cornell_box/CornellBox.glb",
    "bevy_pccm_room/PCCMExample.glb",
    "bevy_irradiance_volume_example/IrradianceVolumeExample.glb",
    "cornellbox_vinc3r_gltf/cornellBox-2.80-Eevee-gltf.gltf",
    "khronos_EmissiveStrengthTest/EmissiveStrengthTest.glb",
    "khronos_LightsPunctualLamp/LightsPunctualLamp.gltf",
    "khronos_SimpleInstancing/SimpleInstancing.glb",
    "khronos_SimpleSparseAccessor/SimpleSparseAccessor.gltf",
    "khronos_MeshPrimitiveModes/MeshPrimitiveModes.gltf",
    "khronos_MultipleScenes/MultipleScenes.gltf",
    "khronos_NegativeScaleTest/NegativeScaleTest.glb",
]


def _assert_finite(out: Path) -> np.lib.npyio.NpzFile:
    data = np.load(out / "probes.npz")
    for key in data.files:
        if data[key].dtype.kind == "f":
            assert np.isfinite(data[key]).all(), key
    return data


@pytest.mark.parametrize("rel", SMALL_SCENES)
def test_shared_scene_bakes_to_finite_probes(scenes_dir, tmp_path, rel):
    path = scenes_dir / rel
    if not path.exists():
        pytest.skip(f"{rel} is not in {scenes_dir}")
    scene = load_scene(path)
    stats = bake_scene(scene, "auto", tmp_path, preset="draft")
    data = _assert_finite(tmp_path)
    n = sum(int(np.prod(data[f"v{i}_resolution"])) for i in range(int(data["volume_count"])))
    assert sum(stats["probe_states"].values()) == n
    if any(np.max(m.emissive) > 0 for m in scene.materials) or scene.lights:
        assert data["v0_sh"][:, 0].max() > 0, "a lit scene baked to black probes"


def test_cornell_box_in_millimetres_is_lit_by_its_ceiling(scenes_dir, tmp_path):
    scene = load_scene(scenes_dir / "bevy_cornell_box" / "CornellBox.glb")
    bake_scene(scene, "auto", tmp_path, preset="draft")
    data = _assert_finite(tmp_path)
    volumes = range(int(data["volume_count"]))
    sh = np.concatenate([data[f"v{i}_sh"] for i in volumes])
    captured = np.concatenate([data[f"v{i}_state"] for i in volumes]) <= 1
    # band-1 y coefficient (Y1-1 ~ y) positive: on average more light arrives from above
    assert (sh[captured, 1, :].mean(axis=0) > 0).all()
    # every captured probe in the box is lit. The box's -X wall leans (x = -552.8..-549.6 mm at the
    # floor, -556 at the ceiling), so auto's lattice face there lies up to 4.7 mm behind it near
    # the floor: those points are pushed in (once one went out through the floor's edge and was
    # captured black); only the corner one, 4.7 mm out (past the push-off's reach), stays outside,
    # where black is right. "Outside": a ray towards the box's centre meets a back face first.
    from renderer.raycast import EmbreeRayCaster

    positions = np.concatenate([data[f"v{i}_positions"] for i in volumes])[captured]
    to_centre = np.array([-278.0, 274.4, -279.6]) - positions
    hits = EmbreeRayCaster(scene.triangles).trace(positions, to_centre / np.linalg.norm(to_centre, axis=1)[:, None],
                                                  t_min=1e-3)
    outside = hits.hit & hits.back
    assert int(outside.sum()) <= 1
    assert (sh[captured][~outside, 0, :] > 0).all()


def test_malformed_files_error_clearly_or_bake_finite(scenes_dir, tmp_path):
    files = sorted((scenes_dir / "malformed").rglob("*.gl*"))
    assert files
    for k, path in enumerate(files):
        try:
            scene = load_scene(path)
        except SceneError as exc:
            assert str(exc) and len(str(exc)) < 500
            continue
        if scene.triangle_count == 0:
            with pytest.raises(SceneError):
                bake_scene(scene, "auto", tmp_path / f"m{k}", preset="draft")
            continue
        bake_scene(scene, "auto", tmp_path / f"m{k}", preset="draft")
        _assert_finite(tmp_path / f"m{k}")


def test_zdm2_fine_lattice_bakes_finite(scenes_dir, tmp_path):
    """Regression: sliver triangles seen edge-on once wrote NaN distances into the capture."""
    path = scenes_dir / "godot_zdm2" / "zdm2.glb"
    if not path.exists():
        pytest.skip("godot_zdm2 is not in the shared scenes")
    bake_scene(load_scene(path), "auto", tmp_path, preset="draft", settings={"auto_probes_per_axis": 12})
    _assert_finite(tmp_path)
