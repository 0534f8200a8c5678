// Surface radiance cache lookup: the GLSL twin of renderer/lattice.py and
// renderer/transport.py SurfaceCache.lookup (buried points and cut cells included).
// Needs SURFACE_TRIS_BINDING, SURFACE_CACHE_BINDING, SURFACE_ALBEDO_BINDING, SURFACE_CUT_INDEX_BINDING,
// SURFACE_CUTS_BINDING.

// per triangle: x = first cache vertex of the front side, y = of the back side (-1: black), z = level
layout(std430, binding = SURFACE_TRIS_BINDING) readonly buffer SurfaceTris { ivec4 surface_tris[]; };
layout(std430, binding = SURFACE_CACHE_BINDING) readonly buffer SurfaceCache { vec4 surface_cache[]; };
// per cache point: albedo (rgb), interpolated like the radiance (the punctual lights' texel direct term)
layout(std430, binding = SURFACE_ALBEDO_BINDING) readonly buffer SurfaceAlbedo { vec4 surface_albedo[]; };
// per triangle: x = first cut row of the front side's cells, y = of the back side's (-1: no cut)
layout(std430, binding = SURFACE_CUT_INDEX_BINDING) readonly buffer SurfaceCutIndex { ivec2 surface_cut_index[]; };
// per cell of a cut side, per cell edge and direction e (6): the plane (n, d) of the surface that
// cuts it (n = 0: none) and in mask[e] bit v set when the cell's vertex v lies on its + side,
// bit 3 + v when it lies within CUT_NEAR spacings of the plane (then on both sides)
struct SurfaceCut { vec4 plane[6]; ivec4 mask_lo; ivec4 mask_hi; };
layout(std430, binding = SURFACE_CUTS_BINDING) readonly buffer SurfaceCuts { SurfaceCut surface_cuts[]; };

// renderer/lattice.py LATTICE_SHRINK: the cache points sit at the lattice barycentrics shrunk
// towards the centroid by this fraction; a lookup maps the hit back first (lattice_uv)
const float LATTICE_SHRINK = 0.005;

int lattice_index(int k, int i, int j) { return j * (k + 1) - (j * (j - 1)) / 2 + i; }

// The lookup of triangle `tri` at barycentrics (u, v) on the given side: the three cache points
// `idx` (absolute) and their weights `w` (buried points left out, a cut cell's far side too);
// false for a black side (no points, or none on the hit's side of a cut: w = 0). `position`
// (local frame) picks the side of a wall that cuts the lattice cell. A relight reshades from
// these (renderer/reshade.py: the same weights on the CPU).
bool surface_weights(int tri, bool back, float u, float v, vec3 position, out ivec3 idx, out vec3 w) {
    idx = ivec3(0);
    w = vec3(0.0);
    ivec4 info = surface_tris[tri];
    int base = back ? info.y : info.x;
    if (base < 0) return false;
    int k = info.z;
    if (k == 0) {
        idx = ivec3(base);
        w = vec3(1.0, 0.0, 0.0);
        return true;
    }
    float kf = float(k);
    float s = clamp((u - 1.0 / 3.0) / (1.0 - LATTICE_SHRINK) + 1.0 / 3.0, 0.0, 1.0) * kf;
    float t = clamp((v - 1.0 / 3.0) / (1.0 - LATTICE_SHRINK) + 1.0 / 3.0, 0.0, 1.0) * kf;
    int j = clamp(int(floor(t)), 0, k - 1);
    int i = clamp(int(floor(s)), 0, max(k - 1 - j, 0));
    float fs = s - float(i);
    float ft = t - float(j);
    bool upper = fs + ft > 1.0 && i + j <= k - 2;
    if (upper) {
        idx = ivec3(lattice_index(k, i + 1, j + 1), lattice_index(k, i, j + 1), lattice_index(k, i + 1, j));
        w = vec3(fs + ft - 1.0, 1.0 - fs, 1.0 - ft);
    } else {
        idx = ivec3(lattice_index(k, i, j), lattice_index(k, i + 1, j), lattice_index(k, i, j + 1));
        w = vec3(1.0 - fs - ft, fs, ft);
    }
    w = max(w, vec3(0.0));
    w /= max(w.x + w.y + w.z, 1e-30);
    int cut_row = back ? surface_cut_index[tri].y : surface_cut_index[tri].x;
    if (cut_row >= 0) {
        SurfaceCut cut = surface_cuts[cut_row + 2 * lattice_index(k - 1, i, j) + (upper ? 1 : 0)];
        vec3 keep = vec3(1.0);
        vec3 front = vec3(1.0);   // only the cuts the hit lies in front of
        vec3 loose = vec3(1.0);   // bits 3..5: the vertex lies within CUT_NEAR spacings of the plane
        for (int e = 0; e < 6; ++e) {
            vec4 plane = cut.plane[e];
            if (abs(plane.x) + abs(plane.y) + abs(plane.z) <= 0.0) continue;
            int hit_side = dot(plane.xyz, position) + plane.w > 0.0 ? 1 : 0;
            int m = e < 4 ? cut.mask_lo[e] : cut.mask_hi[e - 4];
            vec3 same = vec3(equal(ivec3(m & 1, (m >> 1) & 1, (m >> 2) & 1), ivec3(hit_side)));
            keep *= same;
            if (hit_side == 1) front *= same;
            loose *= max(same, vec3(ivec3((m >> 3) & 1, (m >> 4) & 1, (m >> 5) & 1)));
        }
        // no vertex on the hit's side of every cut: the cuts the hit is in front of, then a vertex
        // near a plane counts on both of its sides (renderer/transport.py SurfaceCache._apply_cuts)
        if (dot(w, keep) <= 0.0) keep = front;
        if (dot(w, keep) <= 0.0) keep = loose;
        vec3 kept = w * keep;
        float kept_total = kept.x + kept.y + kept.z;
        // still none (a sliver of a cell in a room's corner): black
        if (kept_total <= 0.0) {
            idx = ivec3(0);
            w = vec3(0.0);
            return false;
        }
        w = kept / kept_total;
    }
    idx += ivec3(base);
    // alpha 0 marks a buried (invalid) point: leave it out and renormalise, unless all are
    vec3 wv = w * vec3(surface_cache[idx.x].a, surface_cache[idx.y].a, surface_cache[idx.z].a);
    float total = wv.x + wv.y + wv.z;
    if (total > 0.0) w = wv / total;
    return true;
}

// A lookup's radiance, and (albedo) its albedo with the same weights.
vec3 surface_apply(ivec3 idx, vec3 w, out vec3 albedo) {
    albedo = w.x * surface_albedo[idx.x].rgb + w.y * surface_albedo[idx.y].rgb + w.z * surface_albedo[idx.z].rgb;
    return w.x * surface_cache[idx.x].rgb + w.y * surface_cache[idx.y].rgb + w.z * surface_cache[idx.z].rgb;
}

// Radiance leaving triangle `tri` at barycentrics (u, v) on the given side, and (albedo) the
// albedo there with the same weights (`surface_weights`).
vec3 surface_radiance(int tri, bool back, float u, float v, vec3 position, out vec3 albedo) {
    ivec3 idx;
    vec3 w;
    albedo = vec3(0.0);
    if (!surface_weights(tri, back, u, v, position, idx, w)) return vec3(0.0);
    return surface_apply(idx, w, albedo);
}
