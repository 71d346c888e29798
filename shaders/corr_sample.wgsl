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

// --- IEEE binary16 packing in plain u32 arithmetic (round to nearest, ties to even; overflow
// saturates to ±inf; NaN is not preserved). Needs no f16 device feature. The same three
// functions appear in corr_volume.wgsl, corr_pool.wgsl and corr_sample.wgsl: keep in sync.
fn f16_bits(v: f32) -> u32 {
    let b = bitcast<u32>(v);
    let sign = (b >> 16u) & 0x8000u;
    let e = i32((b >> 23u) & 0xffu) - 112;
    let m = b & 0x7fffffu;
    if (e >= 31) {
        return sign | 0x7c00u;
    }
    if (e <= 0) {
        if (e < -10) {
            return sign;
        }
        let mm = m | 0x800000u;
        let shift = u32(14 - e);
        var h = mm >> shift;
        let rem = mm & ((1u << shift) - 1u);
        let half = 1u << (shift - 1u);
        if (rem > half || (rem == half && (h & 1u) == 1u)) {
            h = h + 1u;
        }
        return sign | h;
    }
    var h = (u32(e) << 10u) | (m >> 13u);
    let rem = m & 0x1fffu;
    if (rem > 0x1000u || (rem == 0x1000u && (h & 1u) == 1u)) {
        h = h + 1u;
    }
    return sign | h;
}

fn f16_value(h: u32) -> f32 {
    let sign = (h & 0x8000u) << 16u;
    let e = (h >> 10u) & 0x1fu;
    let m = h & 0x3ffu;
    if (e == 0u) {
        // Subnormal: m · 2^-24.
        let mag = f32(m) * 5.9604645e-8;
        return select(mag, -mag, sign != 0u);
    }
    if (e == 31u) {
        return bitcast<f32>(sign | 0x7f800000u | (m << 13u));
    }
    return bitcast<f32>(sign | ((e + 112u) << 23u) | (m << 13u));
}

// (lo, hi) → one word, lo in the low 16 bits (the layout of pack2x16float).
fn pack_f16x2(v: vec2<f32>) -> u32 {
    return f16_bits(v.x) | (f16_bits(v.y) << 16u);
}

fn unpack_f16x2(w: u32) -> vec2<f32> {
    return vec2<f32>(f16_value(w & 0xffffu), f16_value(w >> 16u));
}
