// The part of a ray inside the volume's box and the crop box (mrviewer/crop.py): two slab tests.
// u_crop_from_tex maps texture coordinates to the crop box's unit coordinates ([0, 1]^3 inside);
// an affine map keeps the ray straight and its parameter t, so the slab test there gives t
// directly. Without a crop (u_crop false) the interval is the volume box's alone.
#include "ray_setup.glsl"

uniform bool u_crop;
uniform mat4 u_crop_from_tex;

vec2 ray_interval(Ray r) {
    vec2 tt = intersect_box(r.o_tex, r.d_tex, vec3(0.0), vec3(1.0));
    if (u_crop) {
        vec3 o = (u_crop_from_tex * vec4(r.o_tex, 1.0)).xyz;
        vec3 d = mat3(u_crop_from_tex) * r.d_tex;
        vec2 tc = intersect_box(o, d, vec3(0.0), vec3(1.0));
        tt = vec2(max(tt.x, tc.x), min(tt.y, tc.y));
    }
    return tt;
}
