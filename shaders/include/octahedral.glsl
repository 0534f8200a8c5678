// The standard octahedral encoding (Cigolle et al. 2014, as in DDGI), z is the pole axis.
vec2 sign_not_zero(vec2 v) { return vec2(v.x >= 0.0 ? 1.0 : -1.0, v.y >= 0.0 ? 1.0 : -1.0); }

// unit direction -> [-1, 1]^2
vec2 octahedral_encode(vec3 d) {
    vec2 p = d.xy / (abs(d.x) + abs(d.y) + abs(d.z));
    return d.z < 0.0 ? (1.0 - abs(p.yx)) * sign_not_zero(p) : p;
}

// [-1, 1]^2 -> unit direction
vec3 octahedral_decode(vec2 p) {
    vec3 d = vec3(p, 1.0 - abs(p.x) - abs(p.y));
    if (d.z < 0.0) d.xy = (1.0 - abs(d.yx)) * sign_not_zero(d.xy);
    return normalize(d);
}
