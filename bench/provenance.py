"""Where a result file's numbers come from: the git commit (and whether the tree had
uncommitted changes) and the machine, recorded in every bench/results/*.json that uses it."""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
from collections.abc import Callable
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


def quick_bench_main(argv: list[str] | None, doc: str, run: Callable[[bool], dict],
                     format_table: Callable[[dict], str], default_out: Path, quick_help: str) -> int:
    """The `main` of a bench whose one switch is `--quick`: run it, write the result JSON to
    `--out` (default `default_out`), print its README table."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--out", default=str(default_out))
    args = parser.parse_args(argv)
    result = run(args.quick)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(format_table(result))
    return 0

