//! Naive f64 reference of the correlation pyramid and lookup, written straight from the
//! definitions in [`super`] (test oracle; slow, no parallelism).
//!
//! Unlike the backends, level `k` is computed directly as the `2^k × 2^k` block average of
//! level 0 (not as a cascade of 2×2 poolings), and every bilinear tap is bounds-checked on its
//! own, so the reference shares no code path with [`super::cpu`].

use super::{CorrConfig, CorrError, Edge, FAR_COORD_PX, FeatureMaps, check_coords, level_shape};

/// A pyramid in f64: `levels[k]` is `[E, H·W, (H >> k)·(W >> k)]`.
#[derive(Clone, Debug)]
pub struct RefPyramid {
    /// Edges E.
    pub edges: usize,
    /// Source height H.
    pub h: usize,
    /// Source width W.
    pub w: usize,
    /// Levels and radius.
    pub config: CorrConfig,
    /// The levels.
    pub levels: Vec<Vec<f64>>,
}

/// `C_ij` and its block-averaged levels, in f64.
pub fn build(
    fmaps: &FeatureMaps<'_>,
    edges: &[Edge],
    config: CorrConfig,
) -> Result<RefPyramid, CorrError> {
    config.validate()?;
    fmaps.check_edges(edges)?;
    let (h, w, d) = (fmaps.h(), fmaps.w(), fmaps.d());
    let hw = h * w;
    let scale = fmaps.scale_kind().factor_f64(d);
    let mut level0 = vec![0.0f64; edges.len() * hw * hw];
    for (e, edge) in edges.iter().enumerate() {
        let (fi, fj) = (fmaps.frame(edge.i), fmaps.frame(edge.j));
        for p in 0..hw {
            for q in 0..hw {
                let mut s = 0.0f64;
                for c in 0..d {
                    s += f64::from(fi[p * d + c]) * f64::from(fj[q * d + c]);
                }
                level0[(e * hw + p) * hw + q] = s * scale;
            }
        }
    }
    let mut levels = vec![level0];
    for k in 1..config.levels {
        let (h2, w2) = level_shape(h, w, k);
        let block = 1usize << k;
        let norm = 1.0 / (block * block) as f64;
        let mut lk = vec![0.0f64; edges.len() * hw * h2 * w2];
        for row in 0..edges.len() * hw {
            for y in 0..h2 {
                for x in 0..w2 {
                    let mut s = 0.0;
                    for yy in y * block..(y + 1) * block {
                        for xx in x * block..(x + 1) * block {
                            s += levels[0][row * hw + yy * w + xx];
                        }
                    }
                    lk[(row * h2 + y) * w2 + x] = s * norm;
                }
            }
        }
        levels.push(lk);
    }
    Ok(RefPyramid {
        edges: edges.len(),
        h,
        w,
        config,
        levels,
    })
}

/// Bilinear sample of one level row at `(x, y)` (cell units), each tap 0 outside.
fn bilinear(row: &[f64], h2: usize, w2: usize, x: f64, y: f64) -> f64 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let tap = |cx: f64, cy: f64| -> f64 {
        if cx >= 0.0 && cy >= 0.0 && cx < w2 as f64 && cy < h2 as f64 {
            row[cy as usize * w2 + cx as usize]
        } else {
            0.0
        }
    };
    (1.0 - fx) * (1.0 - fy) * tap(x0, y0)
        + fx * (1.0 - fy) * tap(x0 + 1.0, y0)
        + (1.0 - fx) * fy * tap(x0, y0 + 1.0)
        + fx * fy * tap(x0 + 1.0, y0 + 1.0)
}

/// The lookup in f64 at f64 coordinates `[E, H, W, 2]`; returns `[E, H, W, C]`.
pub fn lookup(pyramid: &RefPyramid, coords: &[f64]) -> Result<Vec<f64>, CorrError> {
    let (h, w, config) = (pyramid.h, pyramid.w, pyramid.config);
    let hw = h * w;
    let expected = pyramid.edges * hw * 2;
    if coords.len() != expected {
        return Err(CorrError::Shape {
            what: "reference coords",
            expected: format!("{expected} values"),
            got: format!("{} values", coords.len()),
        });
    }
    let c = config.channels();
    let r = config.radius as i32;
    let far = f64::from(FAR_COORD_PX);
    let mut out = vec![0.0f64; pyramid.edges * hw * c];
    for px in 0..pyramid.edges * hw {
        let (x, y) = (coords[2 * px], coords[2 * px + 1]);
        if !(x.abs() < far && y.abs() < far) {
            continue;
        }
        for (k, level) in pyramid.levels.iter().enumerate() {
            let (h2, w2) = level_shape(h, w, k);
            let cells = h2 * w2;
            let row = &level[px * cells..(px + 1) * cells];
            let div = f64::from(1u32 << k);
            for ox in -r..=r {
                for oy in -r..=r {
                    let v = bilinear(
                        row,
                        h2,
                        w2,
                        x / div + f64::from(ox),
                        y / div + f64::from(oy),
                    );
                    out[px * c + config.channel(k, ox, oy)] = v;
                }
            }
        }
    }
    Ok(out)
}

/// f32 coordinates widened to f64 (helper for tests), after a shape check.
pub fn widen_coords(
    coords: &[f32],
    edges: usize,
    h: usize,
    w: usize,
) -> Result<Vec<f64>, CorrError> {
    check_coords(coords, edges, h, w)?;
    Ok(coords.iter().map(|&v| f64::from(v)).collect())
}

/// Largest deviations of a backend from the f64 reference on one problem.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BackendErrors {
    /// Largest `|backend − ref| / (1 + |ref|)` over every pyramid level.
    pub pyramid: f64,
    /// The same over the stored-path lookup output.
    pub lookup: f64,
    /// The same over the on-the-fly lookup output.
    pub alt: f64,
    /// The same between the on-the-fly and the stored lookup of the backend itself.
    pub alt_vs_stored: f64,
    /// Largest `|ref|` seen in the lookup (so that a test can tell a zero output from a match).
    pub lookup_max_abs: f64,
}

/// Largest `|a − b| / (1 + |b|)`.
pub fn max_mixed_error(a: &[f32], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (f64::from(x) - y).abs() / (1.0 + y.abs()))
        .fold(0.0, f64::max)
}

/// Runs `backend` (build, lookup, alternate lookup, readback) and measures it against the
/// reference: one test body for every [`super::CorrBackend`].
pub fn backend_errors<B: super::CorrBackend>(
    backend: &B,
    fmaps: &FeatureMaps<'_>,
    edges: &[Edge],
    coords: &[f32],
) -> Result<BackendErrors, CorrError> {
    let config = backend.config();
    let reference = build(fmaps, edges, config)?;
    let ref_out = lookup(
        &reference,
        &widen_coords(coords, edges.len(), fmaps.h(), fmaps.w())?,
    )?;
    let pyramid = backend.build(fmaps, edges)?;
    let host = backend.to_host(&pyramid)?;
    if host.levels.len() != reference.levels.len() {
        return Err(CorrError::Pyramid(format!(
            "backend has {} levels, reference {}",
            host.levels.len(),
            reference.levels.len()
        )));
    }
    let mut pyramid_err = 0.0f64;
    for (k, (a, b)) in host.levels.iter().zip(&reference.levels).enumerate() {
        if a.data.len() != b.len() {
            return Err(CorrError::Pyramid(format!(
                "level {k}: backend has {} values, reference {}",
                a.data.len(),
                b.len()
            )));
        }
        pyramid_err = pyramid_err.max(max_mixed_error(&a.data, b));
    }
    let out = backend.lookup(&pyramid, coords)?;
    let alt = backend.lookup_alt(fmaps, edges, coords)?;
    let out64: Vec<f64> = out.iter().map(|&v| f64::from(v)).collect();
    Ok(BackendErrors {
        pyramid: pyramid_err,
        lookup: max_mixed_error(&out, &ref_out),
        alt: max_mixed_error(&alt, &ref_out),
        alt_vs_stored: max_mixed_error(&alt, &out64),
        lookup_max_abs: ref_out.iter().fold(0.0, |m, v| m.max(v.abs())),
    })
}

/// Far-outside coordinate used by [`stress_coords`], pixels (finite, beyond every map).
const STRESS_FAR_PX: f32 = 1.0e4;
/// Beyond [`FAR_COORD_PX`], used by [`stress_coords`].
const STRESS_HUGE_PX: f32 = 3.0e7;
/// How far past the border [`stress_coords`] scatters its border cases, pixels.
const STRESS_BORDER_PX: f32 = 4.0;

/// Deterministic random features `[frames, h, w, d]`, uniform in `[−1, 1)`.
pub fn random_features(seed: u64, frames: usize, h: usize, w: usize, d: usize) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..frames * h * w * d)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect()
}

/// Deterministic coordinates `[edges, h, w, 2]` mixing the hard cases: for each pixel, by
/// `pixel % 8`: 0–2 sub-pixel flow around the pixel itself, 3 near or past a border,
/// 4 exact integers (one-sided gradient case), 5 far outside (`±1e4`), 6 beyond
/// [`FAR_COORD_PX`], 7 uniform over the map with a margin of the window radius.
pub fn stress_coords(seed: u64, edges: usize, h: usize, w: usize) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (wf, hf) = (w as f32, h as f32);
    let mut out = Vec::with_capacity(edges * h * w * 2);
    for _ in 0..edges {
        for v in 0..h {
            for u in 0..w {
                let (uf, vf) = (u as f32, v as f32);
                let case = (v * w + u) % 8;
                let (x, y) = match case {
                    0..=2 => (
                        uf + rng.random_range(-2.5f32..2.5),
                        vf + rng.random_range(-2.5f32..2.5),
                    ),
                    3 => {
                        let b = STRESS_BORDER_PX;
                        let x = if rng.random_bool(0.5) {
                            rng.random_range(-b..b)
                        } else {
                            wf - 1.0 + rng.random_range(-b..b)
                        };
                        (x, rng.random_range(-b..hf + b))
                    }
                    4 => (
                        rng.random_range(-3i32..w as i32 + 3) as f32,
                        rng.random_range(-3i32..h as i32 + 3) as f32,
                    ),
                    5 => (
                        if rng.random_bool(0.5) {
                            STRESS_FAR_PX
                        } else {
                            -STRESS_FAR_PX
                        },
                        rng.random_range(0.0..hf),
                    ),
                    6 => (STRESS_HUGE_PX, -STRESS_HUGE_PX),
                    _ => (rng.random_range(-1.0..wf), rng.random_range(-1.0..hf)),
                };
                out.push(x);
                out.push(y);
            }
        }
    }
    out
}

/// Largest synthetic flow of the benchmark coordinates, pixels.
pub const FLOW_PX: f32 = 4.0;

/// Coordinates `[E, H, W, 2]`: each pixel plus a deterministic flow within ±[`FLOW_PX`].
pub fn bench_coords(edges: usize, h: usize, w: usize) -> Vec<f32> {
    /// Golden-ratio increment: a low-discrepancy sequence in [0, 1).
    const PHI: f32 = 0.618_034;
    let mut out = Vec::with_capacity(edges * h * w * 2);
    let mut t = 0.0f32;
    for _ in 0..edges {
        for v in 0..h {
            for u in 0..w {
                t = (t + PHI).fract();
                let s = (t + PHI).fract();
                out.push(u as f32 + FLOW_PX * (2.0 * t - 1.0));
                out.push(v as f32 + FLOW_PX * (2.0 * s - 1.0));
            }
        }
    }
    out
}
