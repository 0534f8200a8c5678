"""GPU pieces against their numpy references, on fresh random inputs."""

import numpy as np
import pytest

from renderer.bvh import build_bvh
from renderer.capture import CubeAtlas, CubeProjector
from renderer.gpu import ShaderError, preprocess
from renderer.lattice import lattice_barycentrics, lattice_index, lattice_size, lattice_weights
from renderer.raycast import RayCaster
from renderer.scene_types import Material
from renderer.settings import BakeSettings
from renderer.sh import cube_directions, project_cube_numpy


def test_gpu_projection_equals_numpy_on_random_cubes(gpu, rng):
    for res in (8, 16, 32):
        batch = 7
        atlas = CubeAtlas(gpu, batch, res)
        projector = CubeProjector(gpu, atlas, 8)
        cubes = rng.uniform(0.0, 3.0, (batch, 6, res, res, 4)).astype(np.float32)
        atlas.write_cubes(cubes)
        sh, dist_sh, _ = projector.project(batch, miss_distance=10.0)
        ref = project_cube_numpy(cubes[..., :3].astype(np.float64))
        err = np.linalg.norm(sh - ref) / np.linalg.norm(ref)
        assert err <= 1e-5, (res, err)
        ref_d = project_cube_numpy(cubes[..., 3:4].astype(np.float64))[..., 0]
        np.testing.assert_allclose(dist_sh[..., 0], ref_d, rtol=1e-4, atol=1e-5)
        gpu.free(atlas.fbo, atlas.color, atlas.depth, projector.weights, projector.sh_out, projector.depth_out)


def test_gpu_projection_of_linear_radiance_gives_exact_band1(gpu):
    res = 32
    atlas = CubeAtlas(gpu, 1, res)
    projector = CubeProjector(gpu, atlas, 8)
    a = np.array([0.4, -0.25, 0.9])
    cubes = np.zeros((1, 6, res, res, 4), np.float32)
    cubes[0, ..., 0] = cube_directions(res) @ a + 1.0
    atlas.write_cubes(cubes)
    sh, _, _ = projector.project(1, miss_distance=1.0)
    c1 = np.sqrt(3 / (4 * np.pi))
    np.testing.assert_allclose(sh[0, 1:4, 0], np.array([a[1], a[2], a[0]]) * c1 * 4 * np.pi / 3, rtol=2e-5)
    assert sh[0, 0, 0] == pytest.approx(2 * np.sqrt(np.pi), rel=1e-5)
    assert np.abs(sh[0, 4:, 0]).max() < 1e-4


def test_octahedral_depth_of_sphere_is_its_radius(gpu):
    res, depth = 16, 8
    atlas = CubeAtlas(gpu, 2, res)
    projector = CubeProjector(gpu, atlas, depth)
    cubes = np.zeros((2, 6, res, res, 4), np.float32)
    cubes[0, ..., 3] = 2.5
    cubes[1, ..., 3] = -1.0          # saw nothing: the miss distance
    atlas.write_cubes(cubes)
    _, _, moments = projector.project(2, miss_distance=40.0)
    np.testing.assert_allclose(moments[0, ..., 0], 2.5, rtol=1e-6)
    np.testing.assert_allclose(moments[0, ..., 1], 6.25, rtol=1e-6)
    np.testing.assert_allclose(moments[1, ..., 0], 40.0, rtol=1e-6)


def _brute_closest_hits(tris, origins, dirs):
    best_t = np.full(len(origins), np.inf)
    best = np.full(len(origins), -1)
    for j, (v0, v1, v2) in enumerate(tris):
        e1, e2 = v1 - v0, v2 - v0
        p = np.cross(dirs, e2)
        det = p @ e1
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = origins - v0
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = np.einsum("ij,ij->i", dirs, q) * inv
        t = (q @ e2) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6) & (t < best_t)
        best_t[hit] = t[hit]
        best[hit] = j
    return best, best_t


def test_ray_queries_match_brute_force(gpu, rng):
    tris = rng.uniform(-1, 1, (300, 3, 3))
    tris = tris[:, 0:1] + 0.3 * (tris - tris[:, 0:1])
    caster = RayCaster(gpu, tris)
    origins = rng.uniform(-1.2, 1.2, (4000, 3))
    dirs = rng.normal(size=(4000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = caster.trace(origins, dirs, t_min=1e-6)
    ref, ref_t = _brute_closest_hits(tris, origins, dirs)
    agree = (hits.triangle == ref).mean()
    assert agree > 0.999, agree
    both = (hits.triangle == ref) & (ref >= 0)
    np.testing.assert_allclose(hits.t[both], ref_t[both], rtol=1e-4, atol=1e-5)
    # back faces by winding
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    expect_back = np.einsum("ij,ij->i", dirs[both], n[ref[both]]) > 0
    assert (hits.back[both] == expect_back).all()
    # any-hit agrees on hit / miss
    shadow = caster.trace(origins, dirs, t_min=1e-6, any_hit=True)
    assert (shadow.hit == (ref >= 0)).mean() > 0.999


def test_bvh_bounds_contain_their_triangles(rng):
    tris = rng.normal(size=(1000, 3, 3))
    bvh = build_bvh(tris)
    first_leaf = bvh.leaf_count - 1
    for leaf in range(bvh.leaf_count):
        slots = bvh.leaf_triangles[leaf * 4:(leaf + 1) * 4]
        real = slots[slots[:, 0, 3] >= 0]
        if not len(real):
            continue
        pts = np.concatenate([real[:, 0, :3], real[:, 0, :3] + real[:, 1, :3], real[:, 0, :3] + real[:, 2, :3]])
        lo, hi = bvh.node_bounds[first_leaf + leaf, 0, :3], bvh.node_bounds[first_leaf + leaf, 1, :3]
        assert (pts >= lo - 1e-5).all() and (pts <= hi + 1e-5).all()


def test_lattice_interpolation_is_exact_for_linear_functions(rng):
    for level in (0, 1, 2, 5):
        bary = lattice_barycentrics(level)
        assert len(bary) == lattice_size(np.array([level]))[0]
        # local index order matches lattice_index
        for n, (u, v) in enumerate(bary):
            if level:
                assert lattice_index(level, round(u * level), round(v * level)) == n
        values = 2.0 + 3.0 * bary[:, 0] - 1.5 * bary[:, 1]
        u = rng.uniform(0, 1, 500)
        v = rng.uniform(0, 1, 500) * (1 - u)
        idx, w = lattice_weights(np.full(500, level), u, v)
        got = (values[idx] * w).sum(axis=1)
        expect = 2.0 + 3.0 * u - 1.5 * v if level else np.full(500, values[0])
        np.testing.assert_allclose(got, expect, atol=1e-12)


def test_shader_includes_expand_and_errors_name_the_file():
    source, files = preprocess("capture.frag")
    assert "surface_radiance" in source and files[:2] == ["capture.frag", "include/surface_cache.glsl"]
    assert source.startswith("#version 450")
    with pytest.raises(ShaderError, match="not found"):
        preprocess("no_such_shader.comp")


def test_a_define_the_shader_never_uses_is_an_error(gpu, tmp_path, monkeypatch):
    """A misspelt #define would be ignored by GLSL (the #ifdef default wins silently): the
    preprocessor refuses a define no code of the expanded files names (comments do not count);
    a render program's defines count as used when either stage names them."""
    import renderer.gpu as gpu_module
    source, _ = preprocess("raycast.comp", {"ANY_HIT": 1})   # the real name: accepted
    assert "#define ANY_HIT 1" in source
    with pytest.raises(ShaderError, match=r"ANY_HTI .*misspelt"):
        preprocess("raycast.comp", {"ANY_HTI": 1})
    with pytest.raises(ShaderError, match="ANY_HTI"):
        gpu.compute("raycast.comp", ANY_HTI=1)
    with pytest.raises(ShaderError, match="COLOUR_BY_STATE"):
        gpu.program("preview_probes.vert", "preview_probes.frag", COLOUR_BY_STATE=1)
    gpu.program("preview_probes.vert", "preview_probes.frag", COLOR_BY_STATE=1)   # used by one stage
    (tmp_path / "include").mkdir()
    (tmp_path / "include" / "lib.glsl").write_text("#ifndef WIDTH\n#define WIDTH 1\n#endif\n")
    (tmp_path / "a.comp").write_text('#version 450\n// HEIGHT is mentioned in a comment only\n'
                                     '#include "include/lib.glsl"\nlayout(local_size_x = WIDTH) in;\nvoid main() {}\n')
    monkeypatch.setattr(gpu_module, "SHADER_ROOT", tmp_path)
    assert "#define WIDTH 4" in preprocess("a.comp", {"WIDTH": 4})[0]   # named in an included file
    with pytest.raises(ShaderError, match="HEIGHT"):
        preprocess("a.comp", {"WIDTH": 4, "HEIGHT": 2})


def test_compile_error_names_file_and_line(gpu, tmp_path, monkeypatch):
    import renderer.gpu as gpu_module
    (tmp_path / "include").mkdir()
    (tmp_path / "include" / "bad.glsl").write_text("float f() {\n  return undefined_thing;\n}\n")
    (tmp_path / "broken.comp").write_text('#version 450\nlayout(local_size_x = 1) in;\n'
                                          '#include "include/bad.glsl"\nvoid main() { f(); }\n')
    monkeypatch.setattr(gpu_module, "SHADER_ROOT", tmp_path)
    with pytest.raises(ShaderError, match=r"include/bad\.glsl:2"):
        gpu.compute("broken.comp")
    (tmp_path / "loop.glsl").write_text('#include "loop.glsl"\n')
    with pytest.raises(ShaderError, match="circular"):
        preprocess("loop.glsl")


def test_embree_and_gl_ray_queries_agree(gpu, rng):
    pytest.importorskip("embreex")
    from renderer.raycast import EmbreeRayCaster
    tris = rng.uniform(-1, 1, (300, 3, 3))
    tris = tris[:, 0:1] + 0.3 * (tris - tris[:, 0:1])
    gl, cpu = RayCaster(gpu, tris), EmbreeRayCaster(tris)
    origins = rng.uniform(-1.2, 1.2, (4000, 3))
    dirs = rng.normal(size=(4000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    a, b = gl.trace(origins, dirs, t_min=1e-3), cpu.trace(origins, dirs, t_min=1e-3)
    same = a.triangle == b.triangle
    assert same.mean() > 0.999
    both = same & a.hit
    np.testing.assert_allclose(a.t[both], b.t[both], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(a.u[both], b.u[both], atol=1e-4)
    assert (a.back[both] == b.back[both]).all()
    ref, _ = _brute_closest_hits(tris, origins + dirs * 1e-3, dirs)
    assert (b.triangle == ref).mean() > 0.999
    # bounded and any-hit queries
    a, b = gl.trace(origins, dirs, 1e-3, 0.5, any_hit=True), cpu.trace(origins, dirs, 1e-3, 0.5, any_hit=True)
    assert (a.hit == b.hit).mean() > 0.999


@pytest.mark.parametrize("scale,offset", [(1.0, 0.0), (1e-3, 0.0), (1e3, 0.0), (7.3, 0.0), (1.0, 1e4), (1e3, 1e5)])
def test_coincident_faces_facing_apart_the_front_face_wins(gpu, rng, scale, offset):
    """A panel of two single-sided faces back to back (scenes.back_to_back_panel, turned so its
    plane is not axis-aligned): both ray casters report the face that faces the ray, from either
    side, at any scale and offset (issue 15: Embree reported the back face for 96% of the rays
    and which ones depended on rounding), and with ties="back" (inside tests) the other one; a
    back face with no twin is still reported."""
    from renderer.raycast import EmbreeRayCaster
    from tests import scenes

    plus, minus = scenes.back_to_back_panel(x=0.0, y=(-0.6, 0.7), z=(-0.45, 0.5))
    lone = scenes.quad_triangles(np.array([[0.5, -0.5, 1.0], [0.5, 0.5, 1.0], [-0.5, 0.5, 1.0],
                                           [-0.5, -0.5, 1.0]]))   # faces +Z, nothing behind it
    c, s = np.cos(0.37), np.sin(0.37)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    tris = np.concatenate([plus, minus, lone]) @ rot.T * scale
    n = 1000
    target = np.stack([np.zeros(n), rng.uniform(-0.5, 0.6, n), rng.uniform(-0.35, 0.4, n)], axis=1)
    side = np.where(np.arange(n) < n // 2, -1.0, 1.0)          # rays from -X, then from +X
    start = target + side[:, None] * rng.uniform([0.2, -0.3, -0.3], [0.8, 0.3, 0.3], (n, 3)) * [1, 0.2, 0.2]
    start, target = start @ rot.T * scale, target @ rot.T * scale
    d = (target - start) / np.linalg.norm(target - start, axis=1, keepdims=True)
    # far from the origin the bake traces in its local frame (world - the scene's centre, in float64)
    local = (tris + offset).reshape(-1, 3).mean(axis=0) - offset
    casters = [RayCaster(gpu, tris - local)]
    try:
        casters.append(EmbreeRayCaster(tris - local))
    except ImportError:   # embreex is optional: the GL caster alone
        pass
    for caster in casters:
        hits = caster.trace(start - local, d)
        assert hits.hit.all()
        facing = np.where(side < 0, 2, 0)                   # -X rays see the -X face (triangles 2, 3)
        assert ((hits.triangle == facing) | (hits.triangle == facing + 1)).all(), type(caster).__name__
        assert not hits.back.any()
        np.testing.assert_allclose(hits.t, np.linalg.norm(target - start, axis=1), rtol=1e-4)
        inside = caster.trace(start - local, d, ties="back")
        assert ((inside.triangle == 2 - facing) | (inside.triangle == 3 - facing)).all(), type(caster).__name__
        assert inside.back.all()
        np.testing.assert_allclose(inside.t, hits.t, rtol=1e-4)
        # the lone quad seen from behind is a back face
        back = caster.trace(np.array([[0.3, 0.0, 0.6]]) @ rot.T * scale - local, np.array([[0.0, 0.0, 1.0]]) @ rot.T)
        assert back.triangle[0] in (4, 5) and back.back[0], type(caster).__name__


def test_rasterised_capture_back_faces_lose_ties_in_a_large_atlas(gpu, rng):
    """The back-to-back panel rasterised into a 128-probe atlas: every texel that sees the panel
    shows the face that faces the probe (its cache value), none the other's black back face. The
    interpolated distance erred by ~3e-5 of itself over a large atlas on llvmpipe, more than the
    back faces' depth bias; the texel ray's distance to the triangle's plane does not."""
    from renderer.capture import ProbeCapture
    from renderer.transport import build_surface_cache
    from tests import scenes

    plus, minus = scenes.back_to_back_panel(x=0.0, y=(-0.6, 0.7), z=(-0.45, 0.5))
    c, s = np.cos(0.37), np.sin(0.37)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    scene = scenes.make_scene([(np.concatenate([plus, minus]) @ rot.T, Material("white"))])
    cache = build_surface_cache(scene, scene.triangles, BakeSettings.from_preset("draft"), diagonal=1.6)
    res, batch = 16, 128
    capture = ProbeCapture(gpu, scene.triangles, cache, res, batch, 8, 8.0, np.zeros(3))
    capture.set_cache_radiance(np.ones((cache.size, 3)))     # front faces 1; the single-sided backs 0
    side = np.where(np.arange(batch) % 2 == 0, -1.0, 1.0)
    probes = np.stack([side * rng.uniform(0.2, 0.6, batch), rng.uniform(-0.3, 0.3, batch),
                       rng.uniform(-0.3, 0.3, batch)], axis=1) @ rot.T
    capture.render(probes)
    cubes = capture.atlas.read_cubes(batch)
    seen = cubes[..., 3] > 0
    assert seen.sum() > 1000
    assert (cubes[..., 0][seen] > 0.5).all(), int((cubes[..., 0][seen] <= 0.5).sum())


def test_context_owner_releases_every_resource_kind(new_gpu_context):
    import moderngl

    with new_gpu_context() as gpu:
        buf = gpu.buffer(np.zeros(16, np.float32))
        tex = gpu.track(gpu.ctx.texture((4, 4), 4, dtype="f4"))
        depth = gpu.track(gpu.ctx.depth_texture((4, 4)))
        fbo = gpu.track(gpu.ctx.framebuffer([tex], depth))
        prog = gpu.compute("project_sh.comp")
        assert gpu.compute("project_sh.comp") is prog          # cached by (name, defines)
        assert gpu.compute("raycast.comp", ANY_HIT=1) is not gpu.compute("raycast.comp", ANY_HIT=0)
        gpu.free(buf)
        assert buf not in gpu._resources and fbo in gpu._resources
        assert gpu.ctx.error == "GL_NO_ERROR"
    assert gpu._resources == [] and gpu._programs == {}
    assert isinstance(tex, moderngl.Texture)
    with pytest.raises(RuntimeError, match="could not create"):
        new_gpu_context(backend="no-such-backend")


def test_capture_texels_show_the_surface_a_ray_finds(gpu, rng):
    """Rasterised cube texels against ray casting: each texel must show the cache value of the
    triangle (and side) that a ray from the probe through the texel centre hits first."""
    from renderer.capture import ProbeCapture
    from renderer.sh import cube_directions
    from renderer.transport import build_surface_cache
    from tests import scenes

    scene = scenes.cornell_room()
    tris = scene.triangles - np.array([0.0, 1.0, 0.0])
    s = BakeSettings.from_preset("draft")
    cache = build_surface_cache(scene, tris, s, diagonal=3.5)
    code = rng.uniform(1.0, 2.0, (len(tris), 2))           # one value per (triangle, side)
    side = ((cache.normal * scene.face_normals[cache.triangle]).sum(axis=1) < 0).astype(int)
    values = code[cache.triangle, side]
    res = 16
    capture = ProbeCapture(gpu, tris, cache, res, 4, 8, 20.0, np.zeros(3))
    capture.set_cache_radiance(np.repeat(values[:, None], 3, axis=1))
    probes = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, -0.5], [-0.8, -0.7, 0.8], [0.2, -0.9, 0.7]])
    capture.render(probes)
    cubes = capture.atlas.read_cubes(len(probes))
    dirs = cube_directions(res).reshape(-1, 3)
    caster = RayCaster(gpu, tris)
    agree = []
    for p, cube in zip(probes, cubes, strict=True):
        hits = caster.trace(np.repeat(p[None], len(dirs), axis=0), dirs, t_min=1e-6)
        expect = np.where(hits.hit, code[hits.triangle, hits.back.astype(int)], 0.0)
        got = cube[..., 0].reshape(-1)
        same = np.abs(got - expect) < 1e-5
        # texel centres whose ray lands near a triangle edge may fall on either neighbour
        interior = hits.hit & (np.minimum(np.minimum(hits.u, hits.v), 1 - hits.u - hits.v) > 0.02)
        agree.append(same[interior | ~hits.hit])
        both = same & hits.hit      # distances where both saw the same surface (edges may differ)
        np.testing.assert_allclose(cube[..., 3].reshape(-1)[both], hits.t[both], rtol=1e-3, atol=1e-4)
    agree = np.concatenate(agree)
    assert agree.mean() > 0.995, agree.mean()
