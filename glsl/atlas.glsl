// The block atlas, shared by NB and II: a visible block's samples lie at its atlas origin
// (index entry .xyz, texels), s = block_size >> level per edge. A fetch clamps the block-local
// coordinate to the block's sample boundary [delta, 1 - delta], delta = 1 / (2 s) (thesis
// eq. 3.2, 4.2-4.4), so trilinear filtering never reads a neighbour's texels; invisible blocks
// have no atlas texels and give their mean from the index entry instead.
#include "common.glsl"

uniform sampler3D u_atlas;
uniform vec3 u_atlas_inv;     // 1 / atlas size in texels (x, y, z)

// 2^n for an integer n in [-126, 127], exact, from the float's exponent bits (no division).
float pow2i(int n) { return intBitsToFloat((127 + n) << 23); }

// Level of an entry as an int, invisible (255) clamped to 15 (finite arithmetic either way).
int entry_level_i(uvec4 e) { return int(min(entry_level(e), 15u)); }

// Samples per edge of a block entry (level l: block_size >> l).
float block_samples(uvec4 e) {
    return u_block_size * pow2i(-entry_level_i(e));
}

// Sample boundary delta of a block in block-local units, 1 / (2 s) = delta_0 2^l; invisible
// blocks count as level 0.
float block_delta(uvec4 e) {
    return u_block_delta0 * pow2i(entry_invisible(e) ? 0 : entry_level_i(e));
}

// Trilinear fetch in the atlas of the block with entry e (visible) at block-local coordinate
// `local`, clamped to the block's sample boundary.
float atlas_sample(uvec4 e, vec3 local) {
    float s = max(block_samples(e), 1.0);                 // (finite for invisible entries too)
    float d = min(u_block_delta0 * pow2i(entry_level_i(e)), 0.5);
    vec3 lc = clamp(local, vec3(d), vec3(1.0 - d));
    return textureLod(u_atlas, (vec3(e.xyz) + lc * s) * u_atlas_inv, 0.0).r;
}

// NB sample of the block with entry e at block-local coordinate `local` (NB's sample_block;
// II's phi_b of each block it blends).
float nb_block_sample(uvec4 e, vec3 local) {
    if (entry_invisible(e))
        return entry_mean(e);                          // invisible: the block mean, no atlas fetch
    return atlas_sample(e, local);
}

// The same without a branch (the fetch, then a select): for SIMT GPUs in dense II.
float nb_block_sample_select(uvec4 e, vec3 local) {
    float a = atlas_sample(e, local);
    return entry_invisible(e) ? entry_mean(e) : a;
}
