"""The SQL job queue: claims, progress, cancel checks, heartbeats and the requeue of orphans.

Design note. The API process only writes records; worker processes claim them. A claim is one
conditional UPDATE (`status = queued` -> `running`, a fresh `claim_token`, the worker's id and a
heartbeat), so two workers can never hold the same bake, and every later write by the worker is
conditioned on its token: a worker that lost its claim (declared dead and requeued) cannot clobber the
new attempt. A running bake whose worker is gone (heartbeat older than the timeout, or its process no
longer exists on this host) is queued again until `max_attempts`, then failed with a clear error.

The embedded mode's workers poll `claim_next`; Celery workers (service.celery_tasks) use
`claim_bake(bake_id)` on the one bake their task names, and the same progress / finish / cancel calls.
"""

from __future__ import annotations

import os
import socket
import time
import uuid
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

from sqlalchemy import case, func, select, update
from sqlalchemy.orm import Session

from service.models import BakeStatus
from service.procinfo import process_alive, process_start_time
from service.tables import BakeRecord, WorkerRecord, rows_changed

ALIVE_GRACE = 10  # a running bake of a live local worker process is requeued after this many heartbeat timeouts


@dataclass
class Claim:
    """A bake a worker now holds: everything it needs, as plain data."""

    bake_id: str
    token: str
    scene_id: str
    request: dict[str, Any]
    attempts: int
    output_id: str = ""
    cache_key: str = ""


class QueueMixin:
    """The worker side of JobStore (needs `self.session()`)."""

    def session(self) -> AbstractContextManager[Session]:  # provided by JobStore
        raise NotImplementedError

    # ---- bakes: the worker side --------------------------------------------------------------

    def claim_next(self, worker_id: str) -> Claim | None:
        """Atomically take the oldest queued bake, or None when the queue is empty."""
        oldest = (
            select(BakeRecord.id)
            .where(BakeRecord.status == BakeStatus.queued)
            .order_by(BakeRecord.created_at, BakeRecord.id)
            .limit(1)
            .scalar_subquery()
        )
        return self._claim(BakeRecord.id == oldest, worker_id)

    def claim_bake(self, bake_id: str, worker_id: str) -> Claim | None:
        """Atomically take this one queued bake (a Celery task names it), or None when it is not
        queued (finished, canceled, or running on another worker)."""
        return self._claim(BakeRecord.id == bake_id, worker_id)

    def _claim(self, which: Any, worker_id: str) -> Claim | None:
        token = uuid.uuid4().hex
        now = time.time()
        with self.session() as s:
            res = s.execute(
                update(BakeRecord)
                .where(which, BakeRecord.status == BakeStatus.queued)
                .values(
                    status=BakeStatus.running,
                    worker_id=worker_id,
                    claim_token=token,
                    heartbeat_at=now,
                    attempts=BakeRecord.attempts + 1,
                    started_at=func.coalesce(BakeRecord.started_at, now),
                    progress=0.0,
                    stage="starting",
                    updated_at=now,
                )
                .execution_options(synchronize_session=False)
            )
            if not rows_changed(res):
                return None
            row = s.scalars(select(BakeRecord).where(BakeRecord.claim_token == token)).one()
            s.execute(update(WorkerRecord).where(WorkerRecord.id == worker_id).values(job_id=row.id))
            return Claim(row.id, token, row.scene_id, dict(row.request), row.attempts, row.output_id, row.cache_key)

    def report_progress(self, claim: Claim, progress: float, stage: str | None) -> bool:
        """Write progress and stage; False when the claim was lost (requeued or finished elsewhere)."""
        now = time.time()
        with self.session() as s:
            return _update_claimed(s, claim.bake_id, claim.token, {
                "progress": max(0.0, min(1.0, float(progress))), "stage": stage, "heartbeat_at": now, "updated_at": now,
            })

    def should_stop(self, claim: Claim) -> bool:
        """True when the bake was canceled or the claim is no longer ours."""
        row = self._claim_state(claim)
        if row is None:
            return True
        cancel, token, status = row
        return bool(cancel) or token != claim.token or status != BakeStatus.running

    def still_claimed(self, claim: Claim) -> bool:
        row = self._claim_state(claim)
        return row is not None and row[1] == claim.token and row[2] == BakeStatus.running

    def _claim_state(self, claim: Claim) -> Any:
        """(cancel_requested, claim_token, status) of the claim's bake, or None when it is gone."""
        with self.session() as s:
            return s.execute(
                select(BakeRecord.cancel_requested, BakeRecord.claim_token, BakeRecord.status).where(
                    BakeRecord.id == claim.bake_id
                )
            ).first()

    def finish(
        self,
        claim: Claim,
        status: str,
        *,
        stats: dict | None = None,
        error_code: str | None = None,
        error_message: str | None = None,
        stage: str | None = None,
    ) -> bool:
        now = time.time()
        values: dict[str, Any] = {
            "status": status,
            "finished_at": now,
            "updated_at": now,
            "heartbeat_at": now,
            "error_code": error_code,
            "error_message": error_message,
            "stage": stage or status,
        }
        if status == BakeStatus.succeeded:
            values.update(progress=1.0, stats=stats)
        with self.session() as s:
            return _update_claimed(s, claim.bake_id, claim.token, values)

    def release(self, claim: Claim) -> bool:
        """Give a claimed bake back to the queue without using up an attempt (graceful shutdown)."""
        now = time.time()
        with self.session() as s:
            return _update_claimed(s, claim.bake_id, claim.token, {
                "status": BakeStatus.queued, "claim_token": None, "worker_id": None, "progress": 0.0,
                "stage": "requeued", "attempts": case((BakeRecord.attempts > 0, BakeRecord.attempts - 1), else_=0),
                "updated_at": now,
            })

    def heartbeat(self, worker_id: str, claim: Claim | None) -> None:
        now = time.time()
        with self.session() as s:
            s.execute(
                update(WorkerRecord)
                .where(WorkerRecord.id == worker_id)
                .values(heartbeat_at=now, job_id=claim.bake_id if claim else None)
            )
            if claim is not None:
                s.execute(
                    update(BakeRecord)
                    .where(
                        BakeRecord.id == claim.bake_id,
                        BakeRecord.claim_token == claim.token,
                        BakeRecord.status == BakeStatus.running,
                    )
                    .values(heartbeat_at=now)
                )

    # ---- workers ----------------------------------------------------------------------------

    def register_worker(self, worker_id: str) -> None:
        now = time.time()
        pid = os.getpid()
        with self.session() as s:
            s.merge(
                WorkerRecord(
                    id=worker_id,
                    hostname=socket.gethostname(),
                    pid=pid,
                    proc_start=process_start_time(pid),
                    started_at=now,
                    heartbeat_at=now,
                    job_id=None,
                    stopped=False,
                )
            )

    def stop_worker(self, worker_id: str) -> None:
        with self.session() as s:
            s.execute(update(WorkerRecord).where(WorkerRecord.id == worker_id).values(stopped=True, job_id=None))

    def list_workers(self, include_stopped: bool = False) -> list[WorkerRecord]:
        with self.session() as s:
            q = select(WorkerRecord).order_by(WorkerRecord.started_at)
            if not include_stopped:
                q = q.where(WorkerRecord.stopped.is_(False))
            return list(s.scalars(q).all())

    def prune_workers(self, older_than_s: float) -> None:
        """Forget stopped or long-silent workers (keeps the table small across restarts)."""
        cutoff = time.time() - older_than_s
        with self.session() as s:
            for w in s.scalars(select(WorkerRecord).where(WorkerRecord.heartbeat_at < cutoff)).all():
                if w.stopped or w.heartbeat_at < cutoff:
                    s.delete(w)

    def worker_alive(self, worker: WorkerRecord | None, timeout_s: float, now: float | None = None) -> bool:
        if worker is None or worker.stopped:
            return False
        now = time.time() if now is None else now
        if now - worker.heartbeat_at > timeout_s:
            return False
        if worker.hostname == socket.gethostname():
            return process_alive(worker.pid, worker.proc_start)
        return True

    def requeue_orphans(
        self, timeout_s: float, max_attempts: int, on_requeue: Callable[[str, str], None] | None = None
    ) -> int:
        """Queue again (or fail, after `max_attempts` claims) every running bake whose worker is gone."""
        now = time.time()
        changed = 0
        with self.session() as s:
            running = s.scalars(select(BakeRecord).where(BakeRecord.status == BakeStatus.running)).all()
            workers = {w.id: w for w in s.scalars(select(WorkerRecord)).all()}
            host = socket.gethostname()
            for bake in running:
                worker = workers.get(bake.worker_id or "")
                if worker is None or worker.stopped:
                    dead, limit = True, timeout_s
                elif worker.hostname == host:
                    # its process is visible: trust it over a late heartbeat (a long GL call may hold the
                    # GIL), up to ALIVE_GRACE timeouts; a process that is gone is dead at once
                    dead = not process_alive(worker.pid, worker.proc_start)
                    limit = timeout_s * ALIVE_GRACE
                else:
                    dead, limit = now - worker.heartbeat_at > timeout_s, timeout_s
                stale = bake.heartbeat_at is None or now - bake.heartbeat_at > limit
                if not (dead or stale):
                    continue
                values: dict[str, Any]
                if bake.cancel_requested:
                    values = {
                        "status": BakeStatus.canceled,
                        "finished_at": now,
                        "stage": "canceled",
                        "error_code": "canceled",
                        "error_message": "canceled while its worker was lost",
                    }
                elif bake.attempts >= max_attempts:
                    values = {
                        "status": BakeStatus.failed,
                        "finished_at": now,
                        "stage": "failed",
                        "error_code": "worker_lost",
                        "error_message": f"the worker running this bake died {bake.attempts} times "
                        f"(max_attempts {max_attempts}); giving up",
                    }
                else:
                    values = {"status": BakeStatus.queued, "stage": "requeued", "progress": 0.0}
                values.update(claim_token=None, worker_id=None, updated_at=now)
                if _update_claimed(s, bake.id, bake.claim_token, values):
                    changed += 1
                    if on_requeue is not None:
                        on_requeue(bake.id, values["status"])
        return changed


def _update_claimed(s: Session, bake_id: str, token: str | None, values: dict[str, Any]) -> bool:
    """UPDATE bake `bake_id` with `values` only while it runs under claim `token`; whether it did."""
    res = s.execute(
        update(BakeRecord)
        .where(
            BakeRecord.id == bake_id,
            BakeRecord.claim_token == token,
            BakeRecord.status == BakeStatus.running,
        )
        .values(**values)
    )
    return bool(rows_changed(res))
