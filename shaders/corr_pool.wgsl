// corr_pool.wgsl: one pyramid level from the previous one: 2 × 2 average pooling of the last
// two dims with floor sizes (DROID-SLAM §3.1, avg_pool2d(kernel 2, stride 2)).
//
// Host: src/corr/gpu.rs (GpuCorr). 1D dispatch over `items`, split over (x, y) when needed:
// item i = gid.x + gid.y · num_workgroups.x · CORR_POOL_WG_SIZE.
// `corr_pool`: one item per output cell (f32 words, bitcast). `corr_pool_f16`: one item per
// output word (two cells, pack_f16x2; the half past the row end is 0).

// Workgroup size. Keep in sync with POOL_WG_SIZE in src/corr/gpu.rs.
const CORR_POOL_WG_SIZE: u32 = 64u;

// Keep in sync with src/gpu/gpu_data.rs (CorrPoolParams).
struct CorrPoolParams {
    // Work items: rows · dst_w · dst_h (f32) or rows · dst_row_words (f16).
    items: u32,
    // Cells per source row line (width of the source level).
    src_w: u32,
    // Words per source row.
    src_row_words: u32,
    // Output cell grid.
    dst_h: u32,
    dst_w: u32,
    // Words per output row.
    dst_row_words: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> params: CorrPoolParams;
// [rows, src_row_words] u32 words (f32 bits or packed f16 pairs).
@group(0) @binding(1) var<storage, read> src: array<u32>;
// [rows, dst_row_words] u32 words.
@group(0) @binding(2) var<storage, read_write> dst: array<u32>;

fn src_f32(row: u32, cell: u32) -> f32 {
    return bitcast<f32>(src[row * params.src_row_words + cell]);
}

fn src_f16(row: u32, cell: u32) -> f32 {
    let pair = unpack_f16x2(src[row * params.src_row_words + cell / 2u]);
    return select(pair.x, pair.y, (cell & 1u) == 1u);
}

fn item_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * CORR_POOL_WG_SIZE;
}

@compute @workgroup_size(CORR_POOL_WG_SIZE)
fn corr_pool(@builtin(global_invocation_id) gid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = item_index(gid, nwg);
    if (i >= params.items) {
        return;
    }
    let cells = params.dst_h * params.dst_w;
    let row = i / cells;
    let cell = i % cells;
    let y = cell / params.dst_w;
    let x = cell % params.dst_w;
    let c00 = (2u * y) * params.src_w + 2u * x;
    let c10 = c00 + params.src_w;
    let v = 0.25 * ((src_f32(row, c00) + src_f32(row, c00 + 1u))
        + (src_f32(row, c10) + src_f32(row, c10 + 1u)));
    dst[row * params.dst_row_words + cell] = bitcast<u32>(v);
}

fn pooled_f16(row: u32, cell: u32) -> f32 {
    let y = cell / params.dst_w;
    let x = cell % params.dst_w;
    let c00 = (2u * y) * params.src_w + 2u * x;
    let c10 = c00 + params.src_w;
    return 0.25 * ((src_f16(row, c00) + src_f16(row, c00 + 1u))
        + (src_f16(row, c10) + src_f16(row, c10 + 1u)));
}

@compute @workgroup_size(CORR_POOL_WG_SIZE)
fn corr_pool_f16(@builtin(global_invocation_id) gid: vec3<u32>,
                 @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = item_index(gid, nwg);
    if (i >= params.items) {
        return;
    }
    let cells = params.dst_h * params.dst_w;
    let row = i / params.dst_row_words;
    let word = i % params.dst_row_words;
    let c0 = 2u * word;
    let v0 = pooled_f16(row, c0);
    var v1 = 0.0;
    if (c0 + 1u < cells) {
        v1 = pooled_f16(row, c0 + 1u);
    }
    dst[row * params.dst_row_words + word] = pack_f16x2(vec2<f32>(v0, v1));
}

// f16_bits, f16_value, pack_f16x2 and unpack_f16x2 come from the common/f16.wgsl prelude.
