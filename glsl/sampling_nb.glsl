// Nearest Block sampling (thesis eq. 3.2, 4.2-4.4): one trilinear fetch inside the sample's
// own block, its local coordinate clamped to the block's sample boundary [delta, 1 - delta],
// delta = 1 / (2 s) for a block of s samples per edge, so the fetch never reads a neighbour
// (the fetch and the per-block NB sample live in atlas.glsl, shared with II).
#include "atlas.glsl"

float sample_block(vec3 v, ivec3 b, uvec4 e) {
    return nb_block_sample(e, v / u_block_size - vec3(b));
}

// NB's every sample in an invisible block is the block's mean, which lies in the block's own
// (transparent) value range: the whole block can be skipped, face shell included.
bool skip_whole_block(uvec4 e) { return true; }
