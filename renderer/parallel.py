"""Row-parallel CPU work for kernels that release the GIL (issue 12).

Design note: after the numpy reshade (renderer/reshade.py) a relight's time is two kernels whose
rows are independent: the bounce solve's CSR products with the gather matrix (scipy's
`csr_matvecs` releases the GIL) and the punctual lights' shadow rays of every capture texel and
sub-texel sample (Embree's queries release it, and so do numpy's array loops around them). On the
2-core bench machine one Python thread used one core for both. `map_rows` runs such a function
over contiguous row ranges in `cpu_threads()` threads (the calling thread takes the first range)
and returns the parts in order, so the result is the serial one bit for bit: each row is computed
alone, by the same code, whatever the split (tests/test_parallel.py). Work inside a part never
splits again (no nested waits on the pool). PROBEBAKE_CPU_THREADS sets the thread count (1: the
serial path); the default is the CPU count, at most MAX_THREADS. Only kernels that are safe from
several threads use it: Embree scenes and CSR matrices are read-only there; a GL ray caster
(renderer/raycast.py RayCaster, one GL context) never is.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")

MAX_THREADS = 4          # the default's ceiling: the kernels are memory-bound beyond a few cores
MIN_ROWS = 1 << 14       # rows below which a range is not worth a thread (~0.1 ms of work)

_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()
_inside = threading.local()   # set in a thread running a part: its own calls stay serial


def cpu_threads() -> int:
    """Threads `map_rows` uses: PROBEBAKE_CPU_THREADS, else min(CPU count, MAX_THREADS)."""
    env = os.environ.get("PROBEBAKE_CPU_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"PROBEBAKE_CPU_THREADS must be a positive integer, got {env!r}") from None
    return max(1, min(os.cpu_count() or 1, MAX_THREADS))


def row_ranges(n: int, parts: int, min_rows: int = MIN_ROWS) -> list[slice]:
    """[0, n) as at most `parts` contiguous ranges of at least min_rows rows each (one range
    when n is small), in order, sizes differing by at most one row."""
    count = max(1, min(int(parts), int(n) // max(int(min_rows), 1)))
    bounds = [n * i // count for i in range(count + 1)]
    return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def _executor(size: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size < size:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool, _pool_size = ThreadPoolExecutor(size, thread_name_prefix="probebake-rows"), size
        return _pool


def _run_part(fn: Callable[[slice], T], rows: slice) -> T:
    _inside.active = True
    try:
        return fn(rows)
    finally:
        _inside.active = False


def map_rows(fn: Callable[[slice], T], n: int, min_rows: int = MIN_ROWS) -> list[T]:
    """[fn(rows) for rows in row_ranges(n, cpu_threads(), min_rows)], the ranges after the first
    run in pool threads, the first in the calling thread. Only the calling thread sees the
    bake's cancel check (renderer/cancel.py: the pool's threads have no bake context, so a
    caller's callback, which may query a database, is never called from them): a cancel raises
    once every range has ended. fn must be safe to call from several threads at once."""
    threads = 1 if getattr(_inside, "active", False) else cpu_threads()
    ranges = row_ranges(n, threads, min_rows)
    if len(ranges) == 1:
        return [fn(ranges[0])]
    pool = _executor(threads - 1)
    futures = [pool.submit(_run_part, fn, rows) for rows in ranges[1:]]
    try:
        first = _run_part(fn, ranges[0])
    finally:
        done = [f.exception() for f in futures]   # every range ends before anything is raised
    for exc in done:
        if exc is not None:
            raise exc
    return [first] + [f.result() for f in futures]


class Background:
    """fn(*args) in its own thread, beside the caller's work (work that releases the GIL: zlib,
    file writes; no bake context, so renderer/cancel.py's checks do not reach it); `result()`
    waits and returns its value or raises its exception, `join()` only waits."""

    def __init__(self, fn: Callable[..., T], *args) -> None:
        self._value: object = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(fn, args), name="probebake-background", daemon=True)
        self._thread.start()

    def _run(self, fn: Callable, args: tuple) -> None:
        try:
            self._value = fn(*args)
        except BaseException as exc:   # handed to the caller by result()
            self._error = exc

    def join(self) -> None:
        """Wait for the function to end (its error, if any, is left for `result`)."""
        self._thread.join()

    def result(self):
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value

