"""The distributed mode on real servers: throughput with 1 vs 2 Celery workers, the queue's own overhead
per bake, and a run of 20 bakes with a worker killed (kill -9) 5 times and the API killed and restarted
once: bakes lost, bakes completed twice, outputs compared byte for byte with an undisturbed bake.
Writes bench/results/farm.json.

Every phase runs on its own PostgreSQL database, Redis key prefix and storage folder: `probebake serve`
(API, no local worker) and `probebake worker` processes (Celery, solo pool, one GL context each) as
separate processes, the real renderer, the Cornell-style room of tests/ with one 4x4x4 volume (draft),
each bake a different seed (so none is a cache hit). The reference is `renderer.bake.bake_scene` run in
this process, one fresh GL context per bake.

    python -m bench.farm [--bakes 20] [--kills 5] [--throughput-bakes 10]

Servers: PROBEBAKE_TEST_POSTGRES_URL (default postgresql://postgres@127.0.0.1:5432/postgres) and
PROBEBAKE_TEST_REDIS_URL (default redis://127.0.0.1:6379/0), as for tests/test_farm.py.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import httpx
import numpy as np

from bench.provenance import provenance

REPO = Path(__file__).resolve().parents[1]
RESULT = REPO / "bench" / "results" / "farm.json"
VOLUME = {"name": "room", "min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8], "resolution": [4, 4, 4]}
POSTGRES_ADMIN = os.environ.get("PROBEBAKE_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/postgres")
REDIS_URL = os.environ.get("PROBEBAKE_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
FINISHED = ("succeeded", "failed", "canceled")


def request_for(scene_id: str, seed: int) -> dict:
    return {"scene_id": scene_id, "volumes": [VOLUME], "preset": "draft", "settings": {"seed": seed}}


def output_digest(folder: Path) -> str:
    """SHA-256 over probes.bin and every array of probes.npz (the npz zip stores write times)."""
    h = hashlib.sha256((folder / "probes.bin").read_bytes())
    with np.load(folder / "probes.npz") as npz:
        for key in sorted(npz.files):
            h.update(key.encode())
            h.update(np.ascontiguousarray(npz[key]).tobytes())
    return h.hexdigest()


def reference_digests(scene_path: Path, seeds: list[int], out_root: Path) -> tuple[dict[int, str], list[float]]:
    from renderer.bake import bake_scene
    from renderer.scene import load_scene

    scene = load_scene(scene_path)
    digests, seconds = {}, []
    for seed in seeds:
        out = out_root / f"ref-{seed}"
        out.mkdir(parents=True)
        start = time.perf_counter()
        bake_scene(scene, [VOLUME], out, preset="draft", settings={"seed": seed})
        seconds.append(time.perf_counter() - start)
        digests[seed] = output_digest(out)
    return digests, seconds


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Farm:
    """One API process and N worker processes on a database, key prefix and storage of their own."""

    def __init__(self, root: Path, name: str):
        import psycopg

        self.root = root / name
        self.root.mkdir(parents=True)
        self.db = f"pbbench_{uuid.uuid4().hex[:10]}"
        self.admin = psycopg.connect(POSTGRES_ADMIN, connect_timeout=5, autocommit=True)
        self.admin.execute(f'CREATE DATABASE "{self.db}"')
        from sqlalchemy.engine import make_url

        self.database_url = make_url(POSTGRES_ADMIN).set(drivername="postgresql+psycopg", database=self.db) \
            .render_as_string(hide_password=False)
        self.prefix = f"pbbench-{uuid.uuid4().hex[:10]}"
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, "PYTHONPATH": str(REPO), "PROBEBAKE_DATABASE_URL": self.database_url,
                    "PROBEBAKE_BROKER_URL": REDIS_URL, "PROBEBAKE_REDIS_PREFIX": self.prefix,
                    "PROBEBAKE_STORAGE_DIR": str(self.root / "shared"), "PROBEBAKE_WORKERS": "0",
                    "PROBEBAKE_HEARTBEAT_INTERVAL_S": "0.5", "PROBEBAKE_HEARTBEAT_TIMEOUT_S": "5",
                    "PROBEBAKE_MAX_QUEUED_BAKES": "1000"}
        self.api: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []

    def _spawn(self, args: list[str], log_name: str) -> subprocess.Popen:
        log = open(self.root / log_name, "ab")  # noqa: SIM115
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", *args], cwd=REPO, env=self.env,
                                stdout=log, stderr=subprocess.STDOUT)
        log.close()
        return proc

    def start_api(self) -> None:
        self.api = self._spawn(["serve", "--port", str(self.port), "--data", str(self.root / "api"),
                                "--log-level", "warning"], "api.log")
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                httpx.get(f"{self.base}/openapi.json", timeout=2)
                return
            except httpx.HTTPError:
                time.sleep(0.2)
        raise RuntimeError("the API did not start: " + (self.root / "api.log").read_text()[-2000:])

    def start_worker(self) -> subprocess.Popen:
        n = len(self.workers)
        proc = self._spawn(["worker", "--data", str(self.root / f"w{n}")], f"worker{n}.log")
        self.workers.append(proc)
        return proc

    def live_workers(self) -> list[dict]:
        try:
            r = httpx.get(f"{self.base}/healthz", timeout=10)
        except httpx.HTTPError:
            return []
        return [w for w in r.json()["workers"] if w["alive"]] if r.status_code == 200 else []

    def wait_workers(self, n: int, timeout: float = 180) -> None:
        deadline = time.monotonic() + timeout
        while len(self.live_workers()) < n:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{n} workers did not register")
            time.sleep(0.2)

    def upload(self, glb: bytes) -> str:
        r = httpx.post(f"{self.base}/v1/scenes", content=glb, headers={"Content-Type": "model/gltf-binary"},
                       timeout=120)
        r.raise_for_status()
        return r.json()["id"]

    def submit(self, body: dict) -> str:
        r = httpx.post(f"{self.base}/v1/bakes", json=body, timeout=60)
        assert r.status_code == 202, r.text
        return r.json()["id"]

    def get(self, bid: str) -> dict | None:
        try:
            return httpx.get(f"{self.base}/v1/bakes/{bid}", timeout=10).json()
        except (httpx.HTTPError, ValueError):
            return None  # the API is restarting

    def wait_all(self, ids: list[str], timeout: float = 1800) -> dict[str, dict]:
        deadline = time.monotonic() + timeout
        done: dict[str, dict] = {}
        while len(done) < len(ids) and time.monotonic() < deadline:
            for bid in ids:
                if bid not in done and (b := self.get(bid)) and b.get("status") in FINISHED:
                    done[bid] = b
            time.sleep(0.2)
        return done

    def records(self) -> list[dict]:
        from sqlalchemy import create_engine, text

        engine = create_engine(self.database_url)
        with engine.connect() as conn:
            rows = [dict(r._mapping) for r in conn.execute(text(
                "SELECT id, status, attempts, worker_id, created_at, started_at, finished_at, stats FROM bakes"))]
        engine.dispose()
        return rows

    def succeeded_lines(self) -> dict[str, int]:
        """How often each bake was recorded as succeeded, from every worker's log."""
        counts: dict[str, int] = {}
        for log in self.root.glob("worker*.log"):
            for m in re.finditer(r"bake ([0-9a-f]{32}) succeeded", log.read_text(errors="replace")):
                counts[m.group(1)] = counts.get(m.group(1), 0) + 1
        return counts

    def close(self) -> None:
        for p in [*self.workers, self.api]:
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in [*self.workers, self.api]:
            if p is None:
                continue
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self.admin.execute(f'DROP DATABASE IF EXISTS "{self.db}" WITH (FORCE)')
        self.admin.close()
        import redis

        client = redis.Redis.from_url(REDIS_URL)
        keys = list(client.scan_iter(match=f"{self.prefix}*", count=1000))
        if keys:
            client.delete(*keys)
        client.close()


def throughput_run(root: Path, glb: bytes, workers: int, seeds: list[int], digests: dict[int, str]) -> dict:
    farm = Farm(root, f"throughput{workers}")
    try:
        farm.start_api()
        for _ in range(workers):
            farm.start_worker()
        farm.wait_workers(workers)
        sid = farm.upload(glb)
        ids = {farm.submit(request_for(sid, seed)): seed for seed in seeds}
        done = farm.wait_all(list(ids))
        rows = {r["id"]: r for r in farm.records()}
        ok = [bid for bid, b in done.items() if b["status"] == "succeeded"]
        first = min(rows[b]["created_at"] for b in ids)
        last = max(rows[b]["finished_at"] for b in ok)
        renderer_s = [float(rows[b]["stats"]["timings"]["total"]) for b in ok]
        in_worker_s = [rows[b]["finished_at"] - rows[b]["started_at"] for b in ok]
        identical = sum(output_digest(farm.root / "shared" / "bakes" / b) == digests[ids[b]] for b in ok)
        wall = last - first
        return {"workers": workers, "bakes": len(ids), "succeeded": len(ok), "wall_s": round(wall, 3),
                "bakes_per_min": round(60 * len(ok) / wall, 3), "mean_renderer_s": round(float(np.mean(renderer_s)), 4),
                "mean_claim_to_record_s": round(float(np.mean(in_worker_s)), 4),
                # per bake, what the farm adds to the renderer's own time: dispatch, claim, scene load,
                # publish, record, and the wait for the next task (one worker: wall / bakes - renderer)
                "overhead_per_bake_s": round(wall * workers / len(ok) - float(np.mean(renderer_s)), 4),
                "identical_to_reference": identical}
    finally:
        farm.close()


def null_run(root: Path, glb: bytes, bakes: int) -> dict:
    """The queue alone: bakes that do nothing (the fake renderer of tests/: one step, a few small files)
    through one worker, all queued before the worker starts. Per bake: the worker's whole cycle (fetch
    the task, sweep, claim, read the scene, publish, record, acknowledge) and, within it, the gap
    between one bake's recorded end and the next one's claim (the broker's part)."""
    from tests.test_service_support import FAKE_CALLABLE

    farm = Farm(root, "null")
    farm.env.update({"PROBEBAKE_BAKE_CALLABLE": FAKE_CALLABLE, "PROBEBAKE_FAKE_STEPS": "1",
                     "PROBEBAKE_FAKE_STEP_S": "0"})
    try:
        farm.start_api()
        sid = farm.upload(glb)
        ids = [farm.submit(request_for(sid, seed)) for seed in range(bakes)]
        farm.start_worker()
        done = farm.wait_all(ids)
        rows = sorted((r for r in farm.records() if done.get(r["id"], {}).get("status") == "succeeded"),
                      key=lambda r: r["started_at"])
        wall = rows[-1]["finished_at"] - rows[0]["started_at"]
        gaps = [b["started_at"] - a["finished_at"] for a, b in zip(rows, rows[1:], strict=False)]
        in_task = [r["finished_at"] - r["started_at"] for r in rows]
        return {"bakes": bakes, "succeeded": len(rows), "wall_s": round(wall, 3),
                "queue_overhead_per_bake_s": round(wall / max(1, len(rows) - 1) if len(rows) > 1 else wall, 4),
                "claim_to_record_s": round(float(np.mean(in_task)), 4),
                "end_to_next_claim_s": round(float(np.mean(gaps)), 4) if gaps else None}
    finally:
        farm.close()


def kill_run(root: Path, glb: bytes, seeds: list[int], digests: dict[int, str], kills: int) -> dict:
    farm = Farm(root, "kills")
    events: list[dict] = []
    try:
        farm.start_api()
        for _ in range(2):
            farm.start_worker()
        farm.wait_workers(2)
        sid = farm.upload(glb)
        ids = {farm.submit(request_for(sid, seed)): seed for seed in seeds}
        stop = threading.Event()
        api_restarted = threading.Event()

        def running_victim(spare: set[str]) -> tuple[int, str] | None:
            """(pid, bake id) of a worker process with a bake past 5% (from the database), not one of
            `spare` (a bake killed before: killing one bake MAX_ATTEMPTS times fails it, by design)."""
            from sqlalchemy import create_engine, text

            engine = create_engine(farm.database_url)
            with engine.connect() as conn:
                rows_ = conn.execute(text(
                    "SELECT w.pid, b.id FROM bakes b JOIN workers w ON w.id = b.worker_id "
                    "WHERE b.status = 'running' AND b.progress > 0.05 AND NOT w.stopped")).all()
            engine.dispose()
            return next(((int(p), str(b)) for p, b in rows_ if b not in spare), None)

        def killer() -> None:
            killed = 0
            pids = {p.pid for p in farm.workers}
            while killed < kills and not stop.is_set():
                victim = running_victim({e["bake"] for e in events if "bake" in e})
                if victim is None or victim[0] not in pids:
                    time.sleep(0.05)
                    continue
                os.kill(victim[0], signal.SIGKILL)
                pids.discard(victim[0])
                killed += 1
                events.append({"t": time.time(), "killed_worker_pid": victim[0], "bake": victim[1]})
                pids.add(farm.start_worker().pid)  # a replacement; the survivor and the sweep go on meanwhile
                if killed == 2 and not api_restarted.is_set():  # the API dies too, mid-run, and comes back
                    farm.api.kill()
                    farm.api.wait(10)
                    events.append({"t": time.time(), "api_killed": True})
                    farm.start_api()
                    api_restarted.set()
                time.sleep(1.0)

        thread = threading.Thread(target=killer, daemon=True)
        thread.start()
        done = farm.wait_all(list(ids))
        stop.set()
        thread.join(60)
        rows = {r["id"]: r for r in farm.records()}
        ok = [b for b in ids if done.get(b, {}).get("status") == "succeeded"]
        identical = sum(output_digest(farm.root / "shared" / "bakes" / b) == digests[ids[b]] for b in ok)
        completions = farm.succeeded_lines()
        attempts: dict[str, int] = {}
        for b in ids:
            key = str(rows[b]["attempts"])
            attempts[key] = attempts.get(key, 0) + 1
        leftovers = list((farm.root / "shared" / "bakes" / ".tmp").glob("*"))
        return {"bakes": len(ids), "worker_kills": sum("killed_worker_pid" in e for e in events),
                "api_restarts": sum("api_killed" in e for e in events), "succeeded": len(ok),
                "lost": len(ids) - len(ok), "completed_twice": sum(n > 1 for n in completions.values()),
                "identical_to_reference": identical, "attempts_histogram": attempts,
                "killed_bakes_attempts": [rows[e["bake"]]["attempts"] for e in events if "bake" in e],
                "staging_leftovers": len(leftovers), "events": events}
    finally:
        farm.close()


def format_table(data: dict) -> str:
    lines = ["| workers | bakes | wall s | bakes/min | renderer s/bake | farm overhead s/bake | identical outputs |",
             "|---|---|---|---|---|---|---|"]
    for r in data["throughput"]:
        lines.append(f"| {r['workers']} | {r['bakes']} | {r['wall_s']:.1f} | {r['bakes_per_min']:.1f} | "
                     f"{r['mean_renderer_s']:.2f} | {r['overhead_per_bake_s']:.2f} | "
                     f"{r['identical_to_reference']}/{r['succeeded']} |")
    k, q = data["kills"], data["queue_only"]
    gap = q["end_to_next_claim_s"]
    lines += ["", f"2 workers / 1 worker throughput: **{data['speedup_2_vs_1']:.2f}x** "
                  f"(load average {data['loadavg_start'][0]:.1f} at the start: the machine was shared). "
                  f"The queue alone (bakes that do nothing, one worker, {q['bakes']} queued): "
                  f"**{1000 * q['queue_overhead_per_bake_s']:.0f} ms** per bake, of which "
                  f"{1000 * q['claim_to_record_s']:.0f} ms from claim to recorded end (scene read, files, "
                  f"records) and {1000 * gap:.0f} ms from one bake's end to the next claim (broker).", "",
              "| bakes | worker kill -9 | API kill -9 + restart | succeeded | lost | completed twice | "
              "identical to undisturbed | attempts (bakes) |",
              "|---|---|---|---|---|---|---|---|",
              f"| {k['bakes']} | {k['worker_kills']} | {k['api_restarts']} | {k['succeeded']} | {k['lost']} | "
              f"{k['completed_twice']} | {k['identical_to_reference']}/{k['succeeded']} | "
              + ", ".join(f"{a}: {n}" for a, n in sorted(k["attempts_histogram"].items())) + " |"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bakes", type=int, default=20, help="bakes in the kill run")
    parser.add_argument("--kills", type=int, default=5, help="worker kill -9s in the kill run")
    parser.add_argument("--throughput-bakes", type=int, default=10, help="bakes in each throughput run")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(REPO))
    from tests.test_service_support import room_glb

    glb = room_glb()
    loadavg_start = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="pbfarm-") as tmp:
        root = Path(tmp)
        (root / "room.glb").write_bytes(glb)
        tseeds = list(range(args.throughput_bakes))
        kseeds = list(range(1000, 1000 + args.bakes))
        digests, ref_s = reference_digests(root / "room.glb", sorted(set(tseeds + kseeds)), root / "ref")
        print(f"reference: {len(digests)} bakes in process, mean {np.mean(ref_s):.2f} s", flush=True)
        runs = []
        for workers in (1, 2):
            runs.append(throughput_run(root, glb, workers, tseeds, digests))
            print(json.dumps(runs[-1]), flush=True)
        null = null_run(root, glb, args.bakes)
        print(json.dumps(null), flush=True)
        kills = kill_run(root, glb, kseeds, digests, args.kills)
        print(json.dumps({k: v for k, v in kills.items() if k != "events"}), flush=True)
    data = {**provenance(), "scene": "tests room_glb (14 triangles)", "volume": VOLUME, "preset": "draft",
            "reference_mean_s": round(float(np.mean(ref_s)), 4), "throughput": runs,
            "speedup_2_vs_1": round(runs[1]["bakes_per_min"] / runs[0]["bakes_per_min"], 3), "kills": kills,
            "queue_only": null,
            "loadavg_start": loadavg_start, "loadavg_end": os.getloadavg(),
            "servers": {"postgres": POSTGRES_ADMIN.rsplit("@", 1)[-1], "redis": REDIS_URL.rsplit("@", 1)[-1]}}
    RESULT.parent.mkdir(parents=True, exist_ok=True)
    RESULT.write_text(json.dumps(data, indent=2) + "\n")
    print(format_table(data))
    return 0


if __name__ == "__main__":
    sys.exit(main())
