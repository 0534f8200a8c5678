"""The service under load on loopback: Server-Sent Event clients and status pollers, and what
they do to `/healthz` latency.

Starts `probebake serve` (one worker running the test suite's fake bake, slow enough that bakes
stay running), uploads a scene, queues a few bakes, then for `--seconds`: `--sse` clients follow
the bakes' `/events`, `--pollers` clients loop on `GET /v1/bakes/{id}` every `--poll-interval` s, and one probe times
`GET /healthz` every 50 ms. The same probe runs first without load (baseline). Writes
bench/results/load.json: p50 / p99 / max of /healthz with and without load, requests served,
errors. The issue's figure before any fix: p99 978 ms with 100 SSE clients + 50 pollers.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
SOURCE = provenance()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _quantiles(samples: list[float]) -> dict:
    if not samples:
        return {"count": 0}
    ordered = sorted(samples)
    return {"count": len(ordered), "p50_ms": round(1e3 * statistics.median(ordered), 2),
            "p99_ms": round(1e3 * ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))], 2),
            "max_ms": round(1e3 * ordered[-1], 2)}


async def _probe(client, stop: asyncio.Event, out: list[float], errors: list[str]) -> None:
    while not stop.is_set():
        t0 = time.perf_counter()
        try:
            r = await client.get("/healthz")
            if r.status_code != 200:
                errors.append(f"healthz {r.status_code}")
            out.append(time.perf_counter() - t0)
        except Exception as exc:  # noqa: BLE001 - counted, the run goes on
            errors.append(f"healthz {type(exc).__name__}")
        await asyncio.sleep(0.05)


async def _sse(client, bake_id: str, stop: asyncio.Event, counts: dict, errors: list[str]) -> None:
    while not stop.is_set():
        try:
            async with client.stream("GET", f"/v1/bakes/{bake_id}/events") as r:
                if r.status_code != 200:
                    errors.append(f"sse {r.status_code}")
                    return
                async for line in r.aiter_lines():
                    if line.startswith("event:"):
                        counts["sse_events"] += 1
                    if stop.is_set():
                        return
        except Exception as exc:  # noqa: BLE001
            if not stop.is_set():
                errors.append(f"sse {type(exc).__name__}")
            return


async def _poller(client, bake_id: str, stop: asyncio.Event, counts: dict, errors: list[str],
                  interval: float) -> None:
    while not stop.is_set():
        try:
            r = await client.get(f"/v1/bakes/{bake_id}")
            counts["polls"] += 1
            if r.status_code != 200:
                errors.append(f"poll {r.status_code}")
        except Exception as exc:  # noqa: BLE001
            errors.append(f"poll {type(exc).__name__}")
        await asyncio.sleep(interval)


async def _run(base: str, bake_ids: list[str], sse: int, pollers: int, seconds: float, interval: float) -> dict:
    import httpx

    limits = httpx.Limits(max_connections=sse + pollers + 20, max_keepalive_connections=sse + pollers + 20)
    async with httpx.AsyncClient(base_url=base, timeout=30, limits=limits) as client:
        stop = asyncio.Event()
        baseline, base_errors = [], []
        probe = asyncio.create_task(_probe(client, stop, baseline, base_errors))
        await asyncio.sleep(min(5.0, seconds / 3))
        stop.set()
        await probe
        stop = asyncio.Event()
        counts = {"sse_events": 0, "polls": 0}
        errors: list[str] = []
        loaded: list[float] = []
        tasks = [asyncio.create_task(_sse(client, bake_ids[i % len(bake_ids)], stop, counts, errors))
                 for i in range(sse)]
        tasks += [asyncio.create_task(_poller(client, bake_ids[i % len(bake_ids)], stop, counts, errors, interval))
                  for i in range(pollers)]
        await asyncio.sleep(1.0)   # every client connected
        tasks.append(asyncio.create_task(_probe(client, stop, loaded, errors)))
        await asyncio.sleep(seconds)
        stop.set()
        await asyncio.wait(tasks, timeout=30)
        for t in tasks:
            t.cancel()
    return {"baseline": _quantiles(baseline), "loaded": _quantiles(loaded), **counts,
            "errors": len(errors) + len(base_errors), "error_kinds": sorted(set(errors + base_errors))[:10]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sse", type=int, default=100)
    parser.add_argument("--pollers", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--poll-interval", type=float, default=0.5, help="seconds between one poller's requests")
    args = parser.parse_args(argv)
    import httpx

    sys.path.insert(0, str(ROOT))
    from tests.test_service_support import FAKE_CALLABLE, room_glb

    port = _free_port()
    data = Path(tempfile.mkdtemp(prefix="probebake-load-"))
    env = {**os.environ, "PROBEBAKE_BAKE_CALLABLE": FAKE_CALLABLE, "PROBEBAKE_FAKE_STEPS": "100000",
           "PROBEBAKE_FAKE_STEP_S": "0.05", "PROBEBAKE_WORKERS": "1", "PYTHONPATH": str(ROOT)}
    server = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--data", str(data)],
                              cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{base}/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        else:
            raise SystemExit("the service did not become healthy within 60 s")
        sid = httpx.post(f"{base}/v1/scenes", content=room_glb(tag=0.07),
                         headers={"Content-Type": "model/gltf-binary"}, timeout=60).json()["id"]
        bake_ids = []
        for seed in range(4):
            body = {"scene_id": sid, "volumes": [{"min": [-0.8, 0.2, -0.8], "max": [0.8, 1.8, 0.8],
                                                  "resolution": [2, 2, 2]}],
                    "preset": "draft", "settings": {"seed": seed}}
            bake_ids.append(httpx.post(f"{base}/v1/bakes", json=body, timeout=30).json()["id"])
        result = asyncio.run(_run(base, bake_ids, args.sse, args.pollers, args.seconds, args.poll_interval))
        # the two loads apart, on the same server: which one costs /healthz its latency
        result["apart"] = [{"sse_clients": n_sse, "pollers": n_poll,
                            **asyncio.run(_run(base, bake_ids, n_sse, n_poll, args.seconds, args.poll_interval))}
                           for n_sse, n_poll in ((args.sse, 0), (0, args.pollers))]
        for bid in bake_ids:
            httpx.delete(f"{base}/v1/bakes/{bid}", timeout=30)
    finally:
        server.terminate()
        try:
            server.wait(30)
        except subprocess.TimeoutExpired:
            server.kill()
    data_out = {**SOURCE, "provenance": SOURCE, "sse_clients": args.sse, "pollers": args.pollers,
                "seconds": args.seconds, "poll_interval_s": args.poll_interval,
                "load_average_1min": round(os.getloadavg()[0], 2), **result}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "load.json").write_text(json.dumps(data_out, indent=1))
    print(format_table(data_out))
    return 0


def format_table(data: dict) -> str:
    b, lo = data["baseline"], data["loaded"]
    lines = ["| /healthz | requests | p50 ms | p99 ms | max ms |", "|---|---|---|---|---|",
             f"| idle | {b.get('count', 0)} | {b.get('p50_ms')} | {b.get('p99_ms')} | {b.get('max_ms')} |",
             f"| {data['sse_clients']} SSE clients + {data['pollers']} pollers (every "
             f"{data.get('poll_interval_s', 0.1):g} s) | {lo.get('count', 0)} | "
             f"{lo.get('p50_ms')} | {lo.get('p99_ms')} | {lo.get('max_ms')} |"]
    for row in data.get("apart", []):
        q = row["loaded"]
        lines.append(f"| {row['sse_clients']} SSE clients + {row['pollers']} pollers | {q.get('count', 0)} | "
                     f"{q.get('p50_ms')} | {q.get('p99_ms')} | {q.get('max_ms')} |")
    lines += ["",
             f"Over {data['seconds']:g} s: {data['sse_events']} SSE events and {data['polls']} status polls served, "
             f"{data['errors']} errors{' (' + ', '.join(data['error_kinds']) + ')' if data['errors'] else ''}; "
             f"the machine's 1-minute load average at the end: {data.get('load_average_1min')} "
             f"on {data.get('cpus')} CPUs."]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
