"""Where a result file's numbers come from: the git commit (and whether the tree had
uncommitted changes) and the machine, recorded in every bench/results/*.json that uses it."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def git_commit() -> dict:
    """{"commit": 40-hex HEAD or None, "dirty": bool or None} of the repository bench/ lives in."""
    def git(*args: str) -> str | None:
        try:
            return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, check=True,
                                  timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None

    commit = git("rev-parse", "HEAD")
    # the code the figures depend on (result files rewritten by an earlier bench do not count)
    status = git("status", "--porcelain", "--untracked-files=no", "--", "renderer", "shaders", "bench",
                 ":(exclude)bench/results")
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def provenance() -> dict:
    """git_commit() plus python, machine and CPU count."""
    return {**git_commit(), "python": platform.python_version(), "machine": platform.machine(),
            "cpus": os.cpu_count()}
