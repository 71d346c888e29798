// ba_linearize.wgsl: per edge and pixel residuals and Jacobians of dense bundle adjustment
// (DROID-SLAM §3.3), the f32 twin of src/ba/linearize.rs, plus the first reduction pass.
//
// Dispatch (G, E, 1), G = params.groups: workgroup (g, e) handles pixels g·64 .. g·64+63 of
// edge e. For a valid pixel (weights not both zero, q_z > min_depth_ratio):
//   X = [(x − cx)/fx, (y − cy)/fy, 1, d], q = G_ij X (rows of [R | t] in edge_geo),
//   K = proj'(q) [d I | −q^] (2x6), J_z = proj'(q) t, r = target − proj(q),
//   W = diag(w) · huber factor; per pixel e_K = Kᵀ W J_z, c = J_zᵀ W J_z, w = J_zᵀ W r.
// The workgroup sums Kᵀ W K (upper triangle), Kᵀ W r and the robust cost into
// partials[e, g, 0..28] (no atomics); ba_accum.wgsl then sums over g.

// BaParams and the BA_* layout constants come from the common/ba_params.wgsl prelude.

@group(0) @binding(0) var<uniform> params: BaParams;
// [E, 3] rows of [R | t] of G_ij (f32).
@group(0) @binding(1) var<storage, read> edge_geo: array<vec4<f32>>;
// [E] source frame of each edge.
@group(0) @binding(2) var<storage, read> edge_src: array<u32>;
// [N, H, W] inverse depths.
@group(0) @binding(3) var<storage, read> disps: array<f32>;
// [E, H, W, 2] target pixel coordinates.
@group(0) @binding(4) var<storage, read> targets: array<f32>;
// [E, H, W, 2] weights (0 for masked source pixels).
@group(0) @binding(5) var<storage, read> weights: array<f32>;
// [E, H, W, 8] e_K, c, w.
@group(0) @binding(6) var<storage, read_write> pixel_out: array<f32>;
// [E, G, 28] per-workgroup partial sums.
@group(0) @binding(7) var<storage, read_write> partials: array<f32>;

@compute @workgroup_size(64)
fn ba_linearize(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let e = wid.y;
    let g = wid.x;
    let p = g * BA_WG_SIZE + lid;
    var acc: array<f32, 28>;
    if (p < params.pixels) {
        let out_base = (e * params.pixels + p) * BA_PIXEL_LEN;
        for (var k = 0u; k < BA_PIXEL_LEN; k++) {
            pixel_out[out_base + k] = 0.0;
        }
        let off = (e * params.pixels + p) * 2u;
        let wt = vec2<f32>(weights[off], weights[off + 1u]);
        let r0 = edge_geo[e * 3u];
        let r1 = edge_geo[e * 3u + 1u];
        let r2 = edge_geo[e * 3u + 2u];
        let t = vec3<f32>(r0.w, r1.w, r2.w);
        let intr = params.intrinsics;
        let x = f32(p % params.width);
        let y = f32(p / params.width);
        let d = disps[edge_src[e] * params.pixels + p];
        let ray = vec3<f32>((x - intr.z) / intr.x, (y - intr.w) / intr.y, 1.0);
        let q = vec3<f32>(dot(r0.xyz, ray), dot(r1.xyz, ray), dot(r2.xyz, ray)) + t * d;
        if ((wt.x != 0.0 || wt.y != 0.0) && q.z > params.min_depth_ratio) {
            let inv_z = 1.0 / q.z;
            let xz = q.x * inv_z;
            let yz = q.y * inv_z;
            let uv = vec2<f32>(intr.x * xz + intr.z, intr.y * yz + intr.w);
            let pr0 = vec3<f32>(intr.x * inv_z, 0.0, -intr.x * xz * inv_z);
            let pr1 = vec3<f32>(0.0, intr.y * inv_z, -intr.y * yz * inv_z);
            let res = vec2<f32>(targets[off] - uv.x, targets[off + 1u] - uv.y);
            let s2 = wt.x * res.x * res.x + wt.y * res.y * res.y;
            var kf = 1.0;
            var cost = s2;
            if (params.huber > 0.0 && s2 > params.huber * params.huber) {
                let s = sqrt(s2);
                kf = params.huber / s;
                cost = 2.0 * params.huber * s - params.huber * params.huber;
            }
            var ek: array<f32, 6>;
            var cz = 0.0;
            var wz = 0.0;
            for (var comp = 0u; comp < 2u; comp++) {
                var pr = pr0;
                var wc = wt.x * kf;
                var rc = res.x;
                if (comp == 1u) {
                    pr = pr1;
                    wc = wt.y * kf;
                    rc = res.y;
                }
                var krow: array<f32, 6>;
                krow[0] = d * pr.x;
                krow[1] = d * pr.y;
                krow[2] = d * pr.z;
                // Column c of −q^ is e_c × q.
                krow[3] = dot(pr, vec3<f32>(0.0, -q.z, q.y));
                krow[4] = dot(pr, vec3<f32>(q.z, 0.0, -q.x));
                krow[5] = dot(pr, vec3<f32>(-q.y, q.x, 0.0));
                let jz = dot(pr, t);
                var idx = 0u;
                for (var a = 0u; a < 6u; a++) {
                    let wk = wc * krow[a];
                    for (var b = a; b < 6u; b++) {
                        acc[idx] += wk * krow[b];
                        idx++;
                    }
                    acc[21u + a] += wk * rc;
                    ek[a] += wk * jz;
                }
                cz += wc * jz * jz;
                wz += wc * jz * rc;
            }
            acc[27] = cost;
            for (var a = 0u; a < 6u; a++) {
                pixel_out[out_base + a] = ek[a];
            }
            pixel_out[out_base + 6u] = cz;
            pixel_out[out_base + 7u] = wz;
        }
    }
    // Workgroup sum (common/reduce_tree.wgsl or common/reduce_subgroup.wgsl).
    wg_sum_28(lid, acc);
    if (lid < BA_BLOCK_LEN) {
        partials[(e * params.groups + g) * BA_BLOCK_LEN + lid] = red_28[0][lid];
    }
}
