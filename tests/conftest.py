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


@pytest.fixture
def new_gpu_context(gpu_session):
    """A factory of fresh GpuContexts (for tests of the context owner itself); each must be
    released by the test, and must hold no GL error when it is."""
    made: list[GpuContext] = []

    def make(**kwargs) -> GpuContext:
        ctx = GpuContext(**kwargs)
        made.append(ctx)
        return ctx

    yield make
    for ctx in made:
        assert ctx._resources == [] and ctx._programs == {}, "a test left a GpuContext unreleased"
    gpu_session.make_current()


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


def require_service(reason: str) -> None:
    """A server the test needs (PostgreSQL, Redis) is absent: skip with the reason, or fail when
    PROBEBAKE_REQUIRE_SERVICES=1 (.ci/run sets it, so CI always runs the distributed-mode tests)."""
    if os.environ.get("PROBEBAKE_REQUIRE_SERVICES") == "1":
        pytest.fail(f"{reason} (PROBEBAKE_REQUIRE_SERVICES=1: this run must not skip it)", pytrace=False)
    pytest.skip(reason)
