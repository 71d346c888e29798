// ba_depth.wgsl: the depth terms of dense bundle adjustment per source pixel, gathered over
// the edges out of its frame through CSR lists (no atomics):
//   C = η + Σ_e c_e + α·[sensor valid],  w = Σ_e w_e + α (d_sensor − d)
// (0 where the depth is not a variable or C <= 0). f32 twin of src/ba/schur.rs (reduce).

// BaParams and the BA_* layout constants come from the common/ba_params.wgsl prelude.

@group(0) @binding(0) var<uniform> params: BaParams;
// [N + 1] edge pointers per source frame, then [E] edge indices.
@group(0) @binding(1) var<storage, read> csr: array<u32>;
// [E, H, W, 8] e_K, c, w.
@group(0) @binding(2) var<storage, read> pixel_out: array<f32>;
// [N, H, W] damping η.
@group(0) @binding(3) var<storage, read> eta: array<f32>;
// [N, H, W] sensor inverse depth (<= 0: invalid).
@group(0) @binding(4) var<storage, read> sensor: array<f32>;
// [N, H, W] inverse depths.
@group(0) @binding(5) var<storage, read> disps: array<f32>;
// [N, H, W] 1 where the depth is a variable.
@group(0) @binding(6) var<storage, read> depth_var: array<u32>;
// [N, H, W, 2] (C, w).
@group(0) @binding(7) var<storage, read_write> cw: array<f32>;

@compute @workgroup_size(64)
fn ba_depth_terms(@builtin(global_invocation_id) gid: vec3<u32>) {
    let idx = gid.x;
    if (idx >= params.frames * params.pixels) {
        return;
    }
    var c = 0.0;
    var w = 0.0;
    if (depth_var[idx] != 0u) {
        let frame = idx / params.pixels;
        let p = idx % params.pixels;
        c = eta[idx];
        for (var t = csr[frame]; t < csr[frame + 1u]; t++) {
            let e = csr[params.frames + 1u + t];
            let base = (e * params.pixels + p) * BA_PIXEL_LEN;
            c += pixel_out[base + 6u];
            w += pixel_out[base + 7u];
        }
        let ds = sensor[idx];
        if (ds > 0.0) {
            c += params.alpha;
            w += params.alpha * (ds - disps[idx]);
        }
        if (c <= 0.0) {
            c = 0.0;
            w = 0.0;
        }
    }
    cw[idx * 2u] = c;
    cw[idx * 2u + 1u] = w;
}
