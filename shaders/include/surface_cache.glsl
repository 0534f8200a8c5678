// Surface radiance cache lookup: the GLSL twin of renderer/lattice.py.
// Needs SURFACE_TRIS_BINDING and SURFACE_CACHE_BINDING.

// per triangle: x = first cache vertex of the front side, y = of the back side (-1: black), z = level
layout(std430, binding = SURFACE_TRIS_BINDING) readonly buffer SurfaceTris { ivec4 surface_tris[]; };
layout(std430, binding = SURFACE_CACHE_BINDING) readonly buffer SurfaceCache { vec4 surface_cache[]; };

int lattice_index(int k, int i, int j) { return j * (k + 1) - (j * (j - 1)) / 2 + i; }

// Radiance leaving triangle `tri` at barycentrics (u, v) on the given side.
vec3 surface_radiance(int tri, bool back, float u, float v) {
    ivec4 info = surface_tris[tri];
    int base = back ? info.y : info.x;
    if (base < 0) return vec3(0.0);
    int k = info.z;
    if (k == 0) return surface_cache[base].rgb;
    float kf = float(k);
    float s = clamp(u, 0.0, 1.0) * kf;
    float t = clamp(v, 0.0, 1.0) * kf;
    int j = clamp(int(floor(t)), 0, k - 1);
    int i = clamp(int(floor(s)), 0, max(k - 1 - j, 0));
    float fs = s - float(i);
    float ft = t - float(j);
    ivec3 idx;
    vec3 w;
    if (fs + ft > 1.0 && i + j <= k - 2) {
        idx = ivec3(lattice_index(k, i + 1, j + 1), lattice_index(k, i, j + 1), lattice_index(k, i + 1, j));
        w = vec3(fs + ft - 1.0, 1.0 - fs, 1.0 - ft);
    } else {
        idx = ivec3(lattice_index(k, i, j), lattice_index(k, i + 1, j), lattice_index(k, i, j + 1));
        w = vec3(1.0 - fs - ft, fs, ft);
    }
    w = max(w, vec3(0.0));
    w /= max(w.x + w.y + w.z, 1e-30);
    vec4 a = surface_cache[base + idx.x];
    vec4 b = surface_cache[base + idx.y];
    vec4 c = surface_cache[base + idx.z];
    // alpha 0 marks a buried (invalid) point: leave it out and renormalise, unless all are
    vec3 wv = w * vec3(a.a, b.a, c.a);
    float total = wv.x + wv.y + wv.z;
    if (total > 0.0) w = wv / total;
    return w.x * a.rgb + w.y * b.rgb + w.z * c.rgb;
}
