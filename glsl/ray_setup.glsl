// Ray through a pixel: world (patient mm) ray from the inverse view-projection, mapped into
// texture space. The ray parameter t is in millimetres along the world ray.
uniform mat4 u_world_from_clip;
uniform mat4 u_tex_from_world;

struct Ray { vec3 o_tex; vec3 d_tex; vec3 d_world; };

Ray make_ray(vec2 ndc) {
    vec4 a = u_world_from_clip * vec4(ndc, -1.0, 1.0);
    vec4 b = u_world_from_clip * vec4(ndc, 1.0, 1.0);
    vec3 o = a.xyz / a.w;
    vec3 d = normalize(b.xyz / b.w - o);
    Ray r;
    r.o_tex = (u_tex_from_world * vec4(o, 1.0)).xyz;
    r.d_tex = mat3(u_tex_from_world) * d;
    r.d_world = d;
    return r;
}

// Slab test against the box [lo, hi]; returns (t_near, t_far), empty when t_near > t_far.
vec2 intersect_box(vec3 o, vec3 d, vec3 lo, vec3 hi) {
    vec3 inv = 1.0 / d;
    vec3 t0 = (lo - o) * inv;
    vec3 t1 = (hi - o) * inv;
    vec3 tmin = min(t0, t1), tmax = max(t0, t1);
    return vec2(max(max(tmin.x, tmin.y), max(tmin.z, 0.0)), min(min(tmax.x, tmax.y), tmax.z));
}
