"""Bake settings, the three presets and the preview camera, as pydantic models.

One field = one line, and its bounds are defined there, once: the CLI (`--settings`), the
service (`POST /v1/bakes` `settings`, `cameras`), OpenAPI and the renderer all validate
with these models, so a value the service accepts is a value the worker can bake. Upper
bounds keep every setting's own cost finite; what a combination of settings costs in
memory is estimated before a bake starts (`renderer.memory.estimate_bake_memory`).

Numbers are strict about kind: an int setting takes a whole number (3 or 3.0, not 3.5,
not true, not "3"), a float setting takes any finite number, a bool setting only true or
false. What each preset sets is in README's table.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)

from .environment import environment_spec

PRESETS = ("draft", "default", "high")


def _whole_number(value: Any) -> Any:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError("must be a whole number")
    if isinstance(value, float):
        if not math.isfinite(value) or value != int(value):
            raise ValueError("must be a whole number")
        return int(value)
    return value


def _number(value: Any) -> Any:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError("must be a number")
    return value


Int = Annotated[int, BeforeValidator(_whole_number)]
Float = Annotated[float, BeforeValidator(_number), Field(allow_inf_nan=False)]
Bool = StrictBool


class SettingsError(ValueError):
    """A bad bake setting; the message names it (`setting 'gather_rays' must be <= 1024 ...`)."""


class BakeSettings(BaseModel):
    """Everything that changes a bake's result (part of the cache key). Bounds are inclusive
    unless `gt`/`lt`."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    cube_resolution: Int = Field(32, ge=4, le=256, description="capture face size R (texels)")
    cache_density: Float = Field(64.0, gt=0, le=4096, description="surface-cache lattice points per scene diagonal")
    cache_max_points: Int = Field(400_000, ge=1_000, le=50_000_000, description="cap on surface-cache points (density lowered to fit, with a warning)")  # noqa: E501
    cache_max_level: Int = Field(64, ge=1, le=512, description="cap on one triangle's lattice level (steps along its longest edge)")  # noqa: E501
    cache_refine_rounds: Int = Field(3, ge=0, le=8, description="times a triangle whose cut cells hold a piece with no lattice point of its own may double its level, within cache_max_points (0: off; Sponza's sealed gallery needs it, see docs/ARCHITECTURE.md)")  # noqa: E501
    gather_rays: Int = Field(64, ge=4, le=1024, description="cosine rays per cache point per gather")
    emitter_shadow_samples: Int = Field(32, ge=1, le=1024, description="shadow rays per (cache point, emitter triangle)")  # noqa: E501
    probe_emitter_samples: Int = Field(64, ge=1, le=4096, description="shadow rays per (probe, emitter triangle)")
    analytic_emitters_max: Int = Field(256, ge=1, le=65_536, description="brightest emissive triangles treated as area lights")  # noqa: E501
    shadow_ray_budget: Int = Field(16_000_000, ge=1_000, le=1_000_000_000, description="caps analytic emitters x (cache points + probes) x samples")  # noqa: E501
    bounce_tolerance: Float = Field(1e-4, gt=0, lt=1, description="stop when the largest relative change is below this")
    max_bounces: Int = Field(200, ge=0, le=10_000, description="most bounce iterations")
    classify_rays: Int = Field(64, ge=8, le=1024, description="rays per lattice point for inside/empty tests")
    backface_threshold: Float = Field(0.25, gt=0, le=1, description="fraction of back-face hits that marks 'inside'")
    relocation_max_fraction: Float = Field(1.0, ge=0, le=1, description="farthest relocation, of the smallest cell size")  # noqa: E501
    reach_cells: Float = Field(2.0, gt=0, le=64, description="'no geometry within reach': nothing within this many cells")  # noqa: E501
    include_punctual_direct: Bool = Field(False, description="store punctual lights' direct light in the SH too")
    capture_empty_probes: Bool = Field(False, description="capture probes with no geometry within reach")
    depth: Literal["octahedral", "sh"] = Field("octahedral", description="octahedral moments, or the seed's SH depth (comparison)")  # noqa: E501
    depth_resolution: Int = Field(16, ge=4, le=64, description="octahedral interior texels per side (+1 border each side)")  # noqa: E501
    probe_gradients: Bool = Field(True, description="store each probe's translational SH gradient (probes.npz v{i}_sh_gradient) so sampling extrapolates it towards the receiver (renderer/sh_gradient.py)")  # noqa: E501
    sh_windowing: Literal["adaptive", "none"] = Field("adaptive", description="per-probe Laplacian window so irradiance >= 0, or none")  # noqa: E501
    auto_probes_per_axis: Int = Field(8, ge=2, le=64, description="probes per axis of 'auto' volumes")
    batch_probes: Int = Field(128, ge=1, le=1024, description="probes captured per instanced draw")
    ray_backend: Literal["auto", "gl", "embree"] = Field("auto", description="gl (compute shader), embree (CPU), auto")  # noqa: E501
    seed: Int = Field(0, ge=0, le=2**63 - 1, description="random seed (a bake is repeatable bit for bit)")
    auto_detail: Bool = Field(True, description="'auto': finer lattices around objects inside enclosures")
    capture_edge_samples: Int = Field(4, ge=0, le=8, description="sub-texels per side traced in the cube texels at a radiance edge, their mean replacing the centre sample (anti-aliasing; 0 or 1: off)")  # noqa: E501
    capture_edge_contrast: Float = Field(0.5, gt=0, le=100, description="a texel is at an edge when its radiance second difference along s or t exceeds this x the probe's mean radiance")  # noqa: E501
    capture_edge_inner_contrast: Float = Field(0.25, ge=0, le=100, description="adaptive anti-aliasing (capture_edge_samples >= 3): an edge texel traces its 4 corner sub-texels first and the rest of its pattern only where their second difference through its centre along either diagonal exceeds this x the probe's mean radiance in any channel (a step inside the texel); elsewhere it is the corners' solid-angle mean (0: always the full pattern)")  # noqa: E501
    capture_method: Literal["auto", "raster", "rays"] = Field("auto", description="cube capture: raster, rays (texel rays through the ray backend), auto (by device and scene size)")  # noqa: E501
    # the sky (renderer/environment.py): None (the scene's own, else black), {"color": [r, g, b]},
    # {"image": NAME, "intensity", "rotation_deg"} or {"from_scene": true}
    environment: dict | None = Field(None, description="the sky: {color: [r, g, b]}, {image: NAME, intensity, rotation_deg} or {from_scene: true}")  # noqa: E501
    sky_probe_strata: Int = Field(4096, ge=64, le=65_536, description="sky strata per probe (one ray each, edges refined)")  # noqa: E501
    sky_cache: Literal["gather", "strata"] = Field("gather", description="cache sky: the gather's escaping rays, or strata")  # noqa: E501
    sky_cache_rays: Int = Field(0, ge=0, le=4096, description="sky_cache gather: extra any-hit cosine rays per cache point (pooled)")  # noqa: E501
    sky_guide_rays: Int = Field(32, ge=0, le=4096, description="sky_cache gather: guided any-hit rays per cache point towards the sky its neighbours saw (0: none)")  # noqa: E501
    sky_cache_strata: Int = Field(128, ge=32, le=16_384, description="sky_cache strata: strata per cache point")
    sky_edge_rays: Int = Field(16, ge=1, le=256, description="sub-stratum rays in a stratum at a visibility edge")
    keep_transport_state: Bool = Field(True, description="write transport_state.npz: what relight reuses")
    # renderer/target_error.py: None bakes this preset as it is
    target_error: Float | None = Field(None, ge=1e-4, le=0.5, description="SH relative error to reach: bake the accuracy levels coarse, draft, default, high until the estimate is at or below it (stats.json target_error)")  # noqa: E501

    @field_validator("environment", mode="before")
    @classmethod
    def _environment(cls, value: Any) -> Any:
        return environment_spec(value)

    @classmethod
    def from_preset(cls, preset: str = "default", overrides: dict | None = None) -> BakeSettings:
        """The preset's values with `overrides` on top; SettingsError names a bad preset or setting."""
        if preset not in PRESETS:
            raise SettingsError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
        if overrides is not None and not isinstance(overrides, dict):
            raise SettingsError("settings must be a JSON object of setting: value")
        try:
            return cls.model_validate({**_PRESET_VALUES[preset], **(overrides or {})})
        except ValidationError as exc:
            raise SettingsError(settings_error_message(exc)) from None

    def as_dict(self) -> dict:
        return self.model_dump(mode="json")


def settings_error_message(exc: ValidationError) -> str:
    """The first error of a BakeSettings validation as one line naming the setting."""
    parts = []
    for err in exc.errors()[:3]:
        name = ".".join(str(p) for p in err.get("loc", ()) if not str(p).startswith("function-")) or "settings"
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        if err.get("type") == "extra_forbidden":
            parts.append(f"unknown setting {name!r}")
        else:
            got = err.get("input")
            parts.append(f"setting {name!r} {_phrase(msg)} (got {got!r})")
    return "; ".join(parts)


def _phrase(msg: str) -> str:
    """pydantic's 'Input should be less than or equal to 1024' -> 'must be <= 1024'."""
    for long, short in (("Input should be less than or equal to", "must be <="),
                        ("Input should be greater than or equal to", "must be >="),
                        ("Input should be less than", "must be <"), ("Input should be greater than", "must be >"),
                        ("Input should be", "must be")):
        if msg.startswith(long):
            return short + msg[len(long):]
    return msg


def _optional_fields(model: type[BaseModel]) -> dict[str, Any]:
    """Every field of `model` as an optional field with the same type, bounds and description."""
    out = {}
    for name, info in model.model_fields.items():
        kind = Annotated[info.annotation, *info.metadata] if info.metadata else info.annotation
        annotation = kind | None  # type: ignore[operator]
        out[name] = (annotation, Field(None, description=f"{info.description} (default {info.default!r})"))
    return out


BakeSettingsOverrides = create_model(  # the same fields, each optional: what a request may override
    "BakeSettingsOverrides",
    __config__=ConfigDict(extra="forbid"),
    __doc__="Overrides of the preset's bake settings; each one bounded as in `renderer.settings.BakeSettings`.",
    **_optional_fields(BakeSettings),
)


_PRESET_VALUES: dict[str, dict[str, Any]] = {
    # shadow_ray_budget scales as each preset's cost per emitter triangle does (cache points ~ density^2
    # x samples, probes x samples), so that a denser preset never gathers (rasterises, aliased) an
    # emitter triangle that a sparser one integrates exactly (tests/test_presets.py): draft's at most
    # (28/64)^2 x 8/32 of default's, high's at least (128/64)^2 x 64/32 = 8x
    # draft's 32 gather rays (64 until issue 12): bench.run --quick SH error within 0.06 points of 64's on six
    # of its seven scenes (godot_occlusion_room 0.82% -> 1.00%), transport about half the time.
    # draft's density 28 (24 until the lookups read the shrunk points where they lie, issue 12): at 24 the
    # coarse lattice's darkening no longer cancelled against that stretch (two_rooms 0.36% -> 0.56%);
    # 28: 0.44%, cornell_room 0.90% -> 0.82%, bevy_pccm_room 2.22% -> 1.92% (32: 0.30 / 0.80 / 1.71%);
    # its shadow_ray_budget 0.5 M -> 0.68 M with it ((28/24)^2: its cost per emitter)
    # probe_gradients off in draft: its probes' error is their own SH's, not the sampling's
    # capture_edge_inner_contrast (the adaptive edge refinement, issue 12): default's 0.25 moved bench.capture_aa's
    # SH by <= 0.045% from the full pattern's (bevy_pccm_room; <= 5% of what the refinement itself moves them
    # on 7 of its 8 cases, their reference noise 0.08-0.36%) with 20-47% fewer edge rays (Sponza 1 m: 20%);
    # 0.5: <= 0.10% and 30% fewer on Sponza. high 0.125; draft's 2 x 2 pattern is its corners (no adaptive step)
    "draft": dict(cube_resolution=16, cache_density=28.0, gather_rays=32, emitter_shadow_samples=8,
                  probe_gradients=False, probe_emitter_samples=16, shadow_ray_budget=680_000, bounce_tolerance=1e-3,
                  max_bounces=100, classify_rays=32, auto_probes_per_axis=4, sky_probe_strata=512,
                  sky_cache_strata=64, sky_edge_rays=9, sky_guide_rays=16, capture_edge_samples=2),
    "default": {},
    # high's lattice-level cap grows with its density (default's 64 at 64 per diagonal): capped at 64,
    # cornellbox_vinc3r's 4 m walls got a lattice coarser than the spacing and high baked 5.2% SH
    # error against default's 1.1% (band 0 4.9% too bright; default + cache_density=128 alone: 4.1%);
    # uncapped, 0.80% (issue 12; the capped lattice's bias itself is transport's to find)
    "high": dict(cube_resolution=64, cache_density=128.0, cache_max_level=128, gather_rays=128,
                 emitter_shadow_samples=64,
                 probe_emitter_samples=128, shadow_ray_budget=128_000_000, bounce_tolerance=1e-5,
                 max_bounces=400, classify_rays=128, auto_probes_per_axis=12, sky_probe_strata=8192,
                 sky_cache_strata=512, sky_edge_rays=64, sky_guide_rays=64, capture_edge_inner_contrast=0.125),
}


# --------------------------------------------------------------------------- the camera

FiniteFloat = Annotated[float, BeforeValidator(_number), Field(allow_inf_nan=False)]
Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]


class Camera(BaseModel):
    """CAMERA.json: a perspective camera for a preview image (world space, metres, degrees)."""

    model_config = ConfigDict(extra="forbid")

    eye: Vec3 = Field(description="camera position")
    target: Vec3 = Field(description="the point looked at; must differ from eye")
    up: Vec3 = Field((0.0, 1.0, 0.0), description="up direction; not zero, not parallel to target - eye")
    fov_y: FiniteFloat = Field(60.0, ge=1, le=170, description="vertical field of view, degrees")
    name: str | None = Field(None, max_length=200)

    @model_validator(mode="after")
    def _check_frame(self) -> Camera:
        view = [t - e for e, t in zip(self.eye, self.target, strict=True)]
        length = math.sqrt(sum(c * c for c in view))
        if not length > 1e-9 * (1.0 + math.sqrt(sum(c * c for c in self.eye))):
            raise ValueError("eye and target must differ")
        u = self.up
        f = [c / length for c in view]
        cross = (f[1] * u[2] - f[2] * u[1], f[2] * u[0] - f[0] * u[2], f[0] * u[1] - f[1] * u[0])
        if math.sqrt(sum(c * c for c in cross)) < 1e-6 * max(math.sqrt(sum(c * c for c in u)), 1e-300):
            raise ValueError("up must not be zero or parallel to the view direction")
        return self

    def to_spec(self) -> dict[str, Any]:
        """The plain CAMERA.json dict (floats, lists; no name when absent)."""
        return self.model_dump(mode="json", exclude_none=True)


def camera_error_message(exc: ValidationError) -> str:
    """A camera's first validation error as one line: `camera: eye must be ...`."""
    err = exc.errors()[0]
    loc = [str(p) for p in err.get("loc", ())]
    msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
    if err.get("type") == "extra_forbidden":
        return f"camera: unknown field(s) {', '.join(loc)}"
    if loc and loc[0] in ("eye", "target", "up"):
        if err.get("type") == "missing" and len(loc) == 1:
            return f"camera: {loc[0]} is required (a list of 3 numbers)"
        return f"camera: {loc[0]} must be a list of 3 finite numbers ({msg})"
    if loc and loc[0] == "fov_y":
        return f"camera: fov_y must be a number of degrees within 1..170 ({msg}, got {err.get('input')!r})"
    return f"camera: {'.'.join(loc) + ': ' if loc else ''}{msg}"
