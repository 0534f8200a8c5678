"""Helpers shared by the service tests (no tests here): a hand-written GLB writer, a closed room
scene as GLB bytes, a fake bake function that writes CONTRACT.md's files without rendering, and
`wait_until` (poll a condition with a deadline).

The fake is addressed by dotted path (`tests.test_service_support:fake_bake`) through the setting
`bake_callable`, so that a spawned worker process can import it too. Its speed comes from
environment variables (inherited by worker processes): PROBEBAKE_FAKE_STEPS, PROBEBAKE_FAKE_STEP_S.
A volume named "fail" makes it raise; one named "explode" makes it raise a non-ValueError.
"""

from __future__ import annotations

import json
import os
import struct
import time
from pathlib import Path

import numpy as np

from tests.scenes import box_triangles, quad_triangles

RENDERER_VERSION = "fake-1"
FAKE_CALLABLE = "tests.test_service_support:fake_bake"

# a 1x1 PNG (valid file, any viewer opens it)
PNG_1X1 = bytes.fromhex(
    "89504e470d0a1a0a0000000d49484452000000010000000108060000001f15c489"
    "0000000d49444154789c6360f8cfc0f01f0005000201a0a1f0a00000000049454e44ae426082"
)


class BakeCanceled(Exception):
    """Same name as renderer.bake.BakeCanceled: the worker recognises it by name."""


def glb_bytes(parts: list[tuple[np.ndarray, dict]], lights: list[dict] | None = None, mode: int = 4) -> bytes:
    """A GLB from (triangles (T, 3, 3), glTF material dict) parts: one mesh, one primitive per part,
    non-indexed float32 positions, primitive `mode` (4: triangles, 0: points).
    `lights` are KHR_lights_punctual dicts (placed at their 'position')."""
    blob = bytearray()
    accessors, views, primitives, materials = [], [], [], []
    for i, (tris, material) in enumerate(parts):
        pos = np.ascontiguousarray(np.asarray(tris, np.float32).reshape(-1, 3))
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": pos.nbytes, "target": 34962})
        blob += pos.tobytes()
        while len(blob) % 4:
            blob += b"\0"
        accessors.append({"bufferView": i, "componentType": 5126, "count": len(pos), "type": "VEC3",
                          "min": pos.min(axis=0).tolist(), "max": pos.max(axis=0).tolist()})
        primitives.append({"attributes": {"POSITION": i}, "material": i, "mode": mode})
        materials.append(material)
    doc: dict = {
        "asset": {"version": "2.0", "generator": "probebake tests"},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": primitives}], "materials": materials,
        "accessors": accessors, "bufferViews": views, "buffers": [{"byteLength": len(blob)}],
    }
    if lights:
        doc["extensionsUsed"] = ["KHR_lights_punctual"]
        doc["extensions"] = {"KHR_lights_punctual": {"lights": [
            {k: v for k, v in light.items() if k != "position"} for light in lights]}}
        for j, light in enumerate(lights):
            doc["nodes"].append({"translation": light.get("position", [0, 0, 0]),
                                 "extensions": {"KHR_lights_punctual": {"light": j}}})
        doc["scenes"][0]["nodes"] = list(range(len(doc["nodes"])))
    raw = json.dumps(doc, separators=(",", ":")).encode()
    while len(raw) % 4:
        raw += b" "
    body = struct.pack("<II", len(raw), 0x4E4F534A) + raw + struct.pack("<II", len(blob), 0x004E4942) + bytes(blob)
    return struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body


def room_glb(size: float = 2.0, panel_radiance: float = 4.0, tag: float = 0.0) -> bytes:
    """A closed size^3 room seen from inside (y from 0 to size) with an emissive ceiling panel.
    `tag` nudges the albedo so that tests can make distinct scenes (distinct SHA-256)."""
    h = size / 2
    room = box_triangles([-h, 0, -h], [h, size, h], inward=True)
    s = 0.3 * size / 2
    y = size * 0.999
    panel = quad_triangles(np.array([[-s, y, -s], [s, y, -s], [s, y, s], [-s, y, s]]))[:, ::-1]
    white = {"name": "white", "pbrMetallicRoughness": {"baseColorFactor": [0.7, 0.7 - tag, 0.7, 1],
                                                        "metallicFactor": 0.0}}
    light = {"name": "panel", "pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.8, 0.8, 1], "metallicFactor": 0},
             "emissiveFactor": [1, 1, 1],
             "extensions": {"KHR_materials_emissive_strength": {"emissiveStrength": panel_radiance}}}
    return glb_bytes([(room, white), (panel, light)])


def fake_bake(scene, volumes, out_dir: Path, preset: str = "default", settings=None, cameras=None,
              progress=None, should_cancel=None) -> dict:
    """Writes manifest.json, probes.bin, probes.npz, stats.json and the previews like the renderer,
    with only keys the real bake writes (a subset of them): one volume of the first volume's
    resolution (8 probes for "auto"), all valid."""
    out_dir = Path(out_dir)
    names = [v.get("name", "") for v in volumes] if isinstance(volumes, list) else ["auto"]
    steps = int(os.environ.get("PROBEBAKE_FAKE_STEPS", "4"))
    step_s = float(os.environ.get("PROBEBAKE_FAKE_STEP_S", "0"))
    for i in range(steps):
        if should_cancel is not None and should_cancel():
            raise BakeCanceled("canceled")
        if progress is not None:
            progress(i / steps, f"batch {i + 1}/{steps}")
        if "fail" in names and i == steps // 2:
            raise ValueError("volume 'fail': this fake refuses to bake it")
        if "explode" in names and i == steps // 2:
            raise RuntimeError("the fake renderer exploded")
        time.sleep(step_s)
    first = volumes[0] if isinstance(volumes, list) and volumes else {}
    resolution = [int(r) for r in first.get("resolution", [2, 2, 2])]
    n = int(np.prod(resolution))
    sh = np.zeros((n, 9, 3), np.float32)
    sh[:, 0, :] = 1.0
    arrays = {"volume_count": np.array(1), "v0_resolution": np.array(resolution),
              "v0_grid_positions": np.zeros((n, 3), np.float32), "v0_positions": np.zeros((n, 3), np.float32),
              "v0_sh": sh, "v0_state": np.zeros(n, np.uint8)}
    np.savez(out_dir / "probes.npz", **arrays)
    (out_dir / "probes.bin").write_bytes(sh.tobytes())
    from renderer.formats import FORMAT_VERSION

    manifest = {"asset": {"generator": f"probebake fake bake {RENDERER_VERSION}", "format_version": FORMAT_VERSION},
                "preset": preset, "volumes": volumes if isinstance(volumes, list) else "auto"}
    (out_dir / "manifest.json").write_text(json.dumps(manifest))
    stats = {"renderer_version": RENDERER_VERSION, "preset": preset,
             "probe_states": {"valid": n, "relocated": 0, "inactive": 0, "invalid": 0},
             "timings": {"total": steps * step_s}}
    (out_dir / "stats.json").write_text(json.dumps(stats))
    from renderer.preview.views import VIEWS, preview_file_name

    for k, _cam in enumerate(cameras or []):   # the files the real bake writes: every view's PNG, the lit EXR
        for view in VIEWS:
            (out_dir / preview_file_name(k, view, "png")).write_bytes(PNG_1X1)
        (out_dir / preview_file_name(k, "lit", "exr")).write_bytes(b"v/1\x01fake exr")
    if progress is not None:
        progress(1.0, "done")
    return stats


def wait_until(predicate, what: str, timeout: float = 20.0, interval: float = 0.02):
    """predicate()'s first truthy value, polled every `interval` s; AssertionError after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
