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
//
// Invisible blocks take part with their mean (no atlas fetch). Choice beyond the thesis: on an
// edge between a visible and an invisible block both sides use the level-0 boundary
// delta_0 = 1 / (2 block_size), so the blend toward the mean spans the half-voxel shell around
// the face, as trilinear interpolation at full resolution does, instead of eroding up to
// delta of a coarse visible block. It brings II closer to full; the choice is in
// docs/architecture.md, "Choices beyond the thesis", II's measured quality in docs/benchmarks.md,
// "Quality against budget" (figures live there, not here: they change with the code).
//
// The per-block NB samples phi_b, the sample-boundary deltas and the atlas fetch come from
// atlas.glsl (shared with NB).
#include "atlas.glsl"

// Maximum-distance edge weight of the upper block on an edge (eq. 4.5),
// e = clamp((rho + delta_lo) / (delta_lo + delta_hi), 0, 1); an edge touching an invisible
// block uses delta_0 on both sides.
float edge_weight(float rho, float dlo, float dhi, bool invisible_edge, float d0) {
    float a = invisible_edge ? d0 : dlo, b = invisible_edge ? d0 : dhi;
    return clamp((rho + a) / (a + b), 0.0, 1.0);
}

// Factor of corner i's weight from its edge along axis k (eq. 3.5): the edge weight e for the
// upper corner, 1 - e for the lower one.
float corner_edge_factor(int i, int k, float rho, float dl[8], bool empty[8], float d0) {
    int bit = 1 << k;
    int lo = i & ~bit, hi = i | bit;
    float e = edge_weight(rho, dl[lo], dl[hi], empty[lo] || empty[hi], d0);
    return (i & bit) != 0 ? e : 1.0 - e;
}

// Half-width D of the shell around a block's faces outside which II is the block's own NB
// sample (see the fast path below).
float ii_fast_delta(uvec4 e) {
    return u_block_delta0 * pow2i(max(entry_invisible(e) ? 0 : entry_level_i(e), int(min(entry_reach(e), 15u))));
}

// In an invisible block's face shell II blends the neighbours' NB samples and means.
bool skip_whole_block(uvec4 e) { return entry_skip_whole(e); }

float sample_block(vec3 v, ivec3 b, uvec4 e) {
    vec3 q = v / u_block_size;
    vec3 local = q - vec3(b);
    // Fast path: one fetch when the sample is at least D from the block's faces, D the largest
    // sample-boundary delta in the 3x3x3 neighbourhood (the index's reach). There every other
    // block's weight is exactly 0: each of them has, on some axis, an edge factor that eq. 4.5
    // clamps to 0, since |rho| >= D >= both deltas of that edge. Using only the own delta here
    // would break continuity next to coarser neighbours (their deltas reach further).
    float d = ii_fast_delta(e);
    // The axes on which the sample is within D of a face. On the others every corner that
    // differs from the own block there has weight exactly 0.
    bvec3 shell = bvec3(local.x < d || local.x > 1.0 - d,
                        local.y < d || local.y > 1.0 - d,
                        local.z < d || local.z > 1.0 - d);
#ifdef II_DENSE
    // The own block's NB sample, taken by every lane before the paths part (on SIMT hardware
    // the fast path and the face path then share this fetch instead of issuing it twice).
    float phi_own = nb_block_sample_select(e, local);
    if (!any(shell)) return phi_own;
#else
    if (!any(shell)) return nb_block_sample(e, local);
#endif

    ivec3 c = ivec3(floor(q - 0.5));                      // lower corner of the 2x2x2 neighbourhood
    vec3 rho = q - vec3(c) - 1.0;                         // position past the shared faces
    float d0 = u_block_delta0;
    float phi[8];
    float dl[8];
    bool empty[8];
    float num = 0.0, den = 0.0;
#ifdef II_DENSE
    // Face shell (one shell axis k, most shell samples): only the own block and its neighbour
    // across that face have non-zero weight; phi = (1 - e) phi_lower + e phi_upper (eq. 3.5-3.6).
    if (int(shell.x) + int(shell.y) + int(shell.z) == 1) {
        int k = shell.x ? 0 : (shell.y ? 1 : 2);
        bool own_lower = local[k] > 0.5;
        ivec3 bn = b;
        bn[k] += own_lower ? 1 : -1;
        bn = clamp(bn, ivec3(0), u_grid - ivec3(1));
        uvec4 en = block_entry(bn);
        float phi_n = nb_block_sample_select(en, q - vec3(bn));
        uvec4 elo = own_lower ? e : en, ehi = own_lower ? en : e;
        float w = edge_weight(rho[k], block_delta(elo), block_delta(ehi),
                              entry_invisible(elo) || entry_invisible(ehi), d0);
        return own_lower ? mix(phi_own, phi_n, w) : mix(phi_n, phi_own, w);
    }
    // Edge shell (two shell axes k < m; n the third): only the four blocks that match the own
    // block on axis n have non-zero weight (eq. 3.5 with the n factor exactly 1). Axes are
    // picked by masks, not by runtime-indexed components.
    if (int(shell.x) + int(shell.y) + int(shell.z) == 2) {
        int k = shell.x ? 0 : 1, m = shell.z ? 2 : 1;
        ivec3 uk = ivec3(equal(ivec3(k), ivec3(0, 1, 2))), um = ivec3(equal(ivec3(m), ivec3(0, 1, 2)));
        ivec3 un = ivec3(1) - uk - um;
        ivec3 base = c * (uk + um) + b * un;
        ivec3 hi = u_grid - ivec3(1);
        ivec3 b00 = clamp(base, ivec3(0), hi), b10 = clamp(base + uk, ivec3(0), hi);
        ivec3 b01 = clamp(base + um, ivec3(0), hi), b11 = clamp(base + uk + um, ivec3(0), hi);
        uvec4 e00 = block_entry(b00), e10 = block_entry(b10), e01 = block_entry(b01), e11 = block_entry(b11);
        float p00 = nb_block_sample_select(e00, q - vec3(b00)), p10 = nb_block_sample_select(e10, q - vec3(b10));
        float p01 = nb_block_sample_select(e01, q - vec3(b01)), p11 = nb_block_sample_select(e11, q - vec3(b11));
        float rk = dot(rho, vec3(uk)), rm = dot(rho, vec3(um));
        float s00 = block_delta(e00), s10 = block_delta(e10), s01 = block_delta(e01), s11 = block_delta(e11);
        bool i00 = entry_invisible(e00), i10 = entry_invisible(e10), i01 = entry_invisible(e01), i11 = entry_invisible(e11);
        float ek0 = edge_weight(rk, s00, s10, i00 || i10, d0), ek1 = edge_weight(rk, s01, s11, i01 || i11, d0);
        float em0 = edge_weight(rm, s00, s01, i00 || i01, d0), em1 = edge_weight(rm, s10, s11, i10 || i11, d0);
        float w00 = (1.0 - ek0) * (1.0 - em0), w10 = ek0 * (1.0 - em1);
        float w01 = (1.0 - ek1) * em0, w11 = ek1 * em1;
        return (w00 * p00 + w10 * p10 + w01 * p01 + w11 * p11) / max(w00 + w10 + w01 + w11, 1e-20);
    }
    // All eight corners, without branches: the eight index fetches, then the eight value
    // fetches, are independent and overlap on a GPU (SIMT lanes in a warp would otherwise
    // serialize on diverging corner sets). Weights on axes where the sample is inside the own
    // block's boundary come out exactly 0 or 1 (eq. 4.5 clamps).
    uvec4 ee[8];
    ivec3 bb[8];
    for (int i = 0; i < 8; ++i) {
        bb[i] = clamp(c + ivec3(i & 1, (i >> 1) & 1, (i >> 2) & 1), ivec3(0), u_grid - ivec3(1));
        ee[i] = block_entry(bb[i]);
    }
    for (int i = 0; i < 8; ++i) {
        dl[i] = block_delta(ee[i]);
        empty[i] = entry_invisible(ee[i]);
        phi[i] = nb_block_sample_select(ee[i], q - vec3(bb[i]));
    }
    for (int i = 0; i < 8; ++i) {
        float w = 1.0;                                    // eq. 3.5: product of edge weights
        for (int k = 0; k < 3; ++k)
            w *= corner_edge_factor(i, k, rho[k], dl, empty, d0);
        num += w * phi[i];
        den += w;
    }
#else
    // Sparse corners (for SIMD CPUs such as llvmpipe): on the axes where the sample is at least
    // D from the block's faces (see the fast path) every corner that differs from the own block
    // there has weight exactly 0, so only the 2, 4 or 8 corners that match the own block on
    // those axes are fetched and weighted; the result equals the dense formula.
    ivec3 own = b - c;
    bool used[8];
    for (int i = 0; i < 8; ++i) {
        ivec3 o = ivec3(i & 1, (i >> 1) & 1, (i >> 2) & 1);
        used[i] = (shell.x || o.x == own.x) && (shell.y || o.y == own.y) && (shell.z || o.z == own.z);
        phi[i] = 0.0;
        dl[i] = 1.0;
        empty[i] = false;
        if (!used[i]) continue;
        ivec3 bb = clamp(c + o, ivec3(0), u_grid - ivec3(1));
        uvec4 ee = block_entry(bb);
        dl[i] = block_delta(ee);
        empty[i] = entry_invisible(ee);
        phi[i] = nb_block_sample(ee, q - vec3(bb));
    }
    for (int i = 0; i < 8; ++i) {
        if (!used[i]) continue;
        float w = 1.0;                                    // eq. 3.5: product of edge weights
        for (int k = 0; k < 3; ++k)
            if (shell[k]) w *= corner_edge_factor(i, k, rho[k], dl, empty, d0);   // else exactly 1
        num += w * phi[i];
        den += w;
    }
#endif
    return num / max(den, 1e-20);                         // eq. 3.6
}
