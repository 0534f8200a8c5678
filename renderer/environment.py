"""Environment light (the sky): a constant radiance or an equirectangular HDR image.

Conventions (CONTRACT.md; every manifest repeats them under conventions.environment):

- world +Y is up; the image's top row looks up (+Y), its bottom row down (-Y);
- u (column, left to right) is the azimuth: u = 0 (the left edge) looks along -Z, u = 0.25
  along +X, u = 0.5 (the centre column) along +Z, u = 0.75 along -X; v (row, top to bottom)
  is acos(y) / pi. direction(u, v) = (sin 2pi u sin pi v, cos pi v, -cos 2pi u sin pi v): the
  mapping of Mitsuba's `envmap` (bench/reference.py uses it unrotated);
- `rotation_deg` turns the sky about +Y, right-handed (90 degrees takes what the image shows
  at +Z to +X): world direction d sees the image at R_y(-a) d;
- pixel (row j, column i) covers u in [i, i+1] / W, v in [j, j+1] / H; lookups are bilinear
  between pixel centres (u wraps, v clamps);
- values are radiance in the units of emissive radiance (a sky of constant radiance L gives
  irradiance pi L on an unoccluded up-facing surface), times `intensity`, linear.

Transport (the functions at the bottom) integrates the sky over a fixed world-space grid of
equal-area strata (rows in z, columns in azimuth). The sky's own integrals over each stratum
(of L Y_lm for probes, of L omega for cache points) are computed once from the image at a
fine sub-grid; rays only find what each stratum's visible fraction is: one jittered ray per
stratum, and strata whose visibility differs from a neighbour's (window frames, the
horizon of a ground plane) are refined with `edge_rays` sub-stratum rays. A stratum that is
wholly visible therefore contributes its exact integral (an unoccluded probe gets the sky's
exact SH), and a sun that is visible is never missed by sampling.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .cancel import checkpoint
from .scene_types import SceneError
from .sh import _C0, _C1, _C2, _C20, _C22, sh_basis

MAX_IMAGE_PIXELS = 16 * 1024 * 1024      # 8192 x 2048 or 5792 x 2896: the largest image read
MAX_IMAGE_BYTES = 512 * 1024 * 1024
MAX_RADIANCE = 1e9                       # per pixel / colour channel, after intensity
IMAGE_SUFFIXES = (".hdr", ".exr")

CONVENTION = {
    "up": "+Y",
    "mapping": "equirectangular: u (left to right) is the azimuth, u = 0 looks along -Z, u = 0.25 along +X, "
               "u = 0.5 along +Z, u = 0.75 along -X; v (top to bottom) = acos(y) / pi, the top row looks +Y; "
               "direction(u, v) = (sin(2 pi u) sin(pi v), cos(pi v), -cos(2 pi u) sin(pi v))",
    "rotation": "rotation_deg turns the sky about +Y, right-handed: a world direction d sees the image at R_y(-a) d",
    "pixels": "pixel (row j, column i) covers u in [i, i+1]/W, v in [j, j+1]/H; bilinear between pixel centres, "
              "u wraps, v clamps",
    "units": "radiance in the units of emissive radiance (constant sky L: irradiance pi L on an unoccluded "
             "up-facing surface), times intensity, linear",
}


class EnvironmentImageError(SceneError):
    """A bad environment image (missing, corrupt, huge, NaN / negative pixels), named."""

    code = "environment_invalid"


# ------------------------------------------------------------------------------ the spec


def environment_spec(value) -> dict | None:
    """Validate a `settings.environment` value and return its normal form:
    None, {"color": [r, g, b]}, {"image": NAME, "intensity": k, "rotation_deg": a} or
    {"from_scene": True}. Raises ValueError naming the problem."""
    if value is None:
        return None
    if not isinstance(value, dict):
        raise ValueError("environment must be an object: {\"color\": [r, g, b]}, {\"image\": NAME, ...} "
                         "or {\"from_scene\": true}")
    kinds = [k for k in ("color", "image", "from_scene") if k in value]
    if len(kinds) != 1:
        raise ValueError("environment needs exactly one of color, image, from_scene")
    kind = kinds[0]
    allowed = {"color": {"color"}, "image": {"image", "intensity", "rotation_deg"},
               "from_scene": {"from_scene", "intensity", "rotation_deg"}}[kind]
    extra = sorted(set(value) - allowed)
    if extra:
        raise ValueError(f"environment: unknown key {extra[0]!r} for a {kind} environment")
    if kind == "color":
        color = value["color"]
        if (not isinstance(color, list | tuple) or len(color) != 3
                or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in color)):
            raise ValueError("environment.color must be a list of 3 numbers")
        c = np.asarray(color, np.float64)
        if not np.isfinite(c).all() or (c < 0).any() or (c > MAX_RADIANCE).any():
            raise ValueError(f"environment.color must be finite, >= 0 and <= {MAX_RADIANCE:g}")
        return {"color": [float(x) for x in c]}
    out: dict = {}
    if kind == "image":
        name = value["image"]
        if not isinstance(name, str) or not name.strip():
            raise ValueError("environment.image must be a file name (.hdr or .exr)")
        check_image_name(name)
        out["image"] = name
    else:
        if value["from_scene"] is not True:
            raise ValueError("environment.from_scene must be true")
        out["from_scene"] = True
    for key, default, lo, hi in (("intensity", 1.0, 0.0, 1e6), ("rotation_deg", 0.0, -3600.0, 3600.0)):
        v = value.get(key, default)
        if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or not lo <= v <= hi:
            raise ValueError(f"environment.{key} must be a number within {lo:g}..{hi:g}")
        out[key] = float(v)
    return out


def check_image_name(name: str) -> None:
    """A bundle-relative image name: no absolute path, no '..', a .hdr or .exr suffix."""
    p = Path(name)
    if Path(name).suffix.lower() not in IMAGE_SUFFIXES:
        raise ValueError(f"environment image {name!r}: must be a .hdr (Radiance RGBE) or .exr file")
    if name.startswith(("/", "\\")) or p.is_absolute() or ".." in p.parts or ":" in name:
        raise ValueError(f"environment image {name!r}: must be a name inside the scene's folder "
                         "(no absolute path, no '..')")


# ------------------------------------------------------------------------------ reading images


def _hdr_size(data: bytes, name: str) -> tuple[int, int]:
    """(height, width) from a Radiance header, before any decoding."""
    if not data.startswith((b"#?RADIANCE", b"#?RGBE")):
        raise EnvironmentImageError(f"environment image {name}: not a Radiance HDR file (no #?RADIANCE header)")
    end = data.find(b"\n\n", 0, 65536)
    if end < 0:
        raise EnvironmentImageError(f"environment image {name}: corrupt Radiance header")
    line_end = data.find(b"\n", end + 2, end + 2 + 256)
    parts = data[end + 2:line_end if line_end > 0 else end + 258].split()
    if len(parts) != 4 or parts[0] not in (b"-Y", b"+Y") or parts[2] not in (b"+X", b"-X"):
        raise EnvironmentImageError(f"environment image {name}: unsupported or corrupt resolution line")
    try:
        return int(parts[1]), int(parts[3])
    except ValueError:
        raise EnvironmentImageError(f"environment image {name}: corrupt resolution line") from None


def _check_size(height: int, width: int, name: str, max_pixels: int) -> None:
    if height < 2 or width < 2:
        raise EnvironmentImageError(f"environment image {name}: {width} x {height} is too small (>= 2 x 2)")
    if height * width > max_pixels:
        raise EnvironmentImageError(f"environment image {name}: {width} x {height} exceeds the limit of "
                                f"{max_pixels} pixels")
    if abs(width - 2 * height) > max(1, 0.01 * width):
        raise EnvironmentImageError(f"environment image {name}: {width} x {height} is not equirectangular "
                                "(width must be twice the height)")


def read_environment_image(path: Path | str, name: str | None = None,
                           max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """An equirectangular .hdr (Radiance RGBE, imagecodecs) or .exr (OpenEXR) -> (H, W, 3)
    float32 linear RGB. Raises EnvironmentImageError naming the file for a missing, corrupt, huge,
    non-2:1, NaN, infinite or negative image."""
    path = Path(path)
    name = name or path.name
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise EnvironmentImageError(f"environment image {name}: must be a .hdr or .exr file")
    if not path.is_file():
        raise EnvironmentImageError(f"environment image {name}: no such file")
    if path.stat().st_size > MAX_IMAGE_BYTES:
        raise EnvironmentImageError(f"environment image {name}: file larger than {MAX_IMAGE_BYTES >> 20} MiB")
    if suffix == ".hdr":
        import imagecodecs

        data = path.read_bytes()
        h, w = _hdr_size(data, name)
        _check_size(h, w, name, max_pixels)
        try:
            image = np.asarray(imagecodecs.rgbe_decode(data), np.float32)
        except Exception as exc:  # the codec's own errors: truncated or corrupt pixel data
            raise EnvironmentImageError(f"environment image {name}: corrupt Radiance pixel data ({exc})") from None
    else:
        image = _read_exr(path, name, max_pixels)
    if image.ndim != 3 or image.shape[2] < 3:
        raise EnvironmentImageError(f"environment image {name}: expected RGB pixels, got shape {image.shape}")
    image = np.ascontiguousarray(image[:, :, :3], np.float32)
    _check_size(image.shape[0], image.shape[1], name, max_pixels)
    check_pixels(image, name)
    return image


def _read_exr(path: Path, name: str, max_pixels: int) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(str(path), separate_channels=True, header_only=True) as f:
            (x0, y0), (x1, y1) = f.header()["dataWindow"]   # read inside: the header lives with the file
        _check_size(int(y1) - int(y0) + 1, int(x1) - int(x0) + 1, name, max_pixels)
        with OpenEXR.File(str(path), separate_channels=True) as f:
            channels = f.channels()
            planes = []
            for key in ("R", "G", "B"):
                if key not in channels:
                    raise EnvironmentImageError(f"environment image {name}: no {key} channel "
                                            f"(channels: {', '.join(sorted(channels))})")
                planes.append(np.asarray(channels[key].pixels, np.float32))
    except EnvironmentImageError:
        raise
    except Exception as exc:   # OpenEXR raises plain exceptions for truncated / corrupt files
        raise EnvironmentImageError(f"environment image {name}: not a readable OpenEXR file ({exc})") from None
    return np.stack(planes, axis=-1)


def check_pixels(image: np.ndarray, name: str) -> None:
    """NaN, infinite, negative or absurd pixels -> EnvironmentImageError naming the first one."""
    bad = ~np.isfinite(image)
    for mask, what in ((bad, "NaN or infinite"), (~bad & (image < 0), "negative"),
                       (~bad & (image > MAX_RADIANCE), f"larger than {MAX_RADIANCE:g}")):
        if mask.any():
            j, i, _ = np.argwhere(mask)[0]
            raise EnvironmentImageError(f"environment image {name}: {int(mask.any(axis=2).sum())} pixels are "
                                    f"{what} (first at row {j}, column {i})")


def write_hdr(path: Path | str, image: np.ndarray) -> None:
    """(H, W, 3) float32 -> a Radiance .hdr file (for tests and benches)."""
    import imagecodecs

    Path(path).write_bytes(imagecodecs.rgbe_encode(np.ascontiguousarray(image, np.float32)))


def write_exr(path: Path | str, image: np.ndarray, compress: bool = True) -> None:
    """(H, W, 3) float32 -> an OpenEXR file of float32 R, G, B channels (ZIP or uncompressed)."""
    import OpenEXR

    img = np.ascontiguousarray(image, np.float32)
    channels = {k: np.ascontiguousarray(img[:, :, c]) for c, k in enumerate("RGB")}
    mode = OpenEXR.ZIP_COMPRESSION if compress else OpenEXR.NO_COMPRESSION
    with OpenEXR.File({"compression": mode, "type": OpenEXR.scanlineimage}, channels) as f:
        f.write(str(path))


# ------------------------------------------------------------------------------ the environment


def equirect_directions(u: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Image-frame directions (N, 3) from azimuth fraction u and height z = cos(pi v)."""
    s = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([np.sin(2 * np.pi * u) * s, z, -np.cos(2 * np.pi * u) * s], axis=-1)


def _rotate_y(d: np.ndarray, degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    c, s = math.cos(a), math.sin(a)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return np.stack([c * x + s * z, y, -s * x + c * z], axis=-1)


# ------------------------------------------------------------------------------ cube maps -> equirect

CUBE_RESAMPLE_MAX_FACE = 512    # larger faces are 2 x 2 box-averaged down to this before resampling


def cube_face_coordinates(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M, 3) directions -> face (M,) int in OpenGL order +X -X +Y -Y +Z -Z, and s, t (M,) in
    [0, 1] by the OpenGL cube-map table (renderer/sh.py `face_matrices`): column = s x N,
    row = t x N, row 0 the image's first (top) row."""
    from .sh import face_matrices

    d = np.asarray(directions, np.float64).reshape(-1, 3)
    axis = np.argmax(np.abs(d), axis=1)
    face = 2 * axis + (d[np.arange(len(d)), axis] < 0)
    sc_tc_ma = np.einsum("mij,mj->mi", face_matrices()[face], d)
    ma = np.maximum(sc_tc_ma[:, 2], 1e-300)
    s = np.clip((sc_tc_ma[:, 0] / ma + 1.0) / 2.0, 0.0, 1.0)
    t = np.clip((sc_tc_ma[:, 1] / ma + 1.0) / 2.0, 0.0, 1.0)
    return face, s, t


def _padded_cube(faces: np.ndarray) -> np.ndarray:
    """(6, N, N, C) -> (6, N + 2, N + 2, C): each face with a 1-texel border taken from its
    neighbours (the nearest texel in the direction of the border texel's centre), so that
    bilinear lookups blend across face edges (a seamless cube map)."""
    from .sh import face_matrices

    n = faces.shape[1]
    c = (np.arange(-1, n + 1) + 0.5) / n * 2.0 - 1.0
    tt, ss = np.meshgrid(c, c, indexing="ij")
    local = np.stack([ss, tt, np.ones_like(ss)], axis=-1).reshape(-1, 3)        # (sc, tc, ma)
    out = np.empty((6, n + 2, n + 2, faces.shape[3]), faces.dtype)
    for f, m in enumerate(face_matrices()):
        face, s, t = cube_face_coordinates(local @ m)                             # M^T (sc, tc, 1)
        i = np.minimum((s * n).astype(np.int64), n - 1)
        j = np.minimum((t * n).astype(np.int64), n - 1)
        out[f] = faces[face, j, i].reshape(n + 2, n + 2, -1)
    return out


def cube_radiance(faces: np.ndarray, directions: np.ndarray, padded: np.ndarray | None = None) -> np.ndarray:
    """(6, N, N, C) cube map (OpenGL face order and orientation, row 0 at t = 0) looked up at
    (M, 3) directions: bilinear between texel centres, seamless across face edges -> (M, C)
    float64."""
    n = faces.shape[1]
    p = _padded_cube(faces) if padded is None else padded
    face, s, t = cube_face_coordinates(directions)
    x = s * n + 0.5                       # padded texel coordinates: texel i's centre is at i + 1
    y = t * n + 0.5
    x0 = np.minimum(np.floor(x).astype(np.int64), n)
    y0 = np.minimum(np.floor(y).astype(np.int64), n)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    top = p[face, y0, x0] * (1 - fx) + p[face, y0, x0 + 1] * fx
    bottom = p[face, y0 + 1, x0] * (1 - fx) + p[face, y0 + 1, x0 + 1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float64)


def reduce_cube(faces: np.ndarray) -> np.ndarray:
    """(6, N, N, C) float32 faces 2 x 2 box-averaged while over CUBE_RESAMPLE_MAX_FACE (and even)."""
    faces = np.asarray(faces, np.float32)
    if faces.ndim != 4 or faces.shape[0] != 6 or faces.shape[1] != faces.shape[2]:
        raise ValueError(f"a cube map is (6, N, N, C), got {faces.shape}")
    while faces.shape[1] > CUBE_RESAMPLE_MAX_FACE and faces.shape[1] % 2 == 0:
        n2 = faces.shape[1] // 2
        faces = faces.reshape(6, n2, 2, n2, 2, -1).mean(axis=(2, 4))
    return faces


def cube_to_equirect(faces: np.ndarray, rotation: np.ndarray | None = None, width: int | None = None,
                     sub: int = 2) -> np.ndarray:
    """(6, N, N, 3) cube map on axes that `rotation` (3, 3) turns into the world's -> (W / 2,
    W, 3) float32 equirect image in this module's mapping (world axes, rotation_deg 0): each
    pixel the mean of sub x sub lookups (`cube_radiance`) spread evenly over its solid angle
    (uniform in u and in z), at world direction d reading the cube at R^T d. Default width 4 N
    (the cube's resolution at the equator), clamped to 64..2048 (the strata's sub-grids resolve
    at most 16 samples per stratum column, 2048 across at the high preset's 128 columns); faces
    over CUBE_RESAMPLE_MAX_FACE are 2 x 2 box-averaged first (energy kept)."""
    faces = reduce_cube(faces)
    n = faces.shape[1]
    if width is None:
        width = int(np.clip(4 * n, 64, 2048))
    width += width % 2
    h = width // 2
    rot = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    padded = _padded_cube(faces)
    k = (np.arange(sub) + 0.5) / sub
    uu = ((np.arange(width)[:, None] + k[None, :]) / width).ravel()                # (W * sub,)
    edges = np.cos(np.pi * np.arange(h + 1) / h)
    out = np.zeros((h, width, faces.shape[3]), np.float32)
    rows_per_chunk = max(1, (1 << 20) // (width * sub * sub))
    for start in range(0, h, rows_per_chunk):
        rows = np.arange(start, min(h, start + rows_per_chunk))
        zz = (edges[rows][:, None] + (edges[rows + 1] - edges[rows])[:, None] * k[None, :])   # (R, sub)
        z = np.repeat(zz.reshape(len(rows), sub, 1), len(uu), axis=2)                     # (R, sub, W sub)
        u = np.broadcast_to(uu, z.shape)
        d = equirect_directions(u.ravel(), z.ravel())
        values = cube_radiance(faces, d @ rot, padded)                                     # R^T d, rows
        values = values.reshape(len(rows), sub, width, sub, -1).mean(axis=(1, 3))
        out[rows] = values
    return out


@dataclass
class Environment:
    """The sky. color : (3,) constant radiance (used where image is None);
    image : (H, W, 3) float32 linear radiance with intensity applied, or None;
    rotation_deg about +Y; source: 'none', 'color', 'image' or 'scene'; name: the image's name."""

    color: np.ndarray = field(default_factory=lambda: np.zeros(3))
    image: np.ndarray | None = None
    rotation_deg: float = 0.0
    source: str = "none"
    name: str = ""
    intensity: float = 1.0
    _sh: np.ndarray | None = field(default=None, repr=False)
    _padded: np.ndarray | None = field(default=None, repr=False, compare=False)
    _padded_of: np.ndarray | None = field(default=None, repr=False, compare=False)

    @classmethod
    def constant(cls, color) -> Environment:
        c = np.asarray(color, np.float64).reshape(3)
        return cls(color=c, source="color" if (c > 0).any() else "none")

    @property
    def is_black(self) -> bool:
        if self.image is not None:
            return not bool((self.image > 0).any())
        return not bool((self.color > 0).any())

    @property
    def is_constant(self) -> bool:
        return self.image is None

    def radiance(self, directions: np.ndarray) -> np.ndarray:
        """(N, 3) world directions (unit) -> (N, 3) float64 radiance arriving from them."""
        d = np.asarray(directions, np.float64).reshape(-1, 3)
        if self.image is None:
            return np.broadcast_to(self.color, d.shape).copy()
        e = _rotate_y(d, -self.rotation_deg)
        h, w = self.image.shape[:2]
        u = (np.arctan2(e[:, 0], -e[:, 2]) / (2 * np.pi)) % 1.0
        v = np.arccos(np.clip(e[:, 1], -1.0, 1.0)) / np.pi
        x = u * w - 0.5
        y = np.clip(v * h - 0.5, 0.0, h - 1.0)
        x0 = np.floor(x)
        fx = (x - x0)[:, None]
        j0 = np.minimum(np.floor(y).astype(np.int64), h - 1)
        fy = (y - j0)[:, None]
        # flat taps into the padded image (column 0 repeated after the last, the last row twice):
        # the wrap in u and the clamp in v without per-tap modulo, one gather per tap
        k = j0 * (w + 1) + x0.astype(np.int64) % w
        flat = self._padded_image()
        gx, gy = 1 - fx, 1 - fy
        return (np.take(flat, k, axis=0) * (gx * gy) + np.take(flat, k + 1, axis=0) * (fx * gy)
                + np.take(flat, k + (w + 1), axis=0) * (gx * fy) + np.take(flat, k + (w + 2), axis=0) * (fx * fy))

    def _padded_image(self) -> np.ndarray:
        """((H + 1) (W + 1), 3) float32: the image with its first column repeated after the last and
        its last row twice, flattened (built once; `radiance`'s bilinear taps)."""
        img = self.image
        assert img is not None
        if self._padded is None or self._padded_of is not img:
            p = np.concatenate([img, img[:, :1]], axis=1)
            self._padded = np.ascontiguousarray(np.concatenate([p, p[-1:]], axis=0).reshape(-1, 3))
            self._padded_of = img
        return self._padded

    def sh(self) -> np.ndarray:
        """(9, 3) float64 L2 radiance SH of the sky (DESIGN.md's basis): a sum over pixel centres
        with each pixel's exact solid angle (exact for a constant; for the bilinear image the
        midpoint rule, error O(pixel^2)), summed separably: each basis function is a polynomial in
        the height y and (x, z) = sin(theta) (sin, -cos) of the turned azimuth."""
        if self._sh is None:
            out = np.zeros((9, 3))
            if self.image is None:
                out[0] = self.color * np.sqrt(4 * np.pi)
            else:   # separable: per row, column sums of L times the azimuth's monomials (same midpoint sum)
                img = self.image
                h, w = img.shape[:2]
                u = (np.arange(w) + 0.5) / w
                a = 2 * np.pi * u - math.radians(self.rotation_deg)   # R_y(rotation) turns the azimuth
                cx, cz = np.sin(a), -np.cos(a)                      # (x, z) / sin(theta) per column
                mono = np.stack([np.ones(w), cx, cz, cx * cx, cz * cz, cx * cz], axis=1)     # (W, 6)
                sums = np.zeros((h, 6, 3))
                for start in range(0, h, 128):
                    sums[start:start + 128] = mono.T @ img[start:start + 128].astype(np.float64)   # (R, 6, 3)
                edges = np.cos(np.pi * np.arange(h + 1) / h)
                omega = (edges[:-1] - edges[1:]) * 2 * np.pi / w                  # (H,) per pixel of each row
                y = np.cos(np.pi * (np.arange(h) + 0.5) / h)
                st = np.sqrt(np.maximum(0.0, 1.0 - y * y))
                m1, mx, mz, mxx, mzz, mxz = (sums[:, k] * omega[:, None] for k in range(6))
                out[0] = _C0 * m1.sum(0)
                out[1] = _C1 * (y[:, None] * m1).sum(0)
                out[2] = _C1 * (st[:, None] * mz).sum(0)
                out[3] = _C1 * (st[:, None] * mx).sum(0)
                out[4] = _C2 * ((st * y)[:, None] * mx).sum(0)
                out[5] = _C2 * ((st * y)[:, None] * mz).sum(0)
                out[6] = _C20 * (3.0 * (st * st)[:, None] * mzz - m1).sum(0)
                out[7] = _C2 * ((st * st)[:, None] * mxz).sum(0)
                out[8] = _C22 * ((st * st)[:, None] * mxx - (y * y)[:, None] * m1).sum(0)
            self._sh = out
        return self._sh

    def describe(self) -> dict:
        """What the manifest records about this sky."""
        if self.image is None:
            return {"source": self.source, "type": "constant", "color": [float(c) for c in self.color]}
        return {"source": self.source, "type": "equirectangular", "image": self.name,
                "width": int(self.image.shape[1]), "height": int(self.image.shape[0]),
                "intensity": self.intensity, "rotation_deg": self.rotation_deg,
                "sha256": hashlib.sha256(np.ascontiguousarray(self.image).tobytes()).hexdigest()}

    def hash_bytes(self) -> bytes:
        if self.image is None:
            return np.asarray(self.color, np.float64).tobytes()
        return np.ascontiguousarray(self.image).tobytes() + np.float64(self.rotation_deg).tobytes()


class DeferredEnvironment(Environment):
    """An Environment whose image is made on first use: `make_image()` -> (H, W, 3) float32
    (EXT_lights_image_based's cube map, resampled only when a bake or preview reads it; loading a
    scene does not). key : bytes that identify the image (hash_bytes, without making it)."""

    def __init__(self, make_image: Callable[[], np.ndarray], key: bytes, **fields) -> None:
        self._make: Callable[[], np.ndarray] | None = make_image
        self._made: np.ndarray | None = None
        self._key = key
        super().__init__(**fields)

    @property
    def image(self) -> np.ndarray | None:
        if self._made is None and self._make is not None:
            self._made, self._make = self._make(), None
        return self._made

    @image.setter
    def image(self, value: np.ndarray | None) -> None:
        if value is not None:
            self._made, self._make = value, None

    @property
    def is_made(self) -> bool:
        """Whether the image exists yet."""
        return self._make is None

    def hash_bytes(self) -> bytes:
        return self._key + np.float64(self.rotation_deg).tobytes()


def resolve_environment(spec: dict | None, scene, asset_dir: Path | str | None = None,
                        max_pixels: int = MAX_IMAGE_PIXELS) -> Environment:
    """The bake's sky: the settings' spec (normal form) when given, else the scene's own
    (`scene.environment_map` from EXT_lights_image_based, or `scene.environment`, a constant).
    Image names resolve inside asset_dir (default: the scene file's folder)."""
    own = getattr(scene, "environment_map", None)
    if spec is None:   # a glTF file's EXT_lights_image_based lights a bake only with from_scene
        if own is not None and own.source != "scene":
            return own
        return Environment.constant(scene.environment)
    if "color" in spec:
        env = Environment.constant(spec["color"])
        return env
    if "from_scene" in spec:
        if own is None:
            raise EnvironmentImageError("environment.from_scene: the scene has no EXT_lights_image_based light")
        if own.image is None:
            return Environment.constant(own.color * spec["intensity"])
        return Environment(image=own.image * np.float32(spec["intensity"]),
                           rotation_deg=own.rotation_deg + spec["rotation_deg"], source="scene", name=own.name,
                           intensity=spec["intensity"])
    name = spec["image"]
    check_image_name(name)
    base = Path(asset_dir) if asset_dir is not None else Path(getattr(scene, "source_dir", "") or ".")
    path = (base / name).resolve()
    try:
        path.relative_to(base.resolve())
    except ValueError:
        raise EnvironmentImageError(f"environment image {name}: outside the scene's folder") from None
    image = read_environment_image(path, name, max_pixels)
    image = image * np.float32(spec["intensity"])
    check_pixels(image, name)
    return Environment(image=image, rotation_deg=spec["rotation_deg"], source="image", name=name,
                       intensity=spec["intensity"])


# ------------------------------------------------------------------------------ strata


@dataclass
class SkyStrata:
    """A fixed world grid of rows x cols equal-area strata (rows in z from +1 down, columns in
    world azimuth atan2(x, -z)), with the sky's integrals over each:
    y : (S, 9) integral of Y_lm; ly : (S, 9, 3) of L Y_lm; g : (S, 3) of omega;
    lg : (S, 3, 3) of L_c omega_j [stratum, j, c]."""

    rows: int
    cols: int
    y: np.ndarray
    ly: np.ndarray
    g: np.ndarray
    lg: np.ndarray
    env: Environment | None = None
    _tables: tuple | None = field(default=None, repr=False)

    @property
    def count(self) -> int:
        return self.rows * self.cols

    def directions(self, stratum: np.ndarray, jitter: np.ndarray) -> np.ndarray:
        """(N,) stratum ids and (N, 2) offsets in [0, 1)^2 -> (N, 3) world directions."""
        r, c = np.divmod(stratum, self.cols)
        z = 1.0 - 2.0 * (r + jitter[:, 0]) / self.rows
        u = (c + jitter[:, 1]) / self.cols
        return equirect_directions(u, z)


def sky_strata(env: Environment, count: int, sub: int | None = None) -> SkyStrata:
    """About `count` strata (rows = round(sqrt(count / 2)), cols = 2 rows), each integrated on a
    sub x sub grid (Gauss-Legendre in height, midpoint in azimuth): by default 4 (exact for the
    Y_lm of a constant sky), or for an image as many as a stratum is pixels wide (up to 16)."""
    rows = max(2, int(round(math.sqrt(count / 2.0))))
    cols = 2 * rows
    if sub is None:
        sub = 4 if env.image is None else int(np.clip(math.ceil(env.image.shape[1] / cols), 4, 16))
    s = rows * cols
    # Gauss-Legendre in height, midpoint in azimuth (the Y_lm are low polynomials in the height)
    nodes, weights = np.polynomial.legendre.leggauss(sub)
    a = (np.arange(sub) + 0.5) / sub
    jz, ju = np.meshgrid((nodes + 1) / 2, a, indexing="ij")
    jit = np.stack([jz.ravel(), ju.ravel()], axis=1)                      # (sub^2, 2)
    omega = (np.repeat(weights / 2, sub) / sub * 4 * np.pi / s)[None, :, None]   # (1, sub^2, 1)
    y = np.zeros((s, 9))
    ly = np.zeros((s, 9, 3))
    g = np.zeros((s, 3))
    lg = np.zeros((s, 3, 3))
    stride = max(1, (1 << 18) // len(jit))
    for start in range(0, s, stride):
        checkpoint()
        ids = np.arange(start, min(s, start + stride))
        sid = np.repeat(ids, len(jit))
        grid = SkyStrata(rows, cols, y, ly, g, lg)
        d = grid.directions(sid, np.tile(jit, (len(ids), 1)))
        basis = sh_basis(d).reshape(len(ids), len(jit), 9)
        rad = env.radiance(d).reshape(len(ids), len(jit), 3)
        dd = d.reshape(len(ids), len(jit), 3)
        bw = (basis * omega).transpose(0, 2, 1)                               # (n, 9, sub^2)
        dw = (dd * omega).transpose(0, 2, 1)                                  # (n, 3, sub^2)
        y[ids] = bw.sum(axis=2)
        ly[ids] = bw @ rad
        g[ids] = dw.sum(axis=2)
        lg[ids] = dw @ rad
    return SkyStrata(rows, cols, y, ly, g, lg, env)


def _hash_unit(keys: np.ndarray, salt: int) -> np.ndarray:
    """(...) int64 keys -> (...) floats in [0, 1) (splitmix64), independent of array order."""
    with np.errstate(over="ignore"):
        x = np.asarray(keys, np.int64).astype(np.uint64) + np.uint64(salt) * np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        x = x ^ (x >> np.uint64(31))
    return (x >> np.uint64(11)).astype(np.float64) / float(1 << 53)


_JITTER_SETS = 8   # precomputed jittered directions per stratum; each (origin, stratum) picks one
_FINE_SETS = 2     # precomputed sub-grids per stratum for the edge rays


def _direction_tables(strata: SkyStrata, k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(S, J, 3) float32 one jittered direction per stratum and set; (S, J2, k^2, 3) float32 a
    jittered k x k sub-grid per stratum and set. Fixed by (grid, k, seed): no trigonometry per ray."""
    key = (strata.rows, k, seed)
    if strata._tables is not None and strata._tables[0] == key:
        return strata._tables[1], strata._tables[2]
    rng = np.random.default_rng([seed, strata.rows, k, 0x5C7])
    s, j = strata.count, _JITTER_SETS
    ids = np.repeat(np.arange(s), j)
    coarse = strata.directions(ids, rng.random((s * j, 2))).reshape(s, j, 3).astype(np.float32)
    a = np.arange(k)
    gz, gu = np.meshgrid(a, a, indexing="ij")
    cells = np.stack([gz.ravel(), gu.ravel()], axis=1).astype(np.float64)            # (k^2, 2)
    jf = _FINE_SETS
    fine_ids = np.repeat(np.arange(s), jf)
    jit = (cells[None] + rng.random((s * jf, k * k, 2))) / k
    fine = strata.directions(np.repeat(fine_ids, k * k), jit.reshape(-1, 2)).reshape(s, jf, k * k, 3)
    fine = fine.astype(np.float32)
    # the sky's radiance at the sub-rays (an image only): edge strata weight their visible
    # fraction by it, so that a window edge across a sun counts the sun's side right
    env = strata.env
    fine_l = None if env is None or env.image is None else \
        env.radiance(fine.reshape(-1, 3).astype(np.float64)).reshape(s, jf, k * k, 3)
    strata._tables = (key, coarse, fine, fine_l)
    return coarse, fine


_BRIGHT = 4.0    # an image's stratum this many times the mean stratum's luminance integral is bright
_BRIGHT_K = 4    # ... its edge sub-grid is this many times finer per side (16x the rays), at most 16 x 16


def _bright_tables(strata: SkyStrata, k: int, seed: int):
    """The bright strata of an image sky (ids (B,)) and, for them only, jittered k x k sub-grids
    (B, J2, k^2, 3) with the sky's radiance there (B, J2, k^2, 3). Cached on the strata."""
    key = ("bright", strata.rows, k, seed)
    cache = strata.__dict__.setdefault("_bright", {})
    if key in cache:
        return cache[key]
    lum = strata.ly[:, 0] @ np.array([0.2126, 0.7152, 0.0722])
    ids = np.nonzero(lum > _BRIGHT * max(float(lum.mean()), 1e-300))[0]
    rng = np.random.default_rng([seed, strata.rows, k, 0xB41])
    a = np.arange(k)
    gz, gu = np.meshgrid(a, a, indexing="ij")
    cells = np.stack([gz.ravel(), gu.ravel()], axis=1).astype(np.float64)
    jit = (cells[None] + rng.random((len(ids) * _FINE_SETS, k * k, 2))) / k
    sid = np.repeat(np.repeat(ids, _FINE_SETS), k * k)
    fine = strata.directions(sid, jit.reshape(-1, 2)).reshape(len(ids), _FINE_SETS, k * k, 3)
    assert strata.env is not None   # bright strata exist only for an image sky
    rad = strata.env.radiance(fine.reshape(-1, 3)).reshape(len(ids), _FINE_SETS, k * k, 3)
    cache[key] = (ids, fine.astype(np.float32), rad)
    return cache[key]


def _refine_bright(strata: SkyStrata, origins, keys, ep, es, k: int, vis, vis_w, caster, eps: float,
                   seed: int) -> None:
    """Edge strata of an image sky that hold a bright part of it (a sun: its share of the
    integral is large, so the error of its visible fraction is too) are measured again with a
    sub-grid _BRIGHT_K times finer per side (rays spent where the error is: the optimal count
    grows with the stratum's integral). Overwrites vis and vis_w (P, S[, 3]) there."""
    kb = min(16, _BRIGHT_K * k)
    if kb <= k:
        return
    ids, fine, rad = _bright_tables(strata, kb, seed)
    if not len(ids):
        return
    slot = np.full(strata.count, -1)
    slot[ids] = np.arange(len(ids))
    sel = np.nonzero(slot[es] >= 0)[0]
    if not len(sel):
        return
    bp, bs = ep[sel], es[sel]
    pick = (keys[bp] * 5 + bs * 11 + 1) % _FINE_SETS
    n2 = kb * kb
    chunk = max(1, (1 << 21) // n2)
    for start in range(0, len(bp), chunk):
        r = slice(start, min(len(bp), start + chunk))
        d = fine[slot[bs[r]], pick[r]].reshape(-1, 3)
        h = caster.trace(np.repeat(origins[bp[r]], n2, axis=0), d, t_min=eps, any_hit=True)
        seen = (~h.hit).reshape(-1, n2)
        lum = rad[slot[bs[r]], pick[r]]                                              # (n, kb^2, 3)
        total = lum.sum(axis=1)
        vis[bp[r], bs[r]] = seen.mean(axis=1)
        vis_w[bp[r], bs[r]] = np.divide((lum * seen[:, :, None]).sum(axis=1), total,
                                        out=np.repeat(seen.mean(axis=1)[:, None], 3, axis=1), where=total > 0)


def stratum_visibility(strata: SkyStrata, origins: np.ndarray, keys: np.ndarray, active: np.ndarray,
                       caster, eps: float, edge_rays: int, seed: int, weighted: bool = False):
    """Visible fraction (P, S) of each active stratum from each origin (local frame): one
    jittered any-hit ray per active stratum, then `edge_rays` (rounded to a square k^2)
    stratified sub-rays in every stratum whose coarse answer differs from one of its 4
    neighbours' (azimuth wraps, only active neighbours count). keys (P,) int64 pick each
    origin's jitter sets (repeatable, independent of batching). weighted: also return (P, S, 3)
    the fraction weighted by the sky's radiance at the sub-rays (an image sky; else the same);
    there, edge strata that hold a bright part of the image get a finer sub-grid (_refine_bright)."""
    p, s = active.shape
    vis = np.zeros((p, s))
    pi, si = np.nonzero(active)
    if not len(pi):
        return (vis, np.zeros((p, s, 3))) if weighted else vis
    k = max(1, int(round(math.sqrt(edge_rays))))
    coarse, fine = _direction_tables(strata, k, seed)
    pick = (keys[pi] * 7 + si * 3) % _JITTER_SETS
    hits = caster.trace(origins[pi], coarse[si, pick], t_min=eps, any_hit=True)
    vis[pi, si] = ~hits.hit
    v = vis.reshape(p, strata.rows, strata.cols)
    act = active.reshape(p, strata.rows, strata.cols)
    edge = np.zeros_like(act)
    for axis, shift in ((2, 1), (2, -1), (1, 1), (1, -1)):
        nb = np.roll(v, shift, axis=axis)
        nact = np.roll(act, shift, axis=axis)
        if axis == 1:   # rows do not wrap
            nact[:, 0 if shift == 1 else -1] = False
        edge |= act & nact & (nb != v)
    # and their 4 neighbours: a stratum that an opening covers in part while its own coarse ray
    # hit the wall is refined too when any neighbour saw the sky (without this ring, small
    # openings were found too rarely: cache sky irradiance 41% low at 128 strata, bench.sky)
    ring = edge.copy()
    for axis, shift in ((2, 1), (2, -1), (1, 1), (1, -1)):
        nb = np.roll(edge, shift, axis=axis)
        if axis == 1:
            nb[:, 0 if shift == 1 else -1] = False
        ring |= nb & act
    edge = ring
    ep, es = np.nonzero(edge.reshape(p, s))
    if len(ep) and k > 1:
        epick = (keys[ep] * 5 + es * 11 + 1) % _FINE_SETS
        assert strata._tables is not None  # filled by _direction_tables above
        fine_l = strata._tables[3] if weighted else None
        if fine_l is not None:
            vis_w = np.repeat(vis[:, :, None], 3, axis=2)
        chunk = max(1, (1 << 21) // (k * k))
        for start in range(0, len(ep), chunk):
            checkpoint()
            rows = slice(start, min(len(ep), start + chunk))
            n = rows.stop - rows.start
            d = fine[es[rows], epick[rows]].reshape(-1, 3)
            h = caster.trace(np.repeat(origins[ep[rows]], k * k, axis=0), d, t_min=eps, any_hit=True)
            seen = (~h.hit).reshape(n, k * k)
            vis[ep[rows], es[rows]] = seen.mean(axis=1)
            if fine_l is not None:
                lum = fine_l[es[rows], epick[rows]]                                   # (n, k^2, 3)
                total = lum.sum(axis=1)
                frac = np.divide((lum * seen[:, :, None]).sum(axis=1), total,
                                 out=np.repeat(seen.mean(axis=1)[:, None], 3, axis=1), where=total > 0)
                vis_w[ep[rows], es[rows]] = frac
        if weighted and fine_l is not None:
            _refine_bright(strata, origins, keys, ep, es, k, vis, vis_w, caster, eps, seed)
            return vis, vis_w
    if weighted:
        return vis, np.repeat(vis[:, :, None], 3, axis=2)
    return vis


def probe_sky_sh(env: Environment, strata: SkyStrata, positions_local: np.ndarray, keys: np.ndarray,
                 caster, eps: float, edge_rays: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The sky a probe sees directly: radiance SH (P, 9, 3) and the SH of its sky visibility
    (P, 9) (sky occlusion: integral of V Y_lm), from `stratum_visibility`."""
    pos = np.asarray(positions_local, np.float64).reshape(-1, 3)
    active = np.ones((len(pos), strata.count), bool)
    vis, vis_w = stratum_visibility(strata, pos, np.asarray(keys, np.int64), active, caster, eps, edge_rays, seed,
                                    weighted=True)
    return np.einsum("psc,skc->pkc", vis_w, strata.ly), vis @ strata.y


def cache_sky_irradiance(env: Environment, strata: SkyStrata, positions: np.ndarray, normals: np.ndarray,
                         caster, eps: float, edge_rays: int, seed: int) -> np.ndarray:
    """(M, 3) sky irradiance at surface points (local frame) with unit normals: per stratum
    above the point's horizon, its visible fraction times max(0, n . integral of L omega)
    (exact for a stratum wholly above the horizon)."""
    m = len(positions)
    out = np.zeros((m, 3))
    s = strata.count
    lg = strata.lg.transpose(1, 0, 2).reshape(3, s * 3)                     # [d, s * 3 + c]
    chunk = max(1, (1 << 20) // s)
    for start in range(0, m, chunk):
        checkpoint()
        rows = np.arange(start, min(m, start + chunk))
        n = normals[rows]
        active = (n @ strata.g.T) > 0                                       # (R, S)
        origin = positions[rows] + n * eps
        vis = stratum_visibility(strata, origin, rows.astype(np.int64), active, caster, eps, edge_rays,
                                 seed + 17)
        e = np.maximum(n @ lg, 0.0).reshape(len(rows), s, 3)
        out[rows] = np.einsum("rs,rsc->rc", vis * active, e, optimize=True)
    return out


# ------------------------------------------------------------------------------ relighting


def relight_constant_sky(sh: np.ndarray, sky_sh: np.ndarray, sky_visibility: np.ndarray, old_color,
                         new_color, sky_only: bool) -> np.ndarray:
    """Probe SH (N, 9, 3) under a new constant sky from the stored sky occlusion:
    sh - sky_sh + new_color x sky_visibility replaces the directly seen sky exactly. The rest
    (bounced light) is scaled by new / old per channel when the sky is the bake's only light
    (the transport is linear in the source, so this is exact up to float32), else kept as baked."""
    sh = np.asarray(sh, np.float64)
    direct_new = np.asarray(sky_visibility, np.float64)[..., None] * np.asarray(new_color, np.float64)
    rest = sh - np.asarray(sky_sh, np.float64)
    if sky_only:
        old = np.asarray(old_color, np.float64)
        scale = np.divide(np.asarray(new_color, np.float64), old, out=np.zeros(3), where=old > 0)
        rest = rest * scale
    return rest + direct_new


# ------------------------------------------------------------------------------ previews

BAKE_IMAGE_FILE = "environment.exr"


def save_bake_environment(out_dir: Path | str, env: Environment) -> None:
    """A bake folder keeps its sky image (intensity applied) so that previews show it behind openings."""
    if env.image is not None:
        write_exr(Path(out_dir) / BAKE_IMAGE_FILE, env.image, compress=False)   # float noise barely compresses


def load_bake_environment(bake_dir: Path | str, manifest: dict) -> Environment | None:
    """The sky a bake was lit with (None: black or an older bake)."""
    desc = manifest.get("environment") or {}
    if desc.get("type") == "constant":
        env = Environment.constant(desc.get("color", [0, 0, 0]))
        return None if env.is_black else env
    path = Path(bake_dir) / BAKE_IMAGE_FILE
    if desc.get("type") == "equirectangular" and path.is_file():
        return Environment(image=read_environment_image(path), rotation_deg=float(desc.get("rotation_deg", 0.0)),
                           source=desc.get("source", "image"), name=desc.get("image", ""))
    return None


def camera_view_directions(camera: dict, width: int, height: int) -> np.ndarray:
    """(H, W, 3) unit world directions through the pixel centres of a CAMERA.json camera, row 0
    at the top (the preview's pinhole: look_at + perspective of renderer/preview/camera.py)."""
    eye, target = np.asarray(camera["eye"], float), np.asarray(camera["target"], float)
    up = np.asarray(camera.get("up", [0, 1, 0]), float)
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    t = math.tan(math.radians(float(camera.get("fov_y", 60.0))) / 2)
    x = ((np.arange(width) + 0.5) / width * 2 - 1) * t * width / height
    y = (1 - (np.arange(height) + 0.5) / height * 2) * t
    d = f[None, None] + x[None, :, None] * s[None, None] + y[:, None, None] * u[None, None]
    return d / np.linalg.norm(d, axis=2, keepdims=True)


def cache_sky_extra_rays(env: Environment, positions: np.ndarray, normals: np.ndarray, caster, rays: int,
                         eps: float, seed: int, escapes: list | None = None) -> np.ndarray:
    """(M, 3) mean of V x L_sky over `rays` extra cosine-distributed any-hit rays per surface point
    (a spiral set spun per point by a hash of its index): E_sky / pi, unbiased, added to what the
    gather's own escaping rays found (sky_cache "gather"). escapes, when given, receives per chunk
    (rows, directions, rays per row) of the rays that escaped, as gather_matrix's sky_escapes."""
    from .transport import cosine_directions, orthonormal_frames

    m = len(positions)
    out = np.zeros((m, 3))
    if not rays or not m:
        return out
    local = cosine_directions(rays)
    tangent, bitangent = orthonormal_frames(normals)
    chunk = max(1, (1 << 20) // rays)
    for start in range(0, m, chunk):
        checkpoint()
        rows = np.arange(start, min(m, start + chunk))
        phi = 2 * np.pi * _hash_unit(rows.astype(np.int64) + np.int64(seed) * np.int64(7_919), 5)
        c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
        t = c * tangent[rows] + s * bitangent[rows]
        b = -s * tangent[rows] + c * bitangent[rows]
        d = (local[None, :, :1] * t[:, None] + local[None, :, 1:2] * b[:, None]
             + local[None, :, 2:3] * normals[rows][:, None]).reshape(-1, 3)
        origin = np.repeat(positions[rows] + normals[rows] * eps, rays, axis=0)
        hit = caster.trace(origin, d, t_min=eps, any_hit=True).hit
        rad = np.zeros((len(d), 3))
        rad[~hit] = env.radiance(d[~hit])
        out[rows] = rad.reshape(len(rows), rays, 3).mean(axis=1)
        if escapes is not None:
            esc = np.nonzero(~hit)[0]
            escapes.append((rows[esc // rays], d[esc].astype(np.float32), np.full(len(rows), rays),
                            rad[esc].astype(np.float32)))
    return out


# ------------------------------------------------------------------------------ guided cache sky

GUIDE_ROWS = 16          # the guide's direction grid: 16 x 32 equal-area strata (~9 degrees)
_GUIDE_RECORDS = 16      # escapes per point that enter its neighbours' guide (the first in ray order)
_GUIDE_CELL = 2.0        # the guide's world cells, in cache spacings
_GUIDE_OPEN = 0.5        # an open cell: more than this fraction of the cell's other rays escaped
_GUIDE_OPEN_DIVISOR = 4  # image sky: guided rays in an open cell are sky_guide_rays / this (constant sky: none)


def _normal_bucket(normals: np.ndarray) -> np.ndarray:
    """(M, 3) unit normals -> (M,) 0..5: the dominant axis and its sign (points on one plane share)."""
    axis = np.argmax(np.abs(normals), axis=1)
    return 2 * axis + (normals[np.arange(len(normals)), axis] < 0)


def _guide_stratum(d: np.ndarray, rows: int) -> np.ndarray:
    """(N, 3) unit directions -> (N,) ids of the equal-area grid of SkyStrata(rows, 2 rows)."""
    cols = 2 * rows
    r = np.clip(np.floor((1.0 - d[:, 1]) / 2.0 * rows), 0, rows - 1).astype(np.int64)
    u = (np.arctan2(d[:, 0], -d[:, 2]) / (2 * np.pi)) % 1.0
    c = np.clip(np.floor(u * cols), 0, cols - 1).astype(np.int64)
    return r * cols + c


def _spread(stratum: np.ndarray, rows: int) -> np.ndarray:
    """(N,) stratum ids -> (N, 9) the 3 x 3 block of strata around each (rows clamped, azimuth wraps)."""
    cols = 2 * rows
    r, c = np.divmod(stratum, cols)
    dr = np.repeat(np.arange(-1, 2), 3)
    dc = np.tile(np.arange(-1, 2), 3)
    rr = np.clip(r[:, None] + dr[None], 0, rows - 1)
    cc = (c[:, None] + dc[None]) % cols
    return rr * cols + cc


_DENSE_MAX = 1 << 22   # histograms with up to this many bins are dense arrays, larger ones sorted keys


class _Histogram:
    """Sums of weights per integer key in [0, size): dense (bincount) when small, else sparse."""

    def __init__(self, keys: np.ndarray, weights: np.ndarray, size: int) -> None:
        self.dense = size <= _DENSE_MAX
        if self.dense:
            self.values = np.bincount(keys, weights=weights, minlength=size)
        else:
            self.keys, inv = np.unique(keys, return_inverse=True)
            self.values = np.bincount(inv, weights=weights, minlength=len(self.keys))

    def get(self, keys: np.ndarray) -> np.ndarray:
        if self.dense:
            return self.values[keys]
        if not len(self.keys):
            return np.zeros(len(keys))
        i = np.minimum(np.searchsorted(self.keys, keys), len(self.keys) - 1)
        return np.where(self.keys[i] == keys, self.values[i], 0.0)


def _add_rows(out: np.ndarray, rows: np.ndarray, values: np.ndarray) -> None:
    """out[rows] += values with repeated rows summed (bincount per channel, faster than np.add.at)."""
    for c in range(out.shape[1]):
        out[:, c] += np.bincount(rows, weights=values[:, c], minlength=len(out))


def guided_cache_sky(env: Environment, positions: np.ndarray, normals: np.ndarray, spacing: float,
                     guided: np.ndarray, traced: np.ndarray, esc_rows: np.ndarray, esc_dirs: np.ndarray,
                     caster, rays: int, eps: float, seed: int,
                     esc_radiance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) E_sky / pi at cache points (local frame) from the gather's N_i cosine rays that
    escaped (esc_rows (E,) point, esc_dirs (E, 3) unit direction, esc_radiance (E, 3) the sky
    there when known; traced (M,) N_i) and K guided any-hit rays per point (K = `rays`; in an
    open cell, where most of the neighbours' rays escaped, none under a constant sky and
    rays / _GUIDE_OPEN_DIVISOR under an image, whose guide there is its bright part, a sun),
    combined by the balance heuristic (Veach's multi-sample MIS):

        E_sky = sum over all of a point's rays that escape of L cos / (N_i cos / pi + K q_i),

    unbiased for any guide q_i that does not depend on the point's own rays. q_i is built from
    the escapes of the OTHER points that share its world cell (_GUIDE_CELL spacings) and normal
    bucket (leave-one-out): a histogram over a GUIDE_ROWS x 2 GUIDE_ROWS equal-area direction
    grid, each escape weighted by the sky's luminance there (a sun is sampled where it was
    seen) and spread over its 3 x 3 block of strata (the opening's border). A point whose
    neighbours saw no sky, or not in `guided` (cluster points, whose rays leave from members),
    keeps the cosine estimate mean(V L) over its own rays. Rays of the guide that fall below a
    point's horizon add nothing (f = 0), so the estimate stays unbiased. Returns that and
    (M,) bool, the points it applies to (elsewhere the value is 0: keep the cosine mean)."""
    m = len(positions)
    n_cos = np.maximum(np.asarray(traced, np.float64), 1.0)
    esc_rows = np.asarray(esc_rows, np.int64)
    esc_dirs = np.asarray(esc_dirs).reshape(-1, 3)      # float32 from the gather: converted per chunk
    if not len(esc_rows) or not rays:
        return np.zeros((m, 3)), np.zeros(m, bool)
    esc_l = np.asarray(esc_radiance) if esc_radiance is not None else None
    rows_g, cols_g = GUIDE_ROWS, 2 * GUIDE_ROWS
    s_count = rows_g * cols_g
    cell_omega = 4 * np.pi / s_count
    lum_w = np.array([0.2126, 0.7152, 0.0722])
    # cells: world grid of _GUIDE_CELL spacings x normal bucket
    h = _GUIDE_CELL * max(spacing, 1e-12)
    ijk = np.floor(positions / h).astype(np.int64)
    ijk -= ijk.min(axis=0)
    span = ijk.max(axis=0) + 1
    cell = ((ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]) * 6 + _normal_bucket(normals)
    cell = np.unique(cell, return_inverse=True)[1].reshape(-1)        # compact ids, same order
    guided = np.asarray(guided, bool).copy()
    # open cells (the others' rays mostly escaped): under a constant sky cosine rays are near-optimal
    # there (no guide); under an image only its bright part (a sun) needs the guide: fewer rays
    own_esc = np.bincount(esc_rows, minlength=m).astype(np.float64)
    cell_esc = np.bincount(cell, weights=own_esc)[cell] - own_esc
    cell_rays = np.bincount(cell, weights=n_cos)[cell] - n_cos
    open_cell = cell_esc > _GUIDE_OPEN * cell_rays
    k_point = np.full(m, int(rays), np.int64)
    if env.is_constant or not _GUIDE_OPEN_DIVISOR:
        guided &= ~open_cell
    else:
        k_point[open_cell] = max(1, int(rays) // _GUIDE_OPEN_DIVISOR)
    # the guide's records: each point's first _GUIDE_RECORDS escapes
    order = np.argsort(esc_rows, kind="stable")
    er = esc_rows[order]
    first = np.searchsorted(er, np.arange(m), side="left")
    keep = ((np.arange(len(er)) - first[er]) < _GUIDE_RECORDS) & guided[er]
    rec = order[keep]
    del order, er, keep
    rec_point, rec_dir = esc_rows[rec], esc_dirs[rec].astype(np.float64)
    rec_l = (env.radiance(rec_dir) if esc_l is None else esc_l[rec].astype(np.float64)) @ lum_w
    rec_s = _guide_stratum(rec_dir, rows_g)
    # records sorted by (cell, point): a point's own records are one run inside its cell's run
    rc = cell[rec_point]
    o = np.lexsort((rec_point, rc))
    rec_point, rec_s, rec_l, rc = rec_point[o], rec_s[o], rec_l[o], rc[o]
    cum = np.cumsum(rec_l)
    spread = _spread(rec_s, rows_g)                                              # (R, 9)
    w9 = np.repeat(rec_l / 9.0, 9)
    n_cells = int(cell.max()) + 1
    cell_hist = _Histogram(np.repeat(rc, 9) * s_count + spread.ravel(), w9, n_cells * s_count)
    own_hist = _Histogram(np.repeat(rec_point, 9) * s_count + spread.ravel(), w9, m * s_count)
    own_tot = np.bincount(rec_point, weights=rec_l, minlength=m)
    c_tot = np.bincount(rc, weights=rec_l, minlength=n_cells)[cell]
    w_out = c_tot - own_tot                                                      # (M,) the guide's mass
    use = guided & (w_out > 1e-9 * np.maximum(c_tot, 1e-300))

    def q(point: np.ndarray, d: np.ndarray) -> np.ndarray:
        s = _guide_stratum(d, rows_g)
        g = cell_hist.get(cell[point] * s_count + s) - own_hist.get(point * s_count + s)
        return np.maximum(g, 0.0) / np.maximum(w_out[point], 1e-300) / cell_omega

    def contribution(point: np.ndarray, d: np.ndarray, radiance: np.ndarray) -> np.ndarray:
        cos = np.einsum("ij,ij->i", d, normals[point])
        k = np.where(use[point], k_point[point], 0).astype(np.float64)
        den = n_cos[point] * np.maximum(cos, 0.0) / np.pi + k * q(point, d)
        f = np.where(cos > 0, cos, 0.0)
        return radiance * np.divide(f, den, out=np.zeros_like(f), where=den > 0)[:, None]

    out = np.zeros((m, 3))
    # the gather's escapes, re-weighted (where a point has no guide this is pi L / N_i: the cosine mean)
    mine = np.nonzero(use[esc_rows])[0]
    for start in range(0, len(mine), 1 << 20):
        sl = mine[start:start + (1 << 20)]
        d = esc_dirs[sl].astype(np.float64)
        _add_rows(out, esc_rows[sl], contribution(esc_rows[sl], d, env.radiance(d) if esc_l is None
                                                  else esc_l[sl].astype(np.float64)))
    # the guided rays: a record of the cell outside the point's own run (by weight), one of its
    # 9 strata, a uniform direction inside that stratum
    pts = np.nonzero(use)[0]
    if len(pts):
        rng = np.random.default_rng([int(seed), 0x6D15])
        grid = SkyStrata(rows_g, cols_g, np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))
        cell_start = np.searchsorted(rc, cell, side="left")
        # records are sorted by (cell, point): a point's own run, found by its (cell, point) key
        key = rc * (m + 1) + rec_point
        own_start = np.searchsorted(key, cell * (m + 1) + np.arange(m), side="left")
        before_cell = np.where(cell_start > 0, cum[np.maximum(cell_start - 1, 0)], 0.0)
        before_own = np.where(own_start > 0, cum[np.maximum(own_start - 1, 0)], 0.0)
        chunk = max(1, (1 << 20) // rays)
        for start in range(0, len(pts), chunk):
            p = np.repeat(pts[start:start + chunk], k_point[pts[start:start + chunk]])
            t = rng.random(len(p)) * w_out[p]
            lead = before_own[p] - before_cell[p]           # the cell's weight before the point's own run
            t = before_cell[p] + np.where(t < lead, t, t + own_tot[p])
            r = np.clip(np.searchsorted(cum, t, side="right"), 0, len(cum) - 1)
            s = spread[r, rng.integers(0, 9, len(p))]
            d = grid.directions(s, rng.random((len(p), 2)))
            hit = caster.trace(positions[p] + normals[p] * eps, d, t_min=eps, any_hit=True).hit
            esc = ~hit
            _add_rows(out, p[esc], contribution(p[esc], d[esc], env.radiance(d[esc])))
    return out / np.pi, use


def guide_cache_sky(env: Environment, cache, escapes: list, caster, rays: int, eps: float, seed: int,
                    sky_mean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sky_mean (M, 3) (the cosine mean E_sky / pi of the gather) with `guided_cache_sky`'s
    estimate where it applies: lattice points (cluster points' rays leave from their members, so
    their cosine mean stays). escapes: what gather_matrix's sky_escapes (or
    cache_sky_extra_rays' escapes) collected. Returns (M, 3) and (M,) bool where guided."""
    m = cache.size
    if not escapes or not rays:
        return sky_mean, np.zeros(m, bool)
    rows = np.concatenate([e[0] for e in escapes]).astype(np.int64)
    dirs = np.concatenate([e[1] for e in escapes])
    radiance = np.concatenate([e[3] for e in escapes])
    traced = np.zeros(m)
    at = 0
    for e in escapes:   # chunks cover consecutive rows (gather_matrix, cache_sky_extra_rays)
        traced[at:at + len(e[2])] = e[2]
        at += len(e[2])
    guided = np.ones(m, bool)
    mem = cache.members
    if mem is not None and len(mem.point):
        guided[np.unique(mem.point)] = False
    value, use = guided_cache_sky(env, cache.position, cache.normal, cache.spacing, guided, traced, rows, dirs,
                                  caster, rays, eps, seed, radiance)
    out = sky_mean.copy()
    out[use] = value[use]
    return out, use
