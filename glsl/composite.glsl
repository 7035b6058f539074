// Front-to-back compositing (thesis eq. 2.5-2.6) of samples on the lattice t = t_near + k dt:
//     C += (1 - A) a c,   A += (1 - A) a
// Two nested loops bounded by 255 with a conditional break (as the HLSL SM3 original), early
// ray termination at A >= u_max_alpha, empty-space skipping: a sample inside the interior of an
// invisible block (the block shrunk by half a voxel, where no sampling mode can produce a
// non-zero opacity) jumps to the first lattice point past that interior. Samples in the
// half-voxel shell at the faces are taken as usual: there they mix in the neighbour's voxels.
uniform float u_step;          // step length dt in mm
uniform float u_max_alpha;     // early ray termination threshold (0.99)
uniform bool u_skip_empty;

vec4 composite(Ray r) {
    vec2 tt = intersect_box(r.o_tex, r.d_tex, vec3(0.0), vec3(1.0));
    vec4 acc = vec4(0.0);
    if (tt.x > tt.y) return acc;
    float k = 0.0;
    bool done = false;
    float half_voxel = 0.5;
    for (int outer = 0; outer < 255; ++outer) {
        for (int inner = 0; inner < 255; ++inner) {
            float t = tt.x + k * u_step;
            if (t > tt.y || acc.a >= u_max_alpha) { done = true; break; }
            vec3 p = r.o_tex + t * r.d_tex;
            k += 1.0;
            if (u_skip_empty) {
                vec3 v = voxel_coord(p);
                ivec3 b = block_of(v / u_block_size);
                vec3 vlo = vec3(b) * u_block_size + half_voxel;
                vec3 vhi = vec3(b + 1) * u_block_size - half_voxel;
                if (entry_invisible(block_entry(b)) && all(greaterThanEqual(v, vlo)) && all(lessThanEqual(v, vhi))) {
                    vec2 tb = intersect_box(r.o_tex, r.d_tex, vlo / u_dims, vhi / u_dims);
                    if (tb.y > t) k = max(k, floor((tb.y - tt.x) / u_step) + 1.0);
                    continue;
                }
            }
            float u = sample_value(p) * u_value_scale;
            vec4 c = transfer(u);
            if (c.a <= 0.0) continue;
            float a = correct_opacity(c.a);
            vec3 rgb = shade(c.rgb, p, r.d_world);
            acc.rgb += (1.0 - acc.a) * a * rgb;
            acc.a += (1.0 - acc.a) * a;
        }
        if (done) break;
    }
    return acc;
}
