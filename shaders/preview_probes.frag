#version 450
// Debug view, fragment stage. COLOR_BY_STATE=0: the sphere is a white Lambert ball lit by its
// own probe (radiance E(n) / pi, tonemapped with the image). COLOR_BY_STATE=1: flat state
// colours (valid green, relocated yellow, inactive grey, invalid red) written to the overlay,
// which is composited after the tonemap.
struct DebugProbe {
    vec4 position_radius;
    vec4 state_color;
    vec4 sh[9];
};
layout(std430, binding = 0) readonly buffer DebugProbes { DebugProbe probes[]; };

uniform vec3 eye_direction;   // unit vector the camera looks along

in vec3 v_normal;
flat in int v_probe;

layout(location = 0) out vec4 out_radiance;
layout(location = 1) out vec4 out_overlay;

void main() {
    vec3 n = normalize(v_normal);
#if COLOR_BY_STATE
    float shade = 0.45 + 0.55 * abs(dot(n, eye_direction));
    out_radiance = vec4(0.0, 0.0, 0.0, 1.0);
    out_overlay = vec4(probes[v_probe].state_color.rgb * shade, 1.0);
#else
    vec4 s[9] = probes[v_probe].sh;
    const float A0 = 3.14159265358979;
    const float A1 = 2.09439510239320;
    const float A2 = 0.78539816339745;
    vec3 e = A0 * 0.282095 * s[0].rgb
           + A1 * 0.488603 * (n.y * s[1].rgb + n.z * s[2].rgb + n.x * s[3].rgb)
           + A2 * (1.092548 * n.x * n.y * s[4].rgb + 1.092548 * n.y * n.z * s[5].rgb
                   + 0.315392 * (3.0 * n.z * n.z - 1.0) * s[6].rgb + 1.092548 * n.x * n.z * s[7].rgb
                   + 0.546274 * (n.x * n.x - n.y * n.y) * s[8].rgb);
    out_radiance = vec4(max(e, 0.0) / 3.14159265358979, 1.0);
    out_overlay = vec4(0.0);
#endif
}
