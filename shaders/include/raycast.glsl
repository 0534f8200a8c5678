// Closest-hit / any-hit ray queries against the heap-layout BVH of renderer/bvh.py.
// Needs: BVH_NODES_BINDING, BVH_TRIS_BINDING and BVH_LEAF_COUNT-independent layout.

layout(std430, binding = BVH_NODES_BINDING) readonly buffer BvhNodes { vec4 bvh_nodes[]; };   // 2 per node
layout(std430, binding = BVH_TRIS_BINDING) readonly buffer BvhTris { vec4 bvh_tris[]; };      // 3 per slot

uniform int bvh_leaf_count;   // power of two
const int BVH_LEAF_SIZE = 4;
// Closest hits: coincident faces facing apart tie (which one won was float rounding, so the
// scene's scale and position: issue 15). A face of the preferred facing (front; back when
// bvh_tie_back != 0) up to bvh_tie (along its normal; the caster's tie_distance, relative to the
// scene's extent) behind the nearest hit wins, as renderer/raycast.py's Embree caster breaks
// ties; grazing faces count at most BVH_TIE_GRAZING x bvh_tie along the ray.
uniform float bvh_tie;
uniform int bvh_tie_back;
const float BVH_TIE_GRAZING = 20.0;

struct Hit {
    float t;
    float u;
    float v;
    int triangle;   // original index, -1 for a miss
    bool back;      // the ray hit the triangle's back face (by winding)
};

bool bvh_slab(vec3 lo, vec3 hi, vec3 origin, vec3 inv_dir, float t_max, out float t_near) {
    vec3 t0 = (lo - origin) * inv_dir;
    vec3 t1 = (hi - origin) * inv_dir;
    vec3 tmin = min(t0, t1);
    vec3 tmax = max(t0, t1);
    t_near = max(max(tmin.x, tmin.y), max(tmin.z, 0.0));
    float t_far = min(min(tmax.x, tmax.y), min(tmax.z, t_max));
    return t_near <= t_far;
}

// Moller-Trumbore; det > 0 <=> front face (CCW seen from the ray origin).
bool ray_triangle(vec3 origin, vec3 dir, vec3 v0, vec3 e1, vec3 e2, float t_min, float t_max,
                  out float t, out float u, out float v, out bool back) {
    vec3 p = cross(dir, e2);
    float det = dot(e1, p);
    if (abs(det) < 1e-30) return false;
    float inv_det = 1.0 / det;
    vec3 s = origin - v0;
    u = dot(s, p) * inv_det;
    if (u < 0.0 || u > 1.0) return false;
    vec3 q = cross(s, e1);
    v = dot(dir, q) * inv_det;
    if (v < 0.0 || u + v > 1.0) return false;
    t = dot(e2, q) * inv_det;
    back = det < 0.0;
    return t > t_min && t < t_max;
}

// any_hit: stop at the first hit (shadow rays); otherwise the closest hit, ordered by
// t less (preferred facing only) bvh_tie / |dir . n| (see bvh_tie).
// Stackless traversal of the complete heap-layout tree: after a node is done (missed, or a
// leaf tested) go to its right sibling, or up until a left child is found.
Hit trace_ray(vec3 origin, vec3 dir, float t_min, float t_max, bool any_hit) {
    Hit hit = Hit(t_max, 0.0, 0.0, -1, false);
    vec3 inv_dir = 1.0 / dir;   // IEEE inf for zero components is what the slab test wants
    int first_leaf = bvh_leaf_count - 1;
    int node = 0;
    float t_near;
    float dir_length = length(dir);
    float slack = any_hit ? 0.0 : BVH_TIE_GRAZING * bvh_tie / max(dir_length, 1e-30);
    float key = t_max;          // the best hit's order key
    float limit = t_max;        // no candidate beyond this can win
    while (true) {
        bool descend = bvh_slab(bvh_nodes[2 * node].xyz, bvh_nodes[2 * node + 1].xyz, origin, inv_dir,
                                limit, t_near);
        if (descend && node < first_leaf) {
            node = 2 * node + 1;
            continue;
        }
        if (descend) {
            int base = (node - first_leaf) * BVH_LEAF_SIZE;
            for (int k = 0; k < BVH_LEAF_SIZE; ++k) {
                vec4 a = bvh_tris[3 * (base + k)];
                if (a.w < 0.0) continue;
                float t, u, v;
                bool back;
                vec3 e1 = bvh_tris[3 * (base + k) + 1].xyz;
                vec3 e2 = bvh_tris[3 * (base + k) + 2].xyz;
                if (ray_triangle(origin, dir, a.xyz, e1, e2, t_min, limit, t, u, v, back)) {
                    if (any_hit) return Hit(t, u, v, int(a.w), back);
                    float order = t;
                    if (back == (bvh_tie_back != 0)) {
                        float c = abs(dot(dir, normalize(cross(e1, e2))));
                        order -= bvh_tie / max(c, dir_length / BVH_TIE_GRAZING);
                    }
                    if (order < key) {
                        hit = Hit(t, u, v, int(a.w), back);
                        key = order;
                        limit = min(t_max, key + slack);
                    }
                }
            }
        }
        // next: climb while we are a right child (even index), then step to the sibling
        while (node > 0 && (node & 1) == 0) node = (node - 1) >> 1;
        if (node == 0) break;
        node += 1;
    }
    return hit;
}
