// Blinn-Phong shading with a headlight (light = view direction, two-sided). The gradient comes
// from central differences through the active sampling mode (sample_differences in
// composite.glsl: the six taps f(p +- h), h one voxel along x, y, z, at tap_offset below).
#include "common.glsl"

uniform bool u_shading;
uniform vec4 u_material;           // ambient, diffuse, specular, specular power
uniform mat3 u_normal_matrix;      // texture-space gradient -> world (patient mm) gradient
// (u_texel, one voxel in texture coordinates, comes from common.glsl.)

// Offset of central-difference tap i (0..5: +x, -x, +y, -y, +z, -z) in texture coordinates.
vec3 tap_offset(int i) {
    vec3 h = vec3(0.0);
    int k = i >> 1;
    h[k] = (i & 1) == 0 ? u_texel[k] : -u_texel[k];
    return h;
}

// World-space gradient (normalized value per mm) from the differences f(p + h) - f(p - h).
vec3 gradient_world(vec3 differences) {
    return u_normal_matrix * (differences / (2.0 * u_texel));
}

// Gradients weaker than this (normalized value per mm, ~0.5 HU/mm on a CT range) have no
// reliable direction: there the sample fades to unlit (ambient + diffuse), continuously.
const float GRADIENT_FLOOR = 1e-4;

vec3 shade(vec3 color, vec3 differences, vec3 view_dir_world) {
    vec3 g = gradient_world(differences);
    float len = length(g);
    vec3 unlit = color * (u_material.x + u_material.y);
    if (len < GRADIENT_FLOOR) return unlit;
    vec3 n = g / len;
    vec3 l = -view_dir_world;                      // headlight: light comes from the eye
    float ndl = abs(dot(n, l));                    // two-sided
    float spec = pow(ndl, u_material.w);           // Blinn-Phong: h = l for a headlight
    vec3 lit = color * (u_material.x + u_material.y * ndl) + vec3(u_material.z * spec);
    return clamp(mix(unlit, lit, clamp(len / GRADIENT_FLOOR - 1.0, 0.0, 1.0)), 0.0, 1.0);
}
