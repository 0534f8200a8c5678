#version 450
// Radiance cube (atlas tiles) -> L2 SH per probe, plus SH of radial distance and its square.
// One workgroup per probe; each thread sums a strided share of the 6 R^2 texels with
// precomputed weights Y_lm * texel solid angle (float64 on the CPU), then a shared-memory
// pairwise reduction.
layout(local_size_x = 64) in;

layout(binding = 0) uniform sampler2D atlas;                     // rgb radiance, a = distance
layout(std430, binding = 1) readonly buffer Weights { float weights[]; };  // (6, R, R, 9)
layout(std430, binding = 2) writeonly buffer Result { vec4 result[]; };    // (P, 9, 2): rgb+d, d^2

uniform int resolution;
uniform ivec2 tiles;
uniform int probe_offset;      // output index of this batch's first probe
uniform float miss_distance;   // distance used where the texel saw nothing

shared vec4 acc_rgbd[64][9];
shared float acc_d2[64][9];

void main() {
    int probe = int(gl_WorkGroupID.x);
    int lid = int(gl_LocalInvocationID.x);
    vec4 rgbd[9];
    float d2[9];
    for (int k = 0; k < 9; ++k) { rgbd[k] = vec4(0.0); d2[k] = 0.0; }
    int per_face = resolution * resolution;
    int total = 6 * per_face;
    for (int texel = lid; texel < total; texel += 64) {
        int face = texel / per_face;
        int rem = texel - face * per_face;
        int row = rem / resolution;
        int col = rem - row * resolution;
        int tile = probe * 6 + face;
        ivec2 origin = ivec2(tile % tiles.x, tile / tiles.x) * resolution;
        vec4 value = texelFetch(atlas, origin + ivec2(col, row), 0);
        float d = value.a < 0.0 ? miss_distance : value.a;
        for (int k = 0; k < 9; ++k) {
            float w = weights[texel * 9 + k];
            rgbd[k] += w * vec4(value.rgb, d);
            d2[k] += w * d * d;
        }
    }
    for (int k = 0; k < 9; ++k) { acc_rgbd[lid][k] = rgbd[k]; acc_d2[lid][k] = d2[k]; }
    barrier();
    for (int stride = 32; stride > 0; stride >>= 1) {
        if (lid < stride) {
            for (int k = 0; k < 9; ++k) {
                acc_rgbd[lid][k] += acc_rgbd[lid + stride][k];
                acc_d2[lid][k] += acc_d2[lid + stride][k];
            }
        }
        barrier();
    }
    if (lid == 0) {
        int out_probe = probe_offset + probe;
        for (int k = 0; k < 9; ++k) {
            result[(out_probe * 9 + k) * 2] = acc_rgbd[0][k];
            result[(out_probe * 9 + k) * 2 + 1] = vec4(acc_d2[0][k], 0.0, 0.0, 0.0);
        }
    }
}
