#version 450
// Ray-traced cube capture: one invocation per (probe, face texel) writes the same atlas texel the
// rasterised capture (capture.vert/.frag) writes: rgb = the surface cache's radiance of the first
// surface the texel-centre ray hits, a = its radial distance (-1: a miss, shaded by
// miss_texel below); and the same second image (albedo, hit code). TRACE_IN_SHADER=1 traces
// against the BVH of renderer/bvh.py (a GPU); 0 reads hits traced elsewhere (Embree on the CPU),
// laid out [probe, face, row, column]. SAMPLE_LIST=1 (renderer/capture_aa.py, the sub-texel rays of
// edge texels): invocation i shades sample i of a list (its direction and probe in `texel_directions`,
// its hit traced elsewhere) into `sample_out` (radiance, t; albedo, code) instead of the atlas.
// LOOKUP_OUT=1: each texel's (or sample's) cache lookup, its three points and weights
// (`surface_weights`; zeros for a miss or a black side), goes to `lookups` too: what a relight
// reshades from in numpy (renderer/reshade.py).
#ifndef LOOKUP_OUT
#define LOOKUP_OUT 0
#endif
#define SURFACE_TRIS_BINDING 0
#define SURFACE_CACHE_BINDING 1
#define SURFACE_ALBEDO_BINDING 3
#define SURFACE_CUT_INDEX_BINDING 5
#define SURFACE_CUTS_BINDING 6
#include "include/surface_cache.glsl"
#if TRACE_IN_SHADER
#define BVH_NODES_BINDING 8
#define BVH_TRIS_BINDING 9
#include "include/raycast.glsl"
#else
struct TexelHit { int code; float t; float u; float v; };   // code: triangle, -2 - triangle (back), -1 miss
layout(std430, binding = 8) readonly buffer Hits { TexelHit texel_hits[]; };
#endif

layout(local_size_x = 64) in;

layout(std430, binding = 4) readonly buffer Probes { vec4 probe_positions[]; };
layout(std430, binding = 7) readonly buffer Directions { vec4 texel_directions[]; };   // (6, R, R)
#if LOOKUP_OUT
struct TexelLookup { ivec4 index; vec4 weight; };   // xyz: cache points, weights; w unused
layout(std430, binding = 11) writeonly buffer Lookups { TexelLookup lookups[]; };
#endif
#if SAMPLE_LIST
// per sample: radiance (rgb), t (a; -1 a miss), then albedo (rgb), hit code (a)
layout(std430, binding = 10) writeonly buffer SampleOut { vec4 sample_out[]; };
#else
layout(rgba32f, binding = 0) writeonly uniform image2D atlas_image;
// albedo (rgb) and the hit's code (a), as capture.frag's second output
layout(rgba32f, binding = 1) writeonly uniform image2D aux_image;
#endif

uniform int resolution;
uniform ivec2 tiles;
uniform int probe_count;
uniform int texel_base;        // texels [texel_base, texel_end) in this dispatch (a batch may take several)
uniform int texel_end;
uniform float near_plane;      // rays start here (the rasteriser's near plane)
uniform float depth_far;       // nothing is seen beyond (the rasteriser's far plane)
uniform vec3 environment;      // constant radiance where a texel sees no geometry
#if RASTER_DIRECTIONS
// reshading a rasterised capture's hit records (a relight): the texel's direction as
// capture.frag computes it from gl_FragCoord (the pixel centre), so the atlas is the raster's
uniform mat3 face_matrix[6];
#endif

// The one place a ray capture texel that sees no geometry gets its value (the rasterised
// capture's counterpart is ProbeCapture.clear_to_misses).
vec4 miss_texel(vec3 direction) {
    return vec4(environment, -1.0);
}

// The shading of a hit, its lookup written to lookups[slot] with LOOKUP_OUT.
vec3 shade_hit(int slot, int tri, bool back, float u, float v, vec3 position, out vec3 albedo) {
#if LOOKUP_OUT
    ivec3 idx;
    vec3 w;
    albedo = vec3(0.0);
    bool lit = surface_weights(tri, back, u, v, position, idx, w);
    lookups[slot] = TexelLookup(ivec4(idx, 0), vec4(w, 0.0));
    return lit ? surface_apply(idx, w, albedo) : vec3(0.0);   // surface_radiance, its lookup kept
#else
    return surface_radiance(tri, back, u, v, position, albedo);
#endif
}

void no_hit(int slot) {
#if LOOKUP_OUT
    lookups[slot] = TexelLookup(ivec4(0), vec4(0.0));
#endif
}

#if SAMPLE_LIST
void main() {
    int i = texel_base + int((gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x) * 64u
                             + gl_LocalInvocationID.x);
    if (i >= texel_end) return;
    vec4 entry = texel_directions[i];     // xyz: direction, w: the sample's probe (exact as a float)
    vec3 dir = entry.xyz;
    vec3 origin = probe_positions[int(entry.w)].xyz;
    TexelHit h = texel_hits[i];
    int tri = h.code >= 0 ? h.code : (h.code <= -2 ? -2 - h.code : -1);
    bool back = h.code <= -2;
    if (tri < 0 || !(h.t < depth_far)) {
        sample_out[2 * i] = miss_texel(dir);
        sample_out[2 * i + 1] = vec4(0.0, 0.0, 0.0, -1.0);
        no_hit(i);
        return;
    }
    vec3 albedo;
    vec3 radiance = shade_hit(i, tri, back, h.u, h.v, origin + h.t * dir, albedo);
    sample_out[2 * i] = vec4(radiance, h.t);
    sample_out[2 * i + 1] = vec4(albedo, float(back ? -2 - tri : tri));
}
#else
void main() {
    int per_probe = 6 * resolution * resolution;
    int texel = texel_base + int((gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x) * 64u
                                 + gl_LocalInvocationID.x);
    if (texel >= min(texel_end, probe_count * per_probe)) return;
    int probe = texel / per_probe;
    int rem = texel - probe * per_probe;
    int face = rem / (resolution * resolution);
    int pix = rem - face * resolution * resolution;
    int row = pix / resolution;
    int col = pix - row * resolution;
    int tile = probe * 6 + face;
    ivec2 where = ivec2(tile % tiles.x, tile / tiles.x) * resolution + ivec2(col, row);
#if RASTER_DIRECTIONS
    vec2 corner = vec2(tile % tiles.x, tile / tiles.x) * float(resolution);
    vec2 st = 2.0 * (vec2(where) + 0.5 - corner) / float(resolution) - 1.0;
    vec3 dir = normalize(transpose(face_matrix[face]) * vec3(st, 1.0));
#else
    vec3 dir = texel_directions[rem].xyz;
#endif
    vec3 origin = probe_positions[probe].xyz;
#if TRACE_IN_SHADER
    Hit h = trace_ray(origin, dir, near_plane, depth_far, false);
    int tri = h.triangle;
    bool back = h.back;
    float t = h.t, u = h.u, v = h.v;
#else
    TexelHit h = texel_hits[texel];
    int tri = h.code >= 0 ? h.code : (h.code <= -2 ? -2 - h.code : -1);
    bool back = h.code <= -2;
    float t = h.t, u = h.u, v = h.v;
#endif
    if (tri < 0 || !(t < depth_far)) {
        imageStore(atlas_image, where, miss_texel(dir));
        no_hit(texel);
        return;
    }
    vec3 position = origin + t * dir;
    vec3 albedo;
    imageStore(atlas_image, where, vec4(shade_hit(texel, tri, back, u, v, position, albedo), t));
    imageStore(aux_image, where, vec4(albedo, float(back ? -2 - tri : tri)));
}
#endif
