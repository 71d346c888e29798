// ba_backsub.wgsl: depth back-substitution of dense bundle adjustment (DROID-SLAM §3.3):
// per source pixel with C > 0,
//   Δd = (w − Σ_e e_K,e · y_e) / C   (0 elsewhere),
// where y_e = A_i Δξ_i + A_j Δξ_j is computed per edge on the host. Nothing is applied here:
// the host checks Δd, then ba_retract.wgsl applies it. The f32 twin of src/ba/schur.rs
// (back_substitute).

// BaParams and the BA_* layout constants come from the common/ba_params.wgsl prelude.

@group(0) @binding(0) var<uniform> params: BaParams;
// [N + 1] edge pointers per source frame, then [E] edge indices.
@group(0) @binding(1) var<storage, read> csr: array<u32>;
// [E, 6] y_e.
@group(0) @binding(2) var<storage, read> edge_y: array<f32>;
// [E, H, W, 8] e_K, c, w.
@group(0) @binding(3) var<storage, read> pixel_out: array<f32>;
// [N, H, W, 2] (C, w).
@group(0) @binding(4) var<storage, read> cw: array<f32>;
// [N, H, W] Δd (0 where the depth is not a variable).
@group(0) @binding(5) var<storage, read_write> delta: array<f32>;

@compute @workgroup_size(64)
fn ba_backsub(@builtin(global_invocation_id) gid: vec3<u32>) {
    let idx = gid.x;
    if (idx >= params.frames * params.pixels) {
        return;
    }
    let c = cw[idx * 2u];
    if (c <= 0.0) {
        delta[idx] = 0.0;
        return;
    }
    let frame = idx / params.pixels;
    let p = idx % params.pixels;
    var acc = cw[idx * 2u + 1u];
    for (var t = csr[frame]; t < csr[frame + 1u]; t++) {
        let e = csr[params.frames + 1u + t];
        let base = (e * params.pixels + p) * BA_PIXEL_LEN;
        for (var k = 0u; k < 6u; k++) {
            acc -= pixel_out[base + k] * edge_y[e * 6u + k];
        }
    }
    delta[idx] = acc / c;
}
