// Transfer function: a baked RGBA lookup table over the volume's normalized value range
// (texel i holds the TF at value vmin + (i + 0.5) / size * (vmax - vmin), so the texture
// coordinate is the normalized value u itself), opacity per u_unit_distance of ray length.
uniform sampler2D u_tf;
uniform float u_opacity_exponent;   // step length / TF unit distance (eq. 3.1)

vec4 transfer(float u) {
    return textureLod(u_tf, vec2(u, 0.5), 0.0);
}

// Opacity correction for the step length (thesis eq. 3.1): a_adj = 1 - (1 - a)^(dx_adj / dx_orig).
float correct_opacity(float a) {
    return 1.0 - pow(max(1.0 - a, 0.0), u_opacity_exponent);
}
