"""Cooperative cancellation: `checkpoint()` calls in every long loop of a bake.

`bake_scene` installs its cancel check for the duration of the bake with `cancellation(fn)`
(a context variable, so threads and other bakes do not see it); `fn` raises to stop the
bake (`renderer.bake.BakeCanceled`). Outside a bake `checkpoint()` does nothing. Every stage
calls it at least once per chunk of work that takes well under a second on the 2-core CPU
(tests/test_cancel.py measures the latency at every stage).

Work that one call cannot interrupt (a GL draw, a compute dispatch, one Embree call) is cut
into units by `timed_units`: the first unit's size comes from a cost model, every later one
from the rate the previous unit ran at, so that each takes about `UNIT_SECONDS` whatever the
device and the scene (bench/hardening.py measures the cancel latency this gives). Callers cut
only work whose result does not depend on the cut (tests/test_cancel.py checks bit for bit).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar

UNIT_SECONDS = 0.2   # the wall-clock length aimed at for one uninterruptible unit of work
_MAX_GROWTH = 4.0    # a unit is at most this many times the previous one (a fast unit may be noise)

_current: ContextVar[Callable[[], None] | None] = ContextVar("probebake_cancel_check", default=None)


def checkpoint() -> None:
    """Raise if the running bake was asked to stop (no-op outside a bake)."""
    check = _current.get()
    if check is not None:
        check()


@contextmanager
def cancellation(check: Callable[[], None] | None) -> Iterator[None]:
    """Make `check` the cancel check of `checkpoint()` inside the block."""
    token = _current.set(check)
    try:
        yield
    finally:
        _current.reset(token)


def timed_units(total: int, seconds_per_item: float, most: int | None = None,
                target: float | None = None) -> Iterator[tuple[int, int]]:
    """Consecutive [start, stop) ranges covering range(total), `checkpoint()` before each. The
    first has `target / seconds_per_item` items (a cost model's estimate); each later one
    `target` seconds at the rate (items per second) the previous one ran at, within x4 of it;
    none more than `most` (a memory bound). The caller does the unit's work, to completion
    (GL: finish), before asking for the next."""
    target = UNIT_SECONDS if target is None else target
    most = total if most is None else max(1, int(most))
    start = 0
    size = max(1, min(most, int(min(target / max(seconds_per_item, 1e-12), 1 << 62))))
    while start < total:
        checkpoint()
        stop = min(total, start + size)
        began = time.perf_counter()
        yield start, stop
        elapsed = time.perf_counter() - began
        rate = (stop - start) / max(elapsed, 1e-9)
        size = int(max(1, min(size * _MAX_GROWTH, rate * target, most)))
        start = stop
