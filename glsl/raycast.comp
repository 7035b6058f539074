#version 430 core
// The same ray caster as a GLSL 4.3 compute shader: same includes, one invocation per pixel.
layout(local_size_x = 8, local_size_y = 8) in;
#include "common.glsl"
#include SAMPLING_FILE
#include "transfer.glsl"
#include "shading.glsl"
#include "ray_setup.glsl"
#include "crop.glsl"
#include "jitter.glsl"
#include "composite.glsl"

uniform vec4 u_background;
uniform ivec2 u_size;       // the image the rays span (pixel px casts the ray through NDC (px + 0.5) / u_size)
// The pixels this dispatch shades: (x, y, w, h) inside u_size, invocation (0, 0) at (x, y), so a
// strip (RayCaster.draw with a scissor) casts exactly the rays the whole image has there. A
// zero w or h (the default) shades all of u_size from (0, 0).
uniform ivec4 u_rect;
layout(rgba32f, binding = 0) writeonly uniform image2D u_image;

void main() {
    bool rect = all(greaterThan(u_rect.zw, ivec2(0)));
    ivec2 lo = rect ? u_rect.xy : ivec2(0);
    ivec2 hi = rect ? min(u_rect.xy + u_rect.zw, u_size) : u_size;
    ivec2 px = lo + ivec2(gl_GlobalInvocationID.xy);
    if (px.x >= hi.x || px.y >= hi.y) return;
    vec2 ndc = (vec2(px) + 0.5) / vec2(u_size) * 2.0 - 1.0;
    vec4 acc = cast_ray(make_ray(ndc), ray_jitter(px));
    imageStore(u_image, px, vec4(acc.rgb + (1.0 - acc.a) * u_background.rgb * u_background.a,
                                 acc.a + (1.0 - acc.a) * u_background.a));
}
