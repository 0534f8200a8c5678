"""Running the Node / Chromium consumers of the exports and the page from pytest: the pinned npm
packages (package.json, installed by `make setup` into node_modules/) and Debian's chromium.
Tests that need them skip with a visible reason when they are missing (make test installs them)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
JS = ROOT / "tests" / "js"
CHROMIUM = Path("/usr/bin/chromium")


def need_node_package(name: str) -> None:
    if shutil.which("node") is None:
        pytest.skip("node is not installed (make setup needs Node 20+ and npm)")
    if not (ROOT / "node_modules" / name / "package.json").is_file():
        pytest.skip(f"npm package {name} missing: run `make setup` (npm ci)")


def need_chromium() -> None:
    need_node_package("playwright-core")
    if not CHROMIUM.is_file():
        pytest.skip("Debian's chromium is missing: `apt-get install chromium` (make test does it as root)")


def run_node(script: str, *args: str, timeout: float = 300) -> dict:
    """Run tests/js/SCRIPT with args; its stdout is one JSON document."""
    proc = subprocess.run(["node", str(JS / script), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)
    if proc.returncode != 0:
        raise AssertionError(f"{script} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout)
