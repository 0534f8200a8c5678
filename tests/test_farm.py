"""The distributed mode against real servers: jobs in PostgreSQL (Alembic schema), bakes as Celery tasks
over Redis, `probebake worker` processes (Celery, solo pool), outputs on a storage shared by API and
workers. Skipped with the reason where the servers are absent; .ci/run makes such a skip a failure.

The fake renderer (tests/test_service_support.py) keeps these fast; bench/farm.py runs the real one
(20 bakes, two workers, kill -9 five times, outputs compared with an undisturbed run)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from service.app import create_app
from service.migrations import current_revision, head_revision, upgrade
from service.settings import Settings
from service.store import JobStore
from tests.farm_servers import farm_servers, postgres_database  # noqa: F401  (fixtures)
from tests.test_migrations import schema_diff
from tests.test_service_support import FAKE_CALLABLE, room_glb, wait_until

REPO = Path(__file__).resolve().parents[1]
GLB = {"Content-Type": "model/gltf-binary"}
VOLUME = {"name": "v", "min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [2, 2, 2]}
START_S = 90.0
FINISHED = ("succeeded", "failed", "canceled")


class Farm:
    """The API in this process (TestClient) and N `probebake worker` processes on one farm."""

    def __init__(self, servers, tmp_path: Path, step_s: float = 0.05, steps: int = 10):
        self.tmp = tmp_path
        self.settings = Settings(
            data=tmp_path / "api", storage_dir=tmp_path / "shared", database_url=servers.database_url,
            broker_url=servers.broker_url, redis_prefix=servers.redis_prefix, workers=0,
            bake_callable=FAKE_CALLABLE, heartbeat_interval_s=0.2, heartbeat_timeout_s=3.0,
        )
        self.env = {
            **os.environ, "PYTHONPATH": str(REPO), "PROBEBAKE_DATABASE_URL": servers.database_url,
            "PROBEBAKE_BROKER_URL": servers.broker_url, "PROBEBAKE_REDIS_PREFIX": servers.redis_prefix,
            "PROBEBAKE_STORAGE_DIR": str(tmp_path / "shared"), "PROBEBAKE_BAKE_CALLABLE": FAKE_CALLABLE,
            "PROBEBAKE_HEARTBEAT_INTERVAL_S": "0.2", "PROBEBAKE_HEARTBEAT_TIMEOUT_S": "3",
            "PROBEBAKE_FAKE_STEPS": str(steps), "PROBEBAKE_FAKE_STEP_S": str(step_s),
        }
        self.workers: list[subprocess.Popen] = []
        self.client: TestClient | None = None

    def start_api(self) -> TestClient:
        self.client = TestClient(create_app(self.settings))
        self.client.__enter__()
        return self.client

    def stop_api(self) -> None:
        if self.client is not None:
            self.client.__exit__(None, None, None)
            self.client = None

    def start_worker(self) -> subprocess.Popen:
        n = len(self.workers)
        log = open(self.tmp / f"worker{n}.log", "wb")  # noqa: SIM115
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "worker", "--data", str(self.tmp / f"w{n}")],
                                cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        log.close()
        self.workers.append(proc)
        return proc

    def logs(self) -> str:
        return "\n".join(p.read_text(errors="replace")[-3000:] for p in sorted(self.tmp.glob("worker*.log")))

    def live_worker_pids(self) -> set[int]:
        r = self.client.get("/healthz")
        return {w["pid"] for w in r.json()["workers"] if w["alive"]} if r.status_code == 200 else set()

    def bake(self, sid: str, **extra) -> str:
        r = self.client.post("/v1/bakes", json={"scene_id": sid, "volumes": [VOLUME], "preset": "draft", **extra})
        assert r.status_code == 202, r.text
        return r.json()["id"]

    def get(self, bid: str) -> dict:
        return self.client.get(f"/v1/bakes/{bid}").json()

    def finished(self, bid: str, timeout: float = START_S) -> dict:
        return wait_until(lambda: (b := self.get(bid))["status"] in FINISHED and b, f"bake {bid}", timeout)

    def close(self) -> None:
        for p in self.workers:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.workers:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self.stop_api()


@pytest.fixture
def farm(farm_servers, tmp_path):  # noqa: F811
    f = Farm(farm_servers, tmp_path)
    yield f
    f.close()


def test_postgres_schema_comes_from_alembic(postgres_database):  # noqa: F811
    engine = create_engine(postgres_database)
    upgrade(engine)
    assert current_revision(engine) == head_revision()
    assert schema_diff(engine) == []
    upgrade(engine)  # again: nothing to do
    # a database made before Alembic (tables, no alembic_version) is stamped and upgraded
    with engine.begin() as conn:
        conn.execute(text("DROP INDEX ix_bakes_queue_order"))
        conn.execute(text("DROP INDEX ix_bakes_owner_status"))
        conn.execute(text("DROP TABLE alembic_version"))
    upgrade(engine)
    assert current_revision(engine) == head_revision() and schema_diff(engine) == []
    engine.dispose()


def test_claims_are_exclusive_across_connections_on_postgres(postgres_database):  # noqa: F811
    """Four threads, each with its own engine, claim 40 queued bakes: each bake exactly once."""
    store = JobStore(postgres_database)
    store.migrate()
    with store.engine.begin() as conn:
        conn.execute(text("INSERT INTO scenes VALUES ('s', 'glb', 'x', 1, '{}', 0)"))
        for i in range(40):
            conn.execute(text(
                "INSERT INTO bakes (id, owner, scene_id, cache_key, request, status, progress, output_id, cached,"
                " cancel_requested, attempts, created_at, updated_at) VALUES (:id, '', 's', :id, '{}', 'queued', 0,"
                " :id, false, false, 0, :t, :t)"), {"id": f"b{i:03d}", "t": float(i)})
    claimed: list[str] = []
    lock = threading.Lock()

    def claimer(n: int) -> None:
        own = JobStore(postgres_database)
        while (claim := own.claim_next(f"w{n}")) is not None:
            with lock:
                claimed.append(claim.bake_id)
        own.dispose()

    threads = [threading.Thread(target=claimer, args=(n,)) for n in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(claimed) == [f"b{i:03d}" for i in range(40)]
    store.dispose()


def test_two_celery_workers_run_the_queue_once_and_survive_kill9(farm):
    client = farm.start_api()
    for _ in range(2):
        farm.start_worker()
    wait_until(lambda: len(farm.live_worker_pids()) == 2, "two workers to register", START_S)
    sid = client.post("/v1/scenes", content=room_glb(), headers=GLB).json()["id"]
    assert (farm.tmp / "shared" / "scenes" / sid).is_dir()  # the upload went to the shared storage
    ids = [farm.bake(sid, settings={"seed": i}) for i in range(6)]
    done = [farm.finished(b) for b in ids]
    assert [d["status"] for d in done] == ["succeeded"] * 6, farm.logs()
    assert all(d["attempts"] == 1 for d in done), done
    with JobStore(farm.settings.database_url).session() as s:
        workers_used = {r[0] for r in s.execute(text("SELECT worker_id FROM bakes"))}
    assert len(workers_used) == 2, "both workers took bakes"

    # kill -9 the worker running a slow bake: the other one runs it again, to the same outputs
    farm.env["PROBEBAKE_FAKE_STEP_S"] = "0.3"
    for p in farm.workers:
        p.send_signal(signal.SIGTERM)
        p.wait(30)
    farm.workers.clear()
    for _ in range(2):
        farm.start_worker()
    wait_until(lambda: len(farm.live_worker_pids()) == 2, "two new workers", START_S)
    victim_bake = farm.bake(sid, settings={"seed": 100})
    wait_until(lambda: farm.get(victim_bake)["progress"] > 0.1, "the slow bake to start", START_S)
    health = client.get("/healthz").json()
    (pid,) = [w["pid"] for w in health["workers"] if w["job"] == victim_bake]
    os.kill(pid, signal.SIGKILL)
    final = farm.finished(victim_bake, 120)
    assert final["status"] == "succeeded" and final["attempts"] == 2, (final, farm.logs())
    reference = farm.get(ids[0])
    shared = farm.tmp / "shared" / "bakes"
    for name in ("probes.bin", "manifest.json"):
        assert (shared / victim_bake / name).read_bytes() == (shared / reference["id"] / name).read_bytes()
    a, b = np.load(shared / victim_bake / "probes.npz"), np.load(shared / reference["id"] / "probes.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a.files)
    assert not list((shared / ".tmp").glob(f"{victim_bake}-*")), "the killed attempt's staging folder was left"


def test_cancel_revokes_a_queued_task_and_stops_a_running_bake(farm):
    farm.env["PROBEBAKE_FAKE_STEP_S"] = "0.5"
    client = farm.start_api()
    farm.start_worker()
    wait_until(lambda: len(farm.live_worker_pids()) == 1, "the worker", START_S)
    sid = client.post("/v1/scenes", content=room_glb(), headers=GLB).json()["id"]
    running = farm.bake(sid, settings={"seed": 1})
    queued = farm.bake(sid, settings={"seed": 2})
    wait_until(lambda: farm.get(running)["status"] == "running", "the first bake to run", START_S)
    r = client.delete(f"/v1/bakes/{queued}")
    assert r.status_code == 200 and r.json()["status"] == "canceled"
    r = client.delete(f"/v1/bakes/{running}")
    assert r.status_code == 202
    assert farm.finished(running, 30)["status"] == "canceled"
    time.sleep(1.0)  # the revoked task reached the worker: it never ran
    assert farm.get(queued)["attempts"] == 0 and farm.get(queued)["status"] == "canceled"


def test_an_api_restart_mid_run_loses_nothing(farm):
    client = farm.start_api()
    farm.start_worker()
    wait_until(lambda: len(farm.live_worker_pids()) == 1, "the worker", START_S)
    sid = client.post("/v1/scenes", content=room_glb(), headers=GLB).json()["id"]
    ids = [farm.bake(sid, settings={"seed": i}) for i in range(4)]
    farm.stop_api()
    time.sleep(0.5)
    farm.start_api()
    done = [farm.finished(b) for b in ids]
    assert [d["status"] for d in done] == ["succeeded"] * 4, farm.logs()
    assert all(d["attempts"] == 1 for d in done)
