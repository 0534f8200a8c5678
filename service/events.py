"""One database poll for every Server-Sent Events client (issue 13: /healthz p99 under load).

Each `/events` client used to read its bake from the database every 0.2 s through the thread
pool: 100 clients made 500 queries a second and queued every other request behind them. A
`BakeWatcher` (one per event loop) reads all the bakes that have listeners in one thread-pool
call per interval and wakes the listeners; a client only waits on the watcher.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from typing import Any

from fastapi.concurrency import run_in_threadpool


class BakeWatcher:
    """Polls the store for the watched bake ids every `interval` seconds while any client listens."""

    def __init__(self, store: Any, interval: float = 0.2):
        self.store, self.interval = store, interval
        self.listeners: Counter[str] = Counter()
        self.latest: dict[str, Any] = {}
        self._tick = asyncio.Event()
        self._task: asyncio.Task | None = None

    def subscribe(self, bake_id: str) -> None:
        self.listeners[bake_id] += 1
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run())

    def unsubscribe(self, bake_id: str) -> None:
        self.listeners[bake_id] -= 1
        if self.listeners[bake_id] <= 0:
            del self.listeners[bake_id]
            self.latest.pop(bake_id, None)

    async def next(self, bake_id: str) -> Any:
        """The bake's record after the next poll (None: no such bake)."""
        await self._tick.wait()
        return self.latest.get(bake_id)

    def _read(self, ids: list[str]) -> dict[str, Any]:
        return {i: self.store.get_bake(i) for i in ids}

    async def _run(self) -> None:
        while self.listeners:
            ids = list(self.listeners)
            try:
                records = await run_in_threadpool(self._read, ids)
                self.latest.update(records)
            finally:
                tick, self._tick = self._tick, asyncio.Event()
                tick.set()
            await asyncio.sleep(self.interval)


_WATCHERS: dict[tuple[int, int], BakeWatcher] = {}


def watcher_for(store: Any) -> BakeWatcher:
    """The watcher of `store` on the running event loop."""
    key = (id(store), id(asyncio.get_running_loop()))
    watcher = _WATCHERS.get(key)
    if watcher is None:
        for stale in [k for k in _WATCHERS if k[0] == id(store)]:   # an earlier loop's (tests restart loops)
            del _WATCHERS[stale]
        watcher = _WATCHERS[key] = BakeWatcher(store)
    return watcher
