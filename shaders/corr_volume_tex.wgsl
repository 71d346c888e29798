// corr_volume_tex.wgsl: all-pairs correlation volume C = s · F_i F_jᵀ for a chunk of
// edges (DROID-SLAM §3.1), tuned for CPU adapters (lavapipe / llvmpipe), which run the
// invocations of a workgroup as SIMD lanes (8 with AVX2).
//
// Why this shape (measured on llvmpipe, Mesa 22.3, see src/corr/gpu.rs): llvmpipe turns every
// storage-buffer load into a per-lane loop with a bounds-check branch per component, uniform
// address or not, while a texel fetch is a branchless gather. So the features are read through
// a texture, and each value is fetched once per subgroup where possible:
// - Each invocation computes TEX_ROWS (32) rows × TEX_COLS (8) columns of C. The 32 rows are
//   the same for every invocation of a workgroup (WG_Y = 1, rows from the workgroup id).
// - Per step k along D (one vec4), lane l of a subgroup fetches row row0 + 8g + (l mod 8) for
//   g = 0..3, and subgroupBroadcast hands row 8g + r from lane r to every lane: 4 fetches
//   instead of 32. The 8 columns are per invocation: 8 fetches. 12 fetches per 1024
//   multiply-adds (corr_volume_rows: 12 per 128).
// - No shared memory, no barriers.
// Requirements (checked by the host): the SUBGROUP feature, subgroups of at least 8 lanes,
// WG_Y = 1 and WG_X a multiple of 8 (so every subgroup has its lanes 0..7), and no invocation
// leaves before the loop (loads are clamped; stores are skipped past P).
//
// Host: src/corr/gpu.rs (GpuCorr, VolumeKernelKind::TexRows32x8). Dispatch
// [ceil(P / (8·WG_X)), ceil(P / 32), E].
// Features: texture_2d<f32> (rgba32float) of width rows_per_line · D/4; feature row n (frame
// f, pixel p: n = f·P + p) starts at texel ((n mod rows_per_line) · D/4, n / rows_per_line),
// rows_per_line = textureDimensions(features).x / (D/4), so any D and row count fit the
// device's texture limits.
// Output words: as corr_volume.wgsl (`corr_volume_tex`: f32 bits at row·P + col;
// `corr_volume_tex_f16`: packed f16 pairs at row·row_words + col/2). The sums are those of
// corr_volume, in the same order (c + a * B per vec4 step).

// CorrVolumeParams: shaders/common/corr_volume_params.wgsl.

// Workgroup shape: WG_X a multiple of 8, WG_Y = 1 (set by the host).
override WG_X: u32 = 16u;
override WG_Y: u32 = 1u;
// Rows per invocation (shared by the subgroup). Keep in sync with TEX_ROWS in src/corr/gpu.rs.
const TEX_ROWS: u32 = 32u;
// Columns per invocation. Keep in sync with TEX_COLS in src/corr/gpu.rs.
const TEX_COLS: u32 = 8u;
// Lanes that fetch and broadcast one group of 8 rows.
const BCAST_LANES: u32 = 8u;

@group(0) @binding(0) var<uniform> params: CorrVolumeParams;
// [F_chunk · P rows, D / 4] rgba32float, rows wrapped as described above.
@group(0) @binding(1) var features: texture_2d<f32>;
// [E] (i, j): local frame indices.
@group(0) @binding(2) var<storage, read> edges: array<vec2<u32>>;
// [E, P, row_words] u32 words.
@group(0) @binding(3) var<storage, read_write> volume: array<u32>;

// Eight rows × eight columns of C: `a*` columns col0..col0 + 3, `b*` columns col0 + 4..col0 + 7,
// one field per row (no arrays, so they stay in registers / SSA values on every driver).
struct Tile8 {
    a0: vec4<f32>,
    a1: vec4<f32>,
    a2: vec4<f32>,
    a3: vec4<f32>,
    a4: vec4<f32>,
    a5: vec4<f32>,
    a6: vec4<f32>,
    a7: vec4<f32>,
    b0: vec4<f32>,
    b1: vec4<f32>,
    b2: vec4<f32>,
    b3: vec4<f32>,
    b4: vec4<f32>,
    b5: vec4<f32>,
    b6: vec4<f32>,
    b7: vec4<f32>,
}

// The first texel of feature row n.
fn row_texel(n: u32, rows_per_line: u32) -> vec2<u32> {
    return vec2<u32>((n % rows_per_line) * params.dim4, n / rows_per_line);
}

fn fetch(base: vec2<u32>, k: u32) -> vec4<f32> {
    return textureLoad(features, vec2<u32>(base.x + k, base.y), 0);
}

// One step along D: row r of the tile takes lane r's `fa`; cb0 / cb1 hold the invocation's
// columns 0..3 / 4..7 (matrix column c = feature column c).
fn tile_step(t: Tile8, fa: vec4<f32>, cb0: mat4x4<f32>, cb1: mat4x4<f32>) -> Tile8 {
    let x0 = subgroupBroadcast(fa, 0u);
    let x1 = subgroupBroadcast(fa, 1u);
    let x2 = subgroupBroadcast(fa, 2u);
    let x3 = subgroupBroadcast(fa, 3u);
    let x4 = subgroupBroadcast(fa, 4u);
    let x5 = subgroupBroadcast(fa, 5u);
    let x6 = subgroupBroadcast(fa, 6u);
    let x7 = subgroupBroadcast(fa, 7u);
    return Tile8(
        t.a0 + x0 * cb0,
        t.a1 + x1 * cb0,
        t.a2 + x2 * cb0,
        t.a3 + x3 * cb0,
        t.a4 + x4 * cb0,
        t.a5 + x5 * cb0,
        t.a6 + x6 * cb0,
        t.a7 + x7 * cb0,
        t.b0 + x0 * cb1,
        t.b1 + x1 * cb1,
        t.b2 + x2 * cb1,
        t.b3 + x3 * cb1,
        t.b4 + x4 * cb1,
        t.b5 + x5 * cb1,
        t.b6 + x6 * cb1,
        t.b7 + x7 * cb1,
    );
}

// The invocation's 32 × 8 block, already scaled: tiles[g] holds rows row0 + 8g.. + 7.
struct TexBlock {
    t0: Tile8,
    t1: Tile8,
    t2: Tile8,
    t3: Tile8,
}

fn tex_block(e: u32, row0: u32, col0: u32, lane: u32) -> TexBlock {
    let p = params.pixels;
    let d4 = params.dim4;
    let rows_per_line = textureDimensions(features).x / d4;
    let edge = edges[e];
    let last = p - 1u;
    let ai = edge.x * p;
    let r = lane % BCAST_LANES;
    let a0 = row_texel(ai + min(row0 + r, last), rows_per_line);
    let a1 = row_texel(ai + min(row0 + BCAST_LANES + r, last), rows_per_line);
    let a2 = row_texel(ai + min(row0 + 2u * BCAST_LANES + r, last), rows_per_line);
    let a3 = row_texel(ai + min(row0 + 3u * BCAST_LANES + r, last), rows_per_line);
    let bj = edge.y * p;
    let b0 = row_texel(bj + min(col0, last), rows_per_line);
    let b1 = row_texel(bj + min(col0 + 1u, last), rows_per_line);
    let b2 = row_texel(bj + min(col0 + 2u, last), rows_per_line);
    let b3 = row_texel(bj + min(col0 + 3u, last), rows_per_line);
    let b4 = row_texel(bj + min(col0 + 4u, last), rows_per_line);
    let b5 = row_texel(bj + min(col0 + 5u, last), rows_per_line);
    let b6 = row_texel(bj + min(col0 + 6u, last), rows_per_line);
    let b7 = row_texel(bj + min(col0 + 7u, last), rows_per_line);
    let z = vec4<f32>(0.0);
    let zt = Tile8(z, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z);
    var t0 = zt;
    var t1 = zt;
    var t2 = zt;
    var t3 = zt;
    for (var k = 0u; k < d4; k = k + 1u) {
        let cb0 = mat4x4<f32>(fetch(b0, k), fetch(b1, k), fetch(b2, k), fetch(b3, k));
        let cb1 = mat4x4<f32>(fetch(b4, k), fetch(b5, k), fetch(b6, k), fetch(b7, k));
        t0 = tile_step(t0, fetch(a0, k), cb0, cb1);
        t1 = tile_step(t1, fetch(a1, k), cb0, cb1);
        t2 = tile_step(t2, fetch(a2, k), cb0, cb1);
        t3 = tile_step(t3, fetch(a3, k), cb0, cb1);
    }
    return TexBlock(t0, t1, t2, t3);
}

// Stores four f32 values at (row, col0..col0 + 3), skipping rows and columns past P.
// Keep in sync with store_row_f32 in shaders/corr_volume.wgsl.
fn store_row_f32(e: u32, row: u32, col0: u32, v: vec4<f32>) {
    let p = params.pixels;
    if (row >= p) {
        return;
    }
    let base = (e * p + row) * params.row_words + col0;
    for (var q = 0u; q < 4u; q = q + 1u) {
        if (col0 + q < p) {
            volume[base + q] = bitcast<u32>(v[q]);
        }
    }
}

// Stores four values as two packed f16 words (halves past P are 0); col0 is even.
// Keep in sync with store_row_f16 in shaders/corr_volume.wgsl.
fn store_row_f16(e: u32, row: u32, col0: u32, v: vec4<f32>) {
    let p = params.pixels;
    if (row >= p || col0 >= p) {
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

// Stores four values of one row as f32 or packed f16.
fn store4(e: u32, row: u32, col0: u32, v: vec4<f32>, f16: bool) {
    if (f16) {
        store_row_f16(e, row, col0, v);
    } else {
        store_row_f32(e, row, col0, v);
    }
}

// Stores the eight rows of a tile, scaled by s. Written out row by row: a local array indexed
// in a loop would go through scratch memory on llvmpipe (measured 2x slower overall).
fn store_tile(e: u32, row0: u32, col0: u32, t: Tile8, s: f32, f16: bool) {
    let c1 = col0 + 4u;
    store4(e, row0 + 0u, col0, t.a0 * s, f16);
    store4(e, row0 + 0u, c1, t.b0 * s, f16);
    store4(e, row0 + 1u, col0, t.a1 * s, f16);
    store4(e, row0 + 1u, c1, t.b1 * s, f16);
    store4(e, row0 + 2u, col0, t.a2 * s, f16);
    store4(e, row0 + 2u, c1, t.b2 * s, f16);
    store4(e, row0 + 3u, col0, t.a3 * s, f16);
    store4(e, row0 + 3u, c1, t.b3 * s, f16);
    store4(e, row0 + 4u, col0, t.a4 * s, f16);
    store4(e, row0 + 4u, c1, t.b4 * s, f16);
    store4(e, row0 + 5u, col0, t.a5 * s, f16);
    store4(e, row0 + 5u, c1, t.b5 * s, f16);
    store4(e, row0 + 6u, col0, t.a6 * s, f16);
    store4(e, row0 + 6u, c1, t.b6 * s, f16);
    store4(e, row0 + 7u, col0, t.a7 * s, f16);
    store4(e, row0 + 7u, c1, t.b7 * s, f16);
}

fn tex_main(wid: vec3<u32>, gid: vec3<u32>, lane: u32, f16: bool) {
    let p = params.pixels;
    // Every invocation runs the loop (the broadcasts need lanes 0..7); a dispatch never has
    // z >= edges, the clamp only keeps the loads in range.
    let e = min(wid.z, params.edges - 1u);
    let row0 = wid.y * TEX_ROWS;
    let col0 = gid.x * TEX_COLS;
    let b = tex_block(e, row0, col0, lane);
    if (wid.z >= params.edges || row0 >= p || col0 >= p) {
        return;
    }
    let s = params.scale;
    store_tile(e, row0, col0, b.t0, s, f16);
    store_tile(e, row0 + BCAST_LANES, col0, b.t1, s, f16);
    store_tile(e, row0 + 2u * BCAST_LANES, col0, b.t2, s, f16);
    store_tile(e, row0 + 3u * BCAST_LANES, col0, b.t3, s, f16);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn corr_volume_tex(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    tex_main(wid, gid, lane, false);
}

@compute @workgroup_size(WG_X, WG_Y, 1)
fn corr_volume_tex_f16(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    tex_main(wid, gid, lane, true);
}

// pack_f16x2 comes from the common/f16.wgsl prelude.
