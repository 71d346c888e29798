// ba_retract.wgsl: retraction of the inverse depths of dense bundle adjustment
// (DROID-SLAM §3.3): per source pixel whose depth is a variable (C > 0),
//   d ← max(d + Δd, min_disp)
// with Δd from ba_backsub.wgsl. The f32 twin of src/ba/retract.rs (depths; the poses are
// retracted on the host in f64).

// BaParams and the BA_* layout constants come from the common/ba_params.wgsl prelude.

@group(0) @binding(0) var<uniform> params: BaParams;
// [N, H, W, 2] (C, w).
@group(0) @binding(1) var<storage, read> cw: array<f32>;
// [N, H, W] Δd.
@group(0) @binding(2) var<storage, read> delta: array<f32>;
// [N, H, W] inverse depths, updated in place.
@group(0) @binding(3) var<storage, read_write> disps: array<f32>;

@compute @workgroup_size(64)
fn ba_retract_depths(@builtin(global_invocation_id) gid: vec3<u32>) {
    let idx = gid.x;
    if (idx >= params.frames * params.pixels) {
        return;
    }
    if (cw[idx * 2u] > 0.0) {
        disps[idx] = max(disps[idx] + delta[idx], params.min_disp);
    }
}
