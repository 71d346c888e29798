// ba_schur.wgsl: pixel sums of the Schur complement of dense bundle adjustment
// (DROID-SLAM §3.3): for each pair (a, b), a <= b, of edges out of the same source frame,
//   M_ab = Σ_p e_K,a e_K,bᵀ / C_p   (6x6),   r_a = Σ_p e_K,a w_p / C_p   (6)
// over pixels with C_p > 0. One workgroup per pair: threads stride over the pixels, then a
// workgroup sum (no atomics). The host maps M_ab to pose blocks A_sᵀ M_ab A_t in
// f64 and subtracts them from B (src/ba/schur.rs, apply_schur_sums).

// BaParams and the BA_* layout constants come from the common/ba_params.wgsl prelude.

@group(0) @binding(0) var<uniform> params: BaParams;
// [P, 2] edge indices (a, b).
@group(0) @binding(1) var<storage, read> pairs: array<u32>;
// [E] source frame of each edge.
@group(0) @binding(2) var<storage, read> edge_src: array<u32>;
// [E, H, W, 8] e_K, c, w.
@group(0) @binding(3) var<storage, read> pixel_out: array<f32>;
// [N, H, W, 2] (C, w).
@group(0) @binding(4) var<storage, read> cw: array<f32>;
// [P, 42] M_ab (row-major), r_a.
@group(0) @binding(5) var<storage, read_write> pair_out: array<f32>;

@compute @workgroup_size(64)
fn ba_schur_pairs(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let pair = wid.x;
    let ea = pairs[pair * 2u];
    let eb = pairs[pair * 2u + 1u];
    let frame = edge_src[ea];
    var acc: array<f32, 42>;
    for (var p = lid; p < params.pixels; p += BA_WG_SIZE) {
        let k = frame * params.pixels + p;
        let c = cw[k * 2u];
        if (c > 0.0) {
            let inv = 1.0 / c;
            let w = cw[k * 2u + 1u];
            let base_a = (ea * params.pixels + p) * BA_PIXEL_LEN;
            let base_b = (eb * params.pixels + p) * BA_PIXEL_LEN;
            for (var r = 0u; r < 6u; r++) {
                let ua = pixel_out[base_a + r] * inv;
                for (var s = 0u; s < 6u; s++) {
                    acc[r * 6u + s] += ua * pixel_out[base_b + s];
                }
                acc[36u + r] += ua * w;
            }
        }
    }
    // Workgroup sum (common/reduce_tree.wgsl or common/reduce_subgroup.wgsl).
    wg_sum_42(lid, acc);
    if (lid < BA_PAIR_LEN) {
        pair_out[pair * BA_PAIR_LEN + lid] = red_42[0][lid];
    }
}
