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

Edges are supersampled: one light sample at the texel centre aliases shadow edges and silhouettes
(Sponza's 1 m lattice: the probes high in the atrium see the columns' shadows on the floor 9 m
below, ~0.4 m a texel; SH 2.3% at R = 32 against 1.8% at R = 64, bands 1-2 carrying it). A hit
texel whose direct term differs from a face neighbour's by more than EDGE_CONTRAST of the larger
(and that one above EDGE_FLOOR of the probe's mean) is split into SUPERSAMPLE x SUPERSAMPLE
sub-texels (the texels of the face at SUPERSAMPLE x R), each with its own primary ray, hit point,
normal and shadow ray, lit with the centre's albedo; the probe's SH get the difference between
the sub-texels' projection (their own directions and exact solid angles) and the centre's
(`sh_correction`). The atlas keeps the centre values (depth, previews): only the SH change.
Replacing the texel's value by the sub-texels' mean instead projected a box-filtered field with
the centre's basis values, worse than the centre sample near a light (tests/test_texel_light.py).
"""

from __future__ import annotations

import numpy as np

from .capture import CubeAtlas
from .raycast import RayCaster
from .sh import cube_directions, cube_subtexel_directions, sh_basis, texel_solid_angles
from .transport import punctual_irradiance

MAX_TRIANGLES = 1 << 24   # the hit code travels as a float32 in the atlas's aux target
PROBES_PER_CHUNK = 16     # probes whose texels are lit at once (bounds the float64 working arrays)
SUPERSAMPLE = 2           # an edge texel: SUPERSAMPLE^2 sub-texels (odd: the centre's sample is one of them)
EDGE_CONTRAST = 0.5       # an edge: |D - D_neighbour| > this x max(D, D_neighbour) (D: direct radiance, summed rgb)
EDGE_FLOOR = 1.0          # ... and max(D, D_neighbour) > this x the probe's mean D over its texels


class TexelPunctualLight:
    """Adds sum over `lights` of albedo / pi x E(hit point) to every hit texel of an atlas.
    face_normals : (T, 3) unit triangle normals (by winding); origin : the local frame's origin
    (world = local + origin); eps : the bake's ray offset."""

    def __init__(self, lights, origin: np.ndarray, caster: RayCaster, eps: float, face_normals: np.ndarray,
                 resolution: int, near: float = 1e-6, far: float = 3e38, supersample: int = SUPERSAMPLE) -> None:
        """near, far: the capture's primary ray span (sub-texel rays); supersample: 1 lights texel
        centres only."""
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
        self.near, self.far = float(near), float(far)
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.supersample = int(supersample)
        k = np.arange(supersample)
        sub = np.stack(np.meshgrid(k, k, indexing="ij"), axis=-1).reshape(-1, 2)   # (n^2, 2) [row, column]
        self.sub_index = sub
        self.offsets = (sub + 0.5) / supersample - 0.5                            # from the centre, in texels
        centre = np.flatnonzero(np.abs(self.offsets).sum(axis=1) < 1e-12)   # odd n: the texel's own sample
        self.centre_sub = int(centre[0]) if len(centre) else -1
        self.sub_solid_angles = texel_solid_angles(supersample * self.resolution)   # (nR, nR)
        self.centre_weights = sh_basis(self.directions) * texel_solid_angles(self.resolution)[None, :, :, None]
        self.texels_lit = 0
        self.texels_supersampled = 0
        self.correction: np.ndarray | None = None   # (B, 9, 3) of the last `apply`: add to the projected SH

    def irradiance(self, positions: np.ndarray, color: np.ndarray, aux: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """positions (B, 3) local; color, aux (B, 6, R, R, 4) as read from the atlas -> hit mask
        (B, 6, R, R) and the irradiance E (H, 3) at the hit texels (mask order)."""
        hit = color[..., 3] >= 0.0
        dist = color[..., 3][hit].astype(np.float64)
        probe = np.broadcast_to(np.asarray(positions, np.float64)[:, None, None, None, :], hit.shape + (3,))[hit]
        direction = np.broadcast_to(self.directions[None], hit.shape + (3,))[hit]
        point = probe + direction * dist[:, None]
        return hit, self.irradiance_at(point, aux[..., 3][hit])

    def irradiance_at(self, points: np.ndarray, codes: np.ndarray) -> np.ndarray:
        """points (H, 3) local hit points, codes (H,) their hit codes (as floats, >= 0 or <= -2)
        -> (H, 3) irradiance E there (renderer/capture_aa.py lights its sub-texel samples so)."""
        code = np.rint(codes).astype(np.int64)
        back = code <= -2
        tri = np.where(back, -2 - code, code)
        normal = self.face_normals[tri] * np.where(back, -1.0, 1.0)[:, None]
        return punctual_irradiance(points, normal, self.lights, self.origin, self.caster, self.eps)

    def apply(self, atlas: CubeAtlas, positions: np.ndarray) -> None:
        """Add the direct term to the first len(positions) probes' tiles of `atlas` (in place)."""
        count = len(positions)
        if not self.lights or count == 0:
            return
        color = atlas.read_cubes(count)
        aux = atlas.read_cubes(count, atlas.aux)
        self.correction = np.zeros((count, 9, 3))
        for lo in range(0, count, PROBES_PER_CHUNK):   # float64 working arrays for a few probes at a time
            sl = slice(lo, min(count, lo + PROBES_PER_CHUNK))
            pos = np.asarray(positions, np.float64)[sl]
            hit, e = self.irradiance(pos, color[sl], aux[sl])
            albedo = aux[sl, ..., :3][hit].astype(np.float64)
            self.texels_lit += int((e.max(axis=1) > 0).sum()) if len(e) else 0
            if self.supersample > 1 and len(e):
                self.correction[sl] = self._edge_correction(pos, hit, albedo, e)
            rgb = color[sl, ..., :3]
            rgb[hit] += (albedo / np.pi * e).astype(np.float32)
        atlas.write_cubes(color)

    def sh_correction(self, count: int) -> np.ndarray:
        """(count, 9, 3) to add to the SH projected from the atlas the last `apply` lit (zeros if none)."""
        if self.correction is None or len(self.correction) != count:
            return np.zeros((count, 9, 3))
        return self.correction

    def edges(self, hit: np.ndarray, direct: np.ndarray) -> np.ndarray:
        """hit (B, 6, R, R); direct (B, 6, R, R) summed-rgb direct radiance (0 off hits) -> (B, 6, R, R)
        the hit texels whose light differs from a face neighbour's (EDGE_CONTRAST, EDGE_FLOOR)."""
        floor = EDGE_FLOOR * direct.reshape(len(direct), -1).mean(axis=1)[:, None, None, None]
        edge = np.zeros(direct.shape, bool)
        for axis in (2, 3):
            a = np.take(direct, np.arange(direct.shape[axis] - 1), axis=axis)
            b = np.take(direct, np.arange(1, direct.shape[axis]), axis=axis)
            big = np.maximum(a, b)
            jump = (np.abs(a - b) > EDGE_CONTRAST * big) & (big > floor)
            lo_idx = [slice(None)] * 4
            hi_idx = [slice(None)] * 4
            lo_idx[axis], hi_idx[axis] = slice(0, -1), slice(1, None)
            edge[tuple(lo_idx)] |= jump
            edge[tuple(hi_idx)] |= jump
        return edge & hit

    def _edge_correction(self, positions: np.ndarray, hit: np.ndarray, albedo: np.ndarray,
                         e: np.ndarray) -> np.ndarray:
        """positions (B, 3); hit (B, 6, R, R); albedo, e (H, 3) at the hit texels (mask order) -> (B, 9, 3):
        sum over the edge texels (`edges`) of their sub-texels' SH projection less their centre's."""
        out = np.zeros((len(positions), 9, 3))
        direct = np.zeros(hit.shape)
        direct[hit] = (albedo * e).sum(axis=1)
        edge = self.edges(hit, direct)
        if not edge.any():
            return out
        probe, face, row, col = np.nonzero(edge)
        at = np.flatnonzero(edge[hit])              # the edge texels' rows of e (mask order = nonzero order)
        k, n_sub = len(probe), len(self.offsets)
        rep = np.repeat(np.arange(k), n_sub)
        which = np.tile(np.arange(n_sub), k)
        dirs = cube_subtexel_directions(self.resolution, face[rep], row[rep], col[rep], self.offsets[which])
        traced = which != self.centre_sub             # the centre sub-texel is the texel's own sample
        sub_e = np.zeros((k * n_sub, 3))
        if self.centre_sub >= 0:
            sub_e[~traced] = e[at]
        origins = positions[probe[rep[traced]]]
        hits = self.caster.trace(origins, dirs[traced], t_min=self.near, t_max=self.far)
        if hits.hit.any():
            h = hits.hit
            tri = hits.triangle[h]
            normal = self.face_normals[tri] * np.where(hits.back[h], -1.0, 1.0)[:, None]
            point = origins[h] + dirs[traced][h] * hits.t[h].astype(np.float64)[:, None]
            rows = np.flatnonzero(traced)[h]
            sub_e[rows] = punctual_irradiance(point, normal, self.lights, self.origin, self.caster, self.eps)
        n = self.supersample
        omega = self.sub_solid_angles[n * row[rep] + self.sub_index[which, 0], n * col[rep] + self.sub_index[which, 1]]
        sub_radiance = albedo[at][rep] / np.pi * sub_e                                  # (k n^2, 3)
        weights = (sh_basis(dirs) * omega[:, None]).reshape(k, n_sub, 9)
        per_texel = np.einsum("ksb,ksc->kbc", weights, sub_radiance.reshape(k, n_sub, 3))   # (k, 9, 3)
        per_texel -= self.centre_weights[face, row, col][:, :, None] * (albedo[at] / np.pi * e[at])[:, None, :]
        np.add.at(out, probe, per_texel)
        self.texels_supersampled += k
        return out
