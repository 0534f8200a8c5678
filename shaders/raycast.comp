#version 450
// Batch ray queries: rays in, hits out. ANY_HIT=1 for shadow rays.
#define BVH_NODES_BINDING 0
#define BVH_TRIS_BINDING 1
#include "include/raycast.glsl"

layout(local_size_x = 64) in;

struct Ray { vec4 origin_tmin; vec4 dir_tmax; };
layout(std430, binding = 2) readonly buffer Rays { Ray rays[]; };
// hit: (triangle index, or -1; bit 31 set... no: back face as -2 - index), t, u, v
layout(std430, binding = 3) writeonly buffer Hits { vec4 hits[]; };

uniform uint ray_count;

void main() {
    uint i = gl_GlobalInvocationID.x;
    if (i >= ray_count) return;
    Ray r = rays[i];
    Hit h = trace_ray(r.origin_tmin.xyz, r.dir_tmax.xyz, r.origin_tmin.w, r.dir_tmax.w, ANY_HIT != 0);
    float code = h.triangle < 0 ? -1.0 : (h.back ? float(-2 - h.triangle) : float(h.triangle));
    hits[i] = vec4(code, h.t, h.u, h.v);
}
