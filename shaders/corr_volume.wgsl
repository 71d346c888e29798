// corr_volume.wgsl: all-pairs correlation volume C = F_i F_jᵀ / sqrt(D) for a chunk of edges
// (DROID-SLAM §3.1), register-blocked: each invocation computes a BLOCK × BLOCK (4 × 4) block
// of C from vec4 loads along D; a workgroup covers (WG_X · 4) columns × (WG_Y · 4) rows.
//
// Host: src/corr/gpu.rs (GpuCorr). Dispatch [ceil(P / (4·WG_X)), ceil(P / (4·WG_Y)), E].
// Rows (frame i pixels) and columns (frame j pixels) past P are clamped on load and skipped on
// store, so P need not be a multiple of the tile.
// Output words: `corr_volume` stores bitcast<u32>(f32) at row·P + col; `corr_volume_f16`
// stores packed f16 pairs (pack_f16x2: cols 2m, 2m + 1) at row·row_words + m, with
// row_words = ceil(P / 2).

// Keep in sync with src/gpu/gpu_data.rs (CorrVolumeParams).
struct CorrVolumeParams {
    // Edges in this chunk E.
    edges: u32,
    // Pixels per frame P = H · W.
    pixels: u32,
    // D / 4 (vec4 words per feature vector).
    dim4: u32,
    // Output words per volume row (P for f32, ceil(P / 2) for packed f16).
    row_words: u32,
    // 1 / sqrt(D).
    scale: f32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// Workgroup shape (the tile is WG_X · 4 columns × WG_Y · 4 rows); set by the host
// (GpuCorrOptions::workgroup).
override WG_X: u32 = 8u;
override WG_Y: u32 = 8u;
// Outputs per invocation along each axis. Keep in sync with VOLUME_BLOCK in src/corr/gpu.rs.
const BLOCK: u32 = 4u;

@group(0) @binding(0) var<uniform> params: CorrVolumeParams;
// [F_chunk, P, D / 4] vec4<f32>: the frames this chunk uses.
@group(0) @binding(1) var<storage, read> fmaps: array<vec4<f32>>;
// [E] (i, j): local frame indices into `fmaps`.
@group(0) @binding(2) var<storage, read> edges: array<vec2<u32>>;
// [E, P, row_words] u32 words.
@group(0) @binding(3) var<storage, read_write> volume: array<u32>;

// The 4 × 4 block at (row0, col0) of edge e, already scaled: column r of the result is row
// row0 + r, component c is column col0 + c.
fn block(e: u32, row0: u32, col0: u32) -> mat4x4<f32> {
    let p = params.pixels;
    let d4 = params.dim4;
    let edge = edges[e];
    let last = p - 1u;
    let a0 = (edge.x * p + min(row0, last)) * d4;
    let a1 = (edge.x * p + min(row0 + 1u, last)) * d4;
    let a2 = (edge.x * p + min(row0 + 2u, last)) * d4;
    let a3 = (edge.x * p + min(row0 + 3u, last)) * d4;
    let b0 = (edge.y * p + min(col0, last)) * d4;
    let b1 = (edge.y * p + min(col0 + 1u, last)) * d4;
    let b2 = (edge.y * p + min(col0 + 2u, last)) * d4;
    let b3 = (edge.y * p + min(col0 + 3u, last)) * d4;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var k = 0u; k < d4; k = k + 1u) {
        let fa0 = fmaps[a0 + k];
        let fa1 = fmaps[a1 + k];
        let fa2 = fmaps[a2 + k];
        let fa3 = fmaps[a3 + k];
        let fb = mat4x4<f32>(fmaps[b0 + k], fmaps[b1 + k], fmaps[b2 + k], fmaps[b3 + k]);
        // v * M = (dot(v, M[0]), ..., dot(v, M[3])).
        acc0 = acc0 + fa0 * fb;
        acc1 = acc1 + fa1 * fb;
        acc2 = acc2 + fa2 * fb;
        acc3 = acc3 + fa3 * fb;
    }
    let s = params.scale;
    return mat4x4<f32>(acc0 * s, acc1 * s, acc2 * s, acc3 * s);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn corr_volume(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.z;
    let row0 = gid.y * BLOCK;
    let col0 = gid.x * BLOCK;
    let p = params.pixels;
    if (e >= params.edges || row0 >= p || col0 >= p) {
        return;
    }
    let c = block(e, row0, col0);
    for (var r = 0u; r < BLOCK; r = r + 1u) {
        let row = row0 + r;
        if (row >= p) {
            break;
        }
        let base = (e * p + row) * params.row_words;
        let v = c[r];
        for (var q = 0u; q < BLOCK; q = q + 1u) {
            let col = col0 + q;
            if (col < p) {
                volume[base + col] = bitcast<u32>(v[q]);
            }
        }
    }
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn corr_volume_f16(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.z;
    let row0 = gid.y * BLOCK;
    let col0 = gid.x * BLOCK;
    let p = params.pixels;
    if (e >= params.edges || row0 >= p || col0 >= p) {
        return;
    }
    let c = block(e, row0, col0);
    // Zero the halves past the last column so padding words are deterministic.
    let keep = vec4<f32>(
        select(0.0, 1.0, col0 < p),
        select(0.0, 1.0, col0 + 1u < p),
        select(0.0, 1.0, col0 + 2u < p),
        select(0.0, 1.0, col0 + 3u < p),
    );
    let word0 = col0 / 2u;
    for (var r = 0u; r < BLOCK; r = r + 1u) {
        let row = row0 + r;
        if (row >= p) {
            break;
        }
        let base = (e * p + row) * params.row_words + word0;
        let v = c[r] * keep;
        volume[base] = pack_f16x2(v.xy);
        if (col0 + 2u < p) {
            volume[base + 1u] = pack_f16x2(v.zw);
        }
    }
}

// f16_bits, f16_value, pack_f16x2 and unpack_f16x2 come from the common/f16.wgsl prelude.
