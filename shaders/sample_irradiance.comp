#version 450
// Irradiance at points through include/probe_sampling.glsl (renderer/sampling.py).
// MODE 0: sample_irradiance_blended over the point's 3 candidate volumes -> rgb;
// MODE 1: sample_volume_irradiance of candidate .x -> rgb, weight_sum in w;
// MODE 3: sample_volume_irradiance of candidate .x -> confidence in x;
// MODE 2: volume_weight of candidate .x -> x.
layout(local_size_x = 64) in;
#include "include/probe_sampling.glsl"

layout(std430, binding = 0) readonly buffer Inputs { vec4 inputs[]; };          // 3 per point: p, n, v
layout(std430, binding = 1) readonly buffer Candidates { ivec4 candidates[]; };  // xyz volumes (-1 none)
layout(std430, binding = 2) writeonly buffer Result { vec4 result[]; };

uniform int point_count;

void main() {
    int i = int(gl_GlobalInvocationID.x);
    if (i >= point_count) return;
    vec3 p = inputs[3 * i].xyz;
    vec3 n = inputs[3 * i + 1].xyz;
    vec3 v = inputs[3 * i + 2].xyz;
    ivec3 c = candidates[i].xyz;
#if MODE == 0
    result[i] = vec4(sample_irradiance_blended(p, n, v, c), 0.0);
#elif MODE == 1
    float ws, conf;
    vec3 e = sample_volume_irradiance(c.x, p, n, v, ws, conf);
    result[i] = vec4(e, ws);
#elif MODE == 3
    float ws, conf;
    sample_volume_irradiance(c.x, p, n, v, ws, conf);
    result[i] = vec4(conf, 0.0, 0.0, 0.0);
#else
    result[i] = vec4(volume_weight(c.x, p, n), 0.0, 0.0, 0.0);
#endif
}
