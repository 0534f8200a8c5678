#version 450
// Preview lighting pass (DESIGN.md step 7), one fragment per G-buffer pixel:
//   L = emission + albedo / pi * (E_probes + E_punctual)
// E_probes: the pixel's cell of the volume acceleration grid lists at most MAX_CANDIDATES
// volumes (sorted by priority, then coverage); their weights are evaluated, the BLEND_VOLUMES
// that matter most are handed to sample_irradiance_blended of include/probe_sampling.glsl (the
// one sampler: trilinear, backface, Chebyshev; priority and renormalisation over the three).
// Nothing here loops over all volumes: the cost is flat in the number of volumes.
// E_punctual: KHR_lights_punctual lights in glTF units as given (renderer/transport.py),
// shadowed by one any-hit ray query against the scene's BVH (exact, no shadow-map bias).
// DEBUG_WEIGHTS=1 writes the per-volume weight heat map to the overlay output instead.
// Outputs: 0 radiance (the lit image), 1 overlay (debug colours), 2 the probes' irradiance
// E_probes alone, at every surface pixel (the preview's "irradiance" and "indirect" views).

#define BVH_NODES_BINDING 0
#define BVH_TRIS_BINDING 1
#include "include/raycast.glsl"
#include "include/probe_sampling.glsl"

// ---- volume acceleration grid -----------------------------------------------------------------
// cell_volumes: MAX_CANDIDATES volume indices per cell (-1 padded), sorted by priority then
// coverage (renderer/preview/volume_grid.py build_volume_grid): every volume whose weight can be non-zero
// in the cell, and the nearest ones. Points outside the grid read the nearest border cell.
layout(std430, binding = 3) readonly buffer VolumeCells { int cell_volumes[]; };
uniform vec3 grid_min;
uniform vec3 grid_cell_size;
uniform ivec3 grid_dims;

const int BLEND_VOLUMES = 3;   // sample_irradiance_blended takes three

struct Candidate {
    int volume;
    float weight;     // volume_weight
    float priority;
    float outside;    // distance from the box (0 inside)
};

// renderer/sampling.py select_candidates' order: volumes with weight first, then higher
// priority, larger weight, nearer box, lower index.
bool candidate_before(Candidate a, Candidate b) {
    if ((a.weight > 0.0) != (b.weight > 0.0)) return a.weight > 0.0;
    if (a.priority != b.priority) return a.priority > b.priority;
    if (a.weight != b.weight) return a.weight > b.weight;
    if (a.outside != b.outside) return a.outside < b.outside;
    return a.volume < b.volume;
}

// The BLEND_VOLUMES volumes that matter most at p, from the pixel's cell list only.
// ALL_VOLUMES=1 scans every volume instead (the seed's way; a baseline for bench/ only).
ivec3 select_candidates(vec3 p, vec3 n) {
    ivec3 cell = clamp(ivec3(floor((p - grid_min) / grid_cell_size)), ivec3(0), grid_dims - 1);
    int base = ((cell.z * grid_dims.y + cell.y) * grid_dims.x + cell.x) * MAX_CANDIDATES;
    Candidate best[BLEND_VOLUMES];
    for (int j = 0; j < BLEND_VOLUMES; ++j) best[j] = Candidate(-1, 0.0, 0.0, 0.0);
#if ALL_VOLUMES
    for (int k = 0; k < probe_volume_count(); ++k) {
        int vi = k;
#else
    for (int k = 0; k < MAX_CANDIDATES; ++k) {
        int vi = cell_volumes[base + k];
        if (vi < 0) break;
#endif
        vec3 u;
        Candidate c = Candidate(vi, volume_weight(vi, p, n), probe_volumes[vi].half_priority.w,
                                probe_volume_outside(probe_volumes[vi], p, u));
        for (int j = 0; j < BLEND_VOLUMES; ++j) {
            if (best[j].volume < 0 || candidate_before(c, best[j])) {
                Candidate t = best[j];
                best[j] = c;
                c = t;
                if (c.volume < 0) break;
            }
        }
    }
    return ivec3(best[0].volume, best[1].volume, best[2].volume);
}

layout(binding = 0) uniform sampler2D g_position;
layout(binding = 1) uniform sampler2D g_normal;
layout(binding = 2) uniform sampler2D g_albedo;
layout(binding = 3) uniform sampler2D g_emission;

struct PunctualLight {
    vec4 position_kind;     // xyz position (world - the scene's centre), w: 0 point, 1 spot, 2 directional
    vec4 direction_range;   // xyz unit direction the light travels, w: range (<= 0: infinite)
    vec4 color;             // rgb colour x intensity (candela or lux, as given)
    vec4 cone;              // x cos(outer), y 1 / max(cos(inner) - cos(outer), 1e-4)
};
layout(std430, binding = 2) readonly buffer Lights { PunctualLight lights[]; };

uniform int light_count;
uniform int add_punctual_direct;  // 0 when the probes already hold the punctual lights' direct term
uniform vec3 scene_origin;        // the BVH's frame: p - scene_origin (0: the preview renders in that frame)
uniform float ray_epsilon;
uniform vec3 eye;
uniform vec3 environment;         // constant sky radiance, shown where no surface was hit

layout(location = 0) out vec4 out_radiance;
layout(location = 1) out vec4 out_overlay;
layout(location = 2) out vec4 out_irradiance;

const float PI = 3.14159265358979;

vec3 punctual_irradiance_shadowed(vec3 p, vec3 n) {
    vec3 total = vec3(0.0);
    for (int i = 0; i < light_count; ++i) {
        PunctualLight light = lights[i];
        int kind = int(light.position_kind.w);
        vec3 to_light;
        float dist;
        float falloff = 1.0;
        if (kind == 2) {
            to_light = -light.direction_range.xyz;
            dist = 3e38;
        } else {
            vec3 delta = light.position_kind.xyz - p;
            dist = length(delta);
            to_light = delta / max(dist, 1e-30);
            falloff = 1.0 / max(dist * dist, 1e-30);
            float range = light.direction_range.w;
            if (range > 0.0) {
                float x = dist / range;
                falloff *= pow(clamp(1.0 - x * x * x * x, 0.0, 1.0), 2.0);
            }
            if (kind == 1) {
                float cd = dot(-to_light, light.direction_range.xyz);
                float s = clamp((cd - light.cone.x) * light.cone.y, 0.0, 1.0);
                falloff *= s * s;
            }
        }
        float weight = max(dot(to_light, n), 0.0) * falloff;
        if (weight <= 0.0) continue;
        vec3 origin = p - scene_origin + n * ray_epsilon;
        float t_max = kind == 2 ? 3e38 : dist * (1.0 - 1e-6) - ray_epsilon;
        Hit hit = trace_ray(origin, to_light, ray_epsilon, t_max, true);
        if (hit.triangle >= 0) continue;
        total += weight * light.color.rgb;
    }
    return total;
}

vec3 volume_palette(int i) {
    // well-separated hues per volume index (golden-ratio hue steps)
    float h = fract(float(i) * 0.618034 + 0.1);
    vec3 k = clamp(abs(fract(h + vec3(0.0, 2.0 / 3.0, 1.0 / 3.0)) * 6.0 - 3.0) - 1.0, 0.0, 1.0);
    return mix(vec3(0.25), k, 0.85);
}

void main() {
    ivec2 pixel = ivec2(gl_FragCoord.xy);
    vec4 position = texelFetch(g_position, pixel, 0);
    out_overlay = vec4(0.0);
    out_irradiance = vec4(0.0);
    if (position.w < 0.5) {
        out_radiance = vec4(environment, 0.0);
        return;
    }
    vec3 p = position.xyz;
    vec3 n = normalize(texelFetch(g_normal, pixel, 0).xyz);
    vec3 albedo = texelFetch(g_albedo, pixel, 0).rgb;
    vec3 emission = texelFetch(g_emission, pixel, 0).rgb;
    vec3 v = normalize(eye - p);

    ivec3 candidates = select_candidates(p, n);
#if DEBUG_WEIGHTS
    // each volume's share of the light at the point, as sample_irradiance_blended weighs it:
    // a_k c_k / max(1, sum a c) with a_k = w_k x prod (1 - w_j c_j) over higher priorities (c the
    // volume's confidence), plus the nearest volume's reach share (1 - sum a) f c_n, drawn at
    // 30% of its colour; black where no volume lights the point
    float w[3];
    float conf[3];
    float prio[3];
    for (int k = 0; k < 3; ++k) {
        w[k] = candidates[k] >= 0 ? volume_weight(candidates[k], p, n) : 0.0;
        prio[k] = candidates[k] >= 0 ? probe_volumes[candidates[k]].half_priority.w : 0.0;
        conf[k] = 0.0;
        if (w[k] > 0.0) {
            float ws;
            sample_volume_irradiance(candidates[k], p, n, v, ws, conf[k]);
        }
    }
    float a[3];
    float blend_total = 0.0;
    float blend_seen = 0.0;
    for (int k = 0; k < 3; ++k) {
        a[k] = candidates[k] >= 0 ? w[k] : 0.0;
        for (int j = 0; j < 3; ++j)
            if (j != k && candidates[j] >= 0 && candidates[k] >= 0 && prio[j] > prio[k])
                a[k] *= 1.0 - w[j] * conf[j];
        a[k] = max(a[k], 0.0);
        blend_total += a[k];
        blend_seen += a[k] * conf[k];
    }
    vec3 heat = vec3(0.0);
    for (int k = 0; k < 3; ++k)
        if (a[k] > 0.0) heat += a[k] * conf[k] / max(1.0, blend_seen) * volume_palette(candidates[k]);
    if (blend_total < 1.0) {
        int nearest = -1;
        float best = 3.4e38;
        for (int k = 0; k < 3; ++k) {
            if (candidates[k] < 0 || probe_volumes[candidates[k]].depth_info.z <= 0) continue;
            vec3 u;
            float d = probe_volume_outside(probe_volumes[candidates[k]], p, u);
            if (d < best * (1.0 - PROBE_TIE_FRACTION)) { best = d; nearest = candidates[k]; }
        }
        float f = nearest >= 0 ? volume_reach_weight(nearest, p) : 0.0;
        if (f > 0.0) {
            float ws, cn;
            sample_volume_irradiance(nearest, p, n, v, ws, cn);
            heat += 0.3 * (1.0 - blend_total) * f * cn * volume_palette(nearest);
        }
    }
    float shade = 0.35 + 0.65 * abs(dot(n, v));
    out_overlay = vec4(heat * shade, 1.0);
    out_radiance = vec4(0.0, 0.0, 0.0, 1.0);
    return;
#else
    vec3 probe_irradiance = sample_irradiance_blended(p, n, v, candidates);
    vec3 irradiance = vec3(0.0);
    if (albedo != vec3(0.0)) {
        irradiance = probe_irradiance;
        if (add_punctual_direct != 0) irradiance += punctual_irradiance_shadowed(p, n);
    }
    out_radiance = vec4(emission + albedo / PI * irradiance, 1.0);
    out_irradiance = vec4(probe_irradiance, 1.0);
#endif
}
