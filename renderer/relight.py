"""Relight without re-bake (issue 12): keep what depends on geometry alone, redo what light changes.

Design note: a bake's probe classification (positions and states), surface-cache layout
(points, buried flags, lattice cuts) and gather matrix depend on the triangles, the materials'
reflectance and sidedness, which triangles emit, the volumes and the settings, never on the
lights, the emission strengths or the sky. `TransportState` holds them with a `geometry_key`
over exactly those inputs; `bake_scene(..., reuse=state)` takes them as they are and recomputes
direct light, bounces, capture shading and projection. The capture's hits (each texel's
triangle, side, distance and barycentrics) are geometry too: the first bake keeps them
(`capture_hits`, probes x 6 R^2 x 16 bytes) with each texel's cache lookup (`capture_lookups`,
24 bytes: three cache points and their weights, written by the capture's own shaders,
renderer/lookups.py) and the captured probes' distance SH and moments (`capture_depth`), and a
relight reshades them in numpy (renderer/reshade.py: one sparse product of the lookups with the
cache's radiance, no GL draw, upload or read-back; `RayCapture(reshade=method)` on GL for a state
without the lookups' distances), tracing and rasterising nothing; the punctual lights' texel
shadow rays are redone. The edge refiner's sub-texel hits of the refined texels are kept too
(`edge_hits`, with their lookups): a relight chooses its edge texels from its own radiance as a
full bake would, reshades those kept and traces the rest; the first bake's live in the geometry
file, those a relight added in its own state file ("edge_more"). The random numbers
of the recomputed stages do not depend on the skipped ones (one generator per stage), and the
bounces are solved by GMRES (renderer/krylov.py) to the bake's tolerance (at most 1e-4), so a
relight equals a full bake of the relit scene to ~1e-6 relative (tests: within 1e-4). Every bake
writes the state as `transport_geometry.npz` (geometry only: cache layout, gather matrix, plans,
capture hits, lookups and distances, the first sub-texel hits; ~all the bytes) and
`transport_state.npz` (the rest) (npz without pickles: safe to load from a folder a user hands
us) unless `keep_transport_state` is false; `relight_bake` reads both from an earlier bake's
folder, and a relight that reshaded that bake's hits hard-links its geometry file instead of
writing it again.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, overload

import numpy as np
import scipy.sparse as sp

from .capture_aa import EdgeHits
from .formats import read_npz, write_npz
from .lookups import LOOKUP_WIDTH
from .placement import ProbePlan
from .scene_types import Scene, SceneError
from .settings import BakeSettings
from .transport import ClusterMembers, SurfaceCache

STATE_FILE = "transport_state.npz"
STATE_TMP_FILE = "transport_state.tmp.npz"   # written after the bounces, renamed when the bake ends
# the geometry-only part beside it (cache layout, gather matrix, plans, capture hits: ~all the bytes),
# which a relight that reused all of it hard-links from the earlier bake instead of writing again
GEOMETRY_FILE = "transport_geometry.npz"
GEOMETRY_TMP_FILE = "transport_geometry.tmp.npz"
STATE_VERSION = 2   # 2: cut planes stored CUT_SNAP behind the surface, ties broken by facing (issue 15)
# settings that change only light, never geometry-derived state: they may differ in a relight
LIGHT_ONLY_SETTINGS = ("emitter_shadow_samples", "probe_emitter_samples", "analytic_emitters_max",
                       "shadow_ray_budget", "bounce_tolerance", "max_bounces", "include_punctual_direct",
                       "sh_windowing", "environment", "sky_probe_strata", "sky_cache", "sky_cache_rays",
                       "sky_cache_strata", "sky_edge_rays", "sky_guide_rays",
                       # which texels are edges depends on their radiance: a relight picks them as a
                       # bake does, reshades those the kept sub-texel hits hold and traces the others
                       # (renderer/capture_aa.py); kept hits of another capture_edge_samples are unused
                       "capture_edge_samples", "capture_edge_contrast",
                       # the gradients are read from the capture's atlas and the emitters' SH, never kept
                       "probe_gradients")


def geometry_key(scene: Scene, volume_specs: list[dict], settings: BakeSettings) -> str:
    """SHA-256 over what classification, the cache layout and the gather matrix depend on:
    triangles, material indices, each material's base colour (factor and texture), sidedness and
    whether it emits, texture coordinates, the resolved volume specs and the settings other
    than `LIGHT_ONLY_SETTINGS`. Lights, emission strengths and the environment are left out."""
    h = hashlib.sha256(f"probebake-geometry-{STATE_VERSION}".encode())
    h.update(np.ascontiguousarray(scene.triangles, np.float64).data)   # the buffer: no bytes copy
    h.update(np.ascontiguousarray(scene.material_index, np.int32).tobytes())
    for m in scene.materials:
        h.update(np.asarray(m.base_color, np.float64).tobytes())
        h.update(bytes([bool(m.double_sided), bool(float(np.max(m.emissive)) > 0)]))
        tex = m.base_color_texture
        if tex is not None:
            h.update(np.ascontiguousarray(tex.image).data)
            h.update(np.asarray(tex.uv_transform, np.float64).tobytes())
            h.update(bytes([tex.texcoord]))
    for uv in scene.uv_sets:
        h.update(np.ascontiguousarray(uv).data)
    geometric = {k: v for k, v in settings.as_dict().items() if k not in LIGHT_ONLY_SETTINGS and k != "target_error"}
    h.update(json.dumps({"volumes": volume_specs, "settings": geometric}, sort_keys=True, default=str).encode())
    return h.hexdigest()


@dataclass
class TransportState:
    """The geometry-only part of a bake. plans : per volume, positions (N, 3) world, state (N,),
    backface_ratio (N,), reasons, skipped reason; cache : the SurfaceCache without radiance;
    transfer : (M, M) CSR float32 gather matrix or None (the bake had no light), miss : (M,)."""

    key: str
    plans: list[dict]
    cache: SurfaceCache
    transfer: sp.csr_matrix | None
    miss: np.ndarray | None
    # analytic emitters' shadowed light (cache points (M, 3), each volume's probes (N, 9, 3)), valid
    # while `emitter_key` (which triangles, their radiance, the sample counts) is unchanged: a moved
    # point light leaves it as it was
    emitter_key: str = ""
    emitter_irradiance: np.ndarray | None = None
    emitter_stats: dict | None = None
    probe_emitter_sh: list | None = None
    # the capture's geometry-only part: per volume, the captured probes' texel hit records
    # (n_captured, 6 R^2, 4) float32 [code, distance, u, v] of `capture_method` ('raster', 'rays'),
    # so that a relight reshades them (surface cache + texel light) instead of rasterising or tracing
    capture_method: str = ""
    capture_hits: list | None = None
    # the edge refiner's part: per volume, the refined texels' sub-texel hit records
    # (capture_aa.EdgeHits: keys into the captured probes' texels, (K, n^2, 4) records) at n = edge_sub
    edge_sub: int = 0
    edge_hits: list | None = None
    # the folder the state was read from (`load_transport_state`): a relight that reuses all of its
    # geometry links that folder's `transport_geometry.npz` instead of writing it again
    source: Path | None = None
    # per volume, the captured probes' radial distance SH (n_captured, 9, 2) and octahedral moments
    # (n_captured, D, D, 2) float32, kept with the hits (geometry only): a relight that reshades the
    # hits in numpy (renderer/reshade.py) projects radiance only
    capture_depth: list | None = None
    # per volume, the captured texels' cache lookups (n_captured, 6 R^2, lookups.LOOKUP_WIDTH) float32
    # (geometry only; kept beside the hits when both fit the budget): the numpy reshade's sparse weights
    capture_lookups: list | None = None
    # per volume, the analytic emitters' part of the probes' SH gradient (N, 3, 9, 3), valid with
    # `emitter_key` as `probe_emitter_sh` is (None: the bake stored no gradients)
    probe_emitter_grad: list | None = None
    # per volume, the keys of `edge_hits` that the geometry file holds (the first bake's refined
    # texels); a relight that links that file writes only the others, to its state file
    edge_base: list | None = None

    def geometry_file(self) -> Path | None:
        """The source folder's `transport_geometry.npz`, when it has one (a split state)."""
        path = self.source / GEOMETRY_FILE if self.source is not None else None
        return path if path is not None and path.is_file() else None

    def apply_plans(self, volumes) -> list[ProbePlan]:
        """ProbePlans for `volumes` (the parsed specs the key was made from)."""
        return [ProbePlan(vol, p["grid_positions"], p["positions"], p["state"], p["backface_ratio"],
                          p["skipped_reason"], dict(p["reasons"])) for vol, p in zip(volumes, self.plans, strict=True)]


def emitter_key(emitters, settings: BakeSettings) -> str:
    """SHA-256 over what the analytic emitters' shadowed light depends on besides geometry."""
    h = hashlib.sha256(b"probebake-emitters-1")
    h.update(np.asarray(emitters.ids, np.int64).tobytes())
    h.update(np.asarray(emitters.radiance, np.float64).tobytes())
    h.update(np.packbits(np.asarray(emitters.gathered, bool)).tobytes())
    h.update(json.dumps([settings.emitter_shadow_samples, settings.probe_emitter_samples, settings.seed]).encode())
    return h.hexdigest()


def state_from_bake(key: str, plans: list[ProbePlan], cache: SurfaceCache, transfer, miss, emitters_key: str = "",
                    emitter_irradiance=None, emitter_stats=None, probe_emitter_sh=None) -> TransportState:
    return TransportState(key, [{"grid_positions": p.grid_positions, "positions": p.positions, "state": p.state,
                                 "backface_ratio": p.backface_ratio, "skipped_reason": p.skipped_reason,
                                 "reasons": dict(p.reasons)} for p in plans], cache, transfer, miss,
                          emitters_key, emitter_irradiance, emitter_stats, probe_emitter_sh)


_CACHE_ARRAYS = ("tri_base", "tri_level", "position", "normal", "triangle", "albedo", "emission", "valid",
                 "cut_offset", "cut_plane", "cut_mask")
_LIGHT_CACHE_ARRAYS = ("emission",)   # in the state file: a relight may change them (refresh_cache_emission)
_MEMBER_ARRAYS = ("point", "triangle", "area", "position", "normal")


def _narrow(a: np.ndarray) -> np.ndarray:
    """Integer arrays in the smallest of uint8 / int32 that holds them exactly (floats untouched:
    a relight must see the very same positions and planes); `_widen` restores int64."""
    if a.dtype.kind not in "iu" or not a.size:
        return a
    lo, hi = int(a.min()), int(a.max())
    for dtype in (np.uint8, np.int32):
        info = np.iinfo(dtype)
        if info.min <= lo and hi <= info.max:
            return a.astype(dtype)
    return a


@overload
def _widen(a: np.ndarray) -> np.ndarray: ...
@overload
def _widen(a: np.ndarray | None) -> np.ndarray | None: ...
def _widen(a: np.ndarray | None) -> np.ndarray | None:
    return a.astype(np.int64) if a is not None and a.dtype.kind in "iu" else a


def save_transport_state(out_dir: Path | str, state: TransportState) -> Path:
    """Write `transport_state.npz` and `transport_geometry.npz` into out_dir (no pickled objects)."""
    return finish_transport_state(begin_transport_state(out_dir, state), state.probe_emitter_sh)


def _fresh(path: Path) -> Path:
    """path, unlinked first: a file written in place must never be another folder's hard link."""
    path.unlink(missing_ok=True)
    return path


def begin_transport_state(out_dir: Path | str, state: TransportState, geometry_from: Path | None = None) -> Path:
    """Write the state, less its probes' emitter SH, capture and sub-texel hits, to
    `transport_geometry.tmp.npz` (geometry only: the cache's layout, the gather matrix, the
    plans) and `transport_state.tmp.npz` (the rest: meta, emission, emitter light) in out_dir and
    return the second's path: the bake writes them right after the bounces, so that the gather
    matrix can be freed before the capture (its arrays are written as they are, without a copy).
    geometry_from: an earlier bake's `transport_geometry.npz` of the same key with its capture
    hits (a relight that reused them): hard-linked (copied where links fail) instead of written."""
    arrays: dict[str, np.ndarray] = {}
    c = state.cache
    for name in _CACHE_ARRAYS:
        value = getattr(c, name)
        if value is not None and name not in _LIGHT_CACHE_ARRAYS:
            arrays[f"cache_{name}"] = _narrow(np.asarray(value))
    if c.members is not None:
        for name in _MEMBER_ARRAYS:
            arrays[f"members_{name}"] = _narrow(np.asarray(getattr(c.members, name)))
    if state.transfer is not None:
        t = state.transfer.tocsr()
        arrays.update(transfer_data=t.data.astype(np.float32, copy=False),
                      transfer_indices=t.indices.astype(np.int32, copy=False),
                      transfer_indptr=t.indptr.astype(np.int64), miss=np.asarray(state.miss, np.float64))
    if c.dilation is not None:   # `buried_dilation`, geometry only: the relight does not rebuild it
        d = c.dilation.tocsr()
        arrays.update(dilation_data=np.asarray(d.data, np.float64), dilation_indices=d.indices.astype(np.int32),
                      dilation_indptr=d.indptr.astype(np.int64))
    plan_meta = []
    for i, p in enumerate(state.plans):
        for name in ("grid_positions", "positions", "state", "backface_ratio"):
            arrays[f"plan{i}_{name}"] = np.asarray(p[name])
        plan_meta.append({"skipped_reason": p["skipped_reason"], "reasons": p["reasons"]})
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    geo_tmp = _fresh(Path(out_dir) / GEOMETRY_TMP_FILE)
    if geometry_from is not None:
        try:
            os.link(geometry_from, geo_tmp)
        except OSError:   # another file system, or links refused: a copy (the kernel's, no zip pass)
            shutil.copyfile(geometry_from, geo_tmp)
    else:
        arrays["meta_json"] = _meta_bytes({"version": STATE_VERSION, "key": state.key})
        write_npz(geo_tmp, arrays)
    light: dict[str, np.ndarray] = {f"cache_{name}": np.asarray(getattr(c, name)) for name in _LIGHT_CACHE_ARRAYS
                                    if getattr(c, name) is not None}
    if state.emitter_irradiance is not None:
        light["emitter_irradiance"] = np.asarray(state.emitter_irradiance, np.float64)

    meta = {"version": STATE_VERSION, "key": state.key, "spacing": c.spacing, "size": c.size,
            "cache_stats": {k: v for k, v in c.stats.items() if k != "warnings"},
            "cache_warnings": c.stats.get("warnings", []), "plans": plan_meta,
            "emitter_key": state.emitter_key, "emitter_stats": state.emitter_stats}
    light["meta_json"] = _meta_bytes(meta)
    tmp = _fresh(Path(out_dir) / STATE_TMP_FILE)
    write_npz(tmp, light)
    return tmp


def _meta_bytes(meta: dict | str) -> np.ndarray:
    return np.frombuffer(json.dumps(meta).encode(), np.uint8)


def finish_transport_state(tmp: Path, probe_emitter_sh: list | None, capture_method: str = "",
                           capture_hits: list | None = None, edge_sub: int = 0,
                           edge_hits: list[tuple[np.ndarray, list[np.ndarray], list[np.ndarray] | None]] | None = None,
                           geometry_linked: bool = False, capture_depth: list | None = None,
                           probe_emitter_grad: list | None = None, capture_lookups: list | None = None,
                           edge_base: list | None = None) -> Path:
    """Add each volume's probe emitter SH (N, 9, 3) and gradient (N, 3, 9, 3) and the edge
    refiner's sub-texel hits (n = edge_sub; keys (K,) and records as parts, `EdgeHits.join`) to the
    state (with their cache lookups when every volume's are there) and its capture hit records
    (n_captured, 6 R^2, 4) with their distance SH and moments (`TransportState.capture_depth`) and
    cache lookups (`capture_lookups`) to the geometry `begin_transport_state` wrote, and move both
    beside it as `transport_geometry.npz` and `transport_state.npz` (the state last: a folder
    holding it holds its geometry). geometry_linked: the geometry is an earlier bake's file with
    these very capture hits (`begin_transport_state(geometry_from=...)`), left as it is. The
    sub-texel hits go to the geometry written here, or, when it is linked, those not in that
    file's (edge_base: per volume its keys) to the state ("edge_more")."""
    arrays: dict[str, np.ndarray | list[np.ndarray]] = {}
    edges: dict[str, np.ndarray | list[np.ndarray]] = {}
    if edge_hits is not None and edge_sub >= 2 and capture_hits is not None and capture_method:
        prefix = "edge_more" if geometry_linked else "edge"
        if geometry_linked:   # what the linked file lacks
            edge_hits = [_without_keys(e, base) for e, base in
                         zip(edge_hits, edge_base or [np.zeros(0, np.int64)] * len(edge_hits), strict=True)]
        with_lookups = all(lookups is not None for _, _, lookups in edge_hits)
        for i, (keys, parts, lookups) in enumerate(edge_hits):
            edges[f"plan{i}_{prefix}_keys"] = np.asarray(keys, np.int64)
            edges[f"plan{i}_{prefix}_hits"] = [np.asarray(r, np.float32) for r in parts]
            if with_lookups and lookups is not None:
                edges[f"plan{i}_{prefix}_lookups"] = [np.asarray(lk, np.float32) for lk in lookups]
        edges[f"{prefix}_sub"] = np.array(edge_sub, np.int64)
        if geometry_linked:
            arrays.update(edges)
    if probe_emitter_sh is not None:
        arrays.update({f"plan{i}_emitter_sh": np.asarray(e_sh, np.float64) for i, e_sh in enumerate(probe_emitter_sh)})
    if probe_emitter_grad is not None:
        arrays.update({f"plan{i}_emitter_grad": np.asarray(g, np.float64) for i, g in enumerate(probe_emitter_grad)})
    geo_tmp = tmp.with_name(GEOMETRY_TMP_FILE)
    if capture_hits is not None and capture_method and not geometry_linked:
        geometry: dict[str, np.ndarray | list[np.ndarray]] = {
            **{f"plan{i}_capture_hits": np.asarray(h, np.float32) for i, h in enumerate(capture_hits)},
            "capture_method_json": _meta_bytes(capture_method)}
        if capture_lookups is not None:
            geometry.update({f"plan{i}_capture_lookups": np.asarray(lk, np.float32)
                             for i, lk in enumerate(capture_lookups)})
        if capture_depth is not None:
            for i, (dist_sh, moments) in enumerate(capture_depth):
                geometry[f"plan{i}_capture_dist_sh"] = np.asarray(dist_sh, np.float32)
                geometry[f"plan{i}_capture_moments"] = np.asarray(moments, np.float32)
        geometry.update(edges)
        write_npz(geo_tmp, geometry, mode="a")
    if arrays:
        write_npz(tmp, arrays, mode="a")
    geo_tmp.replace(tmp.with_name(GEOMETRY_FILE))
    path = tmp.with_name(STATE_FILE)
    tmp.replace(path)
    return path


def _without_keys(edges: tuple[np.ndarray, list[np.ndarray], list[np.ndarray] | None],
                  drop: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray] | None]:
    """`EdgeHits.join`'s (keys, record parts, lookup parts) less the texels whose keys are in drop."""
    keys, parts, lookups = edges
    gone = np.isin(keys, drop)
    if not gone.any():
        return edges
    keep_parts, keep_lookups, start = [], [], 0
    for i, part in enumerate(parts):
        keep = ~gone[start:start + len(part)]
        keep_parts.append(part[keep])
        if lookups is not None:
            keep_lookups.append(lookups[i][keep])
        start += len(part)
    return keys[~gone], keep_parts, keep_lookups if lookups is not None else None


def discard_transport_state(out_dir: Path | str) -> None:
    """Remove a state `begin_transport_state` wrote and no finish followed (a canceled bake)."""
    for name in (STATE_TMP_FILE, GEOMETRY_TMP_FILE):
        (Path(out_dir) / name).unlink(missing_ok=True)


def load_transport_state(bake_dir: Path | str) -> TransportState:
    """Read an earlier bake's `transport_state.npz` and `transport_geometry.npz` (a state written
    as one file, as before the split, reads too); SceneError when missing or unreadable."""
    path = Path(bake_dir) / STATE_FILE
    geo_path = Path(bake_dir) / GEOMETRY_FILE
    if not path.is_file():
        raise SceneError(f"{bake_dir} holds no {STATE_FILE} (baked with keep_transport_state false, or by an "
                         f"older version): bake again instead of relighting")
    geo: dict[str, np.ndarray] = {}
    try:
        data = read_npz(path)
        meta = json.loads(bytes(data.pop("meta_json")).decode())
        if geo_path.is_file():
            geo = read_npz(geo_path)
            geo_meta = json.loads(bytes(geo.pop("meta_json")).decode())
            if geo_meta.get("key") != meta.get("key") or geo_meta.get("version") != meta.get("version"):
                raise ValueError(f"{GEOMETRY_FILE} belongs to another bake than {STATE_FILE}")
            data.update(geo)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise SceneError(f"{path} is not a readable transport state: {exc}") from None
    if meta.get("version") != STATE_VERSION:
        raise SceneError(f"{path} is transport state version {meta.get('version')}, this build reads "
                         f"{STATE_VERSION}: bake again")
    kw: dict[str, Any] = {name: _widen(data.get(f"cache_{name}")) for name in _CACHE_ARRAYS}
    valid, cut = kw.pop("valid"), {k: kw.pop(k) for k in ("cut_offset", "cut_plane", "cut_mask")}
    cache = SurfaceCache(**kw, spacing=float(meta["spacing"]))
    cache.valid = valid
    cache.cut_offset, cache.cut_plane, cache.cut_mask = cut["cut_offset"], cut["cut_plane"], cut["cut_mask"]
    cache.stats = {**meta["cache_stats"], "warnings": meta["cache_warnings"]}
    if "members_point" in data:
        cache.members = ClusterMembers(*(_widen(data[f"members_{n}"]) for n in _MEMBER_ARRAYS))
    if "dilation_data" in data:
        cache.dilation = sp.csr_matrix((data["dilation_data"], data["dilation_indices"], data["dilation_indptr"]),
                                       shape=(cache.size, cache.size))
    transfer = miss = None
    if "transfer_data" in data:
        m = cache.size
        transfer = sp.csr_matrix((data["transfer_data"], data["transfer_indices"], data["transfer_indptr"]),
                                 shape=(m, m))
        miss = data["miss"]
    plans = []
    for i, p in enumerate(meta["plans"]):
        plans.append({**{n: data[f"plan{i}_{n}"] for n in ("grid_positions", "positions", "state",
                                                           "backface_ratio")}, **p})
    emitter_sh = [data[f"plan{i}_emitter_sh"] for i in range(len(plans))] \
        if plans and all(f"plan{i}_emitter_sh" in data for i in range(len(plans))) else None
    method, hits = "", None
    if "capture_method_json" in data and all(f"plan{i}_capture_hits" in data for i in range(len(plans))):
        method = json.loads(bytes(data["capture_method_json"]).decode())
        hits = [data[f"plan{i}_capture_hits"] for i in range(len(plans))]
    def edge_set(prefix: str) -> tuple[int, list[EdgeHits] | None]:
        if hits is None or f"{prefix}_sub" not in data or \
                not all(f"plan{i}_{prefix}_keys" in data for i in range(len(plans))):
            return 0, None
        sub = int(data[f"{prefix}_sub"])
        sets = [EdgeHits(data[f"plan{i}_{prefix}_keys"].astype(np.int64), data[f"plan{i}_{prefix}_hits"],
                         data.get(f"plan{i}_{prefix}_lookups")) for i in range(len(plans))]
        if any(e.records.shape[1:] != (sub * sub, 4) or len(e.keys) != len(e.records) for e in sets):
            raise SceneError(f"{path} holds sub-texel hit records of an inconsistent shape: bake again")
        if any(e.lookups is not None and e.lookups.shape != e.records.shape[:2] + (LOOKUP_WIDTH,) for e in sets):
            raise SceneError(f"{path} holds sub-texel cache lookups of an inconsistent shape: bake again")
        return sub, sets

    # the geometry file's sub-texel hits (an older state's are in its state file: no base then),
    # and those relights added in the state file ("edge_more": they replace the base at another n)
    edge_sub, edges = edge_set("edge")
    more_sub, more = edge_set("edge_more")
    base_keys = [e.keys if "edge_sub" in geo else np.zeros(0, np.int64) for e in edges] if edges is not None else None
    if more is not None and (edges is None or more_sub != edge_sub):
        edge_sub, edges, base_keys = more_sub, more, [np.zeros(0, np.int64)] * len(more)
    elif more is not None and edges is not None:
        edges = [e.union(m, disjoint=True) for e, m in zip(edges, more, strict=True)]
    depth = None
    if hits is not None and all(f"plan{i}_capture_dist_sh" in data and f"plan{i}_capture_moments" in data
                                for i in range(len(plans))):
        depth = [(data[f"plan{i}_capture_dist_sh"], data[f"plan{i}_capture_moments"]) for i in range(len(plans))]
        if any(len(d) != len(h) or len(m) != len(h) for (d, m), h in zip(depth, hits, strict=True)):
            raise SceneError(f"{path} holds capture distances of another probe count than its hits: bake again")
    lookups = None
    if depth is not None and hits is not None and all(f"plan{i}_capture_lookups" in data for i in range(len(plans))):
        lookups = [data[f"plan{i}_capture_lookups"] for i in range(len(plans))]
        if any(lk.shape != h.shape[:2] + (LOOKUP_WIDTH,) for lk, h in zip(lookups, hits, strict=True)):
            raise SceneError(f"{path} holds capture cache lookups of an inconsistent shape: bake again")
        if any(lk.size and int(np.ascontiguousarray(lk[..., :3]).view(np.int32).max()) >= cache.size
               for lk in lookups):
            raise SceneError(f"{path} holds capture cache lookups past its cache: bake again")
    emitter_grad = [data[f"plan{i}_emitter_grad"] for i in range(len(plans))] \
        if plans and all(f"plan{i}_emitter_grad" in data for i in range(len(plans))) else None
    return TransportState(meta["key"], plans, cache, transfer, miss, meta.get("emitter_key", ""),
                          data.get("emitter_irradiance"), meta.get("emitter_stats"), emitter_sh, method, hits,
                          edge_sub, edges, Path(bake_dir) if geo_path.is_file() else None,
                          capture_depth=depth, probe_emitter_grad=emitter_grad, capture_lookups=lookups,
                          edge_base=base_keys)


def relight_bake(scene: Scene, earlier_dir: Path | str, out_dir: Path | str, cameras: list[dict] | None = None,
                 settings: dict | None = None, progress=None, should_cancel=None) -> dict:
    """Bake `scene` (the earlier bake's geometry with other lights, emission strengths or sky)
    into out_dir reusing the earlier bake's classification, surface cache and gather matrix.
    Volumes, preset and settings are the earlier bake's; `settings` may change only
    `LIGHT_ONLY_SETTINGS`. Raises SceneError when the geometry differs (a full bake is needed)."""
    from .bake import bake_scene

    earlier = Path(earlier_dir)
    manifest_path = earlier / "manifest.json"
    if not manifest_path.is_file():
        raise SceneError(f"{earlier} is not a bake output folder (no manifest.json)")
    manifest = json.loads(manifest_path.read_text())
    overrides = dict(manifest.get("settings", {}))
    for key, value in (settings or {}).items():
        if key not in LIGHT_ONLY_SETTINGS and overrides.get(key) != value:
            raise ValueError(f"setting {key!r} changes geometry-derived state: a relight may change only "
                             f"{', '.join(LIGHT_ONLY_SETTINGS)}")
        overrides[key] = value
    specs = [{k: v[k] for k in ("name", "center", "half_extents", "rotation", "resolution", "priority",
                                "blend_distance")} for v in manifest["volumes"]]
    state = load_transport_state(earlier)
    return bake_scene(scene, specs, out_dir, preset=manifest.get("preset", "default"), settings=overrides,
                      cameras=cameras, progress=progress, should_cancel=should_cancel, reuse=state)
