"""A short, bounded load run against a probebake service (loopback only): status-poll latency under
N concurrent clients, and the time of a cache-hit POST /v1/bakes.

    python -m service.loadcheck --base http://127.0.0.1:8000 --bake BAKE_ID [--clients 50 --requests 20]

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


async def poll_latency(base: str, path: str, clients: int = 50, requests_per_client: int = 20,
                       headers: dict[str, str] | None = None, time_cap_s: float = 60.0) -> dict[str, Any]:
    """`clients` concurrent connections, each sending `requests_per_client` GETs of `path` in a row."""
    _check_loopback(base)
    latencies: list[float] = []
    errors = 0
    deadline = time.monotonic() + time_cap_s
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)

    async with httpx.AsyncClient(base_url=base, headers=headers, limits=limits, timeout=10.0) as client:
        async def one_client() -> None:
            nonlocal errors
            for _ in range(requests_per_client):
                if time.monotonic() > deadline:
                    return
                t0 = time.perf_counter()
                try:
                    r = await client.get(path)
                    ok = r.status_code == 200
                except httpx.HTTPError:
                    ok = False
                latencies.append(time.perf_counter() - t0)
                errors += not ok

        t0 = time.perf_counter()
        await asyncio.gather(*(one_client() for _ in range(clients)))
        wall = time.perf_counter() - t0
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
