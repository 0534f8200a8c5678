"""Ray queries: a compute shader over the BVH of renderer/bvh.py, or Embree on the CPU.

`RayCaster.trace` is the one place rays meet geometry: probe classification, the
surface cache's gather and its shadow rays all call it. On a software rasteriser
(llvmpipe) the compute shader runs ~0.2 M incoherent rays/s on a 60k-triangle scene while
Embree (embreex, the binding trimesh uses) runs ~2 M/s on the same 2 cores, so `make_ray_caster`
picks Embree there and the GL path on a real GPU (bench/ measures both).
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass

import numpy as np

from .bvh import build_bvh
from .cancel import timed_units
from .gpu import GpuContext

_CHUNK = 1 << 20
# Coincident faces facing apart (a block standing on a floor, a cabinet against a wall, two
# touching brushes, a panel modelled as two single-sided faces back to back) tie: which one a
# ray reported was decided by float rounding, so by the scene's scale and position (issue 15).
# Closest hits break the tie by facing, within this fraction of the scene's extent (its largest
# side) along the winning face's normal: ~30 float32 steps of the local frame's largest
# coordinate, far below the ray offset (2e-5 x the diagonal) and any cell or cache spacing.
# ties="front" (what a ray sees: the gather, the capture; as the rasteriser lets back faces
# lose depth ties): the front face wins. ties="back" (inside tests: classification, buried
# sides, enclosures; a ray from inside a cabinet standing against a wall is inside the cabinet,
# although the wall's front face lies on the cabinet's back face): the back face wins.
TIE_FRACTION = 1e-6
TIES = ("front", "back")
# first guesses of a ray's cost (2-core CPU; a large scene), for the first of renderer/cancel.py's
# timed units: every trace is cut into units of about cancel.UNIT_SECONDS, a cancel checked between
EMBREE_NS_PER_RAY = 1500.0
GL_NS_PER_RAY = 3000.0
_LOCAL_SIZE = 64


@dataclass
class RayHits:
    """triangle : (N,) int64, -1 for a miss. back : (N,) bool, hit the back face by winding.
    t : (N,) float32 distance along the (unit) direction; u, v : (N,) barycentrics of v1, v2."""

    triangle: np.ndarray
    back: np.ndarray
    t: np.ndarray
    u: np.ndarray
    v: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.triangle >= 0


def tie_distance(triangles: np.ndarray) -> float:
    """TIE_FRACTION x the largest side of the triangles' bounding box (local frame)."""
    if not len(triangles):
        return 0.0
    pts = np.asarray(triangles, np.float64).reshape(-1, 3)
    return float(TIE_FRACTION * (pts.max(axis=0) - pts.min(axis=0)).max())


def _check_ties(ties: str) -> None:
    if ties not in TIES:
        raise ValueError(f"ties must be one of {', '.join(TIES)}, got {ties!r}")


class RayCaster:
    """Holds the scene's BVH on the GPU of a GpuContext."""

    thread_safe = False   # one GL context: traced from the thread that made it only (renderer/parallel.py)

    def __init__(self, gpu: GpuContext, triangles: np.ndarray) -> None:
        self.gpu = gpu
        bvh = build_bvh(triangles)
        self.leaf_count = bvh.leaf_count
        self.nodes = gpu.buffer(np.ascontiguousarray(bvh.node_bounds))
        self.tris = gpu.buffer(np.ascontiguousarray(bvh.leaf_triangles))
        self.rays = gpu.buffer(reserve=_CHUNK * 32)
        self.hits = gpu.buffer(reserve=_CHUNK * 16)
        self.tie = tie_distance(triangles)
        self.rays_traced = 0

    def trace(self, origins: np.ndarray, directions: np.ndarray, t_min: float | np.ndarray = 0.0,
              t_max: float | np.ndarray = 3e38, any_hit: bool = False, ties: str = "front") -> RayHits:
        """origins, directions : (N, 3); directions need not be unit (t is then in their units).
        ties: which of two coincident faces facing apart a closest hit reports (TIE_FRACTION)."""
        _check_ties(ties)
        origins = np.asarray(origins, np.float32).reshape(-1, 3)
        directions = np.asarray(directions, np.float32).reshape(-1, 3)
        n = len(origins)
        t_min = np.broadcast_to(np.asarray(t_min, np.float32), (n,))
        t_max = np.broadcast_to(np.asarray(t_max, np.float32), (n,))
        out = np.empty((n, 4), np.float32)
        program = self.gpu.compute("raycast.comp", ANY_HIT=int(any_hit))
        program["bvh_leaf_count"] = self.leaf_count
        if not any_hit:
            program["bvh_tie"] = self.tie
            program["bvh_tie_back"] = int(ties == "back")
        self.nodes.bind_to_storage_buffer(0)
        self.tris.bind_to_storage_buffer(1)
        self.rays.bind_to_storage_buffer(2)
        self.hits.bind_to_storage_buffer(3)
        for start, stop in timed_units(n, GL_NS_PER_RAY * 1e-9, most=_CHUNK):
            packed = np.empty((stop - start, 8), np.float32)
            packed[:, 0:3] = origins[start:stop]
            packed[:, 3] = t_min[start:stop]
            packed[:, 4:7] = directions[start:stop]
            packed[:, 7] = t_max[start:stop]
            self.rays.write(packed)
            program["ray_count"] = stop - start
            program.run(group_x=(stop - start + _LOCAL_SIZE - 1) // _LOCAL_SIZE)
            out[start:stop] = np.frombuffer(self.hits.read(size=(stop - start) * 16), np.float32).reshape(-1, 4)
        self.rays_traced += n
        code = out[:, 0].astype(np.int64)
        back = code <= -2
        triangle = np.where(back, -2 - code, code)
        return RayHits(triangle, back, out[:, 1], out[:, 2], out[:, 3])


class EmbreeRayCaster:
    """The same queries through Embree on the CPU (closest hit and occlusion). Ties between
    coincident faces facing apart (TIE_FRACTION): a hit of the losing facing is traced again,
    up to the hit, in a copy of the scene with every triangle moved `tie` along (ties="front")
    or against ("back") its normal, where faces of the winning facing come nearer; what it
    finds there of that facing replaces the hit (each copy is built on first use)."""

    thread_safe = True   # a committed scene's queries may run from several threads (renderer/parallel.py)

    def __init__(self, triangles: np.ndarray) -> None:
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        tris = np.ascontiguousarray(np.asarray(triangles, np.float32).reshape(-1, 3, 3))
        self.scene = rtcore_scene.EmbreeScene()
        self.mesh = TriangleMesh(self.scene, tris) if len(tris) else None
        n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]).astype(np.float64)
        self.normals = n
        length = np.linalg.norm(n, axis=1, keepdims=True)
        self.unit_normals = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
        self.tie = tie_distance(tris)
        self._triangles = tris
        self._moved: dict[float, tuple] = {}
        self._lock = threading.Lock()   # the tie-break copies are built, and the count kept, by one thread at a time
        self.rays_traced = 0

    def _moved_scene(self, sign: float):
        """The Embree scene of the triangles moved sign x tie along their unit normals."""
        with self._lock:
            return self._moved_scene_locked(sign)

    def _moved_scene_locked(self, sign: float):
        if sign not in self._moved:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            scene = rtcore_scene.EmbreeScene()
            moved = self._triangles.astype(np.float64) + sign * self.tie * self.unit_normals[:, None, :]
            self._moved[sign] = (scene, TriangleMesh(scene, np.ascontiguousarray(moved.astype(np.float32))))
        return self._moved[sign][0]

    def trace(self, origins: np.ndarray, directions: np.ndarray, t_min: float | np.ndarray = 0.0,
              t_max: float | np.ndarray = 3e38, any_hit: bool = False, ties: str = "front") -> RayHits:
        """origins, directions : (N, 3); directions need not be unit (t is then in their units).
        ties: which of two coincident faces facing apart a closest hit reports (TIE_FRACTION)."""
        _check_ties(ties)
        given = np.asarray(directions).reshape(-1, 3)
        directions = given.astype(np.float64, copy=False)
        n = len(directions)
        scalar_min, scalar_max = np.ndim(t_min) == 0, np.ndim(t_max) == 0
        t_min = np.broadcast_to(np.asarray(t_min, np.float64), (n,))
        t_max = np.broadcast_to(np.asarray(t_max, np.float64), (n,))
        # Embree has no t_min here: start the rays t_min further along instead (float64, then float32)
        start = np.asarray(origins, np.float64).reshape(-1, 3) + directions * (float(t_min[0]) if scalar_min and n
                                                                              else t_min[:, None])
        start = start.astype(np.float32)
        if scalar_min and scalar_max and n:   # one span for every ray: formed once
            span = np.full(n, np.float32(max(float(t_max[0]) - float(t_min[0]), 0.0)), np.float32)
            t = np.full(n, span[0] + np.float32(t_min[0]), np.float32)
        else:
            span = np.maximum(t_max - t_min, 0.0).astype(np.float32)
            t = span.astype(np.float32) + t_min.astype(np.float32)
        # float32 directions as given (float32 -> float64 -> float32 is exact)
        dirs32 = np.ascontiguousarray(given) if given.dtype == np.float32 else directions.astype(np.float32)
        triangle = np.full(n, -1, np.int64)
        u = np.zeros(n, np.float32)
        v = np.zeros(n, np.float32)
        with self._lock:
            self.rays_traced += n
        if self.mesh is None or n == 0:
            return RayHits(triangle, np.zeros(n, bool), t, u, v)
        for lo, hi in timed_units(n, EMBREE_NS_PER_RAY * 1e-9, most=_CHUNK * 4):   # each ray alone: any cut
            if any_hit:
                occluded = self.scene.run(start[lo:hi], dirs32[lo:hi], dists=span[lo:hi].copy(), query="OCCLUDED")
                triangle[lo:hi] = np.where(np.asarray(occluded) >= 0, 0, -1)
                continue
            res = self.scene.run(start[lo:hi], dirs32[lo:hi], dists=span[lo:hi].copy(), output=1)
            prim = np.asarray(res["primID"], np.int64)
            hit = (np.asarray(res["geomID"]) >= 0) & (prim >= 0)
            triangle[lo:hi] = np.where(hit, prim, -1)
            t[lo:hi] = np.where(hit, res["tfar"] + t_min[lo:hi], t[lo:hi])
            u[lo:hi], v[lo:hi] = res["u"], res["v"]
        hit = triangle >= 0
        back = np.zeros(n, bool)
        if not any_hit:
            back[hit] = np.einsum("ij,ij->i", directions[hit], self.normals[triangle[hit]]) > 0
            self._break_ties(ties == "back", start, dirs32, directions, t_min, triangle, back, t, u, v)
        return RayHits(triangle, back, t, u, v)

    def _break_ties(self, prefer_back: bool, start, dirs32, directions, t_min, triangle, back, t, u, v) -> None:
        """Hits of the losing facing: a face of the winning facing within `tie` (along its normal)
        behind the hit replaces it (the arrays are updated in place)."""
        rows = np.nonzero((triangle >= 0) & (back != prefer_back))[0]
        if not len(rows):
            return
        scene = self._moved_scene(-1.0 if prefer_back else 1.0)
        span = np.maximum(t[rows].astype(np.float64) - t_min[rows], 0.0).astype(np.float32)
        for lo, hi in timed_units(len(rows), EMBREE_NS_PER_RAY * 1e-9, most=_CHUNK * 4):
            r = rows[lo:hi]
            res = scene.run(start[r], dirs32[r], dists=span[lo:hi].copy(), output=1)
            prim = np.asarray(res["primID"], np.int64)
            found = (np.asarray(res["geomID"]) >= 0) & (prim >= 0)
            cos = np.zeros(len(r))
            cos[found] = np.einsum("ij,ij->i", directions[r[found]], self.unit_normals[prim[found]])
            wins = found & ((cos > 0) if prefer_back else (cos < 0))
            k = r[wins]
            triangle[k] = prim[wins]
            back[k] = prefer_back
            # the distance to the face itself (its copy sits `tie` along the normal nearer)
            t[k] = (np.asarray(res["tfar"])[wins] + t_min[k] + self.tie / np.abs(cos[wins])).astype(np.float32)
            u[k], v[k] = np.asarray(res["u"])[wins], np.asarray(res["v"])[wins]


def make_ray_caster(gpu: GpuContext, triangles: np.ndarray, backend: str = "auto"):
    """'gl' (compute shader), 'embree' (CPU), or 'auto': Embree on a software rasteriser when
    embreex is installed, else the GL path. PROBEBAKE_RAY_BACKEND overrides 'auto'."""
    if backend == "auto":
        backend = os.environ.get("PROBEBAKE_RAY_BACKEND", "auto")
    if backend == "auto":
        software = any(name in gpu.renderer.lower() for name in ("llvmpipe", "softpipe", "swrast"))
        backend = "gl"
        if software:
            try:
                import embreex  # noqa: F401
                backend = "embree"
            except ImportError:
                backend = "gl"
    if backend == "embree":
        return EmbreeRayCaster(triangles)
    if backend == "gl":
        return RayCaster(gpu, triangles)
    raise ValueError(f"unknown ray backend {backend!r}: choose auto, gl or embree")
