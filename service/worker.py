"""The bake worker: a process of its own that owns the GL work, and the pool that supervises it.

Design note. The API process never renders: it writes job records (service.store) and a `WorkerPool`
thread keeps `settings.workers` worker processes alive (multiprocessing "spawn": a fresh interpreter,
so the GL context is created after any fork, on the worker's main thread, and kept for its life).

A worker loops: requeue bakes whose worker died, claim the oldest queued bake, load its scene, run
the renderer with a progress callback (writes progress + stage, throttled) and a cancel check
(read from the job record, throttled), write outputs into `bakes/.tmp/<id>-<token>/` and rename that
folder to `bakes/<id>/` before marking the bake succeeded. A heartbeat thread stamps the worker and
its bake every `heartbeat_interval_s`. A worker is killed with its parent (PR_SET_PDEATHSIG), so a
`kill -9` of the service leaves no orphan rendering; the restarted service sees the dead worker's
bake (its process is gone) and queues it again.

A worker process makes one GL context at its first bake (when the bake function takes `gpu=`) and
keeps it for its life; each bake runs inside the context's `scope()`, which releases what the bake
made. In the distributed mode (service.celery_tasks) the same `Worker` runs one bake per Celery task
(`run_bake_id`), and its heartbeat thread also sweeps dead workers' bakes back into the queue and
sends their tasks again (`redispatch`). Outputs go to the shared storage (service.storage).
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib
import inspect
import json
import logging
import math
import multiprocessing
import os
import shutil
import signal
import socket
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

from service.models import BakeStatus
from service.queue import Claim
from service.settings import Settings
from service.storage import LocalStorage
from service.store import JobStore

log = logging.getLogger("probebake.worker")


def resolve_callable(dotted: str) -> Callable[..., Any]:
    """'package.module:function' (or 'package.module.function') -> the function."""
    module_name, _, attr = dotted.partition(":") if ":" in dotted else dotted.rpartition(".")
    module = importlib.import_module(module_name)
    return getattr(module, attr)


def renderer_version(settings: Settings) -> str:
    """RENDERER_VERSION of the module holding the bake function (part of every cache key)."""
    module_name = (
        settings.bake_callable.partition(":")[0]
        if ":" in settings.bake_callable
        else settings.bake_callable.rpartition(".")[0]
    )
    try:
        module = importlib.import_module(module_name)
    except Exception:  # renderer not importable: bakes will fail with a clear error
        return "unavailable"
    return str(getattr(module, "RENDERER_VERSION", "unversioned"))


def json_safe(value: Any) -> Any:
    """A copy of `value` that json.dumps accepts without NaN/Inf (numpy scalars and arrays included)."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist"):
        return json_safe(value.tolist())
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    return str(value)


def release_free_memory() -> None:
    """Collect garbage and hand freed heap pages back to the OS (glibc keeps them otherwise:
    a worker stayed ~3 GB after a large bake), so a worker returns to its baseline between bakes."""
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class _Stop(Exception):
    """Raised inside the bake when it must stop (canceled, claim lost, worker stopping)."""


class Worker:
    """One worker: claims bakes from the store and runs them, one at a time."""

    def __init__(self, settings: Settings, worker_id: str | None = None, store: JobStore | None = None):
        self.settings = settings
        self.id = worker_id or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.store = store or JobStore(settings.job_database_url)
        self.storage = LocalStorage(settings.storage_path)
        self.data_dir = settings.data_dir
        self.stopping = threading.Event()
        self.claim: Claim | None = None
        self._heartbeat_thread: threading.Thread | None = None
        self._parent_pid: int | None = None
        self._gpu: Any = None  # renderer.gpu.GpuContext, made at the first bake that takes one, kept
        # distributed mode: send a bake's task again (after this worker requeued or released it)
        self.redispatch: Callable[[str], None] | None = None
        self._last_sweep = 0.0

    # ---- lifecycle --------------------------------------------------------------------------

    def start_heartbeat(self) -> None:
        self.store.register_worker(self.id)
        self._heartbeat_thread = threading.Thread(target=self._heartbeat_loop, name="heartbeat", daemon=True)
        self._heartbeat_thread.start()

    def _heartbeat_loop(self) -> None:
        while not self.stopping.wait(self.settings.heartbeat_interval_s):
            if self._parent_pid is not None and os.getppid() != self._parent_pid:
                log.warning("worker %s: the service is gone; stopping", self.id)
                self.stopping.set()
                break
            try:
                self.store.heartbeat(self.id, self.claim)
            except Exception:  # a locked database must not kill the heartbeat
                log.exception("heartbeat failed")
            sweep_due = time.monotonic() - self._last_sweep > self.settings.heartbeat_timeout_s / 4
            if self.redispatch is not None and sweep_due:
                self._last_sweep = time.monotonic()
                try:
                    self.sweep()
                except Exception:
                    log.exception("orphan sweep failed")

    def sweep(self) -> int:
        """Requeue the bakes of dead workers (and, distributed, send their tasks again)."""
        def requeued(bake_id: str, status: str) -> None:
            if status == BakeStatus.queued and self.redispatch is not None:
                self.redispatch(bake_id)

        return self.store.requeue_orphans(self.settings.heartbeat_timeout_s, self.settings.max_attempts, requeued)

    def sweep_stale_outputs(self) -> int:
        """Remove `bakes/.tmp/<id>-<token>` folders left by a killed worker whose bake is not
        running now (a running one belongs to a live worker). Returns how many were removed."""
        tmp_root = self.storage.root / "bakes" / ".tmp"
        removed = 0
        for leftover in tmp_root.glob("*-*") if tmp_root.is_dir() else ():
            rec = self.store.get_bake(leftover.name.partition("-")[0])
            if rec is None or rec.status != BakeStatus.running:
                shutil.rmtree(leftover, ignore_errors=True)
                removed += 1
        return removed

    def run_forever(self) -> None:
        try:
            self.sweep_stale_outputs()
        except Exception:
            log.exception("could not sweep stale bake folders")
        log.info("worker %s started (pid %d)", self.id, os.getpid())
        backoff = 0.0
        try:
            while not self.stopping.is_set():
                try:
                    if self._heartbeat_thread is None:
                        self.start_heartbeat()
                    worked = self.run_once()
                    backoff = 0.0
                except Exception as exc:
                    # a database that stopped answering (damaged, unreachable): one line, then wait
                    # longer each time (up to 30 s) rather than spin and log a traceback twice a second
                    problem = self.store.health_problem()
                    if problem is None:
                        log.exception("worker loop error")
                    elif backoff == 0.0:
                        log.error("worker %s: %s (%s); waiting for it", self.id, problem, type(exc).__name__)
                    backoff = min(30.0, max(1.0, 2 * backoff))
                    self.stopping.wait(backoff)
                    continue
                if not worked:
                    self.stopping.wait(self.settings.poll_interval_s)
        finally:
            try:
                self.store.stop_worker(self.id)
            except Exception:
                log.error("worker %s: could not record its stop (the database does not answer)", self.id)
            self.drop_gpu_context()
            log.info("worker %s stopped", self.id)

    def run_once(self) -> bool:
        """Requeue orphans, then claim and run one bake. False when there was nothing to do."""
        self.sweep()
        claim = self.store.claim_next(self.id)
        if claim is None:
            return False
        self.run_claim(claim)
        return True

    def run_bake_id(self, bake_id: str) -> bool:
        """Distributed mode (one Celery task per bake): claim this bake and run it. False when it is
        not queued (finished, canceled, or running on a live worker): a duplicate task does nothing."""
        self.sweep()
        claim = self.store.claim_bake(bake_id, self.id)
        if claim is None:
            return False
        self.run_claim(claim)
        return True

    # ---- one bake -----------------------------------------------------------------------------

    def run_claim(self, claim: Claim) -> None:
        self.claim = claim
        out_tmp = self.storage.new_bake_staging(claim.bake_id, claim.token)
        stop_reason: list[str] = []
        try:
            stats = self._bake(claim, out_tmp, stop_reason)
            if not self.store.still_claimed(claim):
                log.warning("bake %s: claim lost before it could be stored", claim.bake_id)
                return
            output_id = claim.output_id or claim.bake_id
            if not self.storage.publish_bake(out_tmp, output_id):
                log.info("bake %s: outputs already published by an earlier attempt; kept", claim.bake_id)
            final = self.storage.bake_dir(output_id)
            if (final / "stats.json").is_file():
                stats = json.loads((final / "stats.json").read_text())
            self.store.finish(claim, BakeStatus.succeeded, stats=json_safe(stats or {}), stage="done")
            log.info("bake %s succeeded", claim.bake_id)
        except BaseException as exc:  # noqa: BLE001 - every outcome must be recorded
            self._record_failure(claim, exc, stop_reason)
            if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                raise
        finally:
            shutil.rmtree(out_tmp, ignore_errors=True)
            self.claim = None
            release_free_memory()

    def _bake(self, claim: Claim, out_dir: Path, stop_reason: list[str]) -> dict[str, Any]:
        scene_rec = self.store.get_scene(claim.scene_id)
        if scene_rec is None:
            raise _Failure("scene_missing", f"scene {claim.scene_id} is no longer stored")
        scene_path = self.storage.scene_file(claim.scene_id, scene_rec.entry)
        if not scene_path.exists():
            raise _Failure("scene_missing", f"the files of scene {claim.scene_id} are missing from the data dir")

        progress_cb, should_cancel = self._callbacks(claim, stop_reason)
        progress_cb(0.0, "loading scene")
        try:
            load_scene = resolve_callable(self.settings.scene_loader)
            bake = resolve_callable(self.settings.bake_callable)
        except Exception as exc:
            raise _Failure(
                "renderer_unavailable", f"the renderer cannot be imported: {type(exc).__name__}: {exc}"
            ) from None
        scene = load_scene(scene_path)
        if should_cancel():
            raise _Stop()
        request = claim.request
        if request.get("relight_of"):   # reuse an earlier bake's geometry-only state (renderer/relight.py)
            from renderer.relight import relight_bake

            bake = partial(_relight, relight_bake, self.storage.bake_dir(str(request["relight_of"])))
        extra: dict[str, Any] = {}
        if _takes_keyword(bake, "max_memory_bytes"):  # the renderer's own check (test fakes lack it)
            extra["max_memory_bytes"] = self.settings.max_bake_memory
        scope: Any = contextlib.nullcontext()
        if _takes_keyword(bake, "gpu"):
            extra["gpu"] = self._gpu_context()
            scope = extra["gpu"].scope()  # previews included: every object the bake made is released
        with scope:
            stats = bake(
                scene,
                request["volumes"],
                out_dir,
                preset=request.get("preset", "default"),
                settings=request.get("settings") or None,
                cameras=request.get("cameras") or None,
                progress=progress_cb,
                should_cancel=should_cancel,
                **extra,
            )
        if should_cancel():
            raise _Stop()
        return stats if isinstance(stats, dict) else {}

    def _gpu_context(self) -> Any:
        """This worker's one GL context, made on the thread that bakes, kept for the worker's life."""
        if self._gpu is None:
            from renderer.gpu import GpuContext

            self._gpu = GpuContext()
            log.info("worker %s: GL context %s", self.id, self._gpu.renderer)
        return self._gpu

    def drop_gpu_context(self) -> None:
        """Release the GL context (after a bake failed unexpectedly, or when the worker stops)."""
        if self._gpu is not None:
            try:
                self._gpu.release()
            except Exception:
                log.exception("releasing the GL context failed")
            self._gpu = None

    def _callbacks(self, claim: Claim, stop_reason: list[str]):
        interval = self.settings.progress_interval_s
        state: dict[str, Any] = {"last_write": 0.0, "stage": None, "last_check": 0.0, "stop": False}

        def progress(fraction: float, stage: str | None = None) -> None:
            now = time.monotonic()
            try:
                fraction = float(fraction)
            except (TypeError, ValueError):
                fraction = 0.0
            if not math.isfinite(fraction):
                fraction = 0.0
            if stage == state["stage"] and now - state["last_write"] < interval and fraction < 1.0:
                return
            state["last_write"], state["stage"] = now, stage
            try:
                if not self.store.report_progress(claim, fraction, None if stage is None else str(stage)[:200]):
                    state["stop"] = True
                    stop_reason.append("lost")
            except Exception:
                log.exception("progress write failed")

        def should_cancel() -> bool:
            if state["stop"]:
                return True
            if self.stopping.is_set():
                state["stop"] = True
                stop_reason.append("stopping")
                return True
            now = time.monotonic()
            if now - state["last_check"] < min(interval, 0.25):
                return False
            state["last_check"] = now
            try:
                if self.store.should_stop(claim):
                    state["stop"] = True
                    stop_reason.append("canceled")
            except Exception:
                log.exception("cancel check failed")
            return bool(state["stop"])

        return progress, should_cancel

    def _record_failure(self, claim: Claim, exc: BaseException, stop_reason: list[str]) -> None:
        canceled_by_renderer = getattr(exc, "code", None) == "canceled"
        if isinstance(exc, _Stop) or canceled_by_renderer or stop_reason:
            if "stopping" in stop_reason or (self.stopping.is_set() and not stop_reason):
                self._release(claim)
                return
            if "lost" in stop_reason or not self.store.still_claimed(claim):
                log.warning("bake %s: claim lost; leaving it to its new owner", claim.bake_id)
                return
            if canceled_by_renderer or isinstance(exc, _Stop) or "canceled" in stop_reason:
                self.store.finish(
                    claim,
                    BakeStatus.canceled,
                    error_code="canceled",
                    error_message="canceled by request",
                    stage="canceled",
                )
                log.info("bake %s canceled", claim.bake_id)
                return
        code, message = failure_code(exc)
        if code == "bake_error":
            log.error("bake %s failed:\n%s", claim.bake_id, "".join(traceback.format_exception(exc)))
            self.drop_gpu_context()  # the context may be in a bad state: the next bake makes a new one
        self.store.finish(claim, BakeStatus.failed, error_code=code, error_message=message or code, stage="failed")
        log.info("bake %s failed: %s: %s", claim.bake_id, code, message)

    def _release(self, claim: Claim) -> None:
        """Give a bake back to the queue without using up an attempt (graceful shutdown)."""
        if self.store.release(claim) and self.redispatch is not None:
            self.redispatch(claim.bake_id)
        log.info("bake %s released back to the queue", claim.bake_id)


def _relight(relight_bake, earlier_dir: Path, scene, volumes, out_dir, preset="default", settings=None,
             cameras=None, progress=None, should_cancel=None):
    """The bake callable's signature over renderer.relight.relight_bake (volumes, preset and the
    geometric settings come from the earlier bake's manifest)."""
    if not (earlier_dir / "manifest.json").is_file():
        raise _Failure("relight_source_missing", "the earlier bake's outputs are no longer stored: bake again")
    return relight_bake(scene, earlier_dir, out_dir, cameras=cameras, settings=settings, progress=progress,
                        should_cancel=should_cancel)


class _Failure(Exception):
    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


# renderer errors carry a `code` (SceneError: scene_invalid, TooManyTriangles: too_many_triangles,
# EnvironmentImageError: environment_invalid, VolumeError: volume_invalid or too_many_probes,
# BakeCanceled: canceled); the service reports those codes as they are
_CODED = ("scene_invalid", "too_many_triangles", "volume_invalid", "too_many_probes", "settings_invalid",
          "bake_invalid", "environment_invalid", "bake_memory")


def failure_code(exc: BaseException) -> tuple[str, str]:
    """(error code, message) of a failed bake, from the exception's own code where it has one."""
    if isinstance(exc, _Failure):
        return exc.code, exc.message
    code = getattr(exc, "code", None)
    if isinstance(code, str) and code in _CODED:
        return code, str(exc)
    if isinstance(exc, ImportError):
        return "renderer_unavailable", f"the renderer is incomplete in this build: {exc}"
    if isinstance(exc, MemoryError):
        return "out_of_memory", "the bake ran out of memory; use fewer probes or a smaller preset"
    if isinstance(exc, ValueError):
        return "bake_invalid", f"{exc}"
    return "bake_error", f"{type(exc).__name__}: {exc}"


def _takes_keyword(func: Callable[..., Any], name: str) -> bool:
    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


# ---- the worker process ------------------------------------------------------------------------------


def _die_with_parent(parent_pid: int) -> None:
    """Linux: SIGKILL this process when the thread that spawned it ends (the service died)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def worker_process_main(settings_data: dict[str, Any], worker_id: str, parent_pid: int) -> None:
    """Entry point of a spawned worker process."""
    _die_with_parent(parent_pid)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = Settings.model_validate(settings_data)
    worker = Worker(settings, worker_id)
    worker._parent_pid = parent_pid

    def _terminate(_signum, _frame) -> None:
        worker.stopping.set()

    signal.signal(signal.SIGTERM, _terminate)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the service stops us
    worker.run_forever()


class WorkerPool:
    """Keeps `settings.workers` worker processes running; respawns dead ones; requeues their bakes."""

    def __init__(self, settings: Settings, store: JobStore):
        self.settings = settings
        self.store = store
        self.ctx = multiprocessing.get_context("spawn")
        self.slots: list[dict[str, Any]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._started = threading.Event()
        self._grace_s = 10.0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._supervise, name="worker-pool", daemon=True)
        self._thread.start()
        self._started.wait(30)

    def _spawn(self, index: int) -> None:
        worker_id = f"{socket.gethostname()}-w{index}-{uuid.uuid4().hex[:8]}"
        proc = self.ctx.Process(
            target=worker_process_main,
            name=f"probebake-worker-{index}",
            args=(self.settings.model_dump(mode="json"), worker_id, os.getpid()),
            daemon=False,
        )
        proc.start()
        slot = {"index": index, "id": worker_id, "proc": proc, "started": time.time(), "restarts": 0}
        if index < len(self.slots):
            slot["restarts"] = self.slots[index]["restarts"] + 1
            self.slots[index] = slot
        else:
            self.slots.append(slot)
        log.info("started worker %s (pid %s)", worker_id, proc.pid)

    def _supervise(self) -> None:
        # Spawned from this long-lived thread: PR_SET_PDEATHSIG ties the workers to it, so this
        # thread also stops them (gracefully) before it ends.
        try:
            for i in range(self.settings.workers):
                self._spawn(i)
        finally:
            self._started.set()
        while not self._stop.wait(self.settings.heartbeat_interval_s):
            try:
                for slot in list(self.slots):
                    proc = slot["proc"]
                    if proc.is_alive():
                        continue
                    log.error("worker %s exited with code %s; restarting it", slot["id"], proc.exitcode)
                    proc.join(0)
                    self.store.stop_worker(slot["id"])
                    # a worker that dies at once every time must not spin
                    if time.time() - slot["started"] < 5 and slot["restarts"] >= 3:
                        if self._stop.wait(min(60.0, 2.0 ** slot["restarts"])):
                            break
                    self._spawn(slot["index"])
                self.store.requeue_orphans(self.settings.heartbeat_timeout_s, self.settings.max_attempts)
            except Exception:
                log.exception("worker supervision failed")
        self._stop_workers(self._grace_s)

    def _stop_workers(self, grace_s: float) -> None:
        for slot in self.slots:
            if slot["proc"].is_alive():
                slot["proc"].terminate()  # SIGTERM: the worker gives its bake back at the next batch
        deadline = time.monotonic() + grace_s
        for slot in self.slots:
            proc = slot["proc"]
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join(2)
            try:
                self.store.stop_worker(slot["id"])
            except Exception:
                log.exception("could not mark worker %s stopped", slot["id"])

    def stop(self, grace_s: float = 10.0) -> None:
        self._grace_s = grace_s
        self._stop.set()
        if self._thread is not None:
            self._thread.join(grace_s + 5)

    def processes_alive(self) -> dict[str, bool]:
        return {slot["id"]: slot["proc"].is_alive() for slot in self.slots}
