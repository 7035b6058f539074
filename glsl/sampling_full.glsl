// `full`: the whole volume as one 3-D texture, hardware trilinear (the reference path).
uniform sampler3D u_volume;

float sample_value(vec3 p) {
    return texture(u_volume, voxel_coord(p) / u_dims).r;
}
