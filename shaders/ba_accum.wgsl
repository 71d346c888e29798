// ba_accum.wgsl: second reduction pass of dense bundle adjustment: per-edge blocks from the
// per-workgroup partial sums of ba_linearize.wgsl, gathered in a fixed order (no atomics).
//
// One invocation per (edge e, component k < 28): blocks[e, k] = Σ_g partials[e, g, k].
// The host then maps the K-space blocks to pose-pair blocks A_aᵀ H_K A_b in f64 and sums
// them per pose pair (src/ba/schur.rs, assemble_pose_blocks).

// BaParams and the BA_* layout constants come from the common/ba_params.wgsl prelude.

@group(0) @binding(0) var<uniform> params: BaParams;
// [E, G, 28] partial sums.
@group(0) @binding(1) var<storage, read> partials: array<f32>;
// [E, 28] per-edge blocks.
@group(0) @binding(2) var<storage, read_write> blocks: array<f32>;

@compute @workgroup_size(64)
fn ba_accum_edges(@builtin(global_invocation_id) gid: vec3<u32>) {
    let idx = gid.x;
    if (idx >= params.edges * BA_BLOCK_LEN) {
        return;
    }
    let e = idx / BA_BLOCK_LEN;
    let k = idx % BA_BLOCK_LEN;
    var sum = 0.0;
    for (var g = 0u; g < params.groups; g++) {
        sum += partials[(e * params.groups + g) * BA_BLOCK_LEN + k];
    }
    blocks[idx] = sum;
}
