// Include-only prelude of corr_volume.wgsl and corr_volume_tex.wgsl: the volume kernels'
// uniform parameters.

// Keep in sync with `CorrVolumeParams` in src/gpu/gpu_data.rs.
struct CorrVolumeParams {
    // Edges in this chunk E.
    edges: u32,
    // Pixels per frame P = H · W.
    pixels: u32,
    // D / 4 (vec4 words, or texels, per feature vector).
    dim4: u32,
    // Output words per volume row (P for f32, ceil(P / 2) for packed f16).
    row_words: u32,
    // The correlation scale s (1 / sqrt(D) by default).
    scale: f32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}
