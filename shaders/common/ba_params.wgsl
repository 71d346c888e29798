// Include-only prelude of the ba_*.wgsl kernels: their uniform parameters and layout
// constants.

// Uniform parameters shared by the ba_*.wgsl kernels.
// Keep in sync with `BaParams` in src/gpu/gpu_data.rs.
struct BaParams {
    // Number of edges E.
    edges: u32,
    // Pixels per frame H·W.
    pixels: u32,
    // Grid width W.
    width: u32,
    // Number of frames N.
    frames: u32,
    // Partial sums per edge: ceil(H·W / BA_WG_SIZE).
    groups: u32,
    // Number of Schur edge pairs P.
    pairs: u32,
    // Huber threshold (whitened pixels); <= 0 disables it.
    huber: f32,
    // Validity threshold on Z_target / Z_source.
    min_depth_ratio: f32,
    // (fx, fy, cx, cy) at grid resolution.
    intrinsics: vec4<f32>,
    // Smallest inverse depth after retraction.
    min_disp: f32,
    // Weight α of the sensor-depth term.
    alpha: f32,
    pad0: u32,
    pad1: u32,
}

// Workgroup size of every ba kernel. Keep in sync with `BA_WG_SIZE` in src/ba/gpu.rs.
const BA_WG_SIZE: u32 = 64u;
// Floats per edge block: upper triangle of H_K (21), v_K (6), cost (1).
const BA_BLOCK_LEN: u32 = 28u;
// Floats per edge and pixel: e_K (6), c, w.
const BA_PIXEL_LEN: u32 = 8u;
// Floats per Schur pair: M_ab (36, row-major), r_a (6).
const BA_PAIR_LEN: u32 = 42u;
