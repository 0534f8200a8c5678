"""JSON type checks for the glTF document: each returns the checked value or raises
`SceneError` naming where in the JSON the bad value sits (`where`, e.g. "nodes[3].mesh")."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from renderer.scene_types import SceneError


def as_dict(value: Any, where: str) -> dict:
    if not isinstance(value, dict):
        raise SceneError(f"{where} must be a JSON object, got {type(value).__name__}")
    return value


def as_list(value: Any, where: str) -> list:
    if not isinstance(value, list):
        raise SceneError(f"{where} must be a JSON array, got {type(value).__name__}")
    return value


def as_int(value: Any, where: str, lo: int = 0, hi: int | None = None) -> int:
    """An integer in [lo, hi) (hi=None: no upper bound)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or (
            isinstance(value, float) and not value.is_integer()):
        raise SceneError(f"{where} must be an integer, got {value!r}")
    value = int(value)
    if hi is not None and hi <= lo:
        raise SceneError(f"{where} = {value} refers to an entry of an empty list")
    if value < lo or (hi is not None and value >= hi):
        bound = f"[{lo}, {hi - 1}]" if hi is not None else f">= {lo}"
        raise SceneError(f"{where} = {value} is out of range {bound}")
    return value


def as_float(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise SceneError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def as_floats(value: Any, n: int, where: str) -> np.ndarray:
    """(n,) float64 from a JSON array of n finite numbers."""
    items = as_list(value, where)
    if len(items) != n:
        raise SceneError(f"{where} must hold {n} numbers, got {len(items)}")
    return np.array([as_float(v, f"{where}[{i}]") for i, v in enumerate(items)], dtype=np.float64)


def as_bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        raise SceneError(f"{where} must be true or false, got {value!r}")
    return value


def as_str(value: Any, where: str) -> str:
    if not isinstance(value, str):
        raise SceneError(f"{where} must be a string, got {value!r}")
    return value


def section(gltf: dict, name: str) -> list:
    """A top-level array of the document (`meshes`, `nodes`, ...); [] when absent."""
    return as_list(gltf.get(name, []), name)


def entry(gltf: dict, name: str, index: Any, where: str) -> tuple[int, dict]:
    """(index, object) of entry `index` of section `name`, referred to from `where`."""
    items = section(gltf, name)
    if not items:
        raise SceneError(f"{where} = {index!r} refers to `{name}`, which is empty or missing")
    i = as_int(index, where, 0, len(items))
    return i, as_dict(items[i], f"{name}[{i}]")
