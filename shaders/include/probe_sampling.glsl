// Probe sampling: the ONE function that turns baked probe volumes into irradiance at a
// surface point. Used by the preview's lighting pass and `probebake sample` (through
// shaders/sample_irradiance.comp); the bake itself samples no probes. renderer/sampling.py
// holds the numpy twin of every function here (the reference the tests compare against) and `ProbeVolumesGpu`, which
// uploads a bake into the buffers below and binds them.
//
// Includes include/octahedral.glsl: do not include that file a second time.
// Bindings default to 10..16; define PROBE_*_BINDING before the #include to move them.
// "World" below means the uploader's frame: world minus ProbeVolumesGpu's `origin` (zero for the
// preview; `probebake sample` uses the volumes' mean centre so that float32 positions keep their
// precision far from the world origin). Points passed in must be in the same frame. Every bias
// and floor is per volume, in metres derived from its cell (renderer/sampling.py SamplingParams);
// the constants below are dimensionless.
//
// ---------------------------------------------------------------------------------------------
// Formulas (p = world point, n = unit surface normal, v = unit direction towards the viewer;
// `probebake sample` passes v = n). Per volume: centre c, rotation R (local -> world, columns
// axis_x/y/z), half extents h, resolution r (probes per axis), cell = 2h / (r - 1).
//
// sample_volume_irradiance(volume, p, n, v, out W):
//   local q = R^T (p - c); lattice coordinate g = clamp((q + h) / cell, 0, r - 1) (points
//   outside the box use the nearest face's probes); base = min(floor(g), r - 2), a = g - base.
//   Bias          o = n * normal_bias + v * view_bias                  (metres, per volume)
//   For each of the 8 lattice probes i around g (capture position x_i, after relocation):
//     trilinear   t_i = prod_k (off_k ? a_k : 1 - a_k), times the relocation factor
//                 clamp((|g_i - p| + e) / (|x_i - p| + e), 1/4, 4)^2 with g_i the probe's lattice
//                 point and e = PROBE_OFFSET_EPS_CELLS (0.05) smallest cells: 1 for a probe that did
//                 not move; one relocated to the block top beside the point counts up to 16x more
//                 than the probes a cell above it (bench.receivers: Cornell 16^3 4.5% -> 4.0%); t_i
//                 with the factor is used everywhere below (weights, confidences)
//     backface    w_i = ((dot(normalize(x_i - p), n) + 1) / 2)^2 + 0.2         (DDGI)
//     visibility  biased point b_i = p + o * min(1, PROBE_BIAS_REACH (0.5) |x_i - p| / |o|): the
//                 biases move the point at most half way to the probe (a probe 5 cm away in the
//                 gap behind a sofa sees the gap's wall, not the sofa 11 cm out along the normal;
//                 bench.receivers: furnished house auto 7.0% -> 5.7%, the closed room's outside
//                 still ~1e-13 of its inside);
//                 d = |b_i - x_i|, u = (b_i - x_i) / d; with moments (m1, m2) of the probe's radial
//                 distance, chebyshev(m) = 1 if d <= m1, else (s / (s + (d - m1)^2))^3, with
//                 s = max(m2 - m1^2, variance_floor)                             (DDGI);
//                 octahedral maps: the bilinear mix of the 4 nearest texels' chebyshev (bordered
//                 S x S map; bordered texel (col, row) has its centre at octahedral
//                 ((col - 0.5) / D, (row - 0.5) / D) * 2 - 1, D = S - 2 interior texels), not
//                 chebyshev of mixed moments, which lets light through silhouettes;
//                 the seed's SH depth: chebyshev of m_k = sum_j Y_j(u) c_kj;
//                 the weight uses it clamped below at chebyshev_min
//                 w_i *= chebyshev (skipped when the volume's depth mode is 0, "none")
//     crush       w_i < 0.2  ->  w_i *= w_i^2 / 0.2^2                           (DDGI)
//     weight      W_i = w_i * t_i; probes in state 2 (inactive) or 3 (invalid) get W_i = 0.
//   Estimate    Ê = sum W_i E_i / W with W = sum W_i and E_i = sum_lm A_l g_l,i L_lm,i Y_lm(n)
//               (A = pi, 2pi/3, pi/4: the probe's radiance SH convolved to irradiance on use;
//               g_l,i = 1 / (1 + lambda_i l^2 (l+1)^2) its deringing window, stored per probe).
//   Gradients   a volume whose header says so (gradient_info.x = 1: probes.npz v{i}_sh_gradient,
//               renderer/sh_gradient.py) extrapolates each E_i towards the point with the probe's
//               translational SH gradient G_i (dL_lm/dx, binding PROBE_GRADIENT_BINDING, 16):
//               E_i' = clamp(max(0, E_i + sum_lm A_l g_l,i (G_i,lm . d_i) Y_lm(n)), E0 / c, E0 c),
//               d_i = (p - x_i) t_i with t_i the plain trilinear weight (before the relocation
//               factor: a hermite-like damping, 0 at the far corner), E0 = max(0, E_i),
//               c = gradient_info.y (1.25); bench/sh_gradients.py: Cornell 8x6x8 5.55% -> 4.38%.
//   Confidence  c = crush(max(c_cell, c_front)), each in [0, 1], over captured probes (0 if none):
//               c_cell = clamp(W / (PROBE_CELL_CONFIDENCE_FRACTION * W0)), W0 = sum crush(backface_i) t_i
//                 (the share of the cell's DDGI weight that visibility lets through);
//               c_front = clamp(sum s_i f_i v_i / (PROBE_CONFIDENCE_FRACTION * sum s_i (f_i + 0.05)))
//                 with f_i = max(dot(normalize(x_i - p), n), 0)^2 (a probe in front of the
//                 surface), s_i = t_i^(1/4) (a probe far across the cell still counts, one leaving
//                 the cell fades out continuously) and v_i the Chebyshev weight WITHOUT its lower
//                 clamp (1 when the depth mode is "none"): a receiver 2 mm from a lattice plane
//                 whose probes all lie behind a wall is still lit by the visible probes a cell
//                 away. Where no probe sees the point both vanish. c = crush(max(c_cell, c_front)):
//                 below 0.2 it falls as c^3, so a 0.3% share seen of a probe that looks straight
//                 at a bright emitter does not light the outside of a roof.
//   Result      c * Ê. A point that no captured probe sees gets no light from this volume:
//               nothing is renormalised past what visibility allows. W is returned in
//               weight_sum, c in confidence.
//
// volume_weight(volume, p, n):
//   1 inside the box and within a skin of PROBE_SKIN_CELLS (0.05) smallest cells around it (the
//   margin placement pushes probes off surfaces by: receivers on a wall the box ends at stay
//   inside). Beyond, with o = the point's offset from the box's closest point (distance
//   e = |o| - skin, world direction u = R o / |o|):
//     fade = clamp(1 - e / blend_distance, 0, 1)   (0 when blend_distance = 0)
//     occlusion = clamp((1 - dot(n, u)) / 2, 0, 1)   (1 for a surface facing the volume,
//                                                    0 for one facing straight away)
//     weight = fade * mix(occlusion, 1, fade)      (occlusion enters as the point leaves the
//                                                   box, so the weight is continuous there)
//   The fade is OUTSIDE the box: a volume covers its whole box at full weight.
//
// volume_reach_weight(volume, p):
//   1 within PROBE_REACH_CELLS (1) cells of the box (cell = the volume's largest cell side),
//   falling linearly to 0 at 2 cells; 0 for a volume without captured probes. Surfaces just
//   outside a lattice (the walls of a room whose lattice is inset by half a cell) are lit
//   by its border probes through the same visibility test; farther points are not.
//
// sample_irradiance_blended(p, n, v, candidates):
//   Up to 3 volume indices (-1 = none). w_k = volume_weight; a higher priority suppresses lower
//   ones as far as it sees the point: a_k = w_k * prod_{j: priority_j > priority_k} (1 - w_j c_j)
//   (equal priorities blend by weight; a room's lattice that cannot see the outer face of its
//   zero-thickness wall leaves it to the outdoor lattice). With E_k = c_k Ê_k from
//   sample_volume_irradiance:
//     inner = sum a_k E_k / max(1, sum a_k c_k)
//     E = max(inner + (1 - min(1, sum a_k)) * f_n E_n, 0)
//   with n the candidate whose box is nearest (the first on ties within 1e-5 relative) and f_n its
//   volume_reach_weight. Inside a box (sum a_k >= 1) only the blend counts; where the blend
//   weights fade out, the nearest volume's reach takes over continuously (at its box face both
//   give the same c Ê; tiles of one lattice share their border probes, so the switch between
//   two tiles is continuous too); what neither covers, (1 - min(1, sum a_k)) (1 - f_n), sees the
//   unoccluded sky: + that x E_env(normal) from the bake's environment SH (zeros: black; issue 11).
//   No candidate: the sky alone. The final clamp is a guarantee only: each probe's deringing
//   window (sh_windowing; its lambda stored beside the raw SH) is applied here, on use.
// ---------------------------------------------------------------------------------------------
#ifndef PROBE_SAMPLING_GLSL
#define PROBE_SAMPLING_GLSL

#include "include/octahedral.glsl"

#ifndef PROBE_VOLUMES_BINDING
#define PROBE_VOLUMES_BINDING 10
#endif
#ifndef PROBE_POSITIONS_BINDING
#define PROBE_POSITIONS_BINDING 11
#endif
#ifndef PROBE_SH_BINDING
#define PROBE_SH_BINDING 12
#endif
#ifndef PROBE_DEPTH_BINDING
#define PROBE_DEPTH_BINDING 13
#endif
#ifndef PROBE_DEPTH_SH_BINDING
#define PROBE_DEPTH_SH_BINDING 14
#endif
#ifndef PROBE_ENVIRONMENT_BINDING
#define PROBE_ENVIRONMENT_BINDING 15
#endif
#ifndef PROBE_GRADIENT_BINDING
#define PROBE_GRADIENT_BINDING 16
#endif

const float PROBE_WEIGHT_EPS = 1e-9;
const float PROBE_CRUSH_THRESHOLD = 0.2;
const float PROBE_BACKFACE_FLOOR = 0.2;
const float PROBE_CONFIDENCE_FRACTION = 0.1;       // c_front saturates at this visible share
const float PROBE_CELL_CONFIDENCE_FRACTION = 0.5;  // c_cell saturates at this visible share
const float PROBE_CONFIDENCE_FLOOR = 0.05;
const float PROBE_REACH_CELLS = 1.0;
const float PROBE_SKIN_CELLS = 0.05;   // full weight this far outside the box (x smallest cell)
const float PROBE_BIAS_REACH = 0.5;   // the biases move the point at most this share of the way to a probe
const float PROBE_OFFSET_EPS_CELLS = 0.05;   // distance floor of the relocation factor (x smallest cell)
const float PROBE_OFFSET_FACTOR_MAX = 4.0;   // the relocation factor's ratio lies in [1/this, this]
const float PROBE_TIE_FRACTION = 1e-5;  // boxes this close in distance tie: the first candidate wins
const int PROBE_DEPTH_NONE = 0;
const int PROBE_DEPTH_OCTAHEDRAL = 1;
const int PROBE_DEPTH_SH = 2;

// One volume's header: 8 x vec4 (128 bytes, std430). renderer/sampling.py `volume_headers`
// writes the same layout.
struct ProbeVolume {
    vec4 center_blend;       // xyz centre (world), w blend_distance (m)
    vec4 half_priority;      // xyz half extents (local), w priority
    vec4 axis_x;             // xyz world direction of local x (R column 0), w normal bias (m)
    vec4 axis_y;             // xyz R column 1, w view bias (m)
    vec4 axis_z;             // xyz R column 2, w variance floor (m^2)
    ivec4 resolution_first;  // xyz probes per axis, w global index of the volume's first probe
    ivec4 depth_info;        // x S = depth map side with border, y depth mode, z captured probes
                             // (0: the bake skipped the volume, it takes no part),
                             // w index of the volume's first texel in probe_depth
    vec4 cell_params;        // xyz cell size (local), w chebyshev_min
    vec4 gradient_info;      // x 1: the probes carry SH gradients (else 0), y their clamp ratio, zw unused
};

layout(std430, binding = PROBE_VOLUMES_BINDING) readonly buffer ProbeVolumes {
    ivec4 probe_volume_info;          // x volume count
    ProbeVolume probe_volumes[];
};
// per probe: xyz capture position (world), w state (0 valid, 1 relocated, 2 inactive, 3 invalid)
layout(std430, binding = PROBE_POSITIONS_BINDING) readonly buffer ProbePositions { vec4 probe_position_state[]; };
// per probe 9 x vec4: rgb radiance SH (DESIGN.md basis and order); w of the first: the probe's
// deringing lambda (v{i}_sh_window), the others unused
layout(std430, binding = PROBE_SH_BINDING) readonly buffer ProbeSH { vec4 probe_sh[]; };
// per probe S x S texels [row][col]: (mean, mean^2) radial distance, octahedral with border
layout(std430, binding = PROBE_DEPTH_BINDING) readonly buffer ProbeDepth { vec2 probe_depth[]; };
// per probe 9 x vec2: SH of distance and distance^2 (the seed's SH depth; may be a dummy)
layout(std430, binding = PROBE_DEPTH_SH_BINDING) readonly buffer ProbeDepthSH { vec2 probe_depth_sh[]; };
// 9 x vec4: rgb radiance SH of the sky (probes.npz environment_sh, deringed; zeros: no sky)
layout(std430, binding = PROBE_ENVIRONMENT_BINDING) readonly buffer ProbeEnvironment { vec4 probe_environment_sh[9]; };
// (probe * 9 + coefficient) * 3 + axis: rgb dL/dx_axis (world axes); read only for volumes with gradient_info.x = 1
layout(std430, binding = PROBE_GRADIENT_BINDING) readonly buffer ProbeGradient { vec4 probe_sh_gradient[]; };

int probe_volume_count() { return probe_volume_info.x; }

void probe_sh_basis(vec3 d, out float y[9]) {
    y[0] = 0.28209479177387814;
    y[1] = 0.4886025119029199 * d.y;
    y[2] = 0.4886025119029199 * d.z;
    y[3] = 0.4886025119029199 * d.x;
    y[4] = 1.0925484305920792 * d.x * d.y;
    y[5] = 1.0925484305920792 * d.y * d.z;
    y[6] = 0.31539156525252005 * (3.0 * d.z * d.z - 1.0);
    y[7] = 1.0925484305920792 * d.x * d.z;
    y[8] = 0.5462742152960396 * (d.x * d.x - d.y * d.y);
}

// irradiance of one probe for the normal whose basis values are y_n, with the probe's deringing
// window (lambda in probe_sh[9 probe].w: band l scaled by 1 / (1 + lambda l^2 (l+1)^2))
vec3 probe_irradiance(int probe, float y_n[9]) {
    const float A0 = 3.141592653589793;
    const float A1 = 2.0943951023931953;
    const float A2 = 0.7853981633974483;
    int base = probe * 9;
    float lambda = probe_sh[base].w;
    float a1 = A1 / (1.0 + 4.0 * lambda);
    float a2 = A2 / (1.0 + 36.0 * lambda);
    vec3 e = A0 * y_n[0] * probe_sh[base].rgb;
    for (int k = 1; k < 4; ++k) e += a1 * y_n[k] * probe_sh[base + k].rgb;
    for (int k = 4; k < 9; ++k) e += a2 * y_n[k] * probe_sh[base + k].rgb;
    return e;
}

// irradiance of the unoccluded sky for a unit normal (receivers outside every volume's reach)
// the probe's irradiance e0 (probe_irradiance) extrapolated by its SH gradient over d (already damped)
vec3 probe_irradiance_extrapolated(int probe, float y_n[9], vec3 e0, vec3 d, float ratio) {
    const float A0 = 3.141592653589793;
    const float A1 = 2.0943951023931953;
    const float A2 = 0.7853981633974483;
    float lambda = probe_sh[probe * 9].w;
    float a1 = A1 / (1.0 + 4.0 * lambda);
    float a2 = A2 / (1.0 + 36.0 * lambda);
    vec3 de = vec3(0.0);
    for (int k = 0; k < 9; ++k) {
        int row = (probe * 9 + k) * 3;
        vec3 c = d.x * probe_sh_gradient[row].rgb + d.y * probe_sh_gradient[row + 1].rgb
                 + d.z * probe_sh_gradient[row + 2].rgb;
        float a = k == 0 ? A0 : (k < 4 ? a1 : a2);
        de += a * y_n[k] * c;
    }
    vec3 base = max(e0, vec3(0.0));
    return clamp(max(e0 + de, vec3(0.0)), base / ratio, base * ratio);
}

vec3 probe_environment_irradiance(vec3 normal) {
    float y[9];
    probe_sh_basis(normal, y);
    vec3 e = 3.141592653589793 * y[0] * probe_environment_sh[0].rgb;
    for (int k = 1; k < 4; ++k) e += 2.0943951023931953 * y[k] * probe_environment_sh[k].rgb;
    for (int k = 4; k < 9; ++k) e += 0.7853981633974483 * y[k] * probe_environment_sh[k].rgb;
    return e;
}

// Chebyshev's one-sided bound: the chance that the probe sees as far as `dist`
float chebyshev_visibility(vec2 moments, float dist, float variance_floor, float min_weight) {
    float mean = moments.x;
    if (dist <= mean) return 1.0;
    float variance = max(moments.y - mean * mean, variance_floor);
    float excess = dist - mean;
    float w = variance / max(variance + excess * excess, 1e-30);
    return max(w * w * w, min_weight);
}

// DDGI's crush: weights under the threshold fall as w^3 (continuous at the threshold)
float probe_crush(float w) {
    return w < PROBE_CRUSH_THRESHOLD ? w * w * w / (PROBE_CRUSH_THRESHOLD * PROBE_CRUSH_THRESHOLD) : w;
}

// bilinear (mean, mean^2) of one probe's bordered octahedral map in direction dir
vec2 probe_depth_octahedral(int first_texel, int side, vec3 dir) {
    vec2 p = octahedral_encode(dir);
    float interior = float(side - 2);
    vec2 x = (p * 0.5 + 0.5) * interior + 0.5;        // bordered texel coords, integers at centres
    vec2 x0 = clamp(floor(x), vec2(0.0), vec2(float(side - 2)));
    vec2 f = clamp(x - x0, vec2(0.0), vec2(1.0));
    int i = first_texel + int(x0.y) * side + int(x0.x);
    vec2 m00 = probe_depth[i];
    vec2 m10 = probe_depth[i + 1];
    vec2 m01 = probe_depth[i + side];
    vec2 m11 = probe_depth[i + side + 1];
    return mix(mix(m00, m10, f.x), mix(m01, m11, f.x), f.y);
}

// Chebyshev visibility of `dist` in direction dir, bilinear over the 4 nearest texels' own
// tests (not the test of bilinear moments: across a silhouette against the sky the blended
// mean and variance would let every distance through)
float probe_visibility_octahedral(int first_texel, int side, vec3 dir, float dist, float variance_floor) {
    vec2 p = octahedral_encode(dir);
    float interior = float(side - 2);
    vec2 x = (p * 0.5 + 0.5) * interior + 0.5;
    vec2 x0 = clamp(floor(x), vec2(0.0), vec2(float(side - 2)));
    vec2 f = clamp(x - x0, vec2(0.0), vec2(1.0));
    int i = first_texel + int(x0.y) * side + int(x0.x);
    float v00 = chebyshev_visibility(probe_depth[i], dist, variance_floor, 0.0);
    float v10 = chebyshev_visibility(probe_depth[i + 1], dist, variance_floor, 0.0);
    float v01 = chebyshev_visibility(probe_depth[i + side], dist, variance_floor, 0.0);
    float v11 = chebyshev_visibility(probe_depth[i + side + 1], dist, variance_floor, 0.0);
    return mix(mix(v00, v10, f.x), mix(v01, v11, f.x), f.y);
}

// (mean, mean^2) from the seed's SH depth in direction dir
vec2 probe_depth_sh_moments(int probe, vec3 dir) {
    float y[9];
    probe_sh_basis(dir, y);
    vec2 m = vec2(0.0);
    for (int k = 0; k < 9; ++k) m += y[k] * probe_depth_sh[probe * 9 + k];
    return m;
}

vec3 probe_volume_to_local(ProbeVolume v, vec3 world_pos) {
    vec3 rel = world_pos - v.center_blend.xyz;
    return vec3(dot(rel, v.axis_x.xyz), dot(rel, v.axis_y.xyz), dot(rel, v.axis_z.xyz));
}

vec3 sample_volume_irradiance(int volume, vec3 world_pos, vec3 normal, vec3 view_dir, out float weight_sum,
                              out float confidence) {
    ProbeVolume v = probe_volumes[volume];
    ivec3 res = v.resolution_first.xyz;
    int first = v.resolution_first.w;
    int side = v.depth_info.x;
    int mode = v.depth_info.y;
    vec3 g = clamp((probe_volume_to_local(v, world_pos) + v.half_priority.xyz) / v.cell_params.xyz,
                   vec3(0.0), vec3(res - 1));
    ivec3 base = clamp(ivec3(floor(g)), ivec3(0), res - 2);
    vec3 alpha = g - vec3(base);
    vec3 bias = normal * v.axis_x.w + view_dir * v.axis_y.w;
    float bias_length = length(bias);
    float cell_min = min(v.cell_params.x, min(v.cell_params.y, v.cell_params.z));
    float y_n[9];
    probe_sh_basis(normal, y_n);

    vec3 sum = vec3(0.0);
    float wsum = 0.0;
    float seen = 0.0;
    float open = 0.0;
    float wsum_open = 0.0;
    for (int i = 0; i < 8; ++i) {
        ivec3 off = ivec3(i & 1, (i >> 1) & 1, (i >> 2) & 1);
        ivec3 idx = base + off;
        vec3 t3 = mix(1.0 - alpha, alpha, vec3(off));
        float tri = t3.x * t3.y * t3.z;
        int local_probe = idx.x + res.x * (idx.y + res.y * idx.z);
        int probe = first + local_probe;
        vec4 ps = probe_position_state[probe];
        if (ps.w > 1.5) continue;                    // inactive (2) or invalid (3)

        float tri_plain = tri;                        // the gradient's damping: before the relocation factor
        vec3 to_probe = ps.xyz - world_pos;
        float len = length(to_probe);
        // relocation factor: a probe captured nearer the point than its lattice point counts more
        vec3 grid_local = vec3(idx) * v.cell_params.xyz - v.half_priority.xyz;
        vec3 grid_pos = v.center_blend.xyz + v.axis_x.xyz * grid_local.x + v.axis_y.xyz * grid_local.y
                        + v.axis_z.xyz * grid_local.z;
        float offset_eps = PROBE_OFFSET_EPS_CELLS * cell_min;
        float ratio = clamp((length(grid_pos - world_pos) + offset_eps) / (len + offset_eps),
                            1.0 / PROBE_OFFSET_FACTOR_MAX, PROBE_OFFSET_FACTOR_MAX);
        tri *= ratio * ratio;
        vec3 dir_to_probe = len > 0.0 ? to_probe / len : normal;
        float wrap = (dot(dir_to_probe, normal) + 1.0) * 0.5;
        float w = wrap * wrap + PROBE_BACKFACE_FLOOR;
        wsum_open += probe_crush(w) * tri;
        float visible = 1.0;
        if (mode != PROBE_DEPTH_NONE) {
            // the biases move the point at most PROBE_BIAS_REACH of the way to the probe
            float bias_scale = min(1.0, PROBE_BIAS_REACH * len / max(bias_length, 1e-30));
            vec3 probe_to_point = world_pos + bias * bias_scale - ps.xyz;
            float dist = length(probe_to_point);
            vec3 dir = dist > 0.0 ? probe_to_point / dist : normal;
            visible = mode == PROBE_DEPTH_SH
                ? chebyshev_visibility(probe_depth_sh_moments(probe, dir), dist, v.axis_z.w, 0.0)
                : probe_visibility_octahedral(v.depth_info.w + local_probe * side * side, side, dir, dist,
                                              v.axis_z.w);
            w *= max(visible, v.cell_params.w);
        }
        w = probe_crush(w) * tri;
        vec3 e_i = probe_irradiance(probe, y_n);
        if (v.gradient_info.x > 0.5) {
            e_i = probe_irradiance_extrapolated(probe, y_n, e_i, (world_pos - ps.xyz) * tri_plain, v.gradient_info.y);
        }
        sum += w * e_i;
        wsum += w;
        float front = max(dot(dir_to_probe, normal), 0.0);
        float say = sqrt(sqrt(tri));
        seen += say * front * front * visible;
        open += say * (front * front + PROBE_CONFIDENCE_FLOOR);
    }
    weight_sum = wsum;
    float c_front = open > 0.0 ? clamp(seen / (PROBE_CONFIDENCE_FRACTION * open), 0.0, 1.0) : 0.0;
    float c_cell = wsum_open > 0.0 ? clamp(wsum / (PROBE_CELL_CONFIDENCE_FRACTION * wsum_open), 0.0, 1.0) : 0.0;
    confidence = probe_crush(max(c_front, c_cell));   // a sliver of confidence must not carry a bright probe's light
    return wsum > PROBE_WEIGHT_EPS ? confidence * sum / wsum : vec3(0.0);
}

// distance from the box (0 inside) and the world direction from its closest point to the point
float probe_volume_outside(ProbeVolume v, vec3 world_pos, out vec3 direction) {
    vec3 local = probe_volume_to_local(v, world_pos);
    vec3 o = local - clamp(local, -v.half_priority.xyz, v.half_priority.xyz);
    float e = length(o);
    o = e > 0.0 ? o / e : vec3(0.0);
    direction = v.axis_x.xyz * o.x + v.axis_y.xyz * o.y + v.axis_z.xyz * o.z;
    return e;
}

float volume_weight(int volume, vec3 world_pos, vec3 normal) {
    ProbeVolume v = probe_volumes[volume];
    if (v.depth_info.z <= 0) return 0.0;
    vec3 u;
    float e = probe_volume_outside(v, world_pos, u);
    float skin = PROBE_SKIN_CELLS * min(v.cell_params.x, min(v.cell_params.y, v.cell_params.z));
    e = max(e - skin, 0.0);
    if (e <= 0.0) return 1.0;
    float blend = v.center_blend.w;
    float fade = blend > 0.0 ? clamp(1.0 - e / blend, 0.0, 1.0) : 0.0;
    float occlusion = clamp(0.5 - 0.5 * dot(normal, u), 0.0, 1.0);
    return fade * mix(occlusion, 1.0, fade);
}

float volume_reach_weight(int volume, vec3 world_pos) {
    ProbeVolume v = probe_volumes[volume];
    if (v.depth_info.z <= 0) return 0.0;
    vec3 u;
    float e = probe_volume_outside(v, world_pos, u);
    float cell = max(v.cell_params.x, max(v.cell_params.y, v.cell_params.z));
    return clamp(1.0 + PROBE_REACH_CELLS - e / cell, 0.0, 1.0);
}

vec3 sample_irradiance_blended(vec3 world_pos, vec3 normal, vec3 view_dir, ivec3 candidates) {
    int count = probe_volume_count();
    float w[3];
    float priority[3];
    float conf[3];
    vec3 est[3];
    bool ok[3];
    for (int k = 0; k < 3; ++k) {
        ok[k] = candidates[k] >= 0 && candidates[k] < count;
        w[k] = ok[k] ? volume_weight(candidates[k], world_pos, normal) : 0.0;
        priority[k] = ok[k] ? probe_volumes[candidates[k]].half_priority.w : 0.0;
        conf[k] = 0.0;
        est[k] = vec3(0.0);
        if (w[k] > 0.0) {
            float ws;
            est[k] = sample_volume_irradiance(candidates[k], world_pos, normal, view_dir, ws, conf[k]);
        }
    }
    vec3 inner = vec3(0.0);
    float blend_total = 0.0;
    float blend_seen = 0.0;
    for (int k = 0; k < 3; ++k) {
        if (!ok[k] || w[k] <= 0.0) continue;
        float ak = w[k];
        for (int j = 0; j < 3; ++j) {
            if (ok[j] && j != k && priority[j] > priority[k]) ak *= 1.0 - w[j] * conf[j];
        }
        if (ak <= 0.0) continue;
        inner += ak * est[k];
        blend_total += ak;
        blend_seen += ak * conf[k];
    }
    vec3 e = inner / max(1.0, blend_seen);
    if (blend_total < 1.0) {
        int nearest = -1;
        float best = 3.4e38;
        for (int k = 0; k < 3; ++k) {
            if (!ok[k] || probe_volumes[candidates[k]].depth_info.z <= 0) continue;
            vec3 u;
            float d = probe_volume_outside(probe_volumes[candidates[k]], world_pos, u);
            if (d < best * (1.0 - PROBE_TIE_FRACTION)) { best = d; nearest = candidates[k]; }
        }
        float f = nearest >= 0 ? volume_reach_weight(nearest, world_pos) : 0.0;
        if (f > 0.0) {
            float ws, cn;
            e += (1.0 - blend_total) * f * sample_volume_irradiance(nearest, world_pos, normal, view_dir, ws, cn);
        }
        e += (1.0 - blend_total) * (1.0 - f) * probe_environment_irradiance(normal);   // the sky (issue 11)
    }
    return max(e, vec3(0.0));
}

#endif
