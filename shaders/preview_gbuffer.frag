#version 450
// Preview G-buffer, fragment stage. Outputs (all RGBA32F):
//   0 position relative to the scene's centre (PreviewRenderer.origin), w = 1 where a surface was hit (0: background)
//   1 shading normal (the face normal by winding, flipped towards the camera on the back of a
//     double-sided material), w = triangle index
//   2 albedo (baseColorFactor x texture, linear, clamped to [0, 1]), w = 1 front / 0 back
//   3 emitted radiance (emissiveFactor x strength x texture)
// Single-sided materials are culled from behind, as glTF asks of renderers (their back faces
// still occlude light: the shadow rays see them). Texture lookups repeat renderer/materials.py:
// bilinear, no mipmaps, glTF wrap modes per axis, texel centres at (i + 0.5) / W.

layout(std430, binding = 0) readonly buffer TriangleNormals { vec4 tri_normal_material[]; };  // xyz, material
layout(std430, binding = 1) readonly buffer MaterialFactors { vec4 material_factors[]; };     // 2 per material
layout(std430, binding = 2) readonly buffer MaterialTextures { ivec4 material_textures[]; };  // 2 per material
layout(std430, binding = 3) readonly buffer Texels { uvec2 texels[]; };                       // RGBA half floats

uniform vec3 eye;

in vec3 v_world;
in vec2 v_uv_base;
in vec2 v_uv_emissive;
flat in int v_triangle;

layout(location = 0) out vec4 out_position;
layout(location = 1) out vec4 out_normal;
layout(location = 2) out vec4 out_albedo;
layout(location = 3) out vec4 out_emission;

const int WRAP_REPEAT = 0;
const int WRAP_CLAMP = 1;
const int WRAP_MIRROR = 2;

int wrap_texel(int i, int size, int mode) {
    if (mode == WRAP_CLAMP) return clamp(i, 0, size - 1);
    if (mode == WRAP_MIRROR) {
        int m = ((i % (2 * size)) + 2 * size) % (2 * size);
        return m < size ? m : 2 * size - 1 - m;
    }
    return ((i % size) + size) % size;
}

vec4 fetch_texel(int offset, int width, int x, int y) {
    uvec2 halves = texels[offset + y * width + x];
    return vec4(unpackHalf2x16(halves.x), unpackHalf2x16(halves.y));
}

// desc: (texel offset or -1, width, height, wrap_s | wrap_t << 4)
vec4 sample_texture_bilinear(ivec4 desc, vec2 uv) {
    if (desc.x < 0) return vec4(1.0);
    int width = desc.y;
    int height = desc.z;
    int wrap_s = desc.w & 15;
    int wrap_t = (desc.w >> 4) & 15;
    vec2 xy = uv * vec2(width, height) - 0.5;
    vec2 xy0 = floor(xy);
    vec2 f = xy - xy0;
    int x0 = wrap_texel(int(xy0.x), width, wrap_s);
    int x1 = wrap_texel(int(xy0.x) + 1, width, wrap_s);
    int y0 = wrap_texel(int(xy0.y), height, wrap_t);
    int y1 = wrap_texel(int(xy0.y) + 1, height, wrap_t);
    vec4 top = mix(fetch_texel(desc.x, width, x0, y0), fetch_texel(desc.x, width, x1, y0), f.x);
    vec4 bottom = mix(fetch_texel(desc.x, width, x0, y1), fetch_texel(desc.x, width, x1, y1), f.x);
    return mix(top, bottom, f.y);
}

void main() {
    int tri = v_triangle;
    vec4 nm = tri_normal_material[tri];
    int material = int(nm.w);
    vec4 base = material_factors[2 * material];        // rgb, w: double-sided
    vec4 emissive = material_factors[2 * material + 1];
    vec3 to_eye = eye - v_world;
    vec3 n = nm.xyz;
    if (dot(n, n) < 0.5) n = normalize(to_eye);      // degenerate triangle: face the camera
    bool front = dot(n, to_eye) >= 0.0;
    bool double_sided = base.w > 0.5;
    if (!front && !double_sided) discard;
    if (!front) n = -n;
    vec3 albedo = clamp(base.rgb * sample_texture_bilinear(material_textures[2 * material], v_uv_base).rgb,
                        0.0, 1.0);
    vec3 emission = max(emissive.rgb
                        * sample_texture_bilinear(material_textures[2 * material + 1], v_uv_emissive).rgb,
                        0.0);
    out_position = vec4(v_world, 1.0);
    out_normal = vec4(n, float(tri));
    out_albedo = vec4(albedo, front ? 1.0 : 0.0);
    out_emission = vec4(emission, 0.0);
}
