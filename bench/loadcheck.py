"""A short, bounded load run against a probebake service (loopback only): status-poll latency under
N concurrent clients, and the time of a cache-hit POST /v1/bakes.

    python -m bench.loadcheck --base http://127.0.0.1:8000 --bake BAKE_ID [--clients 50 --requests 20]

Prints one JSON object. The number of requests and the wall time are both capped.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import time
from typing import Any
from urllib.parse import urlparse

import httpx

LOOPBACK = ("127.0.0.1", "localhost", "::1", "[::1]")


def _check_loopback(base: str) -> None:
    host = urlparse(base).hostname or ""
    if host not in LOOPBACK:
        raise ValueError(f"load runs are for loopback only (got host {host!r})")


def _summary(latencies_s: list[float], errors: int, wall_s: float) -> dict[str, Any]:
    ms = sorted(1000 * x for x in latencies_s)
    if not ms:
        return {"requests": 0, "errors": errors, "wall_s": round(wall_s, 3)}

    def pct(p: float) -> float:
        return round(ms[min(len(ms) - 1, int(p / 100 * len(ms)))], 2)

    return {"requests": len(ms), "errors": errors, "wall_s": round(wall_s, 3),
            "rps": round(len(ms) / wall_s, 1) if wall_s > 0 else None,
            "p50_ms": pct(50), "p95_ms": pct(95), "p99_ms": pct(99), "max_ms": round(ms[-1], 2),
            "mean_ms": round(statistics.fmean(ms), 2)}


async def _raw_get_loop(host: str, port: int, request: bytes, count: int, deadline: float,
                        latencies: list[float]) -> int:
    """One keep-alive connection sending `count` GETs in a row; returns the number of non-200 answers.
    A minimal HTTP/1.1 client (Content-Length bodies only), so that the client's own CPU cost stays
    small next to the server's on a shared machine."""
    errors = 0
    reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), 10)
    try:
        for _ in range(count):
            if time.monotonic() > deadline:
                break
            t0 = time.perf_counter()
            writer.write(request)
            await writer.drain()
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10)
            lines = head.split(b"\r\n")
            length = 0
            for line in lines[1:]:
                if line.lower().startswith(b"content-length:"):
                    length = int(line.split(b":", 1)[1])
            await asyncio.wait_for(reader.readexactly(length), 10)
            latencies.append(time.perf_counter() - t0)
            errors += lines[0].split()[1] != b"200"
    finally:
        writer.close()
    return errors


async def poll_latency(base: str, path: str, clients: int = 50, requests_per_client: int = 20,
                       headers: dict[str, str] | None = None, time_cap_s: float = 60.0) -> dict[str, Any]:
    """`clients` concurrent keep-alive connections, each sending `requests_per_client` GETs of `path`."""
    _check_loopback(base)
    url = urlparse(base)
    host, port = url.hostname or "127.0.0.1", url.port or 80
    extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())
    request = f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\n{extra}\r\n".encode()
    latencies: list[float] = []
    deadline = time.monotonic() + time_cap_s
    t0 = time.perf_counter()
    results = await asyncio.gather(
        *(_raw_get_loop(host, port, request, requests_per_client, deadline, latencies) for _ in range(clients)),
        return_exceptions=True)
    wall = time.perf_counter() - t0
    errors = sum(r if isinstance(r, int) else requests_per_client for r in results)
    out = _summary(latencies, errors, wall)
    out.update(clients=clients, path=path)
    return out


def cache_hit_latency(base: str, request: dict[str, Any], n: int = 20,
                      headers: dict[str, str] | None = None) -> dict[str, Any]:
    """Time `n` identical POST /v1/bakes that must all be cache hits (one keep-alive connection)."""
    _check_loopback(base)
    latencies, errors = [], 0
    with httpx.Client(base_url=base, headers=headers, timeout=10.0) as client:
        t_all = time.perf_counter()
        for _ in range(n):
            t0 = time.perf_counter()
            r = client.post("/v1/bakes", json=request)
            latencies.append(time.perf_counter() - t0)
            errors += not (r.status_code == 200 and r.json().get("cached") is True)
        wall = time.perf_counter() - t_all
    return _summary(latencies, errors, wall)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", default="http://127.0.0.1:8000")
    parser.add_argument("--bake", required=True, help="id of a succeeded bake (polled, and re-requested)")
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--requests", type=int, default=20, help="per client")
    parser.add_argument("--key", default=None, help="API key, if the service needs one")
    args = parser.parse_args(argv)
    if not (1 <= args.clients <= 200 and 1 <= args.requests <= 200):
        parser.error("--clients and --requests must be within 1..200")
    headers = {"Authorization": f"Bearer {args.key}"} if args.key else None
    bake = httpx.get(f"{args.base}/v1/bakes/{args.bake}", headers=headers, timeout=10).json()
    request = {k: bake[k] for k in ("scene_id", "volumes", "preset", "settings", "cameras")}
    result = {
        "status_poll": asyncio.run(poll_latency(args.base, f"/v1/bakes/{args.bake}", args.clients, args.requests,
                                                headers)),
        "cache_hit": cache_hit_latency(args.base, request, headers=headers) if bake["status"] == "succeeded"
        else None,
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
