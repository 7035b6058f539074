// `full`: the whole volume as one 3-D texture, hardware trilinear (the reference path).
uniform sampler3D u_volume;

float sample_value(vec3 p) {
    return texture(u_volume, voxel_coord(p) / u_dims).r;
}

vec3 sample_differences(vec3 p) {
    vec3 hx = vec3(u_texel.x, 0.0, 0.0), hy = vec3(0.0, u_texel.y, 0.0), hz = vec3(0.0, 0.0, u_texel.z);
    return vec3(sample_value(p + hx) - sample_value(p - hx), sample_value(p + hy) - sample_value(p - hy),
                sample_value(p + hz) - sample_value(p - hz));
}
