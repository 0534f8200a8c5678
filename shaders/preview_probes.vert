#version 450
// Debug view: one small sphere per probe (instanced), at the probe's capture position.
struct DebugProbe {
    vec4 position_radius;   // xyz world, w sphere radius
    vec4 state_color;       // rgb colour of the probe's state, w state (0 valid .. 3 invalid)
    vec4 sh[9];             // radiance SH (rgb), DESIGN.md order
};
layout(std430, binding = 0) readonly buffer DebugProbes { DebugProbe probes[]; };

in vec3 in_direction;       // unit sphere vertex = its normal
uniform mat4 view_projection;

out vec3 v_normal;
flat out int v_probe;

void main() {
    DebugProbe probe = probes[gl_InstanceID];
    v_normal = in_direction;
    v_probe = gl_InstanceID;
    gl_Position = view_projection * vec4(probe.position_radius.xyz + probe.position_radius.w * in_direction, 1.0);
}
