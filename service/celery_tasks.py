"""The distributed mode's Celery side: the app (broker from PROBEBAKE_BROKER_URL), the one task
`probebake.bake(bake_id)`, and `run_worker`, what `probebake worker` runs when a broker is set.

Design note. The job record (PostgreSQL, or any database every machine reaches) is the truth; a task
only says "bake B is queued". A worker process owns one GL context for its life (solo pool: the task
runs on the process's main thread) and, per task, claims bake B with one conditional UPDATE, bakes,
publishes the outputs to the shared storage once, and records the end. So:

- `task_acks_late` + `task_reject_on_worker_lost`: a task whose worker dies is delivered again
  (Redis: after `visibility_timeout`, sized past the longest bake); the redelivery finds the bake
  either finished (nothing to do) or queued again by a sweep (it runs).
- Every worker's heartbeat thread sweeps: a running bake whose worker is gone (its process on this
  host, or its heartbeat elsewhere) is queued again (until `max_attempts`, then failed) and its task
  sent again, so a killed worker's bake runs again within seconds rather than after the visibility
  timeout. Duplicate tasks are harmless: only a queued record can be claimed.
- Outputs are published by renaming a complete folder, once per bake (service.storage): a bake run
  twice writes its files once.
- Cancel: DELETE marks the record and revokes the task; a running bake reads the record at its next
  batch.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import uuid
from typing import Any

from service.settings import Settings

log = logging.getLogger("probebake.celery")
TASK_NAME = "probebake.bake"


def make_celery(settings: Settings):
    """A Celery app for this service's broker, queue and key prefix (no result backend)."""
    from celery import Celery

    app = Celery("probebake", broker=settings.broker_url, set_as_current=False)
    transport: dict[str, Any] = {"visibility_timeout": settings.visibility_timeout_s}
    if (settings.broker_url or "").startswith(("redis://", "rediss://")):
        transport["global_keyprefix"] = f"{settings.redis_prefix}:"
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,
        worker_prefetch_multiplier=1,
        task_default_queue=settings.queue_name,
        task_ignore_result=True,
        task_serializer="json",
        accept_content=["json"],
        broker_transport_options=transport,
        broker_connection_retry_on_startup=True,
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        worker_enable_remote_control=True,
    )
    return app


def run_worker(settings: Settings, worker_id: str | None = None) -> None:
    """Run one Celery worker process (solo pool: one bake at a time, one GL context for its life)."""
    from celery import signals

    from service.worker import Worker

    app = make_celery(settings)
    worker_id = worker_id or f"{socket.gethostname()}-celery-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    baker = Worker(settings, worker_id)
    baker.store.migrate()

    def redispatch(bake_id: str) -> None:
        app.send_task(TASK_NAME, args=[bake_id], task_id=bake_id, queue=settings.queue_name)

    baker.redispatch = redispatch

    @app.task(name=TASK_NAME, bind=True, acks_late=True, reject_on_worker_lost=True)
    def bake(task, bake_id: str) -> bool:
        if baker.stopping.is_set():  # shutting down: leave it queued; another worker takes it
            redispatch(bake_id)
            return False
        return baker.run_bake_id(bake_id)

    @signals.worker_shutting_down.connect
    def _stopping(**_kwargs) -> None:  # warm shutdown: give the running bake back at its next batch
        baker.stopping.set()

    baker.start_heartbeat()
    log.info("celery worker %s on %s (queue %s)", worker_id, settings.broker_url, settings.queue_name)
    try:
        worker = app.Worker(
            pool="solo", concurrency=1, queues=[settings.queue_name], hostname=f"{worker_id}@%h",
            without_gossip=True, without_mingle=True, loglevel="INFO", optimization="fair",
        )
        signal.signal(signal.SIGINT, signal.default_int_handler)
        worker.start()
    finally:
        baker.stopping.set()
        baker.store.stop_worker(baker.id)
        baker.drop_gpu_context()
        baker.store.dispose()
