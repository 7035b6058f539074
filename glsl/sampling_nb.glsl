// Nearest Block sampling (thesis eq. 3.2, 4.2-4.4): one trilinear fetch inside the sample's
// own block, its local coordinate clamped to the block's sample boundary [delta, 1 - delta],
// delta = 1 / (2 s) for a block of s samples per edge, so the fetch never reads a neighbour.
uniform sampler3D u_atlas;

float sample_value(vec3 p);   // defined below (nb) or in sampling_ii.glsl (ii)
uniform vec3 u_atlas_inv;     // 1 / atlas size in texels (x, y, z)

// Samples per edge of a block entry (level l: block_size >> l).
float block_samples(uvec4 e) {
    return u_block_size / float(1u << min(entry_level(e), 15u));
}

// Sample boundary delta of a block in block-local units; invisible blocks count as level 0.
float block_delta(uvec4 e) {
    return entry_invisible(e) ? 0.5 / u_block_size : 0.5 / block_samples(e);
}

// NB sample of block b (entry e) at block-local coordinate `local`.
float nb_block_sample(ivec3 b, uvec4 e, vec3 local) {
    if (entry_invisible(e))
        return texelFetch(u_means, b, 0).r;            // invisible: the block mean, no atlas fetch
    float s = block_samples(e);
    float d = 0.5 / s;
    vec3 l = clamp(local, vec3(d), vec3(1.0 - d));
    return texture(u_atlas, (vec3(e.xyz) + l * s) * u_atlas_inv).r;
}

// The same without a branch (both fetches, then a select): for SIMT GPUs in dense II.
float nb_block_sample_select(ivec3 b, uvec4 e, vec3 local) {
    float s = max(block_samples(e), 1.0);         // invisible entries: keep the clamp well-defined
    float d = 0.5 / s;
    vec3 l = clamp(local, vec3(d), vec3(1.0 - d));
    float a = texture(u_atlas, (vec3(e.xyz) + l * s) * u_atlas_inv).r;
    float m = texelFetch(u_means, b, 0).r;
    return entry_invisible(e) ? m : a;
}

// Central differences of six NB samples of block b (entry e): the taps are at block-local
// coordinates lo/hi (shifted) and local (unshifted) per axis; exact NB taps when every tap
// lies in that block (the callers check).
vec3 nb_block_differences(ivec3 b, uvec4 e, vec3 local, vec3 lo, vec3 hi) {
    return vec3(nb_block_sample(b, e, vec3(hi.x, local.y, local.z)) - nb_block_sample(b, e, vec3(lo.x, local.y, local.z)),
                nb_block_sample(b, e, vec3(local.x, hi.y, local.z)) - nb_block_sample(b, e, vec3(local.x, lo.y, local.z)),
                nb_block_sample(b, e, vec3(local.x, local.y, hi.z)) - nb_block_sample(b, e, vec3(local.x, local.y, lo.z)));
}

// Central differences through sample_value at +- one voxel (the general case).
vec3 tap_differences(vec3 p) {
    vec3 hx = vec3(u_texel.x, 0.0, 0.0), hy = vec3(0.0, u_texel.y, 0.0), hz = vec3(0.0, 0.0, u_texel.z);
    return vec3(sample_value(p + hx) - sample_value(p - hx), sample_value(p + hy) - sample_value(p - hy),
                sample_value(p + hz) - sample_value(p - hz));
}

#ifndef SAMPLING_II
float sample_value(vec3 p) {
    vec3 q = voxel_coord(p) / u_block_size;
    ivec3 b = block_of(q);
    return nb_block_sample(b, block_entry(b), q - vec3(b));
}

// NB central differences; when all six taps fall in the sample's own block they share its
// index entry (one index fetch instead of six; the same values).
vec3 sample_differences(vec3 p) {
    vec3 q = voxel_coord(p) / u_block_size;
    vec3 lo = voxel_coord(p - u_texel) / u_block_size, hi = voxel_coord(p + u_texel) / u_block_size;
    ivec3 b = block_of(q);
    if (all(equal(block_of(lo), b)) && all(equal(block_of(hi), b)))
        return nb_block_differences(b, block_entry(b), q - vec3(b), lo - vec3(b), hi - vec3(b));
    return tap_differences(p);
}
#endif
