// Shared uniforms and block addressing.
// Coordinates: p in [0,1]^3 is the volume's texture coordinate (x, y, z); v = p * u_dims is the
// continuous voxel coordinate (voxel centres at i + 0.5); q = v / u_block_size is in block units.
uniform vec3 u_dims;          // volume size in voxels (x, y, z)
uniform ivec3 u_grid;         // blocks per axis (x, y, z)
uniform float u_block_size;   // samples per block edge at level 0
uniform float u_block_delta0; // 0.5 / u_block_size: the sample-boundary delta of a level-0 block
uniform usampler3D u_index;   // per block: atlas origin xyz (texels), level | reach << 8 | skip-whole << 15
                              // (level 255 = invisible; an invisible block's .x holds its mean as a
                              // 16-bit normalized texel value)
uniform float u_value_scale;  // texel value -> normalized value u in [0, 1] over [vmin, vmax]
uniform vec3 u_texel;         // one voxel in texture coordinates (1 / dims)

const uint LEVEL_INVISIBLE = 255u;

// Voxel coordinate of p, clamped to the voxel-centre range (the same clamp-to-edge for every mode).
vec3 voxel_coord(vec3 p) {
    return clamp(p * u_dims, vec3(0.5), u_dims - vec3(0.5));
}

ivec3 block_of(vec3 q) {
    return clamp(ivec3(floor(q)), ivec3(0), u_grid - ivec3(1));
}

uvec4 block_entry(ivec3 b) {
    return texelFetch(u_index, b, 0);
}

// Level of an index entry (low byte of .w); LEVEL_INVISIBLE for invisible blocks.
uint entry_level(uvec4 e) { return e.w & 255u; }
bool entry_invisible(uvec4 e) { return (e.w & 255u) == LEVEL_INVISIBLE; }
// Reach (bits 8-14): the coarsest visible level among the block's 3x3x3 neighbours.
uint entry_reach(uvec4 e) { return (e.w >> 8) & 127u; }
// Skip-whole flag (bit 15, invisible blocks only): the block and its 26 neighbours are invisible
// and the TF is transparent over the hull of their value ranges, so no sampling mode gives a
// sample in the block, face shell included, a non-zero opacity (mrviewer/preprocess/skipping.py).
bool entry_skip_whole(uvec4 e) { return (e.w & 32768u) != 0u; }
// Mean of an invisible block, as the texel value the volume texture would return.
float entry_mean(uvec4 e) { return float(e.x) * (1.0 / 65535.0); }

// The sampling interface every sampling file implements: the texel value at voxel coordinate
// v (from voxel_coord), given v's block b = block_of(v / u_block_size) and its index entry e.
// The ray caster caches e while consecutive samples stay in one block.
float sample_block(vec3 v, ivec3 b, uvec4 e);
// Whether empty-space skipping may jump over the whole of the invisible block with entry e
// (else only over its interior, the block shrunk by half a voxel).
bool skip_whole_block(uvec4 e);

// The same at texture coordinate p, looking the entry up (probes, tools).
float sample_value(vec3 p) {
    vec3 v = voxel_coord(p);
    ivec3 b = block_of(v / u_block_size);
    return sample_block(v, b, block_entry(b));
}
