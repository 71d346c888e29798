// corr_alt.wgsl: the on-the-fly ("alternate") correlation lookup (DROID-SLAM §3.1): the volume
// is never stored; each window cell is s · <f_i(p), pool_k(f_j)(cell)>, correlated
// directly with the 2 × 2-cascade average-pooled target features.
//
// Host: src/corr/gpu.rs (GpuCorr). Two entry points sharing CorrAltParams:
// - `corr_pool_fmap`: level k of the feature pyramid from level k − 1, in place in `fpyr`;
//   one item per (frame, cell, vec4 channel group).
// - `corr_alt`: one level of the lookup; one item per source pixel of the chunk, same output
//   layout and channel order as corr_sample.wgsl.
// 1D dispatch split over (x, y): item i = gid.x + gid.y · num_workgroups.x · WG.

// Workgroup size. Keep in sync with ALT_WG_SIZE in src/corr/gpu.rs.
const CORR_ALT_WG_SIZE: u32 = 64u;
// Keep in sync with FAR_COORD_PX in src/corr/mod.rs.
const FAR_COORD_PX: f32 = 1.0e7;

// Keep in sync with src/gpu/gpu_data.rs (CorrAltParams).
struct CorrAltParams {
    // Work items of this dispatch.
    items: u32,
    // Source pixels per frame P.
    pixels: u32,
    // D / 4.
    dim4: u32,
    // vec4 words per frame in `fpyr` (Σ_k cells_k · D / 4).
    frame_stride: u32,
    // Offset (vec4 words, within a frame) of the level read (pool: k − 1; alt: k).
    src_offset: u32,
    // Width of the level read.
    src_w: u32,
    // Offset of the level written by corr_pool_fmap.
    dst_offset: u32,
    // Cell grid of level k.
    h2: u32,
    w2: u32,
    // Lookup radius r.
    radius: u32,
    // Channels per output pixel C.
    channels: u32,
    // First channel of level k.
    chan_offset: u32,
    // The maps' correlation scale s (1 / sqrt(D) by default).
    scale: f32,
    // 1 / 2^k.
    inv_scale: f32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> params: CorrAltParams;
// [F_chunk, Σ_k cells_k, D / 4] vec4<f32>: feature pyramid of the chunk's frames (level 0 =
// the feature map).
@group(0) @binding(1) var<storage, read_write> fpyr: array<vec4<f32>>;
// [E_chunk] (i, j) local frame indices.
@group(0) @binding(2) var<storage, read> edges: array<vec2<u32>>;
// [E_chunk · P] (x, y) in level-0 pixels.
@group(0) @binding(3) var<storage, read> coords: array<vec2<f32>>;
// [E_chunk · P, channels] f32.
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

fn item_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * CORR_ALT_WG_SIZE;
}

@compute @workgroup_size(CORR_ALT_WG_SIZE)
fn corr_pool_fmap(@builtin(global_invocation_id) gid: vec3<u32>,
                  @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = item_index(gid, nwg);
    if (i >= params.items) {
        return;
    }
    let per_frame = params.h2 * params.w2 * params.dim4;
    let frame = i / per_frame;
    let rest = i % per_frame;
    let cell = rest / params.dim4;
    let ch = rest % params.dim4;
    let y = cell / params.w2;
    let x = cell % params.w2;
    let fbase = frame * params.frame_stride;
    let s00 = fbase + params.src_offset + ((2u * y) * params.src_w + 2u * x) * params.dim4 + ch;
    let s10 = s00 + params.src_w * params.dim4;
    let d4 = params.dim4;
    let v = 0.25 * ((fpyr[s00] + fpyr[s00 + d4]) + (fpyr[s10] + fpyr[s10 + d4]));
    fpyr[fbase + params.dst_offset + cell * d4 + ch] = v;
}

// s · <f_i(p), pool_k(f_j)(x, y)>, 0 outside the level.
fn corr_cell(a_base: u32, b_frame: u32, x: i32, y: i32) -> f32 {
    if (x < 0 || y < 0 || x >= i32(params.w2) || y >= i32(params.h2)) {
        return 0.0;
    }
    let b_base = b_frame * params.frame_stride + params.src_offset
        + (u32(y) * params.w2 + u32(x)) * params.dim4;
    var acc = vec4<f32>(0.0);
    for (var k = 0u; k < params.dim4; k = k + 1u) {
        acc = acc + fpyr[a_base + k] * fpyr[b_base + k];
    }
    return (acc.x + acc.y + acc.z + acc.w) * params.scale;
}

// The largest window side + 1 (2 · MAX_RADIUS + 2). Keep in sync with MAX_RADIUS in
// src/corr/mod.rs.
const MAX_GRID_SIDE: u32 = 16u;

@compute @workgroup_size(CORR_ALT_WG_SIZE)
fn corr_alt(@builtin(global_invocation_id) gid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = item_index(gid, nwg);
    if (i >= params.items) {
        return;
    }
    let e = i / params.pixels;
    let p = i % params.pixels;
    let edge = edges[e];
    let s = 2u * params.radius + 1u;
    let base = i * params.channels + params.chan_offset;
    let c = coords[i];
    let far = !(abs(c.x) < FAR_COORD_PX && abs(c.y) < FAR_COORD_PX) || params.h2 == 0u
        || params.w2 == 0u;
    if (far) {
        for (var n = 0u; n < s * s; n = n + 1u) {
            out[base + n] = 0.0;
        }
        return;
    }
    let q = c * params.inv_scale;
    let q0 = floor(q);
    let fr = q - q0;
    let r = i32(params.radius);
    let bx = i32(q0.x) - r;
    let by = i32(q0.y) - r;
    let a_base = edge.x * params.frame_stride + p * params.dim4;
    // Two rows of correlation cells (y = by + b and by + b + 1), sliding down the window.
    var top: array<f32, MAX_GRID_SIDE>;
    var bot: array<f32, MAX_GRID_SIDE>;
    for (var a = 0u; a <= s; a = a + 1u) {
        top[a] = corr_cell(a_base, edge.y, bx + i32(a), by);
    }
    for (var b = 0u; b < s; b = b + 1u) {
        for (var a = 0u; a <= s; a = a + 1u) {
            bot[a] = corr_cell(a_base, edge.y, bx + i32(a), by + i32(b) + 1);
        }
        for (var a = 0u; a < s; a = a + 1u) {
            let v = (1.0 - fr.x) * (1.0 - fr.y) * top[a] + fr.x * (1.0 - fr.y) * top[a + 1u]
                + (1.0 - fr.x) * fr.y * bot[a] + fr.x * fr.y * bot[a + 1u];
            out[base + a * s + b] = v;
        }
        top = bot;
    }
}
