"""Ray backends side by side (python -m bench.rays): the compute-shader BVH and Embree on the
same rays, timed in one run, with their agreement (the error side) against each other and,
on a subset, against brute force. Backs the `ray_backend: auto` choice in
docs/ARCHITECTURE.md. Writes bench/results/rays.json.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from bench.provenance import provenance
from renderer.gpu import GpuContext
from renderer.raycast import EmbreeRayCaster, RayCaster

RESULTS = Path(__file__).parent / "results"
SOURCE = provenance()   # taken at import: before a run rewrites the tracked result files



def _brute(tris: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Closest hit triangle per ray by testing every triangle (small subsets only)."""
    best_t, best = np.full(len(o), np.inf), np.full(len(o), -1)
    for j0 in range(0, len(tris), 2048):
        t3 = tris[j0:j0 + 2048]
        v0, e1, e2 = t3[:, 0], t3[:, 1] - t3[:, 0], t3[:, 2] - t3[:, 0]
        p = np.cross(d[:, None], e2[None])
        det = np.einsum("rtk,tk->rt", p, e1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o[:, None] - v0[None]
        u = np.einsum("rtk,rtk->rt", s, p) * inv
        q = np.cross(s, e1[None])
        v = np.einsum("rk,rtk->rt", d, q) * inv
        t = np.einsum("rtk,tk->rt", q, e2) * inv
        t = np.where(ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6), t, np.inf)
        k = t.argmin(axis=1)
        tk = t[np.arange(len(o)), k]
        better = tk < best_t
        best_t[better], best[better] = tk[better], k[better] + j0
    return best


def measure(name: str, tris: np.ndarray, rays: int = 1_000_000, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    o = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), (rays, 3))
    d = rng.normal(size=(rays, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    row = {"scene": name, "triangles": len(tris), "rays": rays}
    with GpuContext() as gpu:
        row["gl_renderer"] = gpu.renderer
        gl, cpu = RayCaster(gpu, tris), EmbreeRayCaster(tris)
        gl.trace(o[:1000], d[:1000], 1e-6)                     # compile and warm up
        for label, caster in (("gl", gl), ("embree", cpu)):
            t0 = time.perf_counter()
            hits = caster.trace(o, d, 1e-6)
            row[f"{label}_seconds"] = time.perf_counter() - t0
            row[f"{label}_mrays_per_s"] = rays / row[f"{label}_seconds"] / 1e6
            row[f"{label}_hits"] = hits
        a, b = row.pop("gl_hits"), row.pop("embree_hits")
        row["agreement"] = float((a.triangle == b.triangle).mean())
        sub = slice(0, 2000)
        ref = _brute(tris.astype(np.float64), o[sub], d[sub])
        row["gl_vs_brute"] = float((a.triangle[sub] == ref).mean())
        row["embree_vs_brute"] = float((b.triangle[sub] == ref).mean())
    return row


def main(argv=None) -> int:
    from tests import scenes as procedural

    cases = [("cornell_room", procedural.cornell_room().triangles)]
    root = os.environ.get("PROBEBAKE_SCENES", "")
    zdm2 = Path(root) / "godot_zdm2" / "zdm2.glb"
    if root and zdm2.is_file():
        from renderer.scene import load_scene
        cases.append(("godot_zdm2", load_scene(zdm2).triangles))
    rows = [measure(name, tris, rays=1_000_000 if len(tris) < 10_000 else 200_000) for name, tris in cases]
    print(f"{'scene':14s} {'tris':>7s} {'rays':>8s} {'GL Mrays/s':>10s} {'Embree Mrays/s':>14s} {'agree':>7s} "
          f"{'GL=brute':>8s} {'Embree=brute':>12s}")
    for r in rows:
        print(f"{r['scene']:14s} {r['triangles']:7d} {r['rays']:8d} {r['gl_mrays_per_s']:10.2f} "
              f"{r['embree_mrays_per_s']:14.2f} {r['agreement']:7.4f} {r['gl_vs_brute']:8.4f} "
              f"{r['embree_vs_brute']:12.4f}")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "rays.json").write_text(json.dumps({**SOURCE, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
