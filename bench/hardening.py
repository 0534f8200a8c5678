"""Issue 13's hardening, measured (python -m bench.hardening).

(a) Cancel latency per stage: a real bake of a large procedural scene (the Cornell room with a
    field of tessellated spheres, `--spheres`, ~2k triangles each; a constant sky with the
    stratified cache sky, so that the sky stage runs) runs on this thread; a watcher
    thread requests the cancel `--delay` seconds after the bake entered a stage (or at 40% of that
    stage's length in an uncanceled bake of the same scene, when shorter), and the figure is the
    seconds from that moment to `bake_scene` raising BakeCanceled (from the moment scheduled, as
    a DELETE from another process would set it: the timer thread may run later, held off by
    the GIL, and its lag is recorded beside). Both capture methods (the
    stages before capture are the same bake, run once). The uncanceled bakes also give each
    stage's length and its longest gap between two cancel checks (the latency's bound).
(b) The issue's hostile node graph (41 nodes, each listing its child 10 times: 58-70 s of CPU
    before the fix), refused by the loader: seconds, and the refusal's message.
(c) API responsiveness: a real `probebake serve` on loopback; two hostile uploads in flight (a
    2 KB GLB whose node DAG instantiates a 14-triangle room 2^levels times, 2^14 by default:
    229k triangles, under the limits, so it is really expanded: seconds of CPU each), then the
    14-triangle room: seconds until it is answered, and what the hostile ones got, and when.
(d) The same server's worker process: resident memory before (after a warm-up bake), peak while
    it bakes a larger bake (sampled every 20 ms from /proc), and after the bake (the worker gives
    freed heap back after each bake).

Writes bench/results/hardening.json (bench/provenance.py header). The machine is a shared 2-core
box: figures are wall-clock under load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.provenance import provenance

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
STAGES = ("plan", "cache", "direct", "sky", "transport", "capture", "write", "preview")
CAMERA = {"eye": [0.0, 1.0, 1.8], "target": [0.0, 1.0, 0.0]}


# ---- (a) cancel latency -----------------------------------------------------------------------------


def large_scene(spheres: int):
    """The Cornell room with `spheres` 2,048-triangle spheres (tests/scenes.py)."""
    from tests import scenes

    scene = scenes.cornell_with_spheres(spheres)
    scene.source_hash = ""
    return scene


def room_volume(scene, resolution):
    lo, hi = scene.bounds
    pad = (hi - lo) * 0.05
    return [{"min": (lo + pad).tolist(), "max": (hi - pad).tolist(), "resolution": list(resolution)}]


class _Watch:
    """should_cancel / progress for one bake: records every check's time and stage; requests the
    cancel `delay` s after `stage` began (from a thread, as the service's DELETE does)."""

    def __init__(self, stage: str | None = None, delay: float = 0.0) -> None:
        self.stage_now = "start"
        self.began: dict[str, float] = {}
        self.checks: list[tuple[float, str]] = []
        self.target, self.delay = stage, delay
        self.requested_at: float | None = None
        self.requested_in: str | None = None
        self._flag = threading.Event()
        self._timer: threading.Timer | None = None

    def progress(self, _fraction: float, name: str) -> None:
        stage = name.split(":")[0]
        if stage != self.stage_now:
            self.stage_now = stage
            self.began.setdefault(stage, time.perf_counter())
            if stage == self.target and self._timer is None:
                self._timer = threading.Timer(self.delay, self._request)
                self._timer.start()

    def _request(self) -> None:
        self.requested_at, self.requested_in = time.perf_counter(), self.stage_now
        self._flag.set()

    def should_cancel(self) -> bool:
        self.checks.append((time.perf_counter(), self.stage_now))
        return self._flag.is_set()

    def max_gaps(self) -> dict[str, float]:
        """Per stage: the longest time between two consecutive cancel checks (s)."""
        out: dict[str, float] = {}
        for (t0, _), (t1, s1) in zip(self.checks, self.checks[1:], strict=False):
            out[s1] = max(out.get(s1, 0.0), t1 - t0)
        return {k: round(v, 3) for k, v in out.items()}


def _bake(scene, volumes, settings, watch: _Watch, preset: str = "draft") -> dict:
    from renderer.bake import BakeCanceled, bake_scene

    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        try:
            stats = bake_scene(scene, volumes, out, preset=preset, settings=settings, cameras=[CAMERA],
                               progress=watch.progress, should_cancel=watch.should_cancel)
        except BakeCanceled:
            stopped = time.perf_counter()
            return {"canceled": True, "seconds": stopped - t0, "stopped_at": stopped,
                    "left_files": sorted(os.listdir(out))}
        return {"canceled": False, "seconds": time.perf_counter() - t0, "stats": stats}


def cancel_latency(spheres: int, lattices: dict[str, list[int]], delay: float, methods: list[str], preset: str,
                   extra: dict) -> dict:
    scene = large_scene(spheres)
    out = {"scene": f"Cornell room + {spheres} spheres (tests/scenes.py cornell_with_spheres)",
           "triangles": int(scene.triangle_count), "preset": preset, "settings": extra, "delay_s": delay,
           "methods": {}}
    for method in methods:
        settings = {**extra, "capture_method": method}
        volumes = room_volume(scene, lattices[method])
        full = _Watch()
        run = _bake(scene, volumes, settings, full, preset)
        timings = run["stats"]["timings"]
        entry = {"lattice": lattices[method], "stage_seconds": {k: v for k, v in timings.items() if k != "total"},
                 "total_seconds": timings["total"], "max_check_gap_s": full.max_gaps(),
                 "probe_states": run["stats"]["probe_states"], "capture_method": run["stats"]["capture_method"],
                 "cancel": {}}
        print(f"[a] {method}: uncanceled {timings}, gaps {entry['max_check_gap_s']}", flush=True)
        for stage in STAGES:
            if stage not in timings:
                continue
            if method != methods[0] and stage not in ("capture", "write", "preview"):
                continue   # the stages before the capture are the same bake whatever the method
            wait = min(delay, 0.4 * timings[stage])
            watch = _Watch(stage, wait)
            got = _bake(scene, volumes, settings, watch, preset)
            if not got["canceled"] or watch.requested_at is None:
                entry["cancel"][stage] = {"stopped": False, "note": "the bake ended before the request"}
                continue
            # the request's moment is the one scheduled (the service's DELETE comes from another process);
            # the timer thread itself may run later, when this thread lets the GIL go
            scheduled = watch.began[stage] + wait
            running = max((t, name) for name, t in watch.began.items() if t <= scheduled)[1]
            entry["cancel"][stage] = {"latency_s": round(got["stopped_at"] - scheduled, 3),
                                      "requested_after_s": round(wait, 3), "requested_in": running,
                                      "stopped_in": watch.stage_now,
                                      "timer_thread_lag_s": round(watch.requested_at - scheduled, 3)}
            print(f"[a] {method} {stage}: {entry['cancel'][stage]}", flush=True)
        out["methods"][method] = entry
    return out


# ---- (b) the hostile node graph ----------------------------------------------------------------------


def _glb_with_nodes(nodes: list[dict], roots: list[int]) -> bytes:
    from tests.test_hardening import _glb_with_nodes as build

    return build(nodes, roots)


def duplicate_children_glb() -> bytes:
    """The issue's file: 41 nodes, each listing its child 10 times (10^40 instances)."""
    return _glb_with_nodes([{"children": [i + 1] * 10} for i in range(40)] + [{"mesh": 0}], [0])


def binary_dag_glb(levels: int) -> bytes:
    """2 * levels + 1 nodes, each level's two nodes listing both of the next: 2^levels instances of the
    room mesh, accepted when under the limits (a real, slow, hostile upload; the tests' own file)."""
    from tests.test_hardening import _binary_dag

    return _binary_dag(levels)


def dag_refusal(repeats: int = 5) -> dict:
    from renderer.scene import load_scene
    from renderer.scene_types import SceneError

    data = duplicate_children_glb()
    seconds, message = [], ""
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "dag.glb"
        path.write_bytes(data)
        for _ in range(repeats):
            t0 = time.perf_counter()
            try:
                load_scene(path, max_triangles=5_000_000)
                message = "accepted"
            except SceneError as exc:
                message = str(exc)
            seconds.append(time.perf_counter() - t0)
    return {"file_bytes": len(data), "nodes": 41, "refused": message != "accepted", "message": message,
            "seconds_max": round(max(seconds), 4), "seconds_median": round(float(np.median(seconds)), 4),
            "repeats": repeats}


# ---- (c) + (d) a real server -------------------------------------------------------------------------


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _children(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                if int(fields[1]) == pid:
                    kids.append(int(entry))
            except OSError:
                continue
    return kids


def _rss(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def _worker_pid(server_pid: int) -> int | None:
    """The worker: the server's child process that runs service.worker (spawned interpreter)."""
    for pid in _children(server_pid):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if b"multiprocessing" in cmd and b"resource_tracker" not in cmd:
            return pid
    return None


def _upload(client, base: str, data: bytes, name: str) -> tuple[int, float, float, str]:
    t0 = time.perf_counter()
    r = client.post(f"{base}/v1/scenes", content=data, headers={"Content-Type": "model/gltf-binary"}, timeout=600)
    t1 = time.perf_counter()
    return r.status_code, t0, t1, r.text[:300]


def server_figures(levels: int, bake_resolution: list[int]) -> dict:
    import httpx

    from tests.test_service_support import room_glb

    out: dict = {}
    with tempfile.TemporaryDirectory() as data_dir:
        port = _free_port()
        base = f"http://127.0.0.1:{port}"
        log = open(Path(data_dir) / "server.log", "wb")  # noqa: SIM115 - the child holds it
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port",
                                 str(port), "--data", str(Path(data_dir) / "data"), "--log-level", "warning"],
                                cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        try:
            with httpx.Client() as client:
                deadline = time.monotonic() + 120
                while time.monotonic() < deadline:
                    try:
                        if client.get(f"{base}/healthz", timeout=2).status_code in (200, 503):
                            break
                    except httpx.HTTPError:
                        pass
                    time.sleep(0.3)
                out["api"] = _responsiveness(client, base, levels, room_glb)
                print(f"[c] {out['api']}", flush=True)
                out["dag_upload"] = _dag_upload(client, base)
                print(f"[b] upload {out['dag_upload']}", flush=True)
                out["worker_memory"] = _worker_memory(client, base, proc.pid, bake_resolution, room_glb)
                print(f"[d] {out['worker_memory']}", flush=True)
        finally:
            os.killpg(proc.pid, 15)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, 9)
    return out


def _responsiveness(client, base: str, levels: int, room_glb) -> dict:
    import httpx

    hostile = binary_dag_glb(levels)
    results: dict[int, tuple] = {}

    def send(i: int) -> None:
        with httpx.Client() as own:
            results[i] = _upload(own, base, hostile if i < 2 else room_glb(tag=0.001 * i), f"h{i}.glb")

    # alone first: how long one hostile upload takes by itself
    alone = _upload(client, base, binary_dag_glb(levels - 1), "alone.glb")
    threads = [threading.Thread(target=send, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    time.sleep(0.5)   # both in flight
    small = _upload(client, base, room_glb(tag=0.05), "small.glb")
    in_flight = [i for i in range(2) if i not in results]
    for t in threads:
        t.join(600)
    return {"hostile_file_bytes": len(hostile), "hostile_instances": 2 ** levels,
            "hostile_triangles": 14 * 2 ** levels,
            "one_hostile_alone": {"status": alone[0], "seconds": round(alone[2] - alone[1], 3),
                                  "instances": 2 ** (levels - 1)},
            "hostile": [{"status": results[i][0], "seconds": round(results[i][2] - results[i][1], 3),
                         "answer": results[i][3][:160]} for i in range(2)],
            "small_upload": {"status": small[0], "seconds": round(small[2] - small[1], 3),
                             "hostile_still_in_flight": len(in_flight)}}


def _dag_upload(client, base: str) -> dict:
    code, t0, t1, text = _upload(client, base, duplicate_children_glb(), "dag.glb")
    return {"status": code, "seconds": round(t1 - t0, 4), "answer": text[:200]}


def _worker_memory(client, base: str, server_pid: int, resolution: list[int], room_glb) -> dict:
    scene_id = client.post(f"{base}/v1/scenes", content=room_glb(tag=0.2),
                           headers={"Content-Type": "model/gltf-binary"}, timeout=60).json()["id"]
    volume = {"name": "room", "min": [-0.9, 0.1, -0.9], "max": [0.9, 1.9, 0.9]}

    def bake(res: list[int], settings: dict) -> dict:
        r = client.post(f"{base}/v1/bakes", json={"scene_id": scene_id, "preset": "draft", "settings": settings,
                                                  "volumes": [{**volume, "resolution": res}]}, timeout=60)
        r.raise_for_status()
        bake_id = r.json()["id"]
        while True:
            state = client.get(f"{base}/v1/bakes/{bake_id}", timeout=30).json()
            if state["status"] in ("succeeded", "failed", "canceled"):
                return state
            time.sleep(0.2)

    bake([2, 2, 2], {})                      # warm-up: libraries, GL context, shaders
    pid = _worker_pid(server_pid)
    time.sleep(2.0)
    baseline = _rss(pid)
    samples: list[int] = []
    stop = threading.Event()

    def sample() -> None:
        while not stop.is_set():
            try:
                samples.append(_rss(pid))
            except OSError:
                return
            time.sleep(0.02)

    sampler = threading.Thread(target=sample)
    sampler.start()
    t0 = time.perf_counter()
    state = bake(resolution, {"gather_rays": 256, "cache_density": 48.0, "seed": 3})
    seconds = time.perf_counter() - t0
    time.sleep(2.0)   # the worker trims its heap after the bake
    stop.set()
    sampler.join()
    after = _rss(pid)
    mib = 2 ** 20
    return {"bake": {"lattice": resolution, "settings": {"gather_rays": 256, "cache_density": 48.0},
                     "status": state["status"], "seconds": round(seconds, 2)},
            "baseline_mib": round(baseline / mib, 1), "peak_mib": round(max(samples) / mib, 1),
            "after_mib": round(after / mib, 1), "after_minus_baseline_mib": round((after - baseline) / mib, 1),
            "samples": len(samples)}


def format_table(data: dict) -> str:
    """README tables (bench/readme_tables.py): cancel latency per stage and method, then the rest."""
    lines = []
    cl = data.get("cancel_latency")
    if cl:
        methods = list(cl["methods"])
        lines += [f"Cancel latency on {cl['scene']}, {cl['triangles']:,} triangles, preset {cl['preset']} + "
                  f"{json.dumps(cl['settings'])}; the cancel requested {cl['delay_s']:g} s into each stage (or at "
                  "40% of a shorter one) from another thread; seconds from the request to the bake stopping, and "
                  "the longest gap between two cancel checks in an uncanceled bake of the same lattice.", "",
                  "| stage | " + " | ".join(f"{m}: stage s | {m}: latency s | {m}: longest gap s" for m in methods)
                  + " |", "|---|" + "---|---|---|" * len(methods)]
        first = cl["methods"][methods[0]]
        for stage in first["stage_seconds"]:
            row = [stage]
            for m in methods:
                e = cl["methods"][m]
                c = e["cancel"].get(stage) or {}
                shared = m != methods[0] and stage in first["cancel"] and not c   # measured once, before capture
                row += [f"{e['stage_seconds'].get(stage, 0):.2f}",
                        f"{c['latency_s']:.3f}" if "latency_s" in c else f"(= {methods[0]})" if shared else "-",
                        f"{e['max_check_gap_s'].get(stage, 0):.3f}"]
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
        latencies = [c["latency_s"] for e in cl["methods"].values() for c in e["cancel"].values() if "latency_s" in c]
        lines.append("Lattices: " + ", ".join(f"{m} {'x'.join(map(str, cl['methods'][m]['lattice']))} "
                                              f"({sum(cl['methods'][m]['probe_states'].values()):,} probes)"
                                              for m in methods)
                     + f"; a stage before the capture is measured once ({methods[0]}). Worst latency: "
                     + f"{max(latencies, default=float('nan')):.3f} s.")
        lines.append("")
    rows = ["| figure | value |", "|---|---|"]
    dag = data.get("dag_refusal")
    if dag:
        rows.append(f"| the issue's node DAG ({dag['file_bytes']:,} B, 41 nodes x 10 children) refused by the loader "
                    f"| {dag['seconds_max'] * 1e3:.1f} ms (max of {dag['repeats']}; 58-70 s before) |")
    up = data.get("dag_upload")
    if up:
        rows.append(f"| the same file uploaded to `probebake serve` | HTTP {up['status']} in "
                    f"{up['seconds'] * 1e3:.0f} ms |")
    api = data.get("api")
    if api:
        h = api["hostile"]
        rows.append(f"| one hostile upload alone ({api['one_hostile_alone']['instances']:,} instances of the room) "
                    f"| {api['one_hostile_alone']['seconds']:.2f} s |")
        rows.append(f"| two hostile uploads at once ({api['hostile_file_bytes']:,} B each, "
                    f"{api['hostile_instances']:,} instances, {api['hostile_triangles']:,} triangles) "
                    f"| HTTP {h[0]['status']}/{h[1]['status']} in "
                    f"{h[0]['seconds']:.2f} / {h[1]['seconds']:.2f} s |")
        rows.append(f"| the 14-triangle room uploaded while both are in flight "
                    f"| HTTP {api['small_upload']['status']} in {api['small_upload']['seconds'] * 1e3:.0f} ms "
                    f"({api['small_upload']['hostile_still_in_flight']} still in flight when it was answered) |")
    mem = data.get("worker_memory")
    if mem:
        b = mem["bake"]
        rows.append(f"| worker RSS: baseline / peak during a {'x'.join(map(str, b['lattice']))} draft bake "
                    f"({b['seconds']:.1f} s) / 2 s after | {mem['baseline_mib']:.0f} / {mem['peak_mib']:.0f} / "
                    f"{mem['after_mib']:.0f} MiB ({mem['after_minus_baseline_mib']:+.0f} MiB) |")
    if len(rows) > 2:
        lines += rows
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spheres", type=int, default=32)
    ap.add_argument("--lattice-rays", type=int, nargs=3, default=[20, 16, 20])
    ap.add_argument("--lattice-raster", type=int, nargs=3, default=[4, 4, 4], help="~80 ms a probe at 65k triangles")
    ap.add_argument("--preset", default="default")
    sky = {"environment": {"color": [0.5, 0.6, 0.8]}, "sky_cache": "strata"}
    ap.add_argument("--settings", help="JSON, on top of the preset",
                    default=json.dumps({"cache_density": 128.0, **sky}))
    ap.add_argument("--delay", type=float, default=1.0)
    ap.add_argument("--methods", nargs="+", default=["rays", "raster"])
    ap.add_argument("--levels", type=int, default=14, help="the hostile DAG upload's 2^levels instances")
    ap.add_argument("--bake-lattice", type=int, nargs=3, default=[12, 12, 12])
    ap.add_argument("--parts", nargs="+", default=["a", "b", "cd"])
    ap.add_argument("--out", default=str(RESULTS / "hardening.json"))
    args = ap.parse_args(argv)
    result: dict = {**provenance(), "machine_note": "shared 2-core machine, other jobs running: wall-clock under load"}
    t0 = time.perf_counter()
    if "b" in args.parts:
        result["dag_refusal"] = dag_refusal()
        print(f"[b] {result['dag_refusal']}", flush=True)
    if "cd" in args.parts:
        result.update(server_figures(args.levels, args.bake_lattice))
    if "a" in args.parts:
        lattices = {"rays": args.lattice_rays, "raster": args.lattice_raster}
        result["cancel_latency"] = cancel_latency(args.spheres, lattices, args.delay, args.methods, args.preset,
                                                  json.loads(args.settings))
    result["bench_seconds"] = round(time.perf_counter() - t0, 1)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
