"""Punctual lights' direct light per capture texel (issue 16), for both captures.

Design note: the surface cache carries the light of point, spot and directional lights at its
points, and a probe that interpolated it saw their sharp shadows and 1/r^2 falloff smeared
over the cache spacing (Sponza, 0.58 m: the probe 2 m from the light carried 73% of the SH
error). The cache still holds that direct term as the source of its bounces, but the capture
reads the cache without it (bake.py: X - albedo E_punct / pi) and this pass adds it back per
texel: albedo (the cache's, interpolated with the texel's own lookup weights: `aux.rgb` of
`CubeAtlas`) / pi x E_punct at the texel's hit point, with one shadow ray per light
(`transport.punctual_irradiance`, the same formula and glTF range / cone windows as at the
cache points). The hit point is the probe + the texel's direction x its radial distance (the
atlas alpha), its normal the hit triangle's, flipped for a back face (`aux` alpha holds the
hit code, a float exact below 2^24 triangles), so the rasterised and the ray-traced capture share this pass and the
bake's one ray caster (Embree or the compute-shader BVH).

Shadow edges and silhouettes are the edge refiner's (renderer/capture_aa.py): a texel whose
radiance, this term included, steps against its neighbours is replaced by the mean of n x n
sub-texel rays, each lit here (`irradiance_at`). An earlier 2 x 2 split of this pass's own (its
SH corrected by the sub-texels' projection, only while the refiner was off) was a second edge
mechanism for the same aliasing, unused by every preset, and is gone (issue 12).
"""

from __future__ import annotations

import numpy as np

from .capture import CubeAtlas
from .raycast import RayCaster
from .sh import cube_directions
from .transport import punctual_irradiance

MAX_TRIANGLES = 1 << 24   # the hit code travels as a float32 in the atlas's aux target
PROBES_PER_CHUNK = 16     # probes whose texels are lit at once (bounds the float64 working arrays)


class TexelPunctualLight:
    """Adds sum over `lights` of albedo / pi x E(hit point) to every hit texel of an atlas.
    face_normals : (T, 3) unit triangle normals (by winding); origin : the local frame's origin
    (world = local + origin); eps : the bake's ray offset."""

    def __init__(self, lights, origin: np.ndarray, caster: RayCaster, eps: float, face_normals: np.ndarray,
                 resolution: int) -> None:
        if len(face_normals) >= MAX_TRIANGLES:
            raise ValueError(f"the texel light's hit codes are exact below {MAX_TRIANGLES} triangles, "
                             f"the scene has {len(face_normals)}")
        self.lights = list(lights)
        self.origin = np.asarray(origin, np.float64)
        self.caster = caster
        self.eps = float(eps)
        self.face_normals = np.asarray(face_normals, np.float64)
        self.directions = cube_directions(resolution)            # (6, R, R, 3) [face, row, column]
        self.resolution = int(resolution)
        self.texels_lit = 0

    def irradiance(self, positions: np.ndarray, color: np.ndarray, aux: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """positions (B, 3) local; color, aux (B, 6, R, R, 4) as read from the atlas -> hit mask
        (B, 6, R, R) and the irradiance E (H, 3) at the hit texels (mask order)."""
        hit = color[..., 3] >= 0.0
        probes = np.asarray(positions, np.float64)[:, None, None, None, :]
        if hit.all():   # a closed room: every texel hits, the arrays are taken whole (the same sums)
            point = probes + self.directions[None] * color[..., 3:4].astype(np.float64)
            return hit, self.irradiance_at(point.reshape(-1, 3), aux[..., 3].reshape(-1))
        dist = color[..., 3][hit].astype(np.float64)
        probe = np.broadcast_to(probes, hit.shape + (3,))[hit]
        direction = np.broadcast_to(self.directions[None], hit.shape + (3,))[hit]
        point = probe + direction * dist[:, None]
        return hit, self.irradiance_at(point, aux[..., 3][hit])

    def irradiance_at(self, points: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """points (H, 3) local hit points, codes (H,) their hit codes (as floats, >= 0 or <= -2)
        -> (H, 3) irradiance E there (renderer/capture_aa.py lights its sub-texel samples so)."""
        code = np.rint(codes).astype(np.int32)   # exact below MAX_TRIANGLES
        back = code <= -2
        normal = np.take(self.face_normals, np.where(back, -2 - code, code), axis=0)
        np.negative(normal, out=normal, where=back[:, None])   # a back face's normal, flipped
        return punctual_irradiance(points, normal, self.lights, self.origin, self.caster, self.eps)

    def apply(self, atlas: CubeAtlas, positions: np.ndarray) -> None:
        """Add the direct term to the first len(positions) probes' tiles of `atlas` (in place)."""
        count = len(positions)
        if not self.lights or count == 0:
            return
        color = atlas.read_cubes(count)
        aux = atlas.read_cubes(count, atlas.aux)
        for lo in range(0, count, PROBES_PER_CHUNK):   # float64 working arrays for a few probes at a time
            sl = slice(lo, min(count, lo + PROBES_PER_CHUNK))
            hit, e = self.irradiance(np.asarray(positions, np.float64)[sl], color[sl], aux[sl])
            whole = bool(hit.all())
            albedo = (aux[sl, ..., :3].reshape(-1, 3) if whole else aux[sl, ..., :3][hit]).astype(np.float64)
            self.texels_lit += int((e.max(axis=1) > 0).sum()) if len(e) else 0
            rgb = color[sl, ..., :3]
            add = (albedo / np.pi * e).astype(np.float32)
            if whole:
                rgb += add.reshape(rgb.shape)
            else:
                rgb[hit] += add
        atlas.write_cubes(color)
