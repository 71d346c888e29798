//! A fixed, weight-free dense descriptor at 1/`stride` resolution: the stand-in for
//! DROID-SLAM's learned feature network `fnet` (DROID-SLAM §3.1, "feature extraction") when no
//! ONNX model is given.
//!
//! # Output
//! A [`FeatureMap`] of `H/s × W/s` cells (`s` = [`FeatureConfig::stride`], 8 by default, 4
//! allowed; sizes rounded down), channel-last `[H/s, W/s, D]` f32. Cell `(x, y)` describes the
//! image around its centre `(s·x + (s−1)/2, s·y + (s−1)/2)` in full-resolution pixels (pixel
//! centre of the top-left pixel at (0, 0)), which is where [`crate::geometry::Intrinsics::scaled`]
//! by `1/s` puts grid point `(x, y)`. Every vector has unit L2 norm (or is all zeros where the
//! image is exactly flat), so **the correlation `⟨f_i, f_j⟩` is a cosine in `[−1, 1]`**.
//!
//! # Construction (all steps deterministic; rows in parallel with rayon)
//! 1. Luma `I ∈ [0, 1]` (BT.601 weights for RGB).
//! 2. Local contrast normalisation, which makes the descriptor invariant to an affine exposure
//!    change `I ↦ a I + b` (a > 0):
//!    `N = (I − G_n * I) / (sqrt(G_n * I² − (G_n * I)²) + ε)`, where `G_σ *` is a separable
//!    Gaussian blur (edge pixels replicated), `σ_n = `[`FeatureConfig::norm_sigma_strides`]` · s`
//!    and `ε = `[`FeatureConfig::contrast_floor`].
//! 3. Two scales of the normalised image: fine `F = G_f * N` with
//!    `σ_f = `[`FeatureConfig::fine_sigma_strides`]` · s`, and coarse `C = G_c * N` with
//!    `σ_c = `[`FeatureConfig::coarse_factor`]` · σ_f`; gradients of the fine image by central
//!    differences, made dimensionless: `(Gx, Gy) = σ_f · ∇F`.
//! 4. `m = D/4` sampling sites: the `m` points of the half-offset lattice
//!    `((i + ½)·Δ, (j + ½)·Δ)`, `Δ = `[`FeatureConfig::site_spacing_strides`]` · s`, nearest the cell
//!    centre (ties broken by angle, so the footprint is a disc: D = 64 gives a 4 × 4 square,
//!    D = 128 an octagon of 32 sites).
//! 5. Per site `o_k` (bilinear samples): `F(c + o_k)`, `Gx(c + o_k)`, `Gy(c + o_k)` and the
//!    coarse intensity one octave out, `C(c + coarse_factor · o_k)`.
//! 6. Channel layout `[F_0..F_m | Gx_0..Gx_m | Gy_0..Gy_m | C_0..C_m]`. The two intensity groups
//!    are made zero-mean (so their cosine is a normalised cross-correlation); each of the three
//!    groups (fine intensity, fine gradient, coarse intensity) is scaled to unit norm and weighted
//!    by `1/√3`; the whole vector is renormalised to unit length.
//!
//! Sub-cell robustness comes from the smoothing (`σ_f = s/2`): a shift of half a cell keeps
//! most of the correlation, so bilinear lookups in a correlation volume are meaningful. The
//! coarse channel gives context over ~3 cells, which separates repeated texture.
//!
//! # Why D = 128 by default
//! On `densa::sim` frames (`features_report_settings` in `tests/system_parts.rs`) the true
//! match is the argmax of a 7 x 7 bilinear lookup window for more cells with D = 128 than with
//! 64 or 32, and with the largest margin over the best wrong correlation (the figures are in
//! `docs/experiments.md`). Its 32 sites (a disc of radius ~3 spacings, i.e. about 1.5 cells)
//! add context that separates repeated texture; a correlation volume costs twice as much as
//! with D = 64 (`O(D)` per pair of cells), extraction a little more. It also matches the
//! dimension of DROID-SLAM's learned `fnet`, so buffers are interchangeable. D is configurable
//! (multiple of 4); 64 is a good choice where correlation cost dominates.

use image::{GrayImage, RgbImage};
use rayon::prelude::*;

/// Default grid stride (pixels per cell), as DROID-SLAM's 1/8 feature resolution.
pub const DEFAULT_STRIDE: u32 = 8;
/// The strides accepted by [`FeatureConfig::stride`].
pub const ALLOWED_STRIDES: [u32; 2] = [4, 8];
/// Default descriptor dimension (see the module docs for the choice).
pub const DEFAULT_DIM: usize = 128;
/// Channels per sampling site (fine intensity, two gradients, coarse intensity).
pub const CHANNELS_PER_SITE: usize = 4;
/// Smallest accepted descriptor dimension.
pub const MIN_DIM: usize = 8;
/// Largest accepted descriptor dimension.
pub const MAX_DIM: usize = 512;
/// Default contrast-normalisation window σ, in strides.
pub const DEFAULT_NORM_SIGMA_STRIDES: f32 = 1.5;
/// Default fine-scale smoothing σ, in strides.
pub const DEFAULT_FINE_SIGMA_STRIDES: f32 = 0.5;
/// Default spacing of the sampling sites, in strides.
pub const DEFAULT_SITE_SPACING_STRIDES: f32 = 0.5;
/// Default ratio of the coarse scale (σ and site spread) to the fine one: one octave.
pub const DEFAULT_COARSE_FACTOR: f32 = 2.0;
/// Default floor added to the local standard deviation (luma units, `[0, 1]`): about half a
/// grey level of an 8-bit image, so that flat regions do not amplify quantisation noise.
pub const DEFAULT_CONTRAST_FLOOR: f32 = 2.0 / 255.0;
/// Largest accepted σ / spacing factor (in strides): keeps blur kernels small.
pub const MAX_SCALE_STRIDES: f32 = 8.0;
/// Gaussian kernels are truncated at this many σ.
const GAUSS_TRUNCATE_SIGMAS: f32 = 3.0;
/// BT.601 luma weights (R, G, B).
const LUMA_WEIGHTS: [f32; 3] = [0.299, 0.587, 0.114];
/// Scale from u8 to `[0, 1]`.
const U8_TO_UNIT: f32 = 1.0 / 255.0;
/// Norms below this are treated as zero (a flat group contributes nothing).
const NORM_EPS: f32 = 1e-12;
/// Number of descriptor groups with their own normalisation (fine intensity, fine gradient,
/// coarse intensity).
const GROUPS: f32 = 3.0;

/// Errors of the descriptor.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// A [`FeatureConfig`] field is out of range.
    #[error("invalid FeatureConfig.{field}: expected {expected}, got {got}")]
    InvalidConfig {
        /// The field name.
        field: &'static str,
        /// What was expected.
        expected: &'static str,
        /// The value given.
        got: String,
    },
    /// The image is smaller than one cell or its buffer has the wrong length.
    #[error("invalid image for features: expected {expected}, got {got}")]
    InvalidImage {
        /// What was expected.
        expected: String,
        /// What was given.
        got: String,
    },
}

/// Parameters of the weight-free descriptor (see the module docs for each symbol).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct FeatureConfig {
    /// Grid stride `s`, pixels per cell: 8 (DROID-SLAM's 1/8 resolution, default) or 4.
    pub stride: u32,
    /// Descriptor dimension `D`, a multiple of 4 in `8..=512` (default [`DEFAULT_DIM`]).
    pub dim: usize,
    /// Contrast-normalisation window `σ_n`, in strides (default 1.5).
    pub norm_sigma_strides: f32,
    /// Fine smoothing `σ_f`, in strides (default 0.5).
    pub fine_sigma_strides: f32,
    /// Site spacing `Δ`, in strides (default 0.5).
    pub site_spacing_strides: f32,
    /// Coarse scale over fine scale, `≥ 1` (default 2: one octave).
    pub coarse_factor: f32,
    /// `ε` added to the local standard deviation, luma units (default 2/255).
    pub contrast_floor: f32,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            stride: DEFAULT_STRIDE,
            dim: DEFAULT_DIM,
            norm_sigma_strides: DEFAULT_NORM_SIGMA_STRIDES,
            fine_sigma_strides: DEFAULT_FINE_SIGMA_STRIDES,
            site_spacing_strides: DEFAULT_SITE_SPACING_STRIDES,
            coarse_factor: DEFAULT_COARSE_FACTOR,
            contrast_floor: DEFAULT_CONTRAST_FLOOR,
        }
    }
}

impl FeatureConfig {
    /// Checks every field; the error names the field and the expected range.
    pub fn validate(&self) -> Result<(), FeatureError> {
        let bad = |field, expected, got: String| {
            Err(FeatureError::InvalidConfig {
                field,
                expected,
                got,
            })
        };
        if !ALLOWED_STRIDES.contains(&self.stride) {
            return bad("stride", "4 or 8", self.stride.to_string());
        }
        if !(MIN_DIM..=MAX_DIM).contains(&self.dim) || !self.dim.is_multiple_of(CHANNELS_PER_SITE) {
            return bad("dim", "a multiple of 4 in 8..=512", self.dim.to_string());
        }
        let scale_ok = |v: f32| v.is_finite() && v > 0.0 && v <= MAX_SCALE_STRIDES;
        if !scale_ok(self.norm_sigma_strides) {
            return bad(
                "norm_sigma_strides",
                "a value in (0, 8]",
                self.norm_sigma_strides.to_string(),
            );
        }
        if !scale_ok(self.fine_sigma_strides) {
            return bad(
                "fine_sigma_strides",
                "a value in (0, 8]",
                self.fine_sigma_strides.to_string(),
            );
        }
        if !scale_ok(self.site_spacing_strides) {
            return bad(
                "site_spacing_strides",
                "a value in (0, 8]",
                self.site_spacing_strides.to_string(),
            );
        }
        if !(self.coarse_factor.is_finite()
            && self.coarse_factor >= 1.0
            && self.coarse_factor * self.fine_sigma_strides <= MAX_SCALE_STRIDES)
        {
            return bad(
                "coarse_factor",
                "a value >= 1 with coarse_factor * fine_sigma_strides <= 8",
                self.coarse_factor.to_string(),
            );
        }
        if !(self.contrast_floor.is_finite()
            && self.contrast_floor > 0.0
            && self.contrast_floor < 1.0)
        {
            return bad(
                "contrast_floor",
                "a value in (0, 1)",
                self.contrast_floor.to_string(),
            );
        }
        Ok(())
    }
}

/// A dense descriptor map, channel-last `[height, width, dim]`.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureMap {
    /// Rows of cells (`H / stride`).
    pub height: usize,
    /// Columns of cells (`W / stride`).
    pub width: usize,
    /// Channels per cell `D`.
    pub dim: usize,
    /// `height · width · dim` values; cell `(x, y)` starts at `(y · width + x) · dim`.
    pub data: Vec<f32>,
}

impl FeatureMap {
    /// The descriptor of cell `(x, y)`, or `None` outside the grid.
    pub fn cell(&self, x: usize, y: usize) -> Option<&[f32]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let start = (y * self.width + x) * self.dim;
        self.data.get(start..start + self.dim)
    }

    /// Bilinear interpolation of the descriptors at grid coordinates `(x, y)` into `out`
    /// (length `dim`); `false` (and `out` untouched) when the 2x2 support leaves the grid or
    /// `out` has the wrong length. The result is not renormalised, so `⟨a, sample(p)⟩` equals
    /// the bilinear interpolation of the correlations, as a correlation-volume lookup gives.
    pub fn sample_bilinear(&self, x: f64, y: f64, out: &mut [f32]) -> bool {
        if out.len() != self.dim || !(x.is_finite() && y.is_finite()) {
            return false;
        }
        if self.width == 0
            || self.height == 0
            || !(0.0..=(self.width - 1) as f64).contains(&x)
            || !(0.0..=(self.height - 1) as f64).contains(&y)
        {
            return false;
        }
        let (x0, y0) = (x.floor(), y.floor());
        let (xi, yi) = (x0 as usize, y0 as usize);
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let x1 = (xi + 1).min(self.width - 1);
        let y1 = (yi + 1).min(self.height - 1);
        let corners = [
            (xi, yi, (1.0 - fx) * (1.0 - fy)),
            (x1, yi, fx * (1.0 - fy)),
            (xi, y1, (1.0 - fx) * fy),
            (x1, y1, fx * fy),
        ];
        out.iter_mut().for_each(|o| *o = 0.0);
        for (cx, cy, w) in corners {
            if let Some(c) = self.cell(cx, cy) {
                for (o, v) in out.iter_mut().zip(c) {
                    *o += w * v;
                }
            }
        }
        true
    }

    /// Memory held by the values, bytes.
    pub fn memory_bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<f32>()
    }
}

/// Dot product of two descriptors (a cosine for unit vectors).
pub fn correlation(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Grid size `(width, height)` in cells of an image of `width_px × height_px` at `stride`.
pub fn grid_size(width_px: u32, height_px: u32, stride: u32) -> (usize, usize) {
    let s = stride.max(1);
    ((width_px / s) as usize, (height_px / s) as usize)
}

/// The weight-free descriptor, with its sampling sites precomputed.
#[derive(Clone, Debug)]
pub struct FeatureExtractor {
    config: FeatureConfig,
    /// Site offsets from the cell centre, pixels.
    sites_px: Vec<[f32; 2]>,
}

impl FeatureExtractor {
    /// Validates the configuration and precomputes the sampling sites.
    pub fn new(config: &FeatureConfig) -> Result<Self, FeatureError> {
        config.validate()?;
        let spacing_px = config.site_spacing_strides * config.stride as f32;
        let sites_px = lattice_sites(config.dim / CHANNELS_PER_SITE)
            .into_iter()
            .map(|[i, j]| [i * spacing_px, j * spacing_px])
            .collect();
        Ok(Self {
            config: config.clone(),
            sites_px,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &FeatureConfig {
        &self.config
    }

    /// Site offsets from the cell centre, pixels, in descriptor order.
    pub fn sites_px(&self) -> &[[f32; 2]] {
        &self.sites_px
    }

    /// Descriptors of an RGB image (converted to BT.601 luma).
    pub fn extract_rgb(&self, image: &RgbImage) -> Result<FeatureMap, FeatureError> {
        let luma: Vec<f32> = image
            .pixels()
            .map(|p| {
                (LUMA_WEIGHTS[0] * p[0] as f32
                    + LUMA_WEIGHTS[1] * p[1] as f32
                    + LUMA_WEIGHTS[2] * p[2] as f32)
                    * U8_TO_UNIT
            })
            .collect();
        self.extract_luma(image.width() as usize, image.height() as usize, &luma)
    }

    /// Descriptors of a grayscale image.
    pub fn extract_gray(&self, image: &GrayImage) -> Result<FeatureMap, FeatureError> {
        let luma: Vec<f32> = image.pixels().map(|p| p[0] as f32 * U8_TO_UNIT).collect();
        self.extract_luma(image.width() as usize, image.height() as usize, &luma)
    }

    /// Descriptors of a row-major luma image (any affine range; `[0, 1]` expected for the
    /// default [`FeatureConfig::contrast_floor`]).
    pub fn extract_luma(
        &self,
        width: usize,
        height: usize,
        luma: &[f32],
    ) -> Result<FeatureMap, FeatureError> {
        let s = self.config.stride as usize;
        if width < s || height < s {
            return Err(FeatureError::InvalidImage {
                expected: format!("at least {s}x{s} pixels (one cell)"),
                got: format!("{width}x{height}"),
            });
        }
        if luma.len() != width * height {
            return Err(FeatureError::InvalidImage {
                expected: format!("{} luma values ({width}x{height})", width * height),
                got: format!("{} values", luma.len()),
            });
        }
        let img = Plane {
            width,
            height,
            data: luma.to_vec(),
        };
        let sf = s as f32;
        let cfg = &self.config;
        let sigma_n = cfg.norm_sigma_strides * sf;
        let sigma_f = cfg.fine_sigma_strides * sf;
        let sigma_c = cfg.coarse_factor * sigma_f;

        // Step 2: local contrast normalisation.
        let mean = img.blur(sigma_n);
        let sq = Plane {
            width,
            height,
            data: img.data.iter().map(|v| v * v).collect(),
        };
        let mean_sq = sq.blur(sigma_n);
        let floor = cfg.contrast_floor;
        let norm = Plane {
            width,
            height,
            data: img
                .data
                .par_iter()
                .zip(mean.data.par_iter().zip(mean_sq.data.par_iter()))
                .map(|(&v, (&m, &m2))| (v - m) / ((m2 - m * m).max(0.0).sqrt() + floor))
                .collect(),
        };
        // Step 3: two scales and the fine gradients.
        let fine = norm.blur(sigma_f);
        let coarse = norm.blur(sigma_c);
        let (gx, gy) = fine.gradients(sigma_f);

        // Steps 4-6: sample the sites per cell.
        let (gw, gh) = (width / s, height / s);
        let dim = cfg.dim;
        let m = self.sites_px.len();
        let half = (sf - 1.0) * 0.5;
        let coarse_factor = cfg.coarse_factor;
        // Where every site of every cell falls halfway between pixels (the default lattice
        // at both strides), each sample is the average of its 2x2 pixels ([`Plane::halfway`]).
        let offsets = self
            .sites_px
            .iter()
            .flat_map(|&[ox, oy]| [[ox, oy], [coarse_factor * ox, coarse_factor * oy]]);
        let halfway = offsets.clone().all(|[ox, oy]| {
            let (px, py) = (half + ox, half + oy);
            px - px.floor() == 0.5 && py - py.floor() == 0.5
        });
        // Cells whose samples (and their right and lower neighbours) are all inside.
        let (lo, hi) = offsets.fold(
            ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]),
            |(lo, hi), [ox, oy]| {
                (
                    [lo[0].min(ox), lo[1].min(oy)],
                    [hi[0].max(ox), hi[1].max(oy)],
                )
            },
        );
        let mut data = vec![0.0f32; gw * gh * dim];
        data.par_chunks_mut(gw * dim)
            .enumerate()
            .for_each(|(y, row)| {
                for (x, d) in row.chunks_mut(dim).enumerate() {
                    let cx = x as f32 * sf + half;
                    let cy = y as f32 * sf + half;
                    let inside = cx + lo[0] >= 0.0
                        && cy + lo[1] >= 0.0
                        && cx + hi[0] + 1.0 <= (width - 1) as f32
                        && cy + hi[1] + 1.0 <= (height - 1) as f32;
                    if halfway && inside {
                        // The same values as the bilinear samples below (weights ½ · ½).
                        let at = |px: f32, py: f32| py as usize * width + px as usize;
                        for (k, [ox, oy]) in self.sites_px.iter().enumerate() {
                            let i = at(cx + ox, cy + oy);
                            d[k] = fine.halfway(i);
                            d[m + k] = gx.halfway(i);
                            d[2 * m + k] = gy.halfway(i);
                            d[3 * m + k] = coarse
                                .halfway(at(cx + coarse_factor * ox, cy + coarse_factor * oy));
                        }
                        normalise_descriptor(d, m);
                        continue;
                    }
                    for (k, [ox, oy]) in self.sites_px.iter().enumerate() {
                        let (px, py) = (cx + ox, cy + oy);
                        d[k] = fine.bilinear(px, py);
                        d[m + k] = gx.bilinear(px, py);
                        d[2 * m + k] = gy.bilinear(px, py);
                        d[3 * m + k] =
                            coarse.bilinear(cx + coarse_factor * ox, cy + coarse_factor * oy);
                    }
                    normalise_descriptor(d, m);
                }
            });
        Ok(FeatureMap {
            height: gh,
            width: gw,
            dim,
            data,
        })
    }
}

/// Zero-mean intensity groups, per-group unit norm weighted by `1/√3`, final unit norm.
fn normalise_descriptor(d: &mut [f32], m: usize) {
    let weight = 1.0 / GROUPS.sqrt();
    for group in [0..m, 3 * m..4 * m] {
        let g = &mut d[group];
        let mean = g.iter().sum::<f32>() / m as f32;
        g.iter_mut().for_each(|v| *v -= mean);
    }
    for group in [0..m, m..3 * m, 3 * m..4 * m] {
        let g = &mut d[group];
        let n = g.iter().map(|v| v * v).sum::<f32>().sqrt();
        let scale = if n > NORM_EPS { weight / n } else { 0.0 };
        g.iter_mut().for_each(|v| *v *= scale);
    }
    let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
    if n > NORM_EPS {
        d.iter_mut().for_each(|v| *v /= n);
    }
}

/// The `m` points `(i + ½, j + ½)` of the half-offset integer lattice nearest the origin, in
/// units of the site spacing, sorted by radius then angle (deterministic, disc-shaped).
fn lattice_sites(m: usize) -> Vec<[f32; 2]> {
    // Radius (in lattice units) large enough to hold m points: the disc of radius r holds
    // about π r² points; the square of half-width r + 1 holds them all.
    let r = ((m as f64).sqrt() as i64) + 2;
    let mut pts: Vec<(i64, f64, [f32; 2])> = Vec::new();
    for j in -r..r {
        for i in -r..r {
            // Doubled coordinates are odd integers: (2i + 1, 2j + 1).
            let (a, b) = (2 * i + 1, 2 * j + 1);
            let r2 = a * a + b * b;
            let angle = (b as f64).atan2(a as f64);
            pts.push((r2, angle, [a as f32 * 0.5, b as f32 * 0.5]));
        }
    }
    pts.sort_by(|p, q| p.0.cmp(&q.0).then(p.1.total_cmp(&q.1)));
    pts.into_iter().take(m).map(|p| p.2).collect()
}

/// `row[x] += kernel[t] · src(t)[x]` for each tap `t` in order, four taps per sweep over the
/// row: every element gets the same multiplications and additions in the same order as with
/// one sweep per tap (bit-identical), with a quarter of the loads and stores of `row`.
#[inline(always)]
fn accumulate_taps<'a>(row: &mut [f32], kernel: &[f32], src: impl Fn(usize) -> &'a [f32]) {
    let full = kernel.len() - kernel.len() % 4;
    for t in (0..full).step_by(4) {
        let [k0, k1, k2, k3] = [kernel[t], kernel[t + 1], kernel[t + 2], kernel[t + 3]];
        let (s0, s1, s2, s3) = (src(t), src(t + 1), src(t + 2), src(t + 3));
        for ((((o, a), b), c), d) in row.iter_mut().zip(s0).zip(s1).zip(s2).zip(s3) {
            let mut v = *o;
            v += k0 * a;
            v += k1 * b;
            v += k2 * c;
            v += k3 * d;
            *o = v;
        }
    }
    for (t, k) in kernel.iter().enumerate().skip(full) {
        for (o, v) in row.iter_mut().zip(src(t)) {
            *o += k * v;
        }
    }
}

/// The horizontal blur of one row: `row[x] = Σ_t kernel[t] · padded[x + t]` ([`accumulate_taps`]
/// on `row`, zeroed), with `padded` the row with `radius` replicated pixels each side.
/// Compiled for AVX2+FMA too and picked at run time: the same operations in the same order,
/// so the same bits (no fused multiply-adds are formed).
#[multiversion::multiversion(targets("x86_64+avx2+fma"))]
fn blur_row(row: &mut [f32], kernel: &[f32], padded: &[f32]) {
    let w = row.len();
    accumulate_taps(row, kernel, |t| &padded[t..t + w]);
}

/// The vertical blur of output row `y` from the horizontally blurred `tmp` (`h` rows of
/// `row.len()`), rows clamped to the image, like [`blur_row`].
#[multiversion::multiversion(targets("x86_64+avx2+fma"))]
fn blur_column_row(
    row: &mut [f32],
    kernel: &[f32],
    tmp: &[f32],
    y: usize,
    radius: isize,
    h: usize,
) {
    let w = row.len();
    accumulate_taps(row, kernel, |t| {
        let sy = (y as isize + t as isize - radius).clamp(0, h as isize - 1) as usize;
        &tmp[sy * w..(sy + 1) * w]
    });
}

/// The normalised Gaussian of `sigma` truncated at [`GAUSS_TRUNCATE_SIGMAS`] (at least one
/// tap each side): its radius and its `2 · radius + 1` taps.
fn gaussian_kernel(sigma: f32) -> (isize, Vec<f32>) {
    let radius = (GAUSS_TRUNCATE_SIGMAS * sigma).ceil().max(1.0) as isize;
    let mut kernel: Vec<f32> = (-radius..=radius)
        .map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f32 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= sum);
    (radius, kernel)
}

/// A row-major f32 image plane.
struct Plane {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl Plane {
    /// Separable Gaussian blur, truncated at [`GAUSS_TRUNCATE_SIGMAS`], edges replicated.
    fn blur(&self, sigma: f32) -> Plane {
        let (radius, kernel) = gaussian_kernel(sigma);
        let (w, h) = (self.width, self.height);
        let clamp = |v: isize, n: usize| v.clamp(0, n as isize - 1) as usize;
        // Horizontal pass, on a copy of the row padded by `radius` replicated edge pixels:
        // the same sums in the same tap order as clamping every index, but the loop over x
        // has no branches and vectorises.
        let mut tmp = vec![0.0f32; w * h];
        let r = radius as usize;
        tmp.par_chunks_mut(w).enumerate().for_each_init(
            || vec![0.0f32; w + 2 * r],
            |padded, (y, row)| {
                let src = &self.data[y * w..(y + 1) * w];
                for (i, p) in padded.iter_mut().enumerate() {
                    *p = src[clamp(i as isize - radius, w)];
                }
                blur_row(row, &kernel, padded);
            },
        );
        // Vertical pass.
        let mut out = vec![0.0f32; w * h];
        out.par_chunks_mut(w)
            .enumerate()
            .for_each(|(y, row)| blur_column_row(row, &kernel, &tmp, y, radius, h));
        Plane {
            width: w,
            height: h,
            data: out,
        }
    }

    /// Central-difference gradients times `scale` (one-sided at the borders).
    fn gradients(&self, scale: f32) -> (Plane, Plane) {
        let (w, h) = (self.width, self.height);
        let at = |x: usize, y: usize| self.data[y * w + x];
        let mut gx = vec![0.0f32; w * h];
        let mut gy = vec![0.0f32; w * h];
        gx.par_chunks_mut(w)
            .zip(gy.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (rx, ry))| {
                let (y0, y1) = (y.saturating_sub(1), (y + 1).min(h - 1));
                for x in 0..w {
                    let (x0, x1) = (x.saturating_sub(1), (x + 1).min(w - 1));
                    let dx = (x1 - x0).max(1) as f32;
                    let dy = (y1 - y0).max(1) as f32;
                    rx[x] = scale * (at(x1, y) - at(x0, y)) / dx;
                    ry[x] = scale * (at(x, y1) - at(x, y0)) / dy;
                }
            });
        (
            Plane {
                width: w,
                height: h,
                data: gx,
            },
            Plane {
                width: w,
                height: h,
                data: gy,
            },
        )
    }

    /// [`Self::bilinear`] at `(x + ½, y + ½)` for the pixel `i = y · w + x`, `x < w − 1`,
    /// `y < h − 1`: the same operations with the weights ½.
    #[inline(always)]
    fn halfway(&self, i: usize) -> f32 {
        let (d, w) = (&self.data, self.width);
        let top = d[i] * 0.5 + d[i + 1] * 0.5;
        let bottom = d[i + w] * 0.5 + d[i + w + 1] * 0.5;
        top * 0.5 + bottom * 0.5
    }

    /// Bilinear sample at `(x, y)` pixels, coordinates clamped to the image.
    #[inline]
    fn bilinear(&self, x: f32, y: f32) -> f32 {
        let (w, h) = (self.width, self.height);
        let x = x.clamp(0.0, (w - 1) as f32);
        let y = y.clamp(0.0, (h - 1) as f32);
        // Non-negative after the clamp, so truncation is the floor (without a libm call).
        let (x0, y0) = (x as usize, y as usize);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let top = self.data[y0 * w + x0] * (1.0 - fx) + self.data[y0 * w + x1] * fx;
        let bottom = self.data[y1 * w + x0] * (1.0 - fx) + self.data[y1 * w + x1] * fx;
        top * (1.0 - fy) + bottom * fy
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lattice_sites_are_a_square_for_16_and_a_disc_for_32() {
        let s16 = lattice_sites(16);
        assert!(s16.iter().all(|[x, y]| x.abs() <= 1.5 && y.abs() <= 1.5));
        let s32 = lattice_sites(32);
        assert_eq!(s32.len(), 32);
        assert!(
            s32.iter()
                .all(|[x, y]| x * x + y * y <= 2.5 * 2.5 + 1.5 * 1.5 + 1e-6)
        );
        // Symmetric footprint: the offsets sum to zero.
        let (sx, sy) = s32.iter().fold((0.0, 0.0), |a, p| (a.0 + p[0], a.1 + p[1]));
        assert!(sx.abs() < 1e-6 && sy.abs() < 1e-6);
    }

    #[test]
    fn blur_is_bit_identical_to_clamped_per_tap_sums() {
        // The padded, four-taps-per-sweep passes against the plain definition: per output,
        // Σ_t k_t · src[clamp(i + t − r)] accumulated from 0 in tap order, rows then columns.
        let (w, h) = (37usize, 23usize);
        let data: Vec<f32> = (0..w * h)
            .map(|i| ((i * 7919 % 251) as f32 / 251.0).sin())
            .collect();
        let p = Plane {
            width: w,
            height: h,
            data,
        };
        for sigma in [0.7f32, 2.0, 4.0, 12.0] {
            let got = p.blur(sigma);
            let (radius, kernel) = gaussian_kernel(sigma);
            let c = |v: isize, n: usize| v.clamp(0, n as isize - 1) as usize;
            let mut tmp = vec![0.0f32; w * h];
            for y in 0..h {
                for x in 0..w {
                    let mut acc = 0.0f32;
                    for (t, k) in kernel.iter().enumerate() {
                        acc += k * p.data[y * w + c(x as isize + t as isize - radius, w)];
                    }
                    tmp[y * w + x] = acc;
                }
            }
            for y in 0..h {
                for x in 0..w {
                    let mut acc = 0.0f32;
                    for (t, k) in kernel.iter().enumerate() {
                        acc += k * tmp[c(y as isize + t as isize - radius, h) * w + x];
                    }
                    assert_eq!(
                        got.data[y * w + x].to_bits(),
                        acc.to_bits(),
                        "σ {sigma} ({x}, {y})"
                    );
                }
            }
        }
    }

    #[test]
    fn blur_keeps_a_constant_image_and_gradients_of_a_ramp() {
        let p = Plane {
            width: 20,
            height: 10,
            data: (0..200).map(|i| (i % 20) as f32).collect(),
        };
        let b = p.blur(2.0);
        // Interior of a ramp is kept by a symmetric kernel.
        assert!((b.data[5 * 20 + 10] - 10.0).abs() < 1e-4);
        let (gx, gy) = p.gradients(1.0);
        assert!((gx.data[5 * 20 + 10] - 1.0).abs() < 1e-6);
        assert!(gy.data[5 * 20 + 10].abs() < 1e-6);
    }
}
