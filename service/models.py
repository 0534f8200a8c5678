"""The HTTP API's schema: one pydantic model family per resource (OpenAPI is generated from these).

`VolumeSpec` and `CameraSpec` are CONTRACT.md's JSON objects; the CLI validates its files with the
same models, so a spec the service accepts is a spec the CLI accepts. Validation here catches what a
person can fix before any work is queued: non-finite numbers, empty boxes, too few probes per axis,
rotations that are not unit quaternions.
"""

from __future__ import annotations

import math
from datetime import datetime
from enum import StrEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from renderer.settings import BakeSettingsOverrides, Camera

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
SceneId = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$", description="SHA-256 of the uploaded file")]
Preset = Literal["draft", "default", "high"]


class ErrorInfo(BaseModel):
    code: str = Field(description="stable machine-readable error code, e.g. `scene_invalid`")
    message: str = Field(description="what went wrong, for a person")


class ErrorBody(BaseModel):
    """Every 4xx (and the 5xx that would be a bug) has this body."""

    detail: ErrorInfo


class VolumeSpec(BaseModel):
    """A probe volume: an AABB (`min`, `max`) or an oriented box (`center`, `half_extents`,
    `rotation`), with `resolution` (probes per axis) or `spacing` (metres between probes)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"name": "hall", "min": [-5, 0, -5], "max": [5, 4, 5], "resolution": [8, 4, 8]}]
        },
    )

    name: str | None = Field(None, max_length=200)
    min: Vec3 | None = None
    max: Vec3 | None = None
    center: Vec3 | None = None
    half_extents: Vec3 | None = None
    rotation: tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat] | None = Field(
        None, description="unit quaternion x y z w; identity when absent"
    )
    resolution: tuple[int, int, int] | None = Field(None, description="probes per axis, each >= 2")
    spacing: FiniteFloat | None = Field(None, description="metres between probes, > 0")
    priority: int = Field(0, description="higher wins where volumes overlap")
    blend_distance: FiniteFloat | None = Field(None, ge=0, description="fade width at the border, metres")

    @model_validator(mode="after")
    def _check_box(self) -> VolumeSpec:
        aabb = self.min is not None or self.max is not None
        obb = self.center is not None or self.half_extents is not None
        if aabb and obb:
            raise ValueError("give either min/max or center/half_extents, not both")
        if aabb:
            if self.min is None or self.max is None:
                raise ValueError("an AABB needs both min and max")
            if not all(lo < hi for lo, hi in zip(self.min, self.max, strict=True)):
                raise ValueError(f"min must be < max on every axis (min {list(self.min)}, max {list(self.max)})")
        elif obb:
            if self.center is None or self.half_extents is None:
                raise ValueError("an oriented box needs both center and half_extents")
            if not all(h > 0 for h in self.half_extents):
                raise ValueError(f"half_extents must be > 0 on every axis (got {list(self.half_extents)})")
        else:
            raise ValueError("a volume needs min/max or center/half_extents")
        if not all(math.isfinite(e) for e in self.extent):
            raise ValueError("the box is too large: its size overflows (use metres, within about 1e300)")
        if self.resolution is not None and self.spacing is not None:
            raise ValueError("give either resolution or spacing, not both")
        if self.resolution is None and self.spacing is None:
            raise ValueError("a volume needs resolution (probes per axis) or spacing (metres)")
        if self.resolution is not None and not all(n >= 2 for n in self.resolution):
            raise ValueError(f"resolution must be >= 2 on every axis (got {list(self.resolution)})")
        if self.spacing is not None and not self.spacing > 0:
            raise ValueError(f"spacing must be > 0 (got {self.spacing})")
        if self.rotation is not None:
            norm = math.sqrt(sum(c * c for c in self.rotation))
            if abs(norm - 1.0) > 1e-3:
                raise ValueError(f"rotation must be a unit quaternion x y z w (its norm is {norm:.6g})")
            self.rotation = tuple(c / norm for c in self.rotation)  # type: ignore[assignment]
        return self

    @property
    def extent(self) -> tuple[float, float, float]:
        """Full size of the box along its own axes, metres."""
        if self.min is not None and self.max is not None:
            return tuple(hi - lo for lo, hi in zip(self.min, self.max, strict=True))  # type: ignore[return-value]
        assert self.half_extents is not None
        return tuple(2 * h for h in self.half_extents)  # type: ignore[return-value]

    def to_spec(self) -> dict[str, Any]:
        """The plain CONTRACT.md dict the renderer takes (absent fields left out)."""
        return self.model_dump(mode="json", exclude_none=True)


class CameraSpec(Camera):
    """CAMERA.json: a perspective camera for a preview image (the renderer's own model,
    `renderer.settings.Camera`: one set of bounds for the CLI, the service and the renderer)."""


class BakeCreate(BaseModel):
    """POST /v1/bakes. `volumes` is a list of volume specs or "auto" (one volume fitted to the
    scene's bounds with the preset's spacing)."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"scene_id": "0" * 64, "volumes": "auto", "preset": "draft"},
                {
                    "scene_id": "0" * 64,
                    "volumes": [{"min": [-1, 0, -1], "max": [1, 2, 1], "resolution": [4, 4, 4]}],
                    "preset": "default",
                    "cameras": [{"eye": [0, 1, 3], "target": [0, 1, 0]}],
                },
            ]
        },
    )

    scene_id: SceneId
    volumes: Literal["auto"] | Annotated[list[VolumeSpec], Field(min_length=1)] = "auto"
    preset: Preset = "default"
    settings: BakeSettingsOverrides = Field(
        default_factory=BakeSettingsOverrides,
        description="overrides of the preset's renderer settings, each bounded (renderer/settings.py)",
    )
    cameras: list[CameraSpec] = Field(default_factory=list, description="one preview image per camera")

    def settings_dict(self) -> dict[str, Any]:
        """The overrides the request set (absent and null ones left out)."""
        return self.settings.model_dump(mode="json", exclude_none=True)

    def volume_specs(self) -> list[dict[str, Any]] | str:
        return "auto" if self.volumes == "auto" else [v.to_spec() for v in self.volumes]

    def camera_specs(self) -> list[dict[str, Any]]:
        return [c.to_spec() for c in self.cameras]


class RelightCreate(BaseModel):
    """POST /v1/bakes/{id}/relight: bake `scene_id` (the earlier bake's geometry with other lights,
    emission strengths or sky) reusing the earlier bake's classification, surface cache and gather
    matrix. Volumes and preset are the earlier bake's; `settings` may change light-only settings."""

    model_config = ConfigDict(extra="forbid")

    scene_id: SceneId
    settings: BakeSettingsOverrides = Field(
        default_factory=BakeSettingsOverrides, description="light-only setting overrides (renderer/relight.py)")
    cameras: list[CameraSpec] = Field(default_factory=list, description="one preview image per camera")

    def settings_dict(self) -> dict[str, Any]:
        """The overrides the request set (absent and null ones left out)."""
        return self.settings.model_dump(mode="json", exclude_none=True)

    def camera_specs(self) -> list[dict[str, Any]]:
        return [c.to_spec() for c in self.cameras]


class BakeStatus(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    canceled = "canceled"

    @property
    def finished(self) -> bool:
        return self in (BakeStatus.succeeded, BakeStatus.failed, BakeStatus.canceled)


class BakeLinks(BaseModel):
    self: str
    events: str
    manifest: str
    probes_bin: str
    probes_npz: str
    previews: list[str]


class BakePublic(BaseModel):
    id: str
    scene_id: str
    status: BakeStatus
    progress: float = Field(ge=0, le=1)
    stage: str | None = Field(None, description="what the bake is doing now (renderer's stage name)")
    error: ErrorInfo | None = None
    stats: dict[str, Any] | None = Field(None, description="the bake's stats.json once it succeeded")
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    cached: bool = Field(False, description="true when this answer reuses an earlier identical bake")
    cancel_requested: bool = False
    attempts: int = Field(0, description="how many times a worker claimed this bake")
    preset: Preset
    volumes: Literal["auto"] | list[dict[str, Any]]
    cameras: list[dict[str, Any]] = Field(default_factory=list)
    settings: dict[str, Any] = Field(default_factory=dict)
    links: BakeLinks


class LightSummary(BaseModel):
    kind: str
    color: list[float]
    intensity: float
    position: list[float]
    name: str = ""


class MaterialSummary(BaseModel):
    name: str
    base_color: list[float]
    emissive: list[float]
    double_sided: bool


class SceneSummary(BaseModel):
    """What POST /v1/scenes learnt from the upload (its id is the SHA-256 of the uploaded bytes)."""

    id: str
    triangles: int
    bounds: list[list[float]] = Field(description="[[min x, y, z], [max x, y, z]], metres")
    lights: list[LightSummary]
    materials: list[MaterialSummary]
    warnings: list[str]
    format: Literal["glb", "gltf"]
    size_bytes: int


class SampleRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    points: list[Vec3] = Field(description="world positions (N, 3), metres")
    normals: list[Vec3] = Field(description="surface normals (N, 3); normalised by the service")

    @model_validator(mode="after")
    def _same_length(self) -> SampleRequest:
        if len(self.points) != len(self.normals):
            raise ValueError(f"points ({len(self.points)}) and normals ({len(self.normals)}) differ in length")
        for i, n in enumerate(self.normals):
            if sum(c * c for c in n) < 1e-24:
                raise ValueError(f"normals[{i}] is zero")
        return self


class SampleResponse(BaseModel):
    irradiance: list[list[float]] = Field(description="irradiance E (N, 3), linear RGB")


class WorkerHealth(BaseModel):
    id: str
    pid: int
    alive: bool
    heartbeat_age_s: float | None
    job: str | None = None


class HealthPublic(BaseModel):
    status: Literal["ok", "degraded"]
    workers: list[WorkerHealth]
    queued: int | None = Field(None, description="queued bakes (shown to a caller with a key, or without keys)")
    running: int | None = Field(None, description="running bakes (as queued)")
    renderer_version: str | None
