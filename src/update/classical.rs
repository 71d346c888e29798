//! The weight-free update operator: flow revision from the correlation pyramid, refined
//! photometrically, with a confidence from peak sharpness and photometric agreement.
//!
//! Per edge and source pixel, with the correlation window of level `k` sampled around the
//! current reprojection (`(2r+1)²` values, offsets `o ∈ [−r, r]²` of `2^k` grid pixels):
//! 1. **Coarse-to-fine peak.** From the finest level up, the first level whose window maximum
//!    lies strictly inside the window gives the revision `2^k · (o* + s)`, where `s` is the
//!    sub-pixel vertex of a parabola through the maximum and its two neighbours along each
//!    axis. When no level has an interior maximum, the coarsest level's maximum is used with a
//!    low confidence ([`ClassicalConfig::border_weight`]).
//! 2. **Sharpness.** `σ_corr = smoothstep(ĉ, c_lo, c_hi)` of the peak's cosine
//!    `ĉ = √D · C(o*)` (features are unit vectors, so `√D · C` is a cosine).
//! 3. **Photometric refinement** (when images are given): a few Lucas–Kanade steps of the
//!    source cell's `s x s` patch against the target image at full resolution
//!    ([`super::photometric`]), accepted when it stays within
//!    [`ClassicalConfig::max_refine_cells`] of the correlation estimate; its normalised
//!    cross-correlation gives `σ_photo = smoothstep(ncc, n_lo, n_hi)`.
//! 4. **Confidence** `w = σ_photo · (b + (1 − b) σ_corr)` with `b =`
//!    [`ClassicalConfig::corr_weight_floor`] (or `σ_corr` alone without images), the same for
//!    x and y. Invalid reprojections get `w = 0`.
//! 5. **Damping** `η =` [`ClassicalConfig::eta`] for every pixel.
//!
//! Forward–backward consistency is checked by the system, which has both directions of an
//! edge pair (see `slam`).

use super::photometric::refine_cell;
use super::{UpdateError, UpdateInput, UpdateOperator, UpdateOutput, check_len};
use crate::corr::{AltLevels, peak_is_interior, window_peak};
use rayon::prelude::*;

/// Default lower edge of the peak-cosine smoothstep.
pub const DEFAULT_PEAK_COS_LO: f32 = 0.3;
/// Default upper edge of the peak-cosine smoothstep.
pub const DEFAULT_PEAK_COS_HI: f32 = 0.9;
/// Default lower edge of the NCC smoothstep.
pub const DEFAULT_NCC_LO: f32 = 0.8;
/// Default upper edge of the NCC smoothstep.
pub const DEFAULT_NCC_HI: f32 = 0.98;
/// Default LK iterations per update.
pub const DEFAULT_REFINE_ITERATIONS: usize = 6;
/// Default largest LK departure from the correlation estimate, grid cells.
pub const DEFAULT_MAX_REFINE_CELLS: f32 = 1.0;
/// Default confidence of a peak on the window border of the coarsest level.
pub const DEFAULT_BORDER_WEIGHT: f32 = 0.05;
/// Default share of the confidence that does not depend on the correlation peak.
pub const DEFAULT_CORR_WEIGHT_FLOOR: f32 = 0.5;
/// Default inverse-depth damping `η` (DROID-SLAM's network predicts it; this is a constant
/// of the same order as its typical output).
pub const DEFAULT_ETA: f32 = 1e-3;

/// Settings of [`ClassicalOperator`] (see the module docs for the symbols).
#[derive(
    Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(default, deny_unknown_fields)]
pub struct ClassicalConfig {
    /// `c_lo` (default [`DEFAULT_PEAK_COS_LO`]).
    pub peak_cos_lo: f32,
    /// `c_hi` (default [`DEFAULT_PEAK_COS_HI`]).
    pub peak_cos_hi: f32,
    /// `n_lo` (default [`DEFAULT_NCC_LO`]).
    pub ncc_lo: f32,
    /// `n_hi` (default [`DEFAULT_NCC_HI`]).
    pub ncc_hi: f32,
    /// LK steps per update; 0 turns the photometric refinement off (default
    /// [`DEFAULT_REFINE_ITERATIONS`]).
    pub refine_iterations: usize,
    /// Largest LK departure from the correlation estimate, grid cells (default
    /// [`DEFAULT_MAX_REFINE_CELLS`]).
    pub max_refine_cells: f32,
    /// Confidence of a border peak (default [`DEFAULT_BORDER_WEIGHT`]).
    pub border_weight: f32,
    /// `b` (default [`DEFAULT_CORR_WEIGHT_FLOOR`]).
    pub corr_weight_floor: f32,
    /// `η` (default [`DEFAULT_ETA`]).
    pub eta: f32,
}

impl Default for ClassicalConfig {
    fn default() -> Self {
        Self {
            peak_cos_lo: DEFAULT_PEAK_COS_LO,
            peak_cos_hi: DEFAULT_PEAK_COS_HI,
            ncc_lo: DEFAULT_NCC_LO,
            ncc_hi: DEFAULT_NCC_HI,
            refine_iterations: DEFAULT_REFINE_ITERATIONS,
            max_refine_cells: DEFAULT_MAX_REFINE_CELLS,
            border_weight: DEFAULT_BORDER_WEIGHT,
            corr_weight_floor: DEFAULT_CORR_WEIGHT_FLOOR,
            eta: DEFAULT_ETA,
        }
    }
}

impl ClassicalConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), UpdateError> {
        let bad = |field: &'static str, expected: &'static str, v: f32| UpdateError::Config {
            field,
            expected,
            value: v.to_string(),
        };
        // Negated comparisons on purpose: NaN settings are rejected too.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(self.peak_cos_lo < self.peak_cos_hi) {
            return Err(bad("peak_cos_lo", "< peak_cos_hi", self.peak_cos_lo));
        }
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(self.ncc_lo < self.ncc_hi) {
            return Err(bad("ncc_lo", "< ncc_hi", self.ncc_lo));
        }
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        if !(self.max_refine_cells > 0.0) {
            return Err(bad("max_refine_cells", "> 0", self.max_refine_cells));
        }
        for (f, v) in [
            ("border_weight", self.border_weight),
            ("corr_weight_floor", self.corr_weight_floor),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(bad(f, "in [0, 1]", v));
            }
        }
        if !(self.eta >= 0.0 && self.eta.is_finite()) {
            return Err(bad("eta", "finite and >= 0", self.eta));
        }
        Ok(())
    }
}

/// The weight-free operator (see the module docs).
#[derive(Clone, Debug, Default)]
pub struct ClassicalOperator {
    config: ClassicalConfig,
}

fn smoothstep(x: f32, lo: f32, hi: f32) -> f32 {
    let t = ((x - lo) / (hi - lo)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Vertex of the parabola through `(−1, a), (0, b), (1, c)`, clamped to `[−½, ½]`.
fn parabola_vertex(a: f32, b: f32, c: f32) -> f32 {
    let den = a - 2.0 * b + c;
    if den < 0.0 {
        (0.5 * (a - c) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    }
}

/// The revision (grid pixels), whether the peak was interior, and the peak cosine.
fn corr_peak(corr: &[f32], levels: usize, radius: usize, cos_scale: f32) -> ([f32; 2], bool, f32) {
    let side = 2 * radius + 1;
    let len = side * side;
    let r = radius as i32;
    let at = |level: usize, ox: i32, oy: i32| {
        corr[level * len + ((ox + r) as usize) * side + (oy + r) as usize]
    };
    let mut fallback = ([0.0; 2], false, 0.0);
    for level in 0..levels {
        let window = &corr[level * len..(level + 1) * len];
        let (best, peak) = window_peak(window);
        let ox = (best / side) as i32 - r;
        let oy = (best % side) as i32 - r;
        let scale = (1u32 << level) as f32;
        if peak_is_interior(best, radius) {
            let sx = parabola_vertex(at(level, ox - 1, oy), peak, at(level, ox + 1, oy));
            let sy = parabola_vertex(at(level, ox, oy - 1), peak, at(level, ox, oy + 1));
            return (
                [scale * (ox as f32 + sx), scale * (oy as f32 + sy)],
                true,
                peak * cos_scale,
            );
        }
        fallback = (
            [scale * ox as f32, scale * oy as f32],
            false,
            peak * cos_scale,
        );
    }
    fallback
}

impl ClassicalOperator {
    /// An operator with the given settings.
    pub fn new(config: ClassicalConfig) -> Result<Self, UpdateError> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The settings.
    pub fn config(&self) -> &ClassicalConfig {
        &self.config
    }
}

impl UpdateOperator for ClassicalOperator {
    fn name(&self) -> &str {
        "classical"
    }

    /// The peak search (module docs, step 1) stops at the first level with an interior
    /// maximum.
    fn alt_levels(&self) -> AltLevels {
        AltLevels::UntilInteriorPeak
    }

    /// Every pixel is handled on its own (module docs), and the operator keeps no state.
    fn pixelwise(&self) -> bool {
        true
    }

    fn update(&mut self, input: &UpdateInput<'_>) -> Result<UpdateOutput, UpdateError> {
        let (e, h, w) = (input.edges, input.height, input.width);
        let hw = h * w;
        let c = input.corr_config.channels();
        check_len("corr", input.corr.len(), e * hw * c, "[E, H, W, C]")?;
        check_len("coords", input.coords.len(), e * hw * 2, "[E, H, W, 2]")?;
        check_len("valid", input.valid.len(), e * hw, "[E, H, W]")?;
        if let Some(images) = input.images {
            check_len("images", images.len(), e, "[E]")?;
        }
        let cfg = self.config;
        // Correlations are <f_i, f_j> / sqrt(D) of unit features: sqrt(D) C is the cosine.
        let cos_scale = (input.feature_dim.max(1) as f32).sqrt();
        let levels = input.corr_config.levels;
        let radius = input.corr_config.radius;
        let mut delta = vec![0.0f32; e * hw * 2];
        let mut weight = vec![0.0f32; e * hw * 2];
        delta
            .par_chunks_mut(2 * w)
            .zip(weight.par_chunks_mut(2 * w))
            .enumerate()
            .for_each(|(row, (d_row, w_row))| {
                let edge = row / h;
                let y = row % h;
                for x in 0..w {
                    let p = edge * hw + y * w + x;
                    if !input.valid[p] {
                        continue;
                    }
                    let corr = &input.corr[p * c..(p + 1) * c];
                    let (rev, interior, peak_cos) = corr_peak(corr, levels, radius, cos_scale);
                    let coords = [input.coords[2 * p], input.coords[2 * p + 1]];
                    let mut target = [coords[0] + rev[0], coords[1] + rev[1]];
                    let sigma_corr = if interior {
                        smoothstep(peak_cos, cfg.peak_cos_lo, cfg.peak_cos_hi)
                    } else {
                        cfg.border_weight
                    };
                    let mut conf = sigma_corr;
                    if let (Some(images), true) = (input.images, cfg.refine_iterations > 0) {
                        let img = images[edge];
                        conf = match refine_cell(
                            img.source,
                            img.target,
                            input.stride,
                            x,
                            y,
                            target,
                            cfg.refine_iterations,
                        ) {
                            Some(r)
                                if (r.coord[0] - target[0]).abs() <= cfg.max_refine_cells
                                    && (r.coord[1] - target[1]).abs() <= cfg.max_refine_cells =>
                            {
                                target = r.coord;
                                smoothstep(r.ncc, cfg.ncc_lo, cfg.ncc_hi)
                                    * (cfg.corr_weight_floor
                                        + (1.0 - cfg.corr_weight_floor) * sigma_corr)
                            }
                            _ => sigma_corr * cfg.border_weight,
                        };
                    }
                    d_row[2 * x] = target[0] - coords[0];
                    d_row[2 * x + 1] = target[1] - coords[1];
                    w_row[2 * x] = conf;
                    w_row[2 * x + 1] = conf;
                }
            });
        Ok(UpdateOutput {
            delta,
            weight,
            eta: vec![cfg.eta; e * hw],
        })
    }
}
