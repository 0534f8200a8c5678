"""The service as users run it: a real `probebake serve` process on a free loopback port with its
own data dir and the real renderer; and the worker pool's supervision of real worker processes.

Every wait is bounded; no test asserts a time (durations are printed for the closing notes).
"""

from __future__ import annotations

import asyncio
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import zipfile
from functools import partial
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from bench.loadcheck import cache_hit_latency, poll_latency
from service.app import create_app
from service.settings import Settings
from tests.test_service_support import FAKE_CALLABLE, room_glb, wait_until

REPO = Path(__file__).resolve().parents[1]
START_TIMEOUT_S = 90.0
BAKE_TIMEOUT_S = 240.0
TINY_VOLUME = {"name": "tiny", "min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [2, 2, 2]}
# big enough that a kill -9 lands while it runs (a few seconds on llvmpipe), small enough for CI
SLOW_VOLUME = {"name": "slow", "min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [6, 6, 6]}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def probebake_command() -> list[str]:
    script = Path(sys.executable).parent / "probebake"
    if script.is_file():
        return [str(script)]
    found = shutil.which("probebake")
    return [found] if found else [sys.executable, "-m", "service.cli"]


class Server:
    """`probebake serve` in its own session (so that a test can kill exactly it, and clean up)."""

    def __init__(self, data_dir: Path, log_path: Path, env: dict[str, str] | None = None):
        self.data_dir = data_dir
        self.log_path = log_path
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, "PYTHONPATH": str(REPO), "PROBEBAKE_HEARTBEAT_INTERVAL_S": "0.5",
                    **(env or {})}
        self.proc: subprocess.Popen | None = None

    def start(self) -> Server:
        log = open(self.log_path, "ab")  # noqa: SIM115 - the child holds it
        self.proc = subprocess.Popen(
            probebake_command() + ["serve", "--host", "127.0.0.1", "--port", str(self.port),
                                   "--data", str(self.data_dir), "--log-level", "warning"],
            cwd=REPO, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"probebake serve exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if httpx.get(self.base + "/healthz", timeout=2).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise AssertionError(f"probebake serve not healthy after {START_TIMEOUT_S} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:] if self.log_path.exists() else ""

    def kill9(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        try:  # anything left in its session (a worker that outlived it would be a bug)
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


@pytest.fixture
def server_factory(tmp_path):
    servers: list[Server] = []

    def make(data_dir: Path | None = None, **env) -> Server:
        s = Server(data_dir or tmp_path / "data", tmp_path / f"server{len(servers)}.log", env)
        servers.append(s)
        return s.start()

    yield make
    for s in servers:
        s.stop()


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead too
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


# the shared poll, every 0.1 s (each try here is an HTTP request to another process, or a /proc read)
wait_for = partial(wait_until, interval=0.1)


def follow_events(base: str, bake_id: str, timeout: float = BAKE_TIMEOUT_S) -> list[tuple[str, dict]]:
    events: list[tuple[str, dict]] = []
    name, data = "message", ""
    with httpx.stream("GET", f"{base}/v1/bakes/{bake_id}/events",
                      timeout=httpx.Timeout(timeout, connect=10)) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("event:"):
                name = line[6:].strip()
            elif line.startswith("data:"):
                data += line[5:].strip()
            elif line == "":
                if data:
                    events.append((name, json.loads(data)))
                    if name == "end":
                        break
                name, data = "message", ""
    return events


def test_serve_upload_bake_follow_download_then_survive_kill9(server_factory, tmp_path):
    server = server_factory()
    base = server.base
    r = httpx.post(f"{base}/v1/scenes", content=room_glb(), headers={"Content-Type": "model/gltf-binary"}, timeout=60)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert r.json()["triangles"] == 14

    camera = {"eye": [0, 1, 0.8], "target": [0, 1, -1], "up": [0, 1, 0], "fov_y": 60}
    request = {"scene_id": sid, "volumes": [TINY_VOLUME], "preset": "draft", "cameras": [camera]}
    r = httpx.post(f"{base}/v1/bakes", json=request, timeout=30)
    assert r.status_code == 202, r.text
    bid = r.json()["id"]
    events = follow_events(base, bid)
    assert events[-1][0] == "end", events
    final = events[-1][1]
    assert final["status"] == "succeeded", (final, server.log())
    stages = [d["stage"] for n, d in events if n == "progress"]
    assert len(stages) >= 2, events
    assert final["stats"]["probe_states"]["valid"] + final["stats"]["probe_states"]["relocated"] > 0

    npz = httpx.get(f"{base}/v1/bakes/{bid}/probes.npz", timeout=30)
    assert npz.status_code == 200
    data = np.load(io.BytesIO(npz.content))
    assert int(data["volume_count"]) == 1
    assert data["v0_sh"].shape == (8, 9, 3) and np.isfinite(data["v0_sh"]).all()
    assert data["v0_state"].shape == (8,) and data["v0_resolution"].tolist() == [2, 2, 2]
    # the room is lit by its ceiling panel: every valid probe sees light
    assert (data["v0_sh"][:, 0, :] > 0).all()
    png = httpx.get(f"{base}/v1/bakes/{bid}/previews/0.png", timeout=30)
    assert png.status_code == 200 and png.content.startswith(b"\x89PNG")
    sample = httpx.post(f"{base}/v1/bakes/{bid}/sample", timeout=60,
                        json={"points": [[0, 0.05, 0], [0, 1, 0], [0.5, 1.5, -0.5]], "normals": [[0, 1, 0]] * 3})
    assert sample.status_code == 200, sample.text
    e = np.asarray(sample.json()["irradiance"])
    assert e.shape == (3, 3) and np.isfinite(e).all() and (e > 0).all()
    manifest = httpx.get(f"{base}/v1/bakes/{bid}/manifest.json", timeout=30).json()
    assert manifest
    assert httpx.get(f"{base}/v1/bakes/{bid}/probes.bin", timeout=30).content

    hit = httpx.post(f"{base}/v1/bakes", json=request, timeout=30)
    assert hit.status_code == 200 and hit.json()["cached"] is True and hit.json()["id"] == bid

    # a short bounded load run: 50 concurrent clients polling the status, 20 cache hits (printed, not asserted)
    polls = asyncio.run(poll_latency(base, f"/v1/bakes/{bid}", clients=50, requests_per_client=10, time_cap_s=60))
    hits = cache_hit_latency(base, request, n=20)
    print(f"\nstatus poll, 50 clients: {json.dumps(polls)}\ncache hit: {json.dumps(hits)}")
    assert polls["errors"] == 0 and polls["requests"] > 0
    assert hits["errors"] == 0

    # ---- kill -9 the service while a bake runs; the restarted service finishes it
    slow = {"scene_id": sid, "volumes": [SLOW_VOLUME], "preset": "default"}
    bid2 = httpx.post(f"{base}/v1/bakes", json=slow, timeout=30).json()["id"]

    def running_with_progress():
        b = httpx.get(f"{base}/v1/bakes/{bid2}", timeout=10).json()
        assert b["status"] in ("queued", "running"), b
        return b if b["status"] == "running" and b["progress"] > 0 else None

    wait_for(running_with_progress, "the slow bake to run", BAKE_TIMEOUT_S)
    worker_pids = [w["pid"] for w in httpx.get(f"{base}/healthz", timeout=10).json()["workers"]]
    server.kill9()
    # the worker dies with the service (no orphan keeps rendering)
    wait_for(lambda: not any(pid_alive(p) for p in worker_pids), "the old worker to die with its service", 20)
    assert not (server.data_dir / "bakes" / bid2).exists()

    server2 = server_factory(server.data_dir)
    base2 = server2.base
    assert httpx.get(f"{base2}/v1/bakes/{bid}", timeout=10).json()["status"] == "succeeded"  # nothing lost
    events = follow_events(base2, bid2)
    final = events[-1][1]
    assert final["status"] == "succeeded", (final, server2.log())
    assert final["attempts"] == 2
    data = np.load(io.BytesIO(httpx.get(f"{base2}/v1/bakes/{bid2}/probes.npz", timeout=30).content))
    assert data["v0_sh"].shape == (216, 9, 3)
    assert not list((server.data_dir / "bakes" / ".tmp").iterdir())


def test_serve_stays_healthy_on_malformed_uploads(server_factory):
    root = os.environ.get("PROBEBAKE_SCENES")
    if not root or not (Path(root) / "malformed").is_dir():
        pytest.skip("PROBEBAKE_SCENES is not set: the shared malformed scenes are not available")
    server = server_factory()
    for path in sorted((Path(root) / "malformed").rglob("*")):
        if path.suffix.lower() == ".glb":
            body, ctype = path.read_bytes(), "model/gltf-binary"
        elif path.suffix.lower() == ".gltf":
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w") as zf:
                zf.writestr(path.name, path.read_bytes())
                for sib in path.parent.iterdir():
                    if sib.is_file() and sib.suffix.lower() not in (".gltf", ".md", ".txt"):
                        zf.writestr(sib.name, sib.read_bytes())
            body, ctype = buf.getvalue(), "application/zip"
        else:
            continue
        r = httpx.post(f"{server.base}/v1/scenes", content=body, headers={"Content-Type": ctype}, timeout=60)
        assert r.status_code < 500, f"{path.name}: {r.status_code} {r.text}"
        if r.status_code >= 400:
            assert r.json()["detail"]["message"], path.name
    assert httpx.get(f"{server.base}/healthz", timeout=10).status_code == 200
    assert server.proc.poll() is None


def test_worker_pool_respawns_a_killed_worker_and_requeues_its_bake(tmp_path, monkeypatch):
    """Real worker processes (spawned by the pool) running the fake bake: kill the worker mid-bake;
    the pool starts a new one, the bake is queued again and succeeds on its second attempt."""
    monkeypatch.setenv("PROBEBAKE_FAKE_STEPS", "40")
    monkeypatch.setenv("PROBEBAKE_FAKE_STEP_S", "0.1")
    monkeypatch.setenv("PYTHONPATH", str(REPO))
    settings = Settings(data=tmp_path / "data", workers=1, bake_callable=FAKE_CALLABLE, heartbeat_interval_s=0.2,
                        poll_interval_s=0.05, progress_interval_s=0.0, max_attempts=3)
    with TestClient(create_app(settings)) as client:
        health = wait_for(lambda: client.get("/healthz").status_code == 200 and client.get("/healthz").json(),
                          "the worker process", START_TIMEOUT_S)
        old_pid = health["workers"][0]["pid"]
        sid = client.post("/v1/scenes", content=room_glb(), headers={"Content-Type": "model/gltf-binary"}).json()["id"]
        bid = client.post("/v1/bakes", json={"scene_id": sid, "volumes": [TINY_VOLUME]}).json()["id"]
        wait_for(lambda: client.get(f"/v1/bakes/{bid}").json()["progress"] > 0, "the bake to start", 60)
        os.kill(old_pid, signal.SIGKILL)

        def new_worker():
            r = client.get("/healthz")
            return r.status_code == 200 and r.json()["workers"][0]["pid"] != old_pid and r.json()

        new_pid = wait_for(new_worker, "a new worker process", START_TIMEOUT_S)["workers"][0]["pid"]
        final = wait_for(lambda: (b := client.get(f"/v1/bakes/{bid}").json())["status"] in
                         ("succeeded", "failed", "canceled") and b, "the requeued bake", BAKE_TIMEOUT_S)
        assert final["status"] == "succeeded", final
        assert final["attempts"] == 2
    # the lifespan's shutdown stopped the worker process
    assert not pid_alive(new_pid)


def test_a_graceful_stop_gives_the_running_bake_back(tmp_path, monkeypatch):
    """Stopping the service (lifespan shutdown: SIGTERM to the workers) puts a running bake back in the
    queue without using up an attempt; the next start finishes it."""
    monkeypatch.setenv("PROBEBAKE_FAKE_STEPS", "200")
    monkeypatch.setenv("PROBEBAKE_FAKE_STEP_S", "0.05")
    monkeypatch.setenv("PYTHONPATH", str(REPO))
    settings = Settings(data=tmp_path / "data", workers=1, bake_callable=FAKE_CALLABLE, heartbeat_interval_s=0.2,
                        poll_interval_s=0.05, progress_interval_s=0.0)
    with TestClient(create_app(settings)) as client:
        wait_for(lambda: client.get("/healthz").status_code == 200, "the worker process", START_TIMEOUT_S)
        sid = client.post("/v1/scenes", content=room_glb(), headers={"Content-Type": "model/gltf-binary"}).json()["id"]
        bid = client.post("/v1/bakes", json={"scene_id": sid, "volumes": [TINY_VOLUME]}).json()["id"]
        wait_for(lambda: client.get(f"/v1/bakes/{bid}").json()["progress"] > 0, "the bake to start", 60)
    with TestClient(create_app(settings.model_copy(update={"workers": 0}))) as client:
        body = client.get(f"/v1/bakes/{bid}").json()
        assert body["status"] == "queued" and body["attempts"] == 0 and body["stage"] == "requeued", body
    monkeypatch.setenv("PROBEBAKE_FAKE_STEP_S", "0")
    with TestClient(create_app(settings)) as client:
        final = wait_for(lambda: (b := client.get(f"/v1/bakes/{bid}").json())["status"] in
                         ("succeeded", "failed", "canceled") and b, "the bake after the restart", BAKE_TIMEOUT_S)
        assert final["status"] == "succeeded" and final["attempts"] == 1, final


def test_an_external_probebake_worker_runs_the_queue(tmp_path):
    """`probebake worker --data DIR` (no HTTP) claims the bakes of a service started with workers=0."""
    data = tmp_path / "data"
    settings = Settings(data=data, workers=0, bake_callable=FAKE_CALLABLE)
    env = {**os.environ, "PYTHONPATH": str(REPO), "PROBEBAKE_BAKE_CALLABLE": FAKE_CALLABLE,
           "PROBEBAKE_HEARTBEAT_INTERVAL_S": "0.2", "PROBEBAKE_POLL_INTERVAL_S": "0.05"}
    with TestClient(create_app(settings)) as client:
        sid = client.post("/v1/scenes", content=room_glb(), headers={"Content-Type": "model/gltf-binary"}).json()["id"]
        bid = client.post("/v1/bakes", json={"scene_id": sid, "volumes": [TINY_VOLUME]}).json()["id"]
        assert client.get("/healthz").status_code == 503
        log = open(tmp_path / "worker.log", "wb")  # noqa: SIM115
        proc = subprocess.Popen(probebake_command() + ["worker", "--data", str(data)], cwd=REPO, env=env,
                                stdout=log, stderr=subprocess.STDOUT)
        log.close()
        try:
            final = wait_for(lambda: (b := client.get(f"/v1/bakes/{bid}").json())["status"] in
                             ("succeeded", "failed", "canceled") and b, "the external worker", START_TIMEOUT_S)
            assert final["status"] == "succeeded", (final, (tmp_path / "worker.log").read_text())
            health = client.get("/healthz")
            assert health.status_code == 200 and health.json()["workers"][0]["pid"] == proc.pid
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
        assert proc.returncode == 0
        wait_for(lambda: client.get("/healthz").status_code == 503, "the stopped worker to drop out", 10)
