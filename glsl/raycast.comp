#version 430 core
// The same ray caster as a GLSL 4.3 compute shader: same includes, one invocation per pixel.
layout(local_size_x = 8, local_size_y = 8) in;
#include "common.glsl"
#include SAMPLING_FILE
#include "transfer.glsl"
#include "shading.glsl"
#include "ray_setup.glsl"
#include "composite.glsl"

uniform vec4 u_background;
uniform ivec2 u_size;
layout(rgba32f, binding = 0) writeonly uniform image2D u_image;

void main() {
    ivec2 px = ivec2(gl_GlobalInvocationID.xy);
    if (px.x >= u_size.x || px.y >= u_size.y) return;
    vec2 ndc = (vec2(px) + 0.5) / vec2(u_size) * 2.0 - 1.0;
    vec4 acc = composite(make_ray(ndc));
    imageStore(u_image, px, vec4(acc.rgb + (1.0 - acc.a) * u_background.rgb * u_background.a,
                                 acc.a + (1.0 - acc.a) * u_background.a));
}
