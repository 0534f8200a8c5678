#version 450
// Preview G-buffer, vertex stage: one vertex per triangle corner, each carrying its triangle's
// index (gl_PrimitiveID is not reliable without a geometry stage on llvmpipe). UVs arrive already mapped
// through each texture's KHR_texture_transform; wrapping happens per fragment.
in vec3 in_position;      // world - the scene's centre (PreviewRenderer.origin); eye and view_projection alike
in vec2 in_uv_base;       // the base-colour texture's UV set, transformed
in vec2 in_uv_emissive;   // the emissive texture's UV set, transformed
in int in_triangle;

uniform mat4 view_projection;

out vec3 v_world;
out vec2 v_uv_base;
out vec2 v_uv_emissive;
flat out int v_triangle;

void main() {
    v_world = in_position;
    v_uv_base = in_uv_base;
    v_uv_emissive = in_uv_emissive;
    v_triangle = in_triangle;
    gl_Position = view_projection * vec4(in_position, 1.0);
}
