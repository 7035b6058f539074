// Ray-start jitter (mrviewer/jitter.py): the lattice offset j in [0, 1) of pixel px, from the PCG
// hash of Jarzynski and Olano (2020); exact in float32 and equal to mrviewer.jitter.pixel_jitter.
uniform bool u_jitter;

uint pcg_hash(uint v) {
    uint state = v * 747796405u + 2891336453u;
    uint word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

// px: the pixel in the image the rays span (column, row from the bottom).
float ray_jitter(ivec2 px) {
    if (!u_jitter) return 0.0;
    uint h = pcg_hash(uint(px.x) + pcg_hash(uint(px.y)));
    return float(h >> 8u) * (1.0 / 16777216.0);
}
