#version 330 core
// GLSL 3.3 ray caster (one full-screen pass). SAMPLING_FILE is set by mrviewer.render.shaders.
#include "common.glsl"
#include SAMPLING_FILE
#include "transfer.glsl"
#include "shading.glsl"
#include "ray_setup.glsl"
#include "crop.glsl"
#include "jitter.glsl"
#include "composite.glsl"

uniform vec4 u_background;
uniform ivec2 u_pixel_origin;   // the viewport's lower-left pixel: pixels count from it (the jitter's px)
in vec2 v_ndc;
out vec4 frag_color;

void main() {
    vec4 acc = cast_ray(make_ray(v_ndc), ray_jitter(ivec2(gl_FragCoord.xy) - u_pixel_origin));
    frag_color = vec4(acc.rgb + (1.0 - acc.a) * u_background.rgb * u_background.a,
                      acc.a + (1.0 - acc.a) * u_background.a);
}
