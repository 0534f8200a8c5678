"""Bake settings and the three presets (what each sets is documented in README's table)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from .environment import environment_spec

PRESETS = ("draft", "default", "high")


@dataclass
class BakeSettings:
    """Everything that changes a bake's result (part of the cache key)."""

    cube_resolution: int = 32            # capture face size R (texels)
    cache_density: float = 64.0          # surface-cache lattice points per scene diagonal
    cache_max_points: int = 400_000      # cap on surface-cache points (density lowered to fit, with a warning)
    cache_max_level: int = 64            # cap on one triangle's lattice level (steps along its longest edge)
    gather_rays: int = 64                # cosine rays per cache point per gather
    emitter_shadow_samples: int = 32     # shadow rays per (cache point, emitter triangle)
    probe_emitter_samples: int = 64      # shadow rays per (probe, emitter triangle)
    analytic_emitters_max: int = 256     # brightest emissive triangles treated as area lights
    shadow_ray_budget: int = 16_000_000  # caps analytic emitters x (cache points + probes) x samples
    bounce_tolerance: float = 1e-4       # stop when the largest relative change is below this
    max_bounces: int = 200
    classify_rays: int = 64              # rays per lattice point for inside/empty tests
    backface_threshold: float = 0.25     # fraction of back-face hits that marks "inside"
    relocation_max_fraction: float = 0.5  # of the smallest cell size
    reach_cells: float = 2.0             # "no geometry within reach": nothing within this many cells
    include_punctual_direct: bool = False
    capture_empty_probes: bool = False
    depth: str = "octahedral"            # or "sh" (the seed's SH depth, for comparison)
    depth_resolution: int = 16           # octahedral interior texels per side (+1 border each side)
    sh_windowing: str = "adaptive"       # "adaptive": per-probe Laplacian window so irradiance >= 0; "none"
    auto_probes_per_axis: int = 8
    auto_detail: bool = True             # `auto`: finer lattices around objects inside enclosures
    batch_probes: int = 128
    ray_backend: str = "auto"            # "gl" (compute shader), "embree" (CPU), "auto"
    seed: int = 0
    # the sky (renderer/environment.py): None (the scene's own, else black), {"color": [r, g, b]},
    # {"image": NAME, "intensity", "rotation_deg"} or {"from_scene": true}
    environment: dict | None = None
    sky_probe_strata: int = 2048         # sky strata per probe (one ray each, edges refined)
    sky_cache: str = "gather"            # cache sky: "gather" (the gather's escaping rays) or "strata"
    sky_cache_rays: int = 0              # sky_cache "gather": extra any-hit cosine rays per cache point (pooled)
    sky_cache_strata: int = 128          # sky_cache "strata": strata per cache point (sphere; half traced)
    sky_edge_rays: int = 16              # sub-stratum rays in a stratum at a visibility edge (square)

    @classmethod
    def from_preset(cls, preset: str = "default", overrides: dict | None = None) -> BakeSettings:
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
        base = cls(**_PRESET_VALUES[preset])
        if overrides:
            known = {f.name: f for f in fields(cls)}
            for key, value in overrides.items():
                if key not in known:
                    raise ValueError(f"unknown setting {key!r}")
                default = getattr(base, key)
                try:
                    if isinstance(default, bool):
                        if not isinstance(value, bool):
                            raise TypeError
                    elif isinstance(default, int):
                        if isinstance(value, bool) or int(value) != value:
                            raise TypeError
                        value = int(value)
                    elif isinstance(default, float):
                        value = float(value)
                    elif isinstance(default, str):
                        value = str(value)
                except (TypeError, ValueError):
                    raise ValueError(f"setting {key!r} must be a {type(default).__name__}") from None
                setattr(base, key, value)
        base.validate()
        return base

    def validate(self) -> None:
        self.environment = environment_spec(self.environment)
        checks = [
            (64 <= self.sky_probe_strata <= 65_536, "sky_probe_strata must be within 64..65536"),
            (32 <= self.sky_cache_strata <= 16_384, "sky_cache_strata must be within 32..16384"),
            (1 <= self.sky_edge_rays <= 256, "sky_edge_rays must be within 1..256"),
            (self.sky_cache in ("gather", "strata"), "sky_cache must be 'gather' or 'strata'"),
            (0 <= self.sky_cache_rays <= 4096, "sky_cache_rays must be within 0..4096"),
            (4 <= self.cube_resolution <= 256, "cube_resolution must be within 4..256"),
            (0 < self.cache_density <= 4096, "cache_density must be within (0, 4096]"),
            (1_000 <= self.cache_max_points <= 50_000_000, "cache_max_points must be within 1000..50000000"),
            (1 <= self.cache_max_level <= 512, "cache_max_level must be within 1..512"),
            (1 <= self.analytic_emitters_max <= 65_536, "analytic_emitters_max must be within 1..65536"),
            (self.shadow_ray_budget >= 1_000, "shadow_ray_budget must be >= 1000"),
            (self.gather_rays >= 4, "gather_rays must be >= 4"),
            (self.emitter_shadow_samples >= 1 and self.probe_emitter_samples >= 1,
             "shadow sample counts must be >= 1"),
            (0 < self.bounce_tolerance < 1, "bounce_tolerance must be within (0, 1)"),
            (0 <= self.max_bounces <= 10_000, "max_bounces must be within 0..10000"),
            (self.classify_rays >= 8, "classify_rays must be >= 8"),
            (0 < self.backface_threshold <= 1, "backface_threshold must be within (0, 1]"),
            (self.depth in ("octahedral", "sh"), "depth must be 'octahedral' or 'sh'"),
            (self.sh_windowing in ("adaptive", "none"), "sh_windowing must be 'adaptive' or 'none'"),
            (4 <= self.depth_resolution <= 64, "depth_resolution must be within 4..64"),
            (2 <= self.auto_probes_per_axis <= 64, "auto_probes_per_axis must be within 2..64"),
            (1 <= self.batch_probes <= 1024, "batch_probes must be within 1..1024"),
            (self.ray_backend in ("auto", "gl", "embree"), "ray_backend must be auto, gl or embree"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def as_dict(self) -> dict:
        return asdict(self)


_PRESET_VALUES = {
    "draft": dict(cube_resolution=16, cache_density=24.0, gather_rays=64, emitter_shadow_samples=8,
                  probe_emitter_samples=16, shadow_ray_budget=4_000_000, bounce_tolerance=1e-3,
                  max_bounces=100, classify_rays=32, auto_probes_per_axis=4, sky_probe_strata=512,
                  sky_cache_strata=64, sky_edge_rays=9),
    "default": {},
    "high": dict(cube_resolution=64, cache_density=128.0, gather_rays=128, emitter_shadow_samples=64,
                 probe_emitter_samples=128, shadow_ray_budget=64_000_000, bounce_tolerance=1e-5,
                 max_bounces=400, classify_rays=128, auto_probes_per_axis=12, sky_probe_strata=8192,
                 sky_cache_strata=512, sky_edge_rays=64),
}
