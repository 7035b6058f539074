// Interblock Interpolation (thesis eq. 3.4-3.6 with the maximum-distance edge weight, eq. 4.5).
//
// Inside its own block's sample boundary a sample is one NB fetch. In the shell between the
// sample boundaries of neighbouring blocks it combines the NB samples phi_b of the 8 nearest
// blocks, phi = sum(w_b phi_b) / sum(w_b). The block weights are products of edge weights
// over the three edges of the 2x2x2 neighbourhood incident to each block; the edge weight
// between blocks i (lower) and j (upper) along an axis is
//     e_ij(rho) = clamp((rho + delta_i) / (delta_i + delta_j), 0, 1)          (eq. 4.5)
// with rho the distance past the block face. Where all eight blocks share a level every
// e_ij is the trilinear weight and II reduces to trilinear interpolation (eq. 4.6).
#define SAMPLING_II
#include "sampling_nb.glsl"

float sample_value(vec3 p) {
    vec3 q = voxel_coord(p) / u_block_size;
    ivec3 b = block_of(q);
    uvec4 e = block_entry(b);
    vec3 local = q - vec3(b);
    float d = block_delta(e);
    if (all(greaterThanEqual(local, vec3(d))) && all(lessThanEqual(local, vec3(1.0 - d))))
        return nb_block_sample(b, e, local);              // fast path: one fetch

    ivec3 c = ivec3(floor(q - 0.5));                      // lower corner of the 2x2x2 neighbourhood
    vec3 rho = q - vec3(c) - 1.0;                         // position past the shared faces
    float phi[8];
    float dl[8];
    for (int i = 0; i < 8; ++i) {
        ivec3 o = ivec3(i & 1, (i >> 1) & 1, (i >> 2) & 1);
        ivec3 bb = clamp(c + o, ivec3(0), u_grid - ivec3(1));
        uvec4 ee = block_entry(bb);
        dl[i] = block_delta(ee);
        phi[i] = nb_block_sample(bb, ee, q - vec3(bb));
    }
    // Edge weights (weight of the upper block): x edges between i and i+1, y between i and i+2,
    // z between i and i+4.
    float ex[4], ey[4], ez[4];
    for (int k = 0; k < 4; ++k) {
        int ix = 2 * k;                                   // (0, y, z) with y = k & 1, z = k >> 1
        ex[k] = clamp((rho.x + dl[ix]) / (dl[ix] + dl[ix + 1]), 0.0, 1.0);
        int iy = (k & 1) + 4 * (k >> 1);                  // (x, 0, z) with x = k & 1, z = k >> 1
        ey[k] = clamp((rho.y + dl[iy]) / (dl[iy] + dl[iy + 2]), 0.0, 1.0);
        int iz = k;                                       // (x, y, 0) with x = k & 1, y = k >> 1
        ez[k] = clamp((rho.z + dl[iz]) / (dl[iz] + dl[iz + 4]), 0.0, 1.0);
    }
    float num = 0.0, den = 0.0;
    for (int i = 0; i < 8; ++i) {
        int a = i & 1, bq = (i >> 1) & 1, cz = (i >> 2) & 1;
        float wx = ex[bq + 2 * cz];  wx = a  == 1 ? wx : 1.0 - wx;
        float wy = ey[a + 2 * cz];   wy = bq == 1 ? wy : 1.0 - wy;
        float wz = ez[a + 2 * bq];   wz = cz == 1 ? wz : 1.0 - wz;
        float w = wx * wy * wz;                           // eq. 3.5
        num += w * phi[i];
        den += w;
    }
    return num / max(den, 1e-20);                         // eq. 3.6
}
