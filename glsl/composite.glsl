// Front-to-back compositing (thesis eq. 2.5-2.6) of samples on the lattice t = t_near + k dt:
//     C += (1 - A) a c,   A += (1 - A) a
// Two nested loops bounded by 255 with a conditional break (as the HLSL SM3 original), early
// ray termination at A >= u_max_alpha, empty-space skipping: a sample inside the interior of an
// invisible block (the block shrunk by half a voxel, where no sampling mode can produce a
// non-zero opacity) jumps to the first lattice point past that interior. Samples in the
// half-voxel shell at the faces are taken as usual: there they mix in the neighbour's voxels,
// unless the sampling mode says the whole block may be skipped (skip_whole_block: NB always,
// full and II where the neighbourhood is transparent too, mrviewer/skipping.py).
// The index entry of the current block is kept while consecutive samples stay in it (one
// index fetch per block visited, not per sample).
//
// What it uses, each file included once (compose skips a repeat): block addressing and the
// sampling interface (common.glsl; sample_block and skip_whole_block come from the sampling file
// the entry shader includes), the TF (transfer.glsl), tap_offset and shade (shading.glsl), the
// ray and the slab test (ray_setup.glsl).
#include "common.glsl"
#include "transfer.glsl"
#include "shading.glsl"
#include "ray_setup.glsl"

uniform float u_step;          // step length dt in mm
uniform float u_max_alpha;     // early ray termination threshold (0.99)
uniform bool u_skip_empty;

// Central differences f(p + h) - f(p - h), h one voxel along x, y, z, through the active
// sampling mode: six independent taps (their fetches overlap on a GPU); a tap in the sample's
// own block b reuses its index entry e.
vec3 sample_differences(vec3 p, ivec3 b, uvec4 e) {
    vec3 diff = vec3(0.0);
    for (int i = 0; i < 6; ++i) {
        vec3 v = voxel_coord(p + tap_offset(i));
        ivec3 bt = block_of(v / u_block_size);
        uvec4 et = e;
        if (any(notEqual(bt, b))) et = block_entry(bt);
        float s = sample_block(v, bt, et);
        diff[i >> 1] += (i & 1) == 0 ? s : -s;
    }
    return diff;
}

vec4 composite(Ray r) {
    vec2 tt = intersect_box(r.o_tex, r.d_tex, vec3(0.0), vec3(1.0));
    vec4 acc = vec4(0.0);
    if (tt.x > tt.y) return acc;
    float k = 0.0;
    bool done = false;
    ivec3 cur = ivec3(-1);     // the block whose index entry e holds
    uvec4 e = uvec4(0u);
    for (int outer = 0; outer < 255; ++outer) {
        for (int inner = 0; inner < 255; ++inner) {
            float t = tt.x + k * u_step;
            if (t > tt.y || acc.a >= u_max_alpha) { done = true; break; }
            vec3 p = r.o_tex + t * r.d_tex;
            k += 1.0;
            vec3 v = voxel_coord(p);
            ivec3 b = block_of(v / u_block_size);
            if (any(notEqual(b, cur))) { e = block_entry(b); cur = b; }
            if (u_skip_empty && entry_invisible(e)) {
                float inset = skip_whole_block(e) ? 0.0 : 0.5;
                vec3 vlo = vec3(b) * u_block_size + inset;
                vec3 vhi = vec3(b + 1) * u_block_size - inset;
                if (all(greaterThanEqual(v, vlo)) && all(lessThanEqual(v, vhi))) {
                    vec2 tb = intersect_box(r.o_tex, r.d_tex, vlo / u_dims, vhi / u_dims);
                    if (tb.y > t) k = max(k, floor((tb.y - tt.x) / u_step) + 1.0);
                    continue;
                }
            }
            vec4 c = transfer(sample_block(v, b, e) * u_value_scale);
            if (c.a <= 0.0) continue;
            float a = correct_opacity(c.a);
            vec3 rgb = u_shading ? shade(c.rgb, sample_differences(p, b, e) * u_value_scale, r.d_world) : c.rgb;
            acc.rgb += (1.0 - acc.a) * a * rgb;
            acc.a += (1.0 - acc.a) * a;
        }
        if (done) break;
    }
    return acc;
}
