"""The only place tests make GL contexts. Also: numpy raises on floating-point errors,
a seeded RNG, and the shared scenes folder (found through PROBEBAKE_SCENES)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from renderer.gpu import GpuContext


@pytest.fixture(autouse=True)
def _numpy_strict():
    old = np.seterr(all="raise", under="ignore")
    yield
    np.seterr(**old)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def gpu_session():
    with GpuContext() as gpu:
        yield gpu


@pytest.fixture
def gpu(gpu_session):
    """A GL context (shared by the session) that must hold no GL error before and after a test."""
    gpu_session.make_current()   # a bake in an earlier test made and released its own context
    assert gpu_session.ctx.error == "GL_NO_ERROR"
    yield gpu_session
    assert gpu_session.ctx.error == "GL_NO_ERROR"


def shared_scenes_dir() -> Path | None:
    value = os.environ.get("PROBEBAKE_SCENES")
    if not value:
        return None
    path = Path(value)
    return path if path.is_dir() else None


@pytest.fixture
def scenes_dir() -> Path:
    """../shared/scenes through PROBEBAKE_SCENES; skips with the reason when it is not there."""
    path = shared_scenes_dir()
    if path is None:
        pytest.skip("PROBEBAKE_SCENES is unset or not a folder: shared glTF scenes not available")
    return path


def pytest_addoption(parser):
    parser.addoption("--regenerate-golden", action="store_true", help="rewrite tests/golden/*.png")
