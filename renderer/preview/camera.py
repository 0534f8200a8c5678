"""Preview cameras: CAMERA.json validation, the default framing camera, the glTF file's
cameras, and the view / projection matrices (float64, OpenGL conventions)."""

from __future__ import annotations

import math

import numpy as np
from pydantic import ValidationError

from ..scene_types import Camera, Scene
from ..settings import Camera as CameraModel
from ..settings import camera_error_message


def validate_camera(camera) -> dict:
    """CAMERA.json dict (or a scene_types.Camera) -> normalised dict {eye, target, up, fov_y[, name]}.

    The rules are `renderer.settings.Camera`'s (the service's and the CLI's too); raises
    ValueError naming the problem: eye/target/up finite 3-vectors, eye != target, up not
    parallel to the view direction, 1 <= fov_y <= 170 degrees."""
    if isinstance(camera, Camera):
        camera = {"eye": camera.eye, "target": camera.target, "up": camera.up, "fov_y": camera.fov_y,
                  "name": camera.name or None}
    if not isinstance(camera, dict):
        raise ValueError("camera must be a JSON object with eye, target, up and fov_y")
    plain = {k: (v.tolist() if isinstance(v, np.ndarray | np.generic) else v) for k, v in camera.items()}
    if plain.get("name"):
        plain["name"] = str(plain["name"])[:200]
    else:
        plain.pop("name", None)
    try:
        return CameraModel.model_validate(plain).to_spec()
    except ValidationError as exc:
        raise ValueError(camera_error_message(exc)) from None


def default_camera(bounds: np.ndarray, fov_y: float = 50.0, aspect: float = 1.0) -> dict:
    """A camera framing the whole of `bounds` (2, 3) from the front-right, above (+Z is glTF's front)."""
    lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
    half = math.radians(fov_y) / 2
    half_fit = min(half, math.atan(math.tan(half) * aspect))
    direction = np.array([0.55, 0.45, 1.0])
    direction /= np.linalg.norm(direction)
    eye = centre + direction * radius / math.sin(half_fit) * 1.02
    return {"eye": eye.tolist(), "target": centre.tolist(), "up": [0.0, 1.0, 0.0], "fov_y": float(fov_y),
            "name": "default"}


def scene_cameras(scene: Scene) -> list[dict]:
    """The glTF file's perspective cameras as CAMERA.json dicts (renderer/scene.py reads them)."""
    return [validate_camera(c) for c in scene.cameras]


def look_at(eye, target, up) -> np.ndarray:
    """(4, 4) float64 world -> view matrix (right-handed, looking down -Z)."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    """(4, 4) float64 OpenGL projection (clip z in [-w, w])."""
    f = 1.0 / math.tan(math.radians(fov_y) / 2)
    m = np.zeros((4, 4))
    m[0, 0], m[1, 1] = f / aspect, f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def clip_planes(eye: np.ndarray, bounds: np.ndarray) -> tuple[float, float]:
    """(near, far) for a camera at `eye` (3,) that must see all of `bounds` (2, 3)."""
    lo, hi = bounds
    diagonal = max(float(np.linalg.norm(hi - lo)), 1e-6)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    far = float(np.linalg.norm(corners - eye, axis=1).max()) * 1.05 + 1e-3 * diagonal
    outside = float(np.linalg.norm(np.maximum(lo - eye, 0) + np.maximum(eye - hi, 0)))
    near = max(0.5 * outside, 1e-4 * diagonal, far * 1e-6)
    return near, far

