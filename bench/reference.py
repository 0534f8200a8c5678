"""Independent path-traced reference (Mitsuba 3, CPU variant `llvm_ad_rgb`).

Design note
-----------
A `renderer.scene_types.Scene` becomes a Mitsuba scene: one mesh per material (face
normals, flat shading: every triangle owns its 3 vertices), a `diffuse` BSDF with the
material's albedo (`twosided` where the material is double-sided; a one-sided diffuse is
black from the back, as DESIGN.md wants), an `area` emitter where the material emits.
Base-colour and emissive textures are mapped for real: the mesh carries the UVs (after
KHR_texture_transform) and the BSDF / emitter a bilinear `bitmap` of factor x image.
Mitsuba's area lights emit from the front face only, so a double-sided emitter gets a
flipped copy, pushed a hair (1e-5 of the scene's diagonal) behind the original so that
rays from either side meet the copy that faces them first. Punctual lights become
Mitsuba `point` / `spot` / `directional` emitters with the values used as given
(irradiance I c cos / r^2, no photometric conversion); a constant environment becomes a
`constant` emitter.

Probe radiance is sampled along rays leaving the probe with the path integrator's
`sample()`, in batches of about a million rays. Camera rays never hit a point, spot or
directional emitter (delta lights; Mitsuba's `directional` is not returned on escaping
rays either: tested), so the radiance already follows DESIGN.md's convention: emitters
seen directly are in, the direct (unbounced) light of punctual lights is out, their
bounced light is in. `punctual_direct_sh` gives the missing direct term analytically for
bakes made with `include_punctual_direct`.

Known differences from glTF semantics (recorded in `reference_warnings`): Mitsuba's spot
falloff is linear in angle between the inner and outer cone (glTF's is the square of a
ramp in cos), and Mitsuba lights have no `range`; both affect bounced light only, since
the direct term (`punctual_direct_sh`) follows glTF exactly.
"""

from __future__ import annotations

import glob
import hashlib
import os
import re
import sys
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bench.sh import sh_basis, sh_basis_rows

CACHE_DIR = Path(__file__).resolve().parent / "results" / "cache"
REFERENCE_VERSION = "2"  # bump when the reference's results change, to invalidate caches
BATCH_RAYS = 1 << 20
MIN_LLVM = 16


# --------------------------------------------------------------------------- LLVM / import

def find_libllvm() -> str | None:
    """Path of the newest libLLVM (major >= 16) on the machine, or None.

    drjit picks the first libLLVM it finds; on Debian 12 that is LLVM 15, whose backend
    aborts on the first path-tracing kernel (`Cannot select ... fmaximum`)."""
    found: list[tuple[int, str]] = []
    patterns = ["/usr/lib/llvm-*/lib/libLLVM*.so*", "/usr/lib/x86_64-linux-gnu/libLLVM*.so*",
                "/usr/lib/aarch64-linux-gnu/libLLVM*.so*", "/usr/lib64/libLLVM*.so*"]
    for pattern in patterns:
        for path in glob.glob(pattern):
            m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
            if m is None:
                m = re.search(r"llvm-(\d+)", path)
            if m and int(m.group(1)) >= MIN_LLVM and os.path.isfile(path):
                found.append((int(m.group(1)), path))
    if not found:
        return None
    found.sort(key=lambda t: (t[0], -len(t[1])))
    return found[-1][1]


_MI = None


def import_mitsuba():
    """Import mitsuba with the llvm_ad_rgb variant, DRJIT_LIBLLVM_PATH set first (unless
    the user set it). Raises ImportError with the install steps when it is missing."""
    global _MI
    if _MI is not None:
        return _MI
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        lib = find_libllvm()
        if lib is None and sys.platform.startswith("linux"):
            # drjit would fall back to an older LLVM and abort the process on the first kernel
            raise ImportError("no libLLVM >= 16 found for drjit: run bench/install_deps.sh "
                              "(apt-get install libllvm19) or set DRJIT_LIBLLVM_PATH")
        if lib is not None:
            if "drjit" in sys.modules:
                warnings.warn("drjit was imported before bench.reference could set DRJIT_LIBLLVM_PATH",
                              stacklevel=2)
            os.environ["DRJIT_LIBLLVM_PATH"] = lib
    try:
        import mitsuba as mi
    except ImportError as exc:  # pragma: no cover - depends on the machine
        raise ImportError("mitsuba is not installed: run `make bench-deps` "
                          "(pip install -e '.[bench]' and bench/install_deps.sh)") from exc
    mi.set_variant("llvm_ad_rgb")
    _MI = mi
    return mi


def mitsuba_available() -> bool:
    try:
        import_mitsuba()
    except ImportError:
        return False
    return True


# --------------------------------------------------------------------------- materials

def _triangle_points(samples: int = 4) -> np.ndarray:
    """(samples^2, 3) barycentrics spread uniformly over a triangle (folded square grid)."""
    s = (np.arange(samples) + 0.5) / samples
    a, b = (g.ravel() for g in np.meshgrid(s, s, indexing="ij"))
    fold = a + b > 1.0
    a, b = np.where(fold, 1.0 - a, a), np.where(fold, 1.0 - b, b)
    return np.stack([1.0 - a - b, a, b], axis=1)


def _texture_mean_per_triangle(tex, uv: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Fallback texture average (nearest texel) when renderer.materials is unavailable.

    tex : scene_types.Texture; uv : (T, 3, 2); bary : (S, 3) -> (T, 3) mean RGB."""
    img = np.asarray(tex.image, dtype=np.float64)[..., :3]
    h, w = img.shape[:2]
    pts = np.einsum("sk,tkd->tsd", bary, np.asarray(uv, np.float64))  # (T, S, 2)
    m = np.asarray(tex.uv_transform, np.float64)
    pts = pts @ m[:2, :2].T + m[:2, 2]

    def wrap(x, mode):
        if mode == 33071:  # clamp
            return np.clip(x, 0.0, 1.0 - 1e-9)
        if mode == 33648:  # mirrored repeat
            f = np.mod(x, 2.0)
            return np.where(f > 1.0, 2.0 - f, f).clip(0.0, 1.0 - 1e-9)
        return np.mod(x, 1.0)

    col = np.minimum((wrap(pts[..., 0], tex.wrap_s) * w).astype(np.int64), w - 1)
    row = np.minimum((wrap(pts[..., 1], tex.wrap_t) * h).astype(np.int64), h - 1)
    return img[row, col].mean(axis=1)


def _per_triangle(scene, factor_attr: str, texture_attr: str, evaluate_name: str) -> np.ndarray:
    """(T, 3) factor x per-triangle texture mean (16 points per triangle) of one channel.

    Textured materials are averaged with `renderer.materials.<evaluate_name>(scene, tri,
    bary)` when it exists (the baker's own texture filtering), else nearest-texel here."""
    try:
        from renderer import materials as rmat

        evaluate = getattr(rmat, evaluate_name)
    except (ImportError, AttributeError):
        evaluate = None
    bary = _triangle_points(4)
    out = np.zeros((scene.triangle_count, 3))
    for i, mat in enumerate(scene.materials):
        sel = np.flatnonzero(scene.material_index == i)
        if not len(sel):
            continue
        out[sel] = np.broadcast_to(np.asarray(getattr(mat, factor_attr), np.float64), 3)
        tex = getattr(mat, texture_attr)
        if tex is None:
            continue
        if evaluate is not None:
            tri = np.repeat(sel, len(bary))
            vals = evaluate(scene, tri, np.tile(bary, (len(sel), 1)))
            out[sel] = np.asarray(vals, np.float64).reshape(len(sel), len(bary), 3).mean(axis=1)
        elif tex.texcoord < len(scene.uv_sets):
            out[sel] *= _texture_mean_per_triangle(tex, scene.uv_sets[tex.texcoord][sel], bary)
    return out


def triangle_albedo(scene) -> np.ndarray:
    """(T, 3) float64 linear albedo per triangle: baseColor factor x texture mean, in [0, 1]."""
    return np.clip(_per_triangle(scene, "base_color", "base_color_texture", "surface_albedo"), 0.0, 1.0)


def triangle_emission(scene) -> np.ndarray:
    """(T, 3) float64 emitted radiance per triangle: emissive factor x texture mean."""
    return np.maximum(_per_triangle(scene, "emissive", "emissive_texture", "surface_emission"), 0.0)


# --------------------------------------------------------------------------- scene build

@dataclass
class ReferenceScene:
    """A Mitsuba scene built from a probebake Scene, plus what was approximated."""

    mi_scene: object
    content_hash: str
    warnings: list[str] = field(default_factory=list)
    integrators: dict = field(default_factory=dict)

    def integrator(self, max_depth: int):
        if max_depth not in self.integrators:
            mi = import_mitsuba()
            self.integrators[max_depth] = mi.load_dict({"type": "path", "max_depth": int(max_depth)})
        return self.integrators[max_depth]


def _rgb(v) -> dict:
    return {"type": "rgb", "value": [float(x) for x in np.broadcast_to(np.asarray(v, float), 3)]}


def _mesh(mi, name: str, tris: np.ndarray, bsdf, emitter=None, face_attrs=None, uv=None):
    """A Mitsuba mesh with flat face normals. tris : (n, 3, 3) float64; uv : (n, 3, 2) or None."""
    props = mi.Properties()
    props["bsdf"] = bsdf
    if emitter is not None:
        props["emitter"] = emitter
    n = len(tris)
    mesh = mi.Mesh(name, 3 * n, n, props=props, has_vertex_normals=False, has_vertex_texcoords=uv is not None)
    for key, values in (face_attrs or {}).items():
        mesh.add_attribute(key, 3, np.ascontiguousarray(values, np.float32).ravel())
    params = mi.traverse(mesh)
    params["vertex_positions"] = np.ascontiguousarray(tris, np.float32).ravel()
    params["faces"] = np.arange(3 * n, dtype=np.uint32)
    if uv is not None:
        params["vertex_texcoords"] = np.ascontiguousarray(uv, np.float32).ravel()
    params.update()
    return mesh


_WRAP = {10497: "repeat", 33071: "clamp", 33648: "mirror"}


def _usable_texture(scene, tex) -> bool:
    return tex is not None and tex.texcoord < len(scene.uv_sets) and np.asarray(tex.image).size > 0


def _transformed_uv(tex, uv: np.ndarray) -> np.ndarray:
    """(n, 3, 2) UVs after the texture's KHR_texture_transform matrix."""
    m = np.asarray(tex.uv_transform, np.float64)
    return np.asarray(uv, np.float64) @ m[:2, :2].T + m[:2, 2]


def _bitmap(mi, tex, factor, notes: list[str], what: str) -> dict:
    """Mitsuba bitmap texture of factor x image RGB (linear, bilinear, glTF UV: (0,0) = top-left,
    the same convention as Mitsuba's)."""
    img = np.asarray(tex.image, np.float32)
    if img.ndim == 2:
        img = img[..., None]
    rgb = img[..., :3] if img.shape[2] >= 3 else np.repeat(img[..., :1], 3, axis=2)
    rgb = np.ascontiguousarray(rgb * np.asarray(factor, np.float32).reshape(1, 1, 3))
    if tex.wrap_s != tex.wrap_t:
        notes.append(f"{what}: wrap modes differ per axis; Mitsuba uses the s mode for both")
    return {"type": "bitmap", "bitmap": mi.Bitmap(rgb), "raw": True, "filter_type": "bilinear",
            "wrap_mode": _WRAP.get(tex.wrap_s, "repeat")}


def _spectrum_or_attr(values: np.ndarray, attr: str) -> dict:
    """Constant rgb when all rows agree, else a per-face mesh attribute."""
    if np.allclose(values, values[0], rtol=0, atol=0):
        return _rgb(values[0])
    return {"type": "mesh_attribute", "name": attr}


def mitsuba_envmap_rows(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) image in renderer/environment.py's convention (row j centred at v = (j + 1/2) / H)
    -> (2H + 1, W, 3) rows for Mitsuba's envmap, whose row k sits at v = k / (rows - 1): our
    bilinear knots are among its rows and our lookup is linear between them, so Mitsuba's
    bilinear lookup reproduces ours exactly (columns already agree: centres at (i + 1/2) / W)."""
    img = np.asarray(image, np.float64)
    h = img.shape[0]
    v = np.arange(2 * h + 1) / (2 * h)
    y = np.clip(v * h - 0.5, 0.0, h - 1.0)
    j0 = np.minimum(np.floor(y).astype(np.int64), h - 1)
    j1 = np.minimum(j0 + 1, h - 1)
    f = (y - j0)[:, None, None]
    return np.ascontiguousarray(img[j0] * (1 - f) + img[j1] * f, np.float32)


def build_reference_scene(scene) -> ReferenceScene:
    """Mitsuba scene of `scene` (see the module docstring for the mapping)."""
    mi = import_mitsuba()
    notes: list[str] = []
    tris = scene.triangles
    bounds = scene.bounds
    diag = float(np.linalg.norm(bounds[1] - bounds[0])) or 1.0
    area = scene.triangle_areas
    keep = area > 1e-14 * diag * diag
    if (~keep).any():
        notes.append(f"dropped {int((~keep).sum())} zero-area triangles")
    albedo = triangle_albedo(scene)
    emission = triangle_emission(scene)
    normals = scene.face_normals
    desc: dict = {"type": "scene"}
    for mat_i, mat in enumerate(scene.materials):
        sel = (scene.material_index == mat_i) & keep
        if not sel.any():
            continue
        t, alb, em = tris[sel], albedo[sel], emission[sel]
        two = bool(mat.double_sided)
        # Textures are mapped for real (per-vertex UVs, one UV set per mesh: the base colour's,
        # else the emissive's); an emissive texture on another UV set falls back to its
        # per-triangle mean.
        tex_b = mat.base_color_texture if _usable_texture(scene, mat.base_color_texture) else None
        tex_e = mat.emissive_texture if _usable_texture(scene, mat.emissive_texture) else None
        uv_tex = tex_b or tex_e
        uv = None if uv_tex is None else _transformed_uv(uv_tex, scene.uv_sets[uv_tex.texcoord][sel])
        if tex_e is not None and uv_tex is not tex_e and not (
                tex_e.texcoord == uv_tex.texcoord and np.allclose(tex_e.uv_transform, uv_tex.uv_transform)):
            notes.append(f"material {mat.name!r}: emissive texture on another UV mapping: per-triangle mean")
            tex_e = None
        if tex_b is not None:
            reflectance = _bitmap(mi, tex_b, np.clip(mat.base_color, 0, 1), notes, f"material {mat.name!r}")
        else:
            reflectance = _spectrum_or_attr(alb, "face_albedo")
        diffuse = {"type": "diffuse", "reflectance": reflectance}
        bsdf_desc = {"type": "twosided", "material": diffuse} if two else diffuse
        attrs = {"face_albedo": alb}
        emits = bool((em > 0).any())
        emitter_desc = None
        if emits:
            radiance = (_bitmap(mi, tex_e, np.maximum(mat.emissive, 0), notes, f"material {mat.name!r}")
                        if tex_e is not None else _spectrum_or_attr(em, "face_emission"))
            emitter_desc = {"type": "area", "radiance": radiance}
            attrs["face_emission"] = em
        desc[f"mesh_{mat_i}"] = _mesh(mi, f"mesh_{mat_i}", t, mi.load_dict(bsdf_desc),
                                      mi.load_dict(emitter_desc) if emits else None, attrs, uv)
        if emits and two:
            # Back-side emission: a flipped copy just behind the original (front = away from it).
            back = t[:, ::-1] - 1e-5 * diag * normals[sel][:, None, :]
            desc[f"mesh_{mat_i}_back"] = _mesh(mi, f"mesh_{mat_i}_back", back, mi.load_dict(bsdf_desc),
                                               mi.load_dict(emitter_desc), attrs,
                                               None if uv is None else uv[:, ::-1])
    for li, light in enumerate(scene.lights):
        power = np.asarray(light.color, float) * float(light.intensity)
        if not np.any(power > 0):
            continue
        if np.isfinite(light.range):
            notes.append(f"light {li} ({light.kind}): range {light.range} ignored in bounced light")
        pos = [float(x) for x in light.position]
        if light.kind == "point":
            desc[f"light_{li}"] = {"type": "point", "position": pos, "intensity": _rgb(power)}
        elif light.kind == "spot":
            d = np.asarray(light.direction, float)
            up = [0.0, 1.0, 0.0] if abs(d[1]) < 0.9 else [1.0, 0.0, 0.0]
            outer = float(np.degrees(light.outer_cone))
            inner = float(np.degrees(min(light.inner_cone, light.outer_cone * 0.999)))
            desc[f"light_{li}"] = {
                "type": "spot", "intensity": _rgb(power), "cutoff_angle": outer, "beam_width": inner,
                "to_world": mi.ScalarTransform4f().look_at(origin=pos, target=list(np.add(pos, d)), up=up),
            }
            notes.append(f"light {li} (spot): Mitsuba's cone falloff (linear in angle) used for bounces")
        elif light.kind == "directional":
            desc[f"light_{li}"] = {"type": "directional", "direction": [float(x) for x in light.direction],
                                   "irradiance": _rgb(power)}
        else:
            notes.append(f"light {li}: unknown kind {light.kind!r} skipped")
    env_map = getattr(scene, "environment_map", None)
    if env_map is not None and env_map.image is not None:
        # renderer/environment.py's mapping is Mitsuba's envmap unrotated (u = 0 along -Z, top row +Y);
        # rotation_deg is the same right-handed turn about +Y
        desc["environment"] = {"type": "envmap", "bitmap": mi.Bitmap(mitsuba_envmap_rows(env_map.image)),
                               "to_world": mi.ScalarTransform4f().rotate([0, 1, 0], float(env_map.rotation_deg))}
    elif env_map is not None and np.any(env_map.color > 0):
        desc["environment"] = {"type": "constant", "radiance": _rgb(env_map.color)}
    elif np.any(scene.environment > 0):
        desc["environment"] = {"type": "constant", "radiance": _rgb(scene.environment)}
    return ReferenceScene(mi.load_dict(desc), scene.content_hash(), notes)


_SCENES: OrderedDict[str, ReferenceScene] = OrderedDict()


def reference_scene(scene) -> ReferenceScene:
    """`build_reference_scene` memoized on the content hash (the last 4 scenes)."""
    key = scene.content_hash()
    if key not in _SCENES:
        _SCENES[key] = build_reference_scene(scene)
        while len(_SCENES) > 4:
            _SCENES.popitem(last=False)
    _SCENES.move_to_end(key)
    return _SCENES[key]


def reference_warnings(scene) -> list[str]:
    """What the reference approximated for `scene` (empty when exact)."""
    return list(reference_scene(scene).warnings)


# --------------------------------------------------------------------------- sampling

def stratified_grid(n: int) -> tuple[int, int]:
    """(rows, cols) with rows * cols <= n, cols ~ 2 rows: cells of the sphere's (z, phi)
    square of near-square shape. The ray count actually used is rows * cols."""
    rows = max(1, int(round(np.sqrt(n / 2.0))))
    return rows, max(1, n // rows)


def _sphere_dirs(cell: np.ndarray, rows: int, cols: int, rng) -> np.ndarray:
    """Jittered equal-area strata: cell : (B,) int in [0, rows*cols) -> (3, B) unit vectors."""
    u, v = rng.random(len(cell)), rng.random(len(cell))
    z = 1.0 - 2.0 * ((cell // cols) + u) / rows
    phi = 2.0 * np.pi * ((cell % cols) + v) / cols
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z])


def _cosine_dirs(cell: np.ndarray, rows: int, cols: int, rng) -> np.ndarray:
    """Jittered strata of the projected disk (cosine-weighted hemisphere around +z): (3, B)."""
    u, v = rng.random(len(cell)), rng.random(len(cell))
    r2 = ((cell // cols) + u) / rows
    phi = 2.0 * np.pi * ((cell % cols) + v) / cols
    r = np.sqrt(r2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - r2))])


def _frames(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent and bitangent (3, B) for unit normals n (3, B) (Duff et al. 2017)."""
    sign = np.where(n[2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    t = np.stack([1.0 + sign * n[0] ** 2 * a, sign * b, -sign * n[0]])
    bt = np.stack([b, sign + n[1] ** 2 * a, -n[1]])
    return t, bt


def _batch_seed(seed: int, batch: int) -> tuple[int, np.random.Generator]:
    ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(batch), 0x9E3779B9])
    return int(ss.generate_state(1)[0]), np.random.default_rng(ss)


_STATS = {"rays": 0, "nonfinite": 0}


def rays_from_numpy(mi, origins: np.ndarray, dirs: np.ndarray):
    """mi.Ray3f from (3, B) origins and directions (float32 on the Mitsuba side)."""
    o = np.ascontiguousarray(origins, np.float32)
    d = np.ascontiguousarray(dirs, np.float32)
    return mi.Ray3f(mi.Point3f(*(mi.Float(o[i]) for i in range(3))),
                    mi.Vector3f(*(mi.Float(d[i]) for i in range(3))))


def trace_radiance(ref: ReferenceScene, origins: np.ndarray, dirs: np.ndarray, seed: int,
                   max_depth: int) -> np.ndarray:
    """Radiance arriving at `origins` from `dirs` (both (3, B)): (3, B) float64."""
    mi = import_mitsuba()
    b = origins.shape[1]
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(int(seed) & 0xFFFFFFFF, b)
    spec, _, _ = ref.integrator(max_depth).sample(ref.mi_scene, sampler, rays_from_numpy(mi, origins, dirs))
    out = np.array(spec, dtype=np.float64).reshape(3, b)
    bad = ~np.isfinite(out)
    if bad.any():
        _STATS["nonfinite"] += int(bad.any(axis=0).sum())
        out[bad] = 0.0
    _STATS["rays"] += b
    return out


def _batches(total: int, batch_rays: int):
    for bi, start in enumerate(range(0, total, batch_rays)):
        yield bi, start, min(total, start + batch_rays)


def incident_radiance_sh(scene, positions: np.ndarray, rays_per_probe: int, seed: int = 0,
                         max_depth: int = -1, batch_rays: int = BATCH_RAYS) -> np.ndarray:
    """L2 SH of the radiance arriving at each probe (DESIGN.md basis, order and convention).

    positions : (P, 3) world points; rays_per_probe : stratified sphere directions per probe
    (rows x cols of `stratified_grid`, so possibly a few fewer); max_depth : Mitsuba's path
    length (-1: unbounded, Russian roulette after 5). Returns (P, 9, 3) float64 radiance SH."""
    ref = reference_scene(scene)
    pos = np.asarray(positions, np.float64).reshape(-1, 3)
    rows, cols = stratified_grid(rays_per_probe)
    n = rows * cols
    sh = np.zeros((len(pos), 9, 3))
    for bi, a, b in _batches(len(pos) * n, batch_rays):
        idx = np.arange(a, b)
        probe, cell = idx // n, idx % n
        mseed, rng = _batch_seed(seed, bi)
        d = _sphere_dirs(cell, rows, cols, rng)
        radiance = trace_radiance(ref, pos[probe].T, d, mseed, max_depth)
        y = sh_basis_rows(d)
        # probes are contiguous within a batch: one small matmul per probe
        cuts = [0, *(np.flatnonzero(np.diff(probe)) + 1), len(idx)]
        for s0, s1 in zip(cuts[:-1], cuts[1:], strict=True):
            sh[probe[s0]] += y[:, s0:s1] @ radiance[:, s0:s1].T
    return sh * (4.0 * np.pi / n)


def irradiance_reference(scene, positions: np.ndarray, normals: np.ndarray, rays: int, seed: int = 0,
                         max_depth: int = -1, batch_rays: int = BATCH_RAYS) -> np.ndarray:
    """Path-traced irradiance E(n) = integral of L cos over the hemisphere around n, by
    stratified cosine-weighted rays (same radiance convention as `incident_radiance_sh`).

    positions : (P, 3); normals : (P, K, 3) or (K, 3) unit; rays : per normal.
    Returns (P, K, 3) float64."""
    ref = reference_scene(scene)
    pos = np.asarray(positions, np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, np.float64)
    if nrm.ndim == 2:
        nrm = np.broadcast_to(nrm, (len(pos),) + nrm.shape)
    nrm = nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)
    k = nrm.shape[1]
    flat_n = nrm.reshape(-1, 3)
    rows, cols = stratified_grid(rays)
    n = rows * cols
    acc = np.zeros((3, len(flat_n)))
    for bi, a, b in _batches(len(flat_n) * n, batch_rays):
        idx = np.arange(a, b)
        pair, cell = idx // n, idx % n
        mseed, rng = _batch_seed(seed, bi)
        local = _cosine_dirs(cell, rows, cols, rng)
        nn = flat_n[pair].T
        t, bt = _frames(nn)
        d = local[0] * t + local[1] * bt + local[2] * nn
        radiance = trace_radiance(ref, pos[pair // k].T, d, mseed, max_depth)
        for c in range(3):
            acc[c] += np.bincount(pair, weights=radiance[c], minlength=len(flat_n))
    return (acc.T * (np.pi / n)).reshape(len(pos), k, 3)


def punctual_direct_sh(scene, positions: np.ndarray) -> np.ndarray:
    """(P, 9, 3) SH of the direct (unbounced) light of punctual lights at each probe, with
    glTF's spot cone and range windows and ray-traced visibility. A light seen in direction
    w with irradiance E (at normal incidence) is a delta of radiance: L_lm = E Y_lm(w)."""
    mi = import_mitsuba()
    ref = reference_scene(scene)
    pos = np.asarray(positions, np.float64).reshape(-1, 3)
    out = np.zeros((len(pos), 9, 3))
    for light in scene.lights:
        power = np.asarray(light.color, float) * float(light.intensity)
        if light.kind == "directional":
            w = -np.asarray(light.direction, float)
            w = np.broadcast_to(w / np.linalg.norm(w), pos.shape)
            dist = np.full(len(pos), np.inf)
            scale = np.ones(len(pos))
        else:
            v = np.asarray(light.position, float) - pos
            dist = np.linalg.norm(v, axis=1)
            w = v / np.maximum(dist, 1e-30)[:, None]
            scale = 1.0 / np.maximum(dist, 1e-30) ** 2
            if np.isfinite(light.range) and light.range > 0:
                scale *= np.clip(1.0 - (dist / light.range) ** 4, 0.0, 1.0) ** 2
            if light.kind == "spot":
                cd = -(w @ np.asarray(light.direction, float))
                cos_outer, cos_inner = np.cos(light.outer_cone), np.cos(light.inner_cone)
                s = 1.0 / max(1e-3, cos_inner - cos_outer)
                scale *= np.clip(cd * s - cos_outer * s, 0.0, 1.0) ** 2
        tmax = np.where(np.isfinite(dist), dist * (1.0 - 1e-4), np.finfo(np.float32).max).astype(np.float32)
        ray = rays_from_numpy(mi, pos.T, np.asarray(w).T)
        ray.maxt = mi.Float(tmax)
        blocked = np.array(ref.mi_scene.ray_test(ray), dtype=bool).reshape(-1)
        e = np.where(blocked, 0.0, scale)
        out += (sh_basis(w) * e[:, None])[:, :, None] * power[None, None, :]
    return out


# --------------------------------------------------------------------------- disk cache

def _cache_key(kind: str, scene, arrays: list[np.ndarray], **params) -> str:
    h = hashlib.sha256()
    h.update(f"{kind}|v{REFERENCE_VERSION}|{sorted(params.items())}".encode())
    h.update(scene.content_hash().encode())
    for a in arrays:
        a = np.ascontiguousarray(a, np.float64)
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:32]


def _cached(key: str, compute, cache_dir: Path | None):
    cache_dir = CACHE_DIR if cache_dir is None else Path(cache_dir)
    path = cache_dir / f"{key}.npy"
    if path.exists():
        return np.load(path), True
    value = compute()
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
    np.save(tmp, value)
    os.replace(tmp, path)
    return value, False


@dataclass
class GroundTruth:
    """Reference SH at many rays per probe, with its own noise estimate.

    sh : (P, 9, 3) mean of two independent halves; halves : (P, 2, 9, 3);
    noise : (P,) relative standard error of `sh` per probe, ||a - b|| / (2 ||sh||);
    rays : rays per probe in all; traced : how many probes were traced now (not cached)."""

    sh: np.ndarray
    halves: np.ndarray
    noise: np.ndarray
    rays: int
    traced: int

    @property
    def rel_noise(self) -> float:
        """Relative standard error of the whole set, in the metric of `sh_rel_err`."""
        return float(np.linalg.norm(self.halves[:, 0] - self.halves[:, 1]) / (2 * np.linalg.norm(self.sh)))


def _probe_seed(kind: str, scene_hash: str, p: np.ndarray, extra: int) -> int:
    h = hashlib.sha256(f"{kind}|{scene_hash}|{extra}".encode() + np.asarray(p, np.float64).tobytes())
    return int.from_bytes(h.digest()[:4], "little")


def ground_truth_sh(scene, positions: np.ndarray, rays_per_probe: int = 1 << 20, max_depth: int = -1,
                    cache_dir: Path | None = None) -> GroundTruth:
    """`incident_radiance_sh` at `rays_per_probe` for every probe, as two independent halves,
    cached on disk one probe at a time (key: scene content hash, the probe's position bytes,
    rays, max_depth, REFERENCE_VERSION), so that new positions trace only what is new.

    positions : (P, 3). Seeds derive from the position: the result does not depend on order."""
    pos = np.asarray(positions, np.float64).reshape(-1, 3)
    h = scene.content_hash()
    halves = np.zeros((len(pos), 2, 9, 3))
    traced = 0
    for i, p in enumerate(pos):
        def compute(p=p):
            return np.stack([incident_radiance_sh(scene, p[None], rays_per_probe // 2,
                                                  seed=_probe_seed("sh", h, p, k), max_depth=max_depth)[0]
                             for k in range(2)])
        key = _cache_key("gt_sh", scene, [p], rays=int(rays_per_probe), max_depth=int(max_depth))
        halves[i], hit = _cached(key, compute, cache_dir)
        traced += not hit
    sh = halves.mean(axis=1)
    num = np.linalg.norm((halves[:, 0] - halves[:, 1]).reshape(len(pos), -1), axis=1)
    den = np.linalg.norm(sh.reshape(len(pos), -1), axis=1)
    noise = num / (2 * np.maximum(den, 1e-300))
    return GroundTruth(sh, halves, noise, int(rays_per_probe), traced)


def ground_truth_irradiance(scene, positions: np.ndarray, normals: np.ndarray, rays: int = 1 << 14,
                            max_depth: int = -1, cache_dir: Path | None = None) -> np.ndarray:
    """`irradiance_reference` (rays per normal) cached one probe at a time like
    `ground_truth_sh`. positions : (P, 3); normals : (K, 3) shared. Returns (P, K, 3)."""
    pos = np.asarray(positions, np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, np.float64).reshape(-1, 3)
    h = scene.content_hash()
    out = np.zeros((len(pos), len(nrm), 3))
    for i, p in enumerate(pos):
        key = _cache_key("gt_irr", scene, [p, nrm], rays=int(rays), max_depth=int(max_depth))
        out[i], _ = _cached(key, lambda p=p: irradiance_reference(
            scene, p[None], nrm, rays, seed=_probe_seed("irr", h, p, 0), max_depth=max_depth)[0], cache_dir)
    return out


def trace_stats() -> dict:
    """Rays traced so far in this process and how many returned non-finite radiance."""
    return dict(_STATS)
