// corr_sample.wgsl: lookup of one pyramid level (DROID-SLAM §3.1): for each source pixel,
// the (2r + 1)² bilinear samples around coords / 2^k, 0 for cells outside the map.
//
// Host: src/corr/gpu.rs (GpuCorr), one dispatch per level. 1D dispatch over `items` source
// pixels, split over (x, y) when needed: item i = gid.x + gid.y · num_workgroups.x · WG.
// Channel order (same as src/corr/cpu.rs): out[i · channels + chan_offset + a · S + b] is
// the sample at offset (ox, oy) = (a − r, b − r), S = 2r + 1.
// `corr_sample` reads f32 words (bitcast); `corr_sample_f16` reads packed f16 pairs.

// Workgroup size. Keep in sync with SAMPLE_WG_SIZE in src/corr/gpu.rs.
const CORR_SAMPLE_WG_SIZE: u32 = 64u;
// Coordinates at or beyond this magnitude read 0. Keep in sync with FAR_COORD_PX in
// src/corr/mod.rs.
const FAR_COORD_PX: f32 = 1.0e7;

// Keep in sync with src/gpu/gpu_data.rs (CorrSampleParams).
struct CorrSampleParams {
    // Source pixels in this chunk (E_chunk · P).
    items: u32,
    // Cell grid of this level.
    h2: u32,
    w2: u32,
    // Words per volume row at this level.
    row_words: u32,
    // Lookup radius r.
    radius: u32,
    // Channels per output pixel C.
    channels: u32,
    // First channel of this level (k · S²).
    chan_offset: u32,
    // 1 / 2^k.
    inv_scale: f32,
}

@group(0) @binding(0) var<uniform> params: CorrSampleParams;
// [E_chunk · P, row_words] u32 words of this level.
@group(0) @binding(1) var<storage, read> level: array<u32>;
// [E_chunk · P] (x, y) in level-0 pixels.
@group(0) @binding(2) var<storage, read> coords: array<vec2<f32>>;
// [E_chunk · P, channels] f32.
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn cell_f32(row: u32, x: i32, y: i32) -> f32 {
    if (x < 0 || y < 0 || x >= i32(params.w2) || y >= i32(params.h2)) {
        return 0.0;
    }
    return bitcast<f32>(level[row * params.row_words + u32(y) * params.w2 + u32(x)]);
}

fn cell_f16(row: u32, x: i32, y: i32) -> f32 {
    if (x < 0 || y < 0 || x >= i32(params.w2) || y >= i32(params.h2)) {
        return 0.0;
    }
    let cell = u32(y) * params.w2 + u32(x);
    let pair = unpack_f16x2(level[row * params.row_words + cell / 2u]);
    return select(pair.x, pair.y, (cell & 1u) == 1u);
}

fn item_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * CORR_SAMPLE_WG_SIZE;
}

// Bilinear weights (w00, w01, w10, w11) and the window's top-left cell, or far = true.
struct Footprint {
    w: vec4<f32>,
    bx: i32,
    by: i32,
    far: bool,
}

fn footprint(p: vec2<f32>) -> Footprint {
    var f: Footprint;
    f.far = !(abs(p.x) < FAR_COORD_PX && abs(p.y) < FAR_COORD_PX) || params.h2 == 0u
        || params.w2 == 0u;
    if (f.far) {
        return f;
    }
    let q = p * params.inv_scale;
    let q0 = floor(q);
    let fr = q - q0;
    f.w = vec4<f32>((1.0 - fr.x) * (1.0 - fr.y), fr.x * (1.0 - fr.y), (1.0 - fr.x) * fr.y,
        fr.x * fr.y);
    let r = i32(params.radius);
    f.bx = i32(q0.x) - r;
    f.by = i32(q0.y) - r;
    return f;
}

@compute @workgroup_size(CORR_SAMPLE_WG_SIZE)
fn corr_sample(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = item_index(gid, nwg);
    if (i >= params.items) {
        return;
    }
    let s = 2u * params.radius + 1u;
    let base = i * params.channels + params.chan_offset;
    let f = footprint(coords[i]);
    for (var a = 0u; a < s; a = a + 1u) {
        for (var b = 0u; b < s; b = b + 1u) {
            var v = 0.0;
            if (!f.far) {
                let x = f.bx + i32(a);
                let y = f.by + i32(b);
                v = f.w.x * cell_f32(i, x, y) + f.w.y * cell_f32(i, x + 1, y)
                    + f.w.z * cell_f32(i, x, y + 1) + f.w.w * cell_f32(i, x + 1, y + 1);
            }
            out[base + a * s + b] = v;
        }
    }
}

@compute @workgroup_size(CORR_SAMPLE_WG_SIZE)
fn corr_sample_f16(@builtin(global_invocation_id) gid: vec3<u32>,
                   @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = item_index(gid, nwg);
    if (i >= params.items) {
        return;
    }
    let s = 2u * params.radius + 1u;
    let base = i * params.channels + params.chan_offset;
    let f = footprint(coords[i]);
    for (var a = 0u; a < s; a = a + 1u) {
        for (var b = 0u; b < s; b = b + 1u) {
            var v = 0.0;
            if (!f.far) {
                let x = f.bx + i32(a);
                let y = f.by + i32(b);
                v = f.w.x * cell_f16(i, x, y) + f.w.y * cell_f16(i, x + 1, y)
                    + f.w.z * cell_f16(i, x, y + 1) + f.w.w * cell_f16(i, x + 1, y + 1);
            }
            out[base + a * s + b] = v;
        }
    }
}

// f16_bits, f16_value, pack_f16x2 and unpack_f16x2 come from the common/f16.wgsl prelude.
