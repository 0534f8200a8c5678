#version 450
// Cube G-buffer capture of many probes per draw: one instance per (probe, face), each drawn
// into its own tile of a 2D atlas (clip distances keep a face inside its tile).
in vec3 in_position;          // triangle soup, local frame (scene origin subtracted)

layout(std430, binding = 4) readonly buffer Probes { vec4 probe_positions[]; };

uniform mat3 face_matrix[6];   // (s_c, t_c, ma) = M_f * r, OpenGL cube-map table (renderer/sh.py)
uniform int probe_base;        // first probe of this batch
uniform int instance_base;     // first tile of this draw (a batch may be drawn in several)
uniform ivec2 tiles;           // atlas tiles per row, rows
uniform float near_plane;

out vec3 v_position;
out vec2 v_bary;
flat out int v_probe;
flat out int v_triangle;     // from gl_VertexID: gl_PrimitiveID is unreliable on some drivers
flat out int v_tile;         // this instance's atlas tile (probe - probe_base) * 6 + face
out float gl_ClipDistance[4];

void main() {
    int tile = instance_base + gl_InstanceID;
    int probe = probe_base + tile / 6;
    int face = tile % 6;
    vec3 r = in_position - probe_positions[probe].xyz;
    vec3 stm = face_matrix[face] * r;
    float tx = float(tile % tiles.x);
    float ty = float(tile / tiles.x);
    float ma = stm.z;
    gl_ClipDistance[0] = ma - stm.x;
    gl_ClipDistance[1] = ma + stm.x;
    gl_ClipDistance[2] = ma - stm.y;
    gl_ClipDistance[3] = ma + stm.y;
    // depth is written by the fragment shader (linear radial distance); keep z inside the
    // clip volume in front of the near plane only
    gl_Position = vec4((stm.x + ma * (2.0 * tx + 1.0 - float(tiles.x))) / float(tiles.x),
                       (stm.y + ma * (2.0 * ty + 1.0 - float(tiles.y))) / float(tiles.y),
                       ma - 2.0 * near_plane, ma);
    v_position = in_position;
    int corner = gl_VertexID % 3;
    v_bary = vec2(corner == 1 ? 1.0 : 0.0, corner == 2 ? 1.0 : 0.0);
    v_probe = probe;
    v_triangle = gl_VertexID / 3;
    v_tile = tile;
}
