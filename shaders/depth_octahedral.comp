#version 450
// Cube distances (atlas alpha) -> octahedral mean and mean-squared radial distance per probe
// (interior texels only; renderer/project.py adds the one-texel border). Each octahedral
// texel averages SUB x SUB directions spread over its footprint: the surfaces they hit, or the
// miss distance where none hits.
#include "include/octahedral.glsl"
layout(local_size_x = 8, local_size_y = 8) in;

layout(binding = 0) uniform sampler2D atlas;
layout(std430, binding = 1) writeonly buffer Moments { vec2 moments[]; };   // (P, D, D)

uniform int resolution;
uniform ivec2 tiles;
uniform int depth_size;        // D, interior texels per side
uniform int probe_offset;
uniform float miss_distance;
const int SUB = 4;

// OpenGL cube-map face selection -> (face, s, t) in [-1, 1]
void cube_lookup(vec3 d, out int face, out vec2 st) {
    vec3 a = abs(d);
    if (a.x >= a.y && a.x >= a.z) {
        face = d.x > 0.0 ? 0 : 1;
        st = d.x > 0.0 ? vec2(-d.z, -d.y) / a.x : vec2(d.z, -d.y) / a.x;
    } else if (a.y >= a.z) {
        face = d.y > 0.0 ? 2 : 3;
        st = d.y > 0.0 ? vec2(d.x, d.z) / a.y : vec2(d.x, -d.z) / a.y;
    } else {
        face = d.z > 0.0 ? 4 : 5;
        st = d.z > 0.0 ? vec2(d.x, -d.y) / a.z : vec2(-d.x, -d.y) / a.z;
    }
}

void main() {
    ivec2 texel = ivec2(gl_GlobalInvocationID.xy);
    int probe = int(gl_GlobalInvocationID.z);
    if (texel.x >= depth_size || texel.y >= depth_size) return;
    float sum = 0.0;
    float sum2 = 0.0;
    float hits = 0.0;
    for (int sy = 0; sy < SUB; ++sy) {
        for (int sx = 0; sx < SUB; ++sx) {
            vec2 p = (vec2(texel) + (vec2(sx, sy) + 0.5) / float(SUB)) / float(depth_size) * 2.0 - 1.0;
            vec3 d = octahedral_decode(p);
            int face;
            vec2 st;
            cube_lookup(d, face, st);
            ivec2 ij = clamp(ivec2((st * 0.5 + 0.5) * float(resolution)), ivec2(0), ivec2(resolution - 1));
            int tile = probe * 6 + face;
            ivec2 origin = ivec2(tile % tiles.x, tile / tiles.x) * resolution;
            float dist = texelFetch(atlas, origin + ij, 0).a;
            if (dist >= 0.0) {
                sum += dist;
                sum2 += dist * dist;
                hits += 1.0;
            }
        }
    }
    // moments of the surfaces the texel sees; misses count only where it sees none (a texel on a
    // silhouette against the sky would otherwise average 0.6 m with 60 m and let light through)
    vec2 m = hits > 0.0 ? vec2(sum / hits, sum2 / hits) : vec2(miss_distance, miss_distance * miss_distance);
    moments[((probe_offset + probe) * depth_size + texel.y) * depth_size + texel.x] = m;
}
