// The ray march shared by every blend mode (mrviewer/projection.py): samples on the lattice
// t = t_near + (k + j) dt, k = 0, 1, ..., j the pixel's jitter in [0, 1) (jitter.glsl; 0 with
// jitter off), t_near and t_far the ray's interval inside the volume and the crop box (crop.glsl).
//
// composite (u_blend 0): front-to-back compositing (thesis eq. 2.5-2.6)
//     C += (1 - A) a c,   A += (1 - A) a
// with early ray termination at A >= u_max_alpha. MIP (1) and MinIP (2) keep the largest and the
// smallest value, ending early once the value reaches the window's end (u_window: the grey can
// grow no more); average (3) the mean. A projection's value is shown grey through the window, or
// in the TF's colour (u_projection_tf), over an opaque ray.
//
// Two nested loops bounded by 255 with a conditional break (as the HLSL SM3 original). Empty-space
// skipping: a sample inside the interior of an invisible block (the block shrunk by half a voxel,
// where no sampling mode can produce a non-zero opacity) jumps to the first lattice point past
// that interior. Samples in the half-voxel shell at the faces are taken as usual: there they mix
// in the neighbour's voxels, unless the sampling mode says the whole block may be skipped
// (skip_whole_block: NB always, full and II where the neighbourhood is transparent too,
// mrviewer/preprocess/skipping.py). "Invisible" is the classification's (the TF for composite, the window's
// stand-in for MIP and MinIP, mrviewer/projection.py), so skipping is exact for those; the
// average counts every sample and does not skip. The index entry of the current block is kept
// while consecutive samples stay in it (one index fetch per block visited, not per sample).
//
// Adaptive sampling per level (u_adaptive_step, composite only; Ljung, Lundstrom, Ynnerman, "Multiresolution
// interblock interpolation in direct volume rendering", EuroVis 2006, section 5): a sample in a block at level l
// stands for the next 2^l lattice points, at most those still inside its block, with the opacity corrected
// for that length, a' = 1 - (1 - a)^(m dt / unit); the lattice stays the same, so level-0 blocks are sampled as
// without it. A long step from a clear sample that lands in opacity goes back and takes every lattice point up
// to the first opaque one, so a surface is entered where the full lattice enters it.
//
// What it uses, each file included once (compose skips a repeat): block addressing and the
// sampling interface (common.glsl; sample_block and skip_whole_block come from the sampling file
// the entry shader includes), the TF (transfer.glsl), tap_offset and shade (shading.glsl), the
// ray (ray_setup.glsl), its interval (crop.glsl) and the jitter (jitter.glsl).
#include "common.glsl"
#include "transfer.glsl"
#include "shading.glsl"
#include "ray_setup.glsl"
#include "crop.glsl"
#include "jitter.glsl"

uniform float u_step;          // step length dt in mm
uniform float u_max_alpha;     // early ray termination threshold (0.99)
uniform bool u_skip_empty;
uniform int u_blend;           // 0 composite, 1 MIP, 2 MinIP, 3 average (mrviewer.modes.Blend.code)
uniform vec2 u_window;         // a projection's grey window (lo, hi) as normalized values u
uniform bool u_projection_tf;  // a projection in the TF's colours instead of grey
uniform bool u_adaptive_step;  // composite: a level-l block's sample stands for 2^l lattice points

const int BLEND_COMPOSITE = 0;
const int BLEND_MIP = 1;
const int BLEND_MINIP = 2;
const int BLEND_AVERAGE = 3;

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

// A projection's value x (normalized) as an opaque colour.
vec4 projection_color(float x) {
    if (u_projection_tf) return vec4(transfer(x).rgb, 1.0);
    return vec4(vec3(clamp((x - u_window.x) / max(u_window.y - u_window.x, 1e-30), 0.0, 1.0)), 1.0);
}

// The colour and opacity of ray r whose lattice starts at offset `jitter` (in steps, [0, 1)).
vec4 cast_ray(Ray r, float jitter) {
    vec2 tt = ray_interval(r);
    vec4 acc = vec4(0.0);
    if (tt.x > tt.y) return acc;
    bool projection = u_blend != BLEND_COMPOSITE;
    bool skip = u_skip_empty && u_blend != BLEND_AVERAGE;
    float ext = u_blend == BLEND_MINIP ? 1e30 : -1e30;   // the extremum so far (MIP, MinIP)
    float sum = 0.0, count = 0.0;                         // the average's
    bool reached = false;                                 // a lattice point lies inside the interval
    float k = 0.0;             // the lattice index (a whole number: the jitter is added apart)
    bool done = false;
    ivec3 cur = ivec3(-1);     // the block whose index entry e holds
    uvec4 e = uvec4(0u);
    bool adaptive = u_adaptive_step && !projection;
    float k_exit = 0.0;        // adaptive: the last lattice index inside the current block
    bool clear_run = false;    // adaptive: the last sample was clear and stood for more than one point,
    float k_clear = 0.0;       // at this lattice index
    bool fine = false;         // adaptive: every lattice point until the next opaque sample
    for (int outer = 0; outer < 255; ++outer) {
        for (int inner = 0; inner < 255; ++inner) {
            float t = tt.x + (k + jitter) * u_step;
            if (t > tt.y || acc.a >= u_max_alpha) { done = true; break; }
            reached = true;
            vec3 p = r.o_tex + t * r.d_tex;
            k += 1.0;
            vec3 v = voxel_coord(p);
            ivec3 b = block_of(v / u_block_size);
            if (any(notEqual(b, cur))) {
                e = block_entry(b);
                cur = b;
                if (adaptive) {
                    vec2 tb = intersect_box(r.o_tex, r.d_tex, vec3(b) * u_block_size / u_dims,
                                            vec3(b + 1) * u_block_size / u_dims);
                    k_exit = floor((tb.y - tt.x) / u_step - jitter);
                }
            }
            if (skip && entry_invisible(e)) {
                float inset = skip_whole_block(e) ? 0.0 : 0.5;
                vec3 vlo = vec3(b) * u_block_size + inset;
                vec3 vhi = vec3(b + 1) * u_block_size - inset;
                if (all(greaterThanEqual(v, vlo)) && all(lessThanEqual(v, vhi))) {
                    vec2 tb = intersect_box(r.o_tex, r.d_tex, vlo / u_dims, vhi / u_dims);
                    // the first lattice point t_near + (n + jitter) dt past tb.y
                    if (tb.y > t) k = max(k, floor((tb.y - tt.x) / u_step - jitter) + 1.0);
                    continue;
                }
            }
            float u = sample_block(v, b, e) * u_value_scale;
            if (projection) {
                if (u_blend == BLEND_MIP) {
                    ext = max(ext, u);
                    if (!u_projection_tf && ext >= u_window.y) { done = true; break; }   // white: no larger grey
                } else if (u_blend == BLEND_MINIP) {
                    ext = min(ext, u);
                    if (!u_projection_tf && ext <= u_window.x) { done = true; break; }   // black: none smaller
                } else {
                    sum += u;
                    count += 1.0;
                }
                continue;
            }
            vec4 c = transfer(u);
            float m = 1.0;     // the lattice points this sample stands for
            if (adaptive) {
                float kc = k - 1.0;                       // this sample's lattice index
                if (c.a > 0.0 && clear_run) {             // a long step from a clear sample landed in opacity:
                    k = k_clear + 1.0;                    // back to the point after the clear sample, every
                    clear_run = false;                    // point until the next opaque one (a surface is
                    fine = true;                          // entered where every lattice point would enter it)
                    continue;
                }
                if (!fine && !entry_invisible(e) && entry_level(e) > 0u)
                    m = clamp(exp2(float(min(entry_level(e), 15u))), 1.0, max(k_exit - kc, 0.0) + 1.0);
                if (c.a > 0.0) fine = false;
                clear_run = c.a <= 0.0 && m > 1.0;
                if (clear_run) k_clear = kc;
                k += m - 1.0;
            }
            if (c.a <= 0.0) continue;
            float a = m == 1.0 ? correct_opacity(c.a) : 1.0 - pow(max(1.0 - c.a, 0.0), u_opacity_exponent * m);
            vec3 rgb = u_shading ? shade(c.rgb, sample_differences(p, b, e) * u_value_scale, r.d_world) : c.rgb;
            acc.rgb += (1.0 - acc.a) * a * rgb;
            acc.a += (1.0 - acc.a) * a;
        }
        if (done) break;
    }
    // A projection is opaque where the ray has lattice points inside the (cropped) box, skipped
    // ones included (they lie in blocks that show black for MIP, white for MinIP).
    if (projection && reached) return projection_color(u_blend == BLEND_AVERAGE ? sum / count : ext);
    return acc;
}
