"""A bake's peak memory, estimated before it starts (issue 13: bounded work for every input).

`estimate_bake_memory` adds up what the bake holds at its largest moment, from the numbers
known before it runs: triangles, probes, settings and (when known) the surface cache's size.
The terms follow the allocations that grow with an input or a setting; the work that is
chunked (classification rays, gather rays, emitter shadow rays, buried-side rays) costs a
constant per chunk. `bench/memory_estimate.py` measures the estimate against real peak RSS
(bench/results/memory_estimate.json); the constants below were set from it so that the
estimate stays above the measured peak. The service refuses a bake whose estimate passes
PROBEBAKE_MAX_BAKE_MEMORY (413 `bake_memory`), and the worker checks again once the cache's
real size is known.
"""

from __future__ import annotations

from dataclasses import dataclass

from .lookups import LOOKUP_BYTES
from .settings import BakeSettings
from .target_error import finest_level

MIB = 1 << 20
BASE_BYTES = 480 * MIB             # interpreter, numpy/scipy, GL context, Embree, shaders, and what glibc's
#   per-thread malloc arenas keep after frees (the same small bake peaked at 390-880 MiB from run to run)
PER_TRIANGLE_BYTES = 3_000         # scene arrays, local copies, BVH / Embree (+ its two tie copies, ~180 B each:
#   renderer/raycast.py), GL buffers, per-triangle tables
PER_CACHE_POINT_BYTES = 600        # position, normal, albedo, emission, radiance, lookups, bounce vectors
GATHER_BYTES_PER_RAY = 80          # per cache point and gather ray: compact records + CSR blocks + the stacked matrix
SKY_ESCAPE_BYTES_PER_RAY = 80      # sky_guide_rays: per escaped gather ray its row, direction, radiance, order
CHUNK_TRANSIENT_BYTES = 300 * MIB  # one chunk of ~1-2M rays (origins, directions, hits, lookups), any stage
PER_PROBE_BYTES = 1_500            # lattice, positions, states, ratios, SH, per-probe stats
CLASSIFY_BYTES_PER_RAY = 48        # per probe and classify ray, kept for the inside probes (relocation)
# capture atlas: GL targets (radiance, aux and barycentrics RGBA32F + depth), their float readbacks, and
# the texel light's per-texel arrays (hit points, directions, normals, codes: ~120 B; renderer/texel_light.py)
ATLAS_BYTES_PER_TEXEL = 256
HIT_RECORD_BYTES = 16              # per captured texel kept for a relight (renderer/relight.py's capture_hits)
KEEP_HITS_MAX_BYTES = 512 * MIB    # ... up to this much (renderer/bake.py; beyond it a relight captures again)
# and, within the same budget, the edge refiner's sub-texel hits: n^2 records and a key per refined
# texel, about this fraction of the texels (bench scenes 9-22%, Sponza's 1 m lattice 19%)
EDGE_TEXEL_FRACTION = 0.2
PREVIEW_BYTES = 200 * MIB          # 512 x 512 G-buffers, candidate grid, images


@dataclass
class MemoryEstimate:
    """bytes : the estimated peak; parts : bytes per term (what dominates)."""

    bytes: int
    parts: dict[str, int]

    def largest(self) -> str:
        return max(self.parts, key=self.parts.__getitem__)


class BakeTooLarge(ValueError):
    """The bake's estimated peak memory passes the configured budget."""

    code = "bake_memory"

    def __init__(self, estimate: MemoryEstimate, limit: int):
        self.estimate, self.limit = estimate, limit
        super().__init__(
            f"the bake would need about {estimate.bytes / 2**30:.2f} GiB of memory (mostly "
            f"{estimate.largest()}), over the limit of {limit / 2**30:.2f} GiB (PROBEBAKE_MAX_BAKE_MEMORY): "
            "use fewer probes, a smaller preset, or lower the setting named")


def peak_rss_bytes() -> int:
    """This process's own peak resident memory: /proc/self/status VmHWM (the address space's
    high-water mark, new with every exec). Not getrusage's ru_maxrss: Linux keeps that across
    execve, so a process spawned by a 1.5 GB parent reports the parent's 1.5 GB. Elsewhere
    (no /proc) ru_maxrss is all there is."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def cache_points_bound(triangles: int, settings: BakeSettings) -> int:
    """The most surface-cache points a scene of `triangles` can get: two sides per triangle at
    the largest lattice level, capped by `cache_max_points` (the layout lowers its density to fit)."""
    level = settings.cache_max_level
    per_side = (level + 1) * (level + 2) // 2
    return int(min(settings.cache_max_points, 2 * max(triangles, 1) * per_side))


def estimate_bake_memory(triangles: int, probes: int, settings: BakeSettings, cameras: int = 0,
                         cache_points: int | None = None) -> MemoryEstimate:
    """Estimated peak bytes of a bake of `probes` lattice points (all volumes, before
    classification) on a scene of `triangles`; `cache_points` None: the bound above. With
    target_error, the finest level the ladder may bake (renderer/target_error.py)."""
    s = finest_level(settings)
    points = cache_points_bound(triangles, s) if cache_points is None else int(cache_points)
    d = s.depth_resolution
    per_probe_out = 9 * 3 * 8 + 9 * 2 * 8 + d * d * 2 * 8            # SH, SH depth, moments (float64)
    write = probes * (d * d * 2 * 8 * 2 + (d + 2) ** 2 * 2 * 12)      # dilated copies, bordered float64 + float32
    atlas = s.batch_probes * 6 * s.cube_resolution ** 2 * ATLAS_BYTES_PER_TEXEL
    parts = {
        "base": BASE_BYTES,
        "scene": triangles * PER_TRIANGLE_BYTES,
        "cache": points * PER_CACHE_POINT_BYTES,
        "gather matrix (gather_rays x cache points)": points * s.gather_rays * GATHER_BYTES_PER_RAY,
        # a sky's guide keeps the gather's escaped rays (at most all of them) beside the matrix
        "sky guide (escaped gather rays)": (points * s.gather_rays * SKY_ESCAPE_BYTES_PER_RAY
                                            if s.environment and s.sky_cache == "gather" and s.sky_guide_rays else 0),
        "probes": probes * (PER_PROBE_BYTES + per_probe_out),
        "classification (classify_rays x probes)": probes * s.classify_rays * CLASSIFY_BYTES_PER_RAY,
        "capture atlas (batch_probes x cube_resolution^2)": atlas,
        # kept from the capture to the state's end (keep_transport_state): probes x 6 R^2 hit records
        # with their cache lookups, and the refined texels' sub-texel records with theirs
        "capture hit records (probes x cube_resolution^2)":
            min(int(probes * 6 * s.cube_resolution ** 2 * (HIT_RECORD_BYTES + LOOKUP_BYTES + (
                EDGE_TEXEL_FRACTION * (s.capture_edge_samples ** 2 * (HIT_RECORD_BYTES + LOOKUP_BYTES) + 8)
                if s.capture_edge_samples >= 2 else 0.0))), KEEP_HITS_MAX_BYTES)
            if s.keep_transport_state else 0,
        "write (depth_resolution^2 x probes)": write,
        "ray chunks": CHUNK_TRANSIENT_BYTES,
        "previews": PREVIEW_BYTES if cameras else 0,
    }
    # stages come one after another: only the largest stage-local term counts, on top of what persists
    # and of one chunk of rays in flight (every stage traces in chunks while it holds its own arrays)
    # the gather matrix is freed after the bounces (relight's transport_state.npz is written then,
    # from the matrix's own arrays, without a copy)
    persistent: tuple[str, ...] = ("base", "scene", "cache", "probes", "ray chunks",
                                   "capture hit records (probes x cube_resolution^2)")
    # the sky guide's escapes live with the gather matrix (built during the gather, freed after the guide)
    coexist = {"gather matrix (gather_rays x cache points)": "sky guide (escaped gather rays)"}
    local = [k for k in parts if k not in persistent and k not in coexist.values()]
    stage = {k: parts[k] + (parts[coexist[k]] if k in coexist else 0) for k in local}
    total = sum(parts[k] for k in persistent) + max(stage.values())
    return MemoryEstimate(int(total), {k: int(v) for k, v in parts.items()})


def check_bake_memory(estimate: MemoryEstimate, limit: int | None) -> None:
    """Raise BakeTooLarge when `limit` (bytes) is set and the estimate passes it."""
    if limit is not None and limit > 0 and estimate.bytes > limit:
        raise BakeTooLarge(estimate, limit)
