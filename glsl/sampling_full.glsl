// `full`: the whole volume as one 3-D texture, hardware trilinear (the reference path).
#include "common.glsl"

uniform sampler3D u_volume;

float sample_block(vec3 v, ivec3 b, uvec4 e) {
    return textureLod(u_volume, v / u_dims, 0.0).r;
}

// Samples in an invisible block's face shell interpolate the neighbours' voxels.
bool skip_whole_block(uvec4 e) { return entry_skip_whole(e); }
