"""How a queued bake reaches a worker.

The job record is the truth; a dispatcher only tells workers that there is work. The embedded mode
needs none (its workers poll the table: `dispatcher` is None). The distributed mode sends one Celery
task per bake, named by the bake id, through the broker (`CeleryDispatcher`); a task that arrives
twice, or for a bake already taken, finished or canceled, finds no queued record to claim and does
nothing. Celery is imported only here and in service.celery_tasks, so the embedded mode needs no broker.
"""

from __future__ import annotations

import logging
from typing import Protocol

from service.settings import Settings

log = logging.getLogger("probebake.dispatch")


class Dispatcher(Protocol):
    def submit(self, bake_id: str) -> None: ...

    def cancel(self, bake_id: str) -> None: ...

    def close(self) -> None: ...


class CeleryDispatcher:
    """Sends `probebake.bake(bake_id)` tasks; revokes a canceled bake's task."""

    def __init__(self, settings: Settings):
        from service.celery_tasks import TASK_NAME, make_celery

        self.settings = settings
        self.app = make_celery(settings)
        self.task_name = TASK_NAME

    def submit(self, bake_id: str) -> None:
        try:
            self.app.send_task(self.task_name, args=[bake_id], task_id=bake_id, queue=self.settings.queue_name)
        except Exception:  # the broker is down: the record stays queued; a worker's sweep sends it again
            log.exception("could not send bake %s to the broker", bake_id)

    def cancel(self, bake_id: str) -> None:
        try:
            self.app.control.revoke(bake_id)  # a task not started yet is dropped; a running one reads the record
        except Exception:
            log.exception("could not revoke bake %s", bake_id)

    def close(self) -> None:
        try:
            self.app.close()
        except Exception:
            log.exception("closing the Celery app failed")


def make_dispatcher(settings: Settings) -> Dispatcher | None:
    return CeleryDispatcher(settings) if settings.distributed else None
