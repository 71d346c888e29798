// corr_volume.wgsl: all-pairs correlation volume C = s · F_i F_jᵀ for a chunk of edges
// (DROID-SLAM §3.1), register-blocked: each invocation computes a BLOCK × BLOCK (4 × 4) block
// of C from vec4 loads along D; a workgroup covers (WG_X · 4) columns × (WG_Y · 4) rows.
//
// Host: src/corr/gpu.rs (GpuCorr). Dispatch [ceil(P / (4·WG_X)), ceil(P / (4·WG_Y)), E].
// Rows (frame i pixels) and columns (frame j pixels) past P are clamped on load and skipped on
// store, so P need not be a multiple of the tile.
// Output words: `corr_volume` stores bitcast<u32>(f32) at row·P + col; `corr_volume_f16`
// stores packed f16 pairs (pack_f16x2: cols 2m, 2m + 1) at row·row_words + m, with
// row_words = ceil(P / 2).

// CorrVolumeParams: shaders/common/corr_volume_params.wgsl.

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

// ---------------------------------------------------------------------------------------------
// Row-uniform variant (`corr_volume_rows`, `corr_volume_rows_f16`; the default on CPU adapters
// without subgroups; with subgroups corr_volume_tex.wgsl is ~18x faster on lavapipe). Each
// invocation computes ROWS_BLOCK (8) rows × BLOCK (4) columns: 12 vec4 loads per 128 multiply-adds (the
// 4x4 kernel: 8 per 64), no shared memory, no barriers. The 8 rows come from the workgroup id
// alone when WG_Y = 1, so they are the same for every invocation of a workgroup. A workgroup
// covers (WG_X · 4) columns × (WG_Y · 8) rows. Dispatch [ceil(P / (4·WG_X)),
// ceil(P / (8·WG_Y)), E]. The sums are those of `corr_volume`, in the same order.

// Rows per invocation of the row-uniform kernels. Keep in sync with ROWS_BLOCK in
// src/corr/gpu.rs.
const ROWS_BLOCK: u32 = 8u;

// Eight rows × four columns of C (row r of the block: field r; component c: column col0 + c).
// The rows are written out by hand (no arrays), so they stay in registers on every driver.
struct RowsBlock {
    r0: vec4<f32>,
    r1: vec4<f32>,
    r2: vec4<f32>,
    r3: vec4<f32>,
    r4: vec4<f32>,
    r5: vec4<f32>,
    r6: vec4<f32>,
    r7: vec4<f32>,
}

// The first row of the invocation's block: from the workgroup id only when WG_Y = 1.
fn rows_row0(wid: vec3<u32>, lid: vec3<u32>) -> u32 {
    return select((wid.y * WG_Y + lid.y) * ROWS_BLOCK, wid.y * ROWS_BLOCK, WG_Y == 1u);
}

fn rows_block(e: u32, row0: u32, col0: u32) -> RowsBlock {
    let p = params.pixels;
    let d4 = params.dim4;
    let edge = edges[e];
    let last = p - 1u;
    let ai = edge.x * p;
    let a0 = (ai + min(row0 + 0u, last)) * d4;
    let a1 = (ai + min(row0 + 1u, last)) * d4;
    let a2 = (ai + min(row0 + 2u, last)) * d4;
    let a3 = (ai + min(row0 + 3u, last)) * d4;
    let a4 = (ai + min(row0 + 4u, last)) * d4;
    let a5 = (ai + min(row0 + 5u, last)) * d4;
    let a6 = (ai + min(row0 + 6u, last)) * d4;
    let a7 = (ai + min(row0 + 7u, last)) * d4;
    let bj = edge.y * p;
    let b0 = (bj + min(col0, last)) * d4;
    let b1 = (bj + min(col0 + 1u, last)) * d4;
    let b2 = (bj + min(col0 + 2u, last)) * d4;
    let b3 = (bj + min(col0 + 3u, last)) * d4;
    var c0 = vec4<f32>(0.0);
    var c1 = vec4<f32>(0.0);
    var c2 = vec4<f32>(0.0);
    var c3 = vec4<f32>(0.0);
    var c4 = vec4<f32>(0.0);
    var c5 = vec4<f32>(0.0);
    var c6 = vec4<f32>(0.0);
    var c7 = vec4<f32>(0.0);
    for (var k = 0u; k < d4; k = k + 1u) {
        let fb = mat4x4<f32>(fmaps[b0 + k], fmaps[b1 + k], fmaps[b2 + k], fmaps[b3 + k]);
        c0 = c0 + fmaps[a0 + k] * fb;
        c1 = c1 + fmaps[a1 + k] * fb;
        c2 = c2 + fmaps[a2 + k] * fb;
        c3 = c3 + fmaps[a3 + k] * fb;
        c4 = c4 + fmaps[a4 + k] * fb;
        c5 = c5 + fmaps[a5 + k] * fb;
        c6 = c6 + fmaps[a6 + k] * fb;
        c7 = c7 + fmaps[a7 + k] * fb;
    }
    let s = params.scale;
    return RowsBlock(c0 * s, c1 * s, c2 * s, c3 * s, c4 * s, c5 * s, c6 * s, c7 * s);
}

// Stores one row of four f32 values at (row, col0..col0 + 3), skipping rows and columns past P.
fn store_row_f32(e: u32, row: u32, col0: u32, v: vec4<f32>) {
    let p = params.pixels;
    if (row >= p) {
        return;
    }
    let base = (e * p + row) * params.row_words + col0;
    for (var q = 0u; q < BLOCK; q = q + 1u) {
        if (col0 + q < p) {
            volume[base + q] = bitcast<u32>(v[q]);
        }
    }
}

// Stores one row of four values as two packed f16 words (halves past P are 0).
fn store_row_f16(e: u32, row: u32, col0: u32, v: vec4<f32>) {
    let p = params.pixels;
    if (row >= p) {
        return;
    }
    let keep = vec4<f32>(
        select(0.0, 1.0, col0 < p),
        select(0.0, 1.0, col0 + 1u < p),
        select(0.0, 1.0, col0 + 2u < p),
        select(0.0, 1.0, col0 + 3u < p),
    );
    let base = (e * p + row) * params.row_words + col0 / 2u;
    let m = v * keep;
    volume[base] = pack_f16x2(m.xy);
    if (col0 + 2u < p) {
        volume[base + 1u] = pack_f16x2(m.zw);
    }
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn corr_volume_rows(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let e = wid.z;
    let row0 = rows_row0(wid, lid);
    let col0 = gid.x * BLOCK;
    let p = params.pixels;
    if (e >= params.edges || row0 >= p || col0 >= p) {
        return;
    }
    let c = rows_block(e, row0, col0);
    store_row_f32(e, row0 + 0u, col0, c.r0);
    store_row_f32(e, row0 + 1u, col0, c.r1);
    store_row_f32(e, row0 + 2u, col0, c.r2);
    store_row_f32(e, row0 + 3u, col0, c.r3);
    store_row_f32(e, row0 + 4u, col0, c.r4);
    store_row_f32(e, row0 + 5u, col0, c.r5);
    store_row_f32(e, row0 + 6u, col0, c.r6);
    store_row_f32(e, row0 + 7u, col0, c.r7);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn corr_volume_rows_f16(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let e = wid.z;
    let row0 = rows_row0(wid, lid);
    let col0 = gid.x * BLOCK;
    let p = params.pixels;
    if (e >= params.edges || row0 >= p || col0 >= p) {
        return;
    }
    let c = rows_block(e, row0, col0);
    store_row_f16(e, row0 + 0u, col0, c.r0);
    store_row_f16(e, row0 + 1u, col0, c.r1);
    store_row_f16(e, row0 + 2u, col0, c.r2);
    store_row_f16(e, row0 + 3u, col0, c.r3);
    store_row_f16(e, row0 + 4u, col0, c.r4);
    store_row_f16(e, row0 + 5u, col0, c.r5);
    store_row_f16(e, row0 + 6u, col0, c.r6);
    store_row_f16(e, row0 + 7u, col0, c.r7);
}

// f16_bits, f16_value, pack_f16x2 and unpack_f16x2 come from the common/f16.wgsl prelude.
