"""Cooperative cancellation: `checkpoint()` calls in every long loop of a bake.

`bake_scene` installs its cancel check for the duration of the bake with `cancellation(fn)`
(a context variable, so threads and other bakes do not see it); `fn` raises to stop the
bake (`renderer.bake.BakeCanceled`). Outside a bake `checkpoint()` does nothing. Every stage
calls it at least once per chunk of work that takes well under a second on the 2-core CPU
(tests/test_cancel.py measures the latency at every stage).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar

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
