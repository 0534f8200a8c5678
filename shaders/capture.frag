#version 450
// Shade each cube texel from the surface radiance cache; write radiance and radial distance.
#define SURFACE_TRIS_BINDING 0
#define SURFACE_CACHE_BINDING 1
#define SURFACE_ALBEDO_BINDING 3
#define SURFACE_CUT_INDEX_BINDING 5
#define SURFACE_CUTS_BINDING 6
#include "include/surface_cache.glsl"

layout(std430, binding = 2) readonly buffer Triangles { vec4 triangle_data[]; };  // v0, e1, e2 per triangle
layout(std430, binding = 4) readonly buffer Probes { vec4 probe_positions[]; };

uniform float depth_far;       // radial distance mapped to depth 1
uniform mat3 face_matrix[6];   // capture.vert's: (s_c, t_c, ma) = M_f * r
uniform ivec2 tiles;
uniform int resolution;        // face size R in texels

// A back face loses depth ties to a front face: at a box's edge (a block's top and front faces
// meet) or where two surfaces coincide (a block's bottom on the floor) both are at the same
// distance, and float rounding, which changes with the scene's scale and offset, picked the
// black back face in some texels at one scale and the lit front face at another (issue 15).
// 16 steps of the 24-bit depth buffer: ~1e-6 x depth_far, i.e. relative to the scene's size.
// The distance is the texel-centre ray's to the triangle's plane, not the interpolated
// position's: llvmpipe's attribute interpolation over a large atlas erred by ~3e-5 of the
// distance, more than the bias, and coincident faces again came out black or lit by rounding.
const float BACK_FACE_DEPTH_BIAS = 16.0 / 16777216.0;

in vec3 v_position;
in vec2 v_bary;
flat in int v_probe;
flat in int v_triangle;
flat in int v_tile;
layout(location = 0) out vec4 out_radiance_distance;
// albedo (rgb) and the hit's code (a, exact in float below 2^24 triangles): triangle, or
// -2 - triangle for a back face (int bits would be NaNs, which a framebuffer need not keep)
layout(location = 1) out vec4 out_albedo_code;
// the barycentrics (rg): with the distance and the code, what a relight reshades from
layout(location = 2) out vec4 out_bary;
// the cache lookup (`surface_weights`): its three points (xyz, as floats: exact below 2^24
// points) and their weights, kept for a relight that reshades in numpy (renderer/reshade.py)
layout(location = 3) out vec4 out_lookup_index;
layout(location = 4) out vec4 out_lookup_weight;

void main() {
    int tri = v_triangle;
    vec3 probe = probe_positions[v_probe].xyz;
    vec3 v0 = triangle_data[3 * tri].xyz;
    vec3 n = cross(triangle_data[3 * tri + 1].xyz, triangle_data[3 * tri + 2].xyz);
    bool back = dot(n, probe - v0) < 0.0;
    float dist = length(v_position - probe);
    // a sliver triangle seen edge-on can interpolate to non-finite varyings on some rasterisers
    if (isnan(dist) || isinf(dist) || any(isnan(v_bary)) || any(isinf(v_bary))) discard;
    // the texel centre's direction (the tile's face) and its ray's distance to the plane
    vec2 corner = vec2(v_tile % tiles.x, v_tile / tiles.x) * float(resolution);
    vec2 st = 2.0 * (gl_FragCoord.xy - corner) / float(resolution) - 1.0;
    vec3 dir = normalize(transpose(face_matrix[v_tile % 6]) * vec3(st, 1.0));
    float facing = dot(n, dir);
    float exact = dot(n, v0 - probe) / facing;
    // edge-on (the division is ill-conditioned there): the interpolated distance stays
    if (abs(facing) > 1e-3 * length(n) && abs(exact - dist) < 1e-2 * dist) dist = exact;
    vec3 position = probe + dist * dir;
    ivec3 idx;
    vec3 w;
    vec3 albedo = vec3(0.0);
    vec3 radiance = vec3(0.0);   // surface_radiance, its lookup kept
    if (surface_weights(tri, back, v_bary.x, v_bary.y, position, idx, w)) radiance = surface_apply(idx, w, albedo);
    out_radiance_distance = vec4(radiance, dist);
    out_albedo_code = vec4(albedo, float(back ? -2 - tri : tri));
    out_bary = vec4(v_bary, 0.0, 0.0);
    out_lookup_index = vec4(vec3(idx), 0.0);
    out_lookup_weight = vec4(w, 0.0);
    gl_FragDepth = clamp(dist / depth_far + (back ? BACK_FACE_DEPTH_BIAS : 0.0), 0.0, 1.0);
}
