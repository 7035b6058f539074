// Nearest Block sampling (thesis eq. 3.2, 4.2-4.4): one trilinear fetch inside the sample's
// own block, its local coordinate clamped to the block's sample boundary [delta, 1 - delta],
// delta = 1 / (2 s) for a block of s samples per edge, so the fetch never reads a neighbour.
uniform sampler3D u_atlas;
uniform vec3 u_atlas_inv;     // 1 / atlas size in texels (x, y, z)

// Samples per edge of a block entry (level l: block_size >> l).
float block_samples(uvec4 e) {
    return u_block_size / float(1u << min(entry_level(e), 15u));
}

// Sample boundary delta of a block in block-local units; invisible blocks count as level 0.
float block_delta(uvec4 e) {
    return entry_invisible(e) ? 0.5 / u_block_size : 0.5 / block_samples(e);
}

// Trilinear fetch in the atlas of the block with entry e (visible) at block-local coordinate
// `local`, clamped to the block's sample boundary.
float atlas_sample(uvec4 e, vec3 local) {
    float s = max(block_samples(e), 1.0);         // (finite for invisible entries too)
    float d = 0.5 / s;
    vec3 l = clamp(local, vec3(d), vec3(1.0 - d));
    return textureLod(u_atlas, (vec3(e.xyz) + l * s) * u_atlas_inv, 0.0).r;
}

// NB sample of the block with entry e at block-local coordinate `local`.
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

#ifndef SAMPLING_II
float sample_block(vec3 v, ivec3 b, uvec4 e) {
    return nb_block_sample(e, v / u_block_size - vec3(b));
}

// NB's every sample in an invisible block is the block's mean, which lies in the block's own
// (transparent) value range: the whole block can be skipped, face shell included.
bool skip_whole_block(uvec4 e) { return true; }
#endif
