"""Process inspection on this host (/proc): tells a live worker process from a dead one or a reused PID."""

from __future__ import annotations

import os


def process_start_time(pid: int) -> str:
    """Kernel start time of a process ('' where /proc is unavailable); '?' when it does not exist."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode(errors="replace")
    except FileNotFoundError:
        return "?"
    except OSError:
        return ""
    # the command name (field 2) may hold spaces and parentheses: split after the last ')'
    fields = stat[stat.rfind(")") + 2 :].split()
    return fields[19] if len(fields) > 19 else ""


def process_alive(pid: int, proc_start: str) -> bool:
    """Whether the process `pid` that started at `proc_start` still runs on this host."""
    now_start = process_start_time(pid)
    if now_start == "?":
        return False
    if now_start and proc_start:
        return now_start == proc_start
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
