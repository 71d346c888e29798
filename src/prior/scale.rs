//! Scale recovery: relative inverse depth → metric depth, two methods side by side.
//!
//! Notation: `rel(p)` is a relative model's output at pixel `p` (inverse-depth-like: larger =
//! nearer, known only up to an unknown affine map of `1/z`), `z_ref` the metric reference
//! (a metric model on a crop, or BA's keyframe inverse depths), `z` the recovered depth.
//!
//! ## Review method (review paper, §3.1, eqs. 1-4)
//! Every [`PriorConfig::period`]-th call the metric model runs on the crop
//! [`PriorConfig::crop`] (the paper's "cropped, structurally grounded region"):
//! - eq. 2: `dr = max(z_ref) − min(z_ref)` over the crop's valid pixels;
//! - eq. 3: `r(p) = (rel(p) − min) / ds · dr`, `ds = max − min` of `rel` over the same crop;
//!   `r` spans `[0, dr]`, so the factor it applies to the normalised map, the "scaling
//!   factor", is `dr` itself (the value of `r` at the crop's `rel` maximum).
//!   *Interpretation*: `r_avg` ("the average of recent scaling factors") is the mean of the
//!   last [`PriorConfig::window`] such factors. [`ReviewReference::Max`] uses the crop's
//!   `max(z_ref)` instead of the range, the reading that the name `depth_max` suggests.
//! - eq. 1: `depth_max_t = α · depth_max_{t−1} + (1 − α) · r_avg` (EWMA, α =
//!   [`PriorConfig::alpha`]), applied at every call `t` (the paper indexes it by frame), the
//!   first reference initialising `depth_max = r_avg`.
//! - eq. 4: `depth_norm = round(255 · (rel − min) / (max − min))` over the whole frame's
//!   valid pixels (an 8-bit image, as the paper writes it), then
//!   `z = (1 − depth_norm / 255) · depth_max`. The nearest pixel gets `z = 0`, which is
//!   marked invalid.
//!
//! **What this assumes.** `1 − depth_norm/255` inverts an inverse-depth-like map, so the
//! relative output must be near = large (Depth Anything, MiDaS). The result is *linear in
//! relative inverse depth*, whereas metric depth is its reciprocal: `z = 1/(a·rel + b)`. It is
//! exact only for the far end of the frame (and for `Max`), maps the nearest pixel to 0 m and
//! compresses everything between; it is only approximately metric when the frame's depth
//! range is small compared with its distance (`z_min ≈ z_max`). See the tests for figures.
//!
//! ## Robust method (densa)
//! A fit `1/z ≈ a · rel + b` per call against the reference pairs `(rel_i, d_i = 1/z_ref_i)`:
//! the metric crop at reference calls, else BA's keyframe inverse depths (the engine passes
//! the previous keyframe's refined depths carried into the new keyframe), so the prior stays
//! consistent with the map's own scale. It minimises the *relative* residual
//! `e_i = (a·rel_i + b − d_i) / d_i` with Huber IRLS: start from the weighted least squares
//! fit, then `[`PriorConfig::irls_iters`]` rounds with `σ = 1.4826 · median|e|`,
//! `k = huber_k · σ` and weights `w_i = min(1, k/|e_i|)`; inliers are `|e_i| ≤ k`. The
//! per-call fit is smoothed over time, `(a, b)_t = β·(a, b)_{t−1} + (1−β)·(a, b)_fit`
//! (β = [`PriorConfig::robust_alpha`]). Guards keep the previous fit (and say why in the
//! record): fewer than [`PriorConfig::min_pixels`] pairs, a singular system (`rel` constant),
//! `a ≤ 0` (the model would be far = large) or a non-finite fit. Pixels whose fitted inverse
//! depth is `≤ 0` or whose depth exceeds [`MAX_DEPTH_M`] become holes (0).

use super::PriorError;
use crate::io::DepthMap;

/// Depth beyond which a recovered value is dropped as implausible, metres.
pub const MAX_DEPTH_M: f64 = 1000.0;
/// Levels of the 8-bit normalised map of eq. 4.
pub const NORM_LEVELS: f64 = 255.0;
/// MAD → standard deviation for Gaussian residuals.
const MAD_TO_SIGMA: f64 = 1.4826;
/// Smallest usable residual scale (relative), so that an exact fit does not divide by 0.
const MIN_SIGMA: f64 = 1e-6;
/// Smallest determinant (relative to the trace squared) of the 2×2 normal equations.
const MIN_REL_DET: f64 = 1e-12;

/// Which scale recovery turns relative output into metric depth.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum ScaleMethod {
    /// The review paper's §3.1 (eqs. 1-4).
    Review,
    /// Huber IRLS fit of scale and shift in inverse depth, smoothed over time.
    Robust,
}

impl ScaleMethod {
    /// The lowercase name.
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Review => "review",
            Self::Robust => "robust",
        }
    }
}

impl std::str::FromStr for ScaleMethod {
    type Err = PriorError;
    fn from_str(s: &str) -> Result<Self, PriorError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "review" => Ok(Self::Review),
            "robust" => Ok(Self::Robust),
            _ => Err(PriorError::Input(format!(
                "unknown scale method `{s}`: expected review or robust"
            ))),
        }
    }
}

/// What eq. 1 smooths in the review method.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "snake_case")]
pub enum ReviewReference {
    /// The crop's depth range `dr` (eq. 2, as written).
    Range,
    /// The crop's largest depth (the name `depth_max`).
    Max,
}

/// A rectangle as fractions of the image: `x0, y0` top-left, `width, height` sizes, in `[0, 1]`.
#[derive(
    Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(deny_unknown_fields)]
pub struct CropFraction {
    /// Left edge, fraction of the width.
    pub x0: f64,
    /// Top edge, fraction of the height.
    pub y0: f64,
    /// Width, fraction of the width.
    pub width: f64,
    /// Height, fraction of the height.
    pub height: f64,
}

impl CropFraction {
    /// The whole image.
    pub const FULL: Self = Self {
        x0: 0.0,
        y0: 0.0,
        width: 1.0,
        height: 1.0,
    };

    /// The pixel rectangle `(x0, y0, w, h)` in an image of `width × height` (at least 1×1).
    pub fn pixels(&self, width: u32, height: u32) -> (u32, u32, u32, u32) {
        let x0 = ((self.x0 * width as f64).round() as u32).min(width.saturating_sub(1));
        let y0 = ((self.y0 * height as f64).round() as u32).min(height.saturating_sub(1));
        let w = ((self.width * width as f64).round() as u32).clamp(1, width - x0);
        let h = ((self.height * height as f64).round() as u32).clamp(1, height - y0);
        (x0, y0, w, h)
    }
}

/// Default reference period (calls).
pub const DEFAULT_PERIOD: usize = 5;
/// Default EWMA coefficient of eq. 1 (the paper gives none).
pub const DEFAULT_ALPHA: f64 = 0.8;
/// Default number of references averaged into `r_avg`.
pub const DEFAULT_WINDOW: usize = 3;
/// Default temporal smoothing of the robust fit.
pub const DEFAULT_ROBUST_ALPHA: f64 = 0.5;
/// Default Huber threshold in robust standard deviations (95 % efficiency).
pub const DEFAULT_HUBER_K: f64 = 1.345;
/// Default IRLS rounds.
pub const DEFAULT_IRLS_ITERS: usize = 10;
/// Default least number of reference pairs for a fit.
pub const DEFAULT_MIN_PIXELS: usize = 50;
/// Default crop: the central half of the image in each direction.
pub const DEFAULT_CROP: CropFraction = CropFraction {
    x0: 0.25,
    y0: 0.25,
    width: 0.5,
    height: 0.5,
};

/// `[prior]`: how relative depth becomes metric.
#[derive(
    Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(default, deny_unknown_fields)]
pub struct PriorConfig {
    /// Scale recovery method (default robust).
    pub method: ScaleMethod,
    /// The metric model runs every `period`-th call, the first call included (default
    /// [`DEFAULT_PERIOD`]). The engine calls the prior once per keyframe.
    pub period: usize,
    /// Crop the metric model sees (default [`DEFAULT_CROP`]).
    pub crop: CropFraction,
    /// α of eq. 1 in `[0, 1)` (default [`DEFAULT_ALPHA`]).
    pub alpha: f64,
    /// References averaged into `r_avg` (default [`DEFAULT_WINDOW`]).
    pub window: usize,
    /// What eq. 1 smooths (default `range`, eq. 2 as written).
    pub review_reference: ReviewReference,
    /// β of the robust fit's smoothing in `[0, 1)` (default [`DEFAULT_ROBUST_ALPHA`]).
    pub robust_alpha: f64,
    /// Huber threshold in robust standard deviations (default [`DEFAULT_HUBER_K`]).
    pub huber_k: f64,
    /// IRLS rounds (default [`DEFAULT_IRLS_ITERS`]).
    pub irls_iters: usize,
    /// Least number of reference pairs for a fit (default [`DEFAULT_MIN_PIXELS`]).
    pub min_pixels: usize,
    /// Fit against BA's keyframe depths between metric references (default true).
    pub ba_feedback: bool,
}

impl Default for PriorConfig {
    fn default() -> Self {
        Self {
            method: ScaleMethod::Robust,
            period: DEFAULT_PERIOD,
            crop: DEFAULT_CROP,
            alpha: DEFAULT_ALPHA,
            window: DEFAULT_WINDOW,
            review_reference: ReviewReference::Range,
            robust_alpha: DEFAULT_ROBUST_ALPHA,
            huber_k: DEFAULT_HUBER_K,
            irls_iters: DEFAULT_IRLS_ITERS,
            min_pixels: DEFAULT_MIN_PIXELS,
            ba_feedback: true,
        }
    }
}

impl PriorConfig {
    /// Checks every field: `Err((field, expected, got))` names the first bad one.
    pub fn check(&self) -> Result<(), (&'static str, &'static str, String)> {
        let unit = |v: f64| v.is_finite() && (0.0..1.0).contains(&v);
        if self.period == 0 {
            return Err(("period", "at least 1", "0".into()));
        }
        if self.window == 0 {
            return Err(("window", "at least 1", "0".into()));
        }
        if !unit(self.alpha) {
            return Err(("alpha", "a value in [0, 1)", self.alpha.to_string()));
        }
        if !unit(self.robust_alpha) {
            return Err((
                "robust_alpha",
                "a value in [0, 1)",
                self.robust_alpha.to_string(),
            ));
        }
        if !(self.huber_k.is_finite() && self.huber_k > 0.0) {
            return Err(("huber_k", "a finite value > 0", self.huber_k.to_string()));
        }
        if self.irls_iters == 0 {
            return Err(("irls_iters", "at least 1", "0".into()));
        }
        if self.min_pixels < 2 {
            return Err(("min_pixels", "at least 2", self.min_pixels.to_string()));
        }
        let c = self.crop;
        let ok = [c.x0, c.y0, c.width, c.height]
            .iter()
            .all(|v| v.is_finite() && (0.0..=1.0).contains(v))
            && c.width > 0.0
            && c.height > 0.0
            && c.x0 + c.width <= 1.0 + 1e-9
            && c.y0 + c.height <= 1.0 + 1e-9;
        if !ok {
            return Err((
                "crop",
                "fractions in [0, 1] with x0 + width <= 1, y0 + height <= 1 and a non-empty size",
                format!("{c:?}"),
            ));
        }
        Ok(())
    }

    /// [`Self::check`] as a [`PriorError`].
    pub fn validate(&self) -> Result<(), PriorError> {
        self.check().map_err(|(field, expected, got)| {
            PriorError::Input(format!("prior.{field}: expected {expected}, got {got}"))
        })
    }
}

/// Why a call kept the previous fit (or has none).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FitStatus {
    /// A new fit was made and blended in.
    Fitted,
    /// No reference this call: the previous fit was reused.
    Held,
    /// Too few valid reference pairs.
    TooFewPixels,
    /// The reference pairs do not determine scale and shift (constant `rel`, empty range).
    Degenerate,
    /// The fit gave a non-positive scale (far = large).
    NonPositiveScale,
    /// The fit was not finite.
    NonFinite,
    /// No fit has been made yet: the output is empty.
    NoFitYet,
}

/// Where a call's reference came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceSource {
    /// None this call.
    None,
    /// The metric model on the crop.
    Metric,
    /// BA's keyframe inverse depths.
    Ba,
}

/// One call's record for the summary.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct ScaleRecord {
    /// Call number (from 0).
    pub call: usize,
    /// Timestamp of the frame, seconds.
    pub tstamp_secs: f64,
    /// The method.
    pub method: ScaleMethod,
    /// The reference used this call.
    pub reference: ReferenceSource,
    /// Robust: `a` of `1/z = a·rel + b`; review: `depth_max` of eq. 4 (metres); 0 before
    /// the first fit.
    pub scale: f64,
    /// Robust: `b` (1/m); review: 0.
    pub shift: f64,
    /// Reference pairs used by this call's fit (0 when none).
    pub pairs: usize,
    /// Inlier pairs of this call's fit (robust), or valid crop pixels (review).
    pub inliers: usize,
    /// Whether the fit was updated or why not.
    pub status: FitStatus,
    /// Fraction of pixels with a metric value in the output.
    pub valid_fraction: f64,
}

/// A robust fit `1/z = a·rel + b`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AffineFit {
    /// Scale.
    pub a: f64,
    /// Shift, 1/m.
    pub b: f64,
    /// Pairs with `|e| ≤ k` at the last round.
    pub inliers: usize,
}

/// Weighted least squares of `d ≈ a·x + b` with weights `w`; `None` when singular.
fn wls(x: &[f64], d: &[f64], w: &[f64]) -> Option<(f64, f64)> {
    let (mut sw, mut sx, mut sxx, mut sd, mut sxd) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for ((&xi, &di), &wi) in x.iter().zip(d).zip(w) {
        sw += wi;
        sx += wi * xi;
        sxx += wi * xi * xi;
        sd += wi * di;
        sxd += wi * xi * di;
    }
    let det = sw * sxx - sx * sx;
    let tr = sw + sxx;
    if !(det.is_finite() && det > MIN_REL_DET * tr * tr) {
        return None;
    }
    let a = (sw * sxd - sx * sd) / det;
    let b = (sxx * sd - sx * sxd) / det;
    Some((a, b))
}

fn median(v: &mut [f64]) -> f64 {
    let mid = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// Huber IRLS fit of `d ≈ a·x + b` on the relative residual `(a·x + b − d)/d`.
/// Pairs with a non-finite `x` or a non-positive / non-finite `d` are skipped.
pub fn fit_affine_inverse_depth(
    rel: &[f64],
    disp: &[f64],
    huber_k: f64,
    iters: usize,
    min_pixels: usize,
) -> Result<AffineFit, FitStatus> {
    let (x, d): (Vec<f64>, Vec<f64>) = rel
        .iter()
        .zip(disp)
        .filter(|(x, d)| x.is_finite() && d.is_finite() && **d > 0.0)
        .map(|(x, d)| (*x, *d))
        .unzip();
    if x.len() < min_pixels.max(2) {
        return Err(FitStatus::TooFewPixels);
    }
    // Relative residuals: weight 1/d² turns |a x + b − d| into |e|.
    let base: Vec<f64> = d.iter().map(|di| 1.0 / (di * di)).collect();
    let (mut a, mut b) = wls(&x, &d, &base).ok_or(FitStatus::Degenerate)?;
    let mut w = base.clone();
    let mut e = vec![0.0; x.len()];
    let mut k = f64::INFINITY;
    for _ in 0..iters {
        for i in 0..x.len() {
            e[i] = (a * x[i] + b - d[i]) / d[i];
        }
        let mut abs: Vec<f64> = e.iter().map(|v| v.abs()).collect();
        let sigma = (MAD_TO_SIGMA * median(&mut abs)).max(MIN_SIGMA);
        k = huber_k * sigma;
        for i in 0..x.len() {
            let r = e[i].abs();
            w[i] = base[i] * if r <= k { 1.0 } else { k / r };
        }
        let (na, nb) = wls(&x, &d, &w).ok_or(FitStatus::Degenerate)?;
        a = na;
        b = nb;
    }
    if !(a.is_finite() && b.is_finite()) {
        return Err(FitStatus::NonFinite);
    }
    if a <= 0.0 {
        return Err(FitStatus::NonPositiveScale);
    }
    let inliers = x
        .iter()
        .zip(&d)
        .filter(|(xi, di)| ((a * **xi + b - **di) / **di).abs() <= k)
        .count();
    Ok(AffineFit { a, b, inliers })
}

/// A pixel rectangle `(x0, y0, width, height)`.
pub type PixelRect = (u32, u32, u32, u32);

/// The relative map and, optionally, a metric reference for one call.
#[derive(Clone, Copy, Debug)]
pub struct ScaleInput<'a> {
    /// Relative inverse depth at the frame's resolution (`width × height`, row-major;
    /// non-finite or `0` = no value).
    pub rel: &'a [f32],
    /// Width of `rel`.
    pub width: u32,
    /// Height of `rel`.
    pub height: u32,
    /// Timestamp of the frame, seconds.
    pub tstamp_secs: f64,
    /// The metric reference on the crop: `(crop rectangle in pixels (x0, y0, w, h), metric
    /// depth of size w × h)`.
    pub metric: Option<(PixelRect, &'a DepthMap)>,
    /// BA's inverse depths on a grid: `(relative values per cell, BA disp per cell)`, only
    /// cells where both are known.
    pub ba_pairs: Option<(&'a [f64], &'a [f64])>,
}

/// A relative value is usable when finite and not exactly 0 (the "no prediction" mark).
pub fn valid_rel(v: f32) -> bool {
    v.is_finite() && v != 0.0
}

/// `(rel, 1/z)` pairs over the metric crop.
fn crop_pairs(input: &ScaleInput<'_>) -> (Vec<f64>, Vec<f64>) {
    let mut xs = Vec::new();
    let mut ds = Vec::new();
    if let Some(((x0, y0, w, h), map)) = input.metric {
        for y in 0..h.min(map.height) {
            for x in 0..w.min(map.width) {
                let (px, py) = (x0 + x, y0 + y);
                if px >= input.width || py >= input.height {
                    continue;
                }
                let r = input.rel[(py * input.width + px) as usize];
                let z = map.data[(y * map.width + x) as usize];
                if valid_rel(r) && DepthMap::is_valid_value(z) {
                    xs.push(r as f64);
                    ds.push(1.0 / z as f64);
                }
            }
        }
    }
    (xs, ds)
}

/// State of either method across calls.
#[derive(Clone, Debug)]
pub struct ScaleRecovery {
    config: PriorConfig,
    calls: usize,
    /// Review: recent scaling factors (eq. 3) and the smoothed `depth_max` (eq. 1).
    recent: std::collections::VecDeque<f64>,
    depth_max: Option<f64>,
    /// Robust: the smoothed fit.
    fit: Option<(f64, f64)>,
}

impl ScaleRecovery {
    /// A fresh state (validates the configuration).
    pub fn new(config: PriorConfig) -> Result<Self, PriorError> {
        config.validate()?;
        Ok(Self {
            config,
            calls: 0,
            recent: Default::default(),
            depth_max: None,
            fit: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PriorConfig {
        &self.config
    }

    /// Whether the next call is a metric reference call (every `period`-th, from the first).
    pub fn wants_metric(&self) -> bool {
        self.calls.is_multiple_of(self.config.period)
    }

    /// The current robust fit `(a, b)`, if any.
    pub fn robust_fit(&self) -> Option<(f64, f64)> {
        self.fit
    }

    /// The current smoothed `depth_max` of eq. 1, if any.
    pub fn depth_max(&self) -> Option<f64> {
        self.depth_max
    }

    /// Converts one relative map to metric depth with the configured method.
    pub fn apply(&mut self, input: &ScaleInput<'_>) -> Result<(DepthMap, ScaleRecord), PriorError> {
        let n = input.width as usize * input.height as usize;
        if input.rel.len() != n || n == 0 {
            return Err(PriorError::Input(format!(
                "relative map of {} values for a {}x{} frame",
                input.rel.len(),
                input.width,
                input.height
            )));
        }
        let call = self.calls;
        self.calls += 1;
        let (map, mut rec) = match self.config.method {
            ScaleMethod::Review => self.review(input),
            ScaleMethod::Robust => self.robust(input),
        };
        rec.call = call;
        rec.valid_fraction = map.valid_fraction();
        Ok((map, rec))
    }

    fn record(&self, input: &ScaleInput<'_>) -> ScaleRecord {
        ScaleRecord {
            call: 0,
            tstamp_secs: input.tstamp_secs,
            method: self.config.method,
            reference: ReferenceSource::None,
            scale: 0.0,
            shift: 0.0,
            pairs: 0,
            inliers: 0,
            status: FitStatus::Held,
            valid_fraction: 0.0,
        }
    }

    fn review(&mut self, input: &ScaleInput<'_>) -> (DepthMap, ScaleRecord) {
        let mut rec = self.record(input);
        if let Some(((x0, y0, w, h), map)) = input.metric {
            rec.reference = ReferenceSource::Metric;
            // Eq. 2 over the crop's valid metric pixels.
            let (mut zmin, mut zmax, mut count) = (f64::INFINITY, f64::NEG_INFINITY, 0usize);
            for z in map.valid_values() {
                zmin = zmin.min(z as f64);
                zmax = zmax.max(z as f64);
                count += 1;
            }
            // Eq. 3's ds over the same crop of the relative map.
            let (mut pmin, mut pmax) = (f64::INFINITY, f64::NEG_INFINITY);
            for y in y0..(y0 + h).min(input.height) {
                for x in x0..(x0 + w).min(input.width) {
                    let r = input.rel[(y * input.width + x) as usize];
                    if valid_rel(r) {
                        pmin = pmin.min(r as f64);
                        pmax = pmax.max(r as f64);
                    }
                }
            }
            rec.pairs = count;
            rec.inliers = count;
            let dr = zmax - zmin;
            let ds = pmax - pmin;
            if count < self.config.min_pixels {
                rec.status = FitStatus::TooFewPixels;
            } else if !(dr > 0.0 && ds > 0.0 && dr.is_finite() && ds.is_finite()) {
                rec.status = FitStatus::Degenerate;
            } else {
                // Eq. 3 at the crop's rel maximum: r = (max − min)/ds · dr = dr, the factor
                // the normalised map is scaled by.
                let r_at_max = (pmax - pmin) / ds * dr;
                let factor = match self.config.review_reference {
                    ReviewReference::Range => r_at_max,
                    ReviewReference::Max => zmax,
                };
                self.recent.push_back(factor);
                while self.recent.len() > self.config.window {
                    self.recent.pop_front();
                }
                rec.status = FitStatus::Fitted;
            }
        }
        // Eq. 1 at every call once a reference exists.
        if !self.recent.is_empty() {
            let r_avg = self.recent.iter().sum::<f64>() / self.recent.len() as f64;
            let a = self.config.alpha;
            self.depth_max = Some(match self.depth_max {
                Some(prev) => a * prev + (1.0 - a) * r_avg,
                None => r_avg,
            });
        }
        let Some(depth_max) = self.depth_max else {
            rec.status = FitStatus::NoFitYet;
            return (DepthMap::zeros(input.width, input.height), rec);
        };
        rec.scale = depth_max;
        // Eq. 4 over the whole frame.
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for &r in input.rel.iter().filter(|r| valid_rel(**r)) {
            lo = lo.min(r as f64);
            hi = hi.max(r as f64);
        }
        let mut out = DepthMap::zeros(input.width, input.height);
        if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
            if rec.status == FitStatus::Fitted || rec.status == FitStatus::Held {
                rec.status = FitStatus::Degenerate;
            }
            return (out, rec);
        }
        for (o, &r) in out.data.iter_mut().zip(input.rel) {
            if valid_rel(r) {
                let norm = (NORM_LEVELS * (r as f64 - lo) / (hi - lo)).round();
                let z = (1.0 - norm / NORM_LEVELS) * depth_max;
                *o = if z > 0.0 && z < MAX_DEPTH_M {
                    z as f32
                } else {
                    0.0
                };
            }
        }
        (out, rec)
    }

    fn robust(&mut self, input: &ScaleInput<'_>) -> (DepthMap, ScaleRecord) {
        let mut rec = self.record(input);
        let (xs, ds, source) = if input.metric.is_some() {
            let (x, d) = crop_pairs(input);
            (x, d, ReferenceSource::Metric)
        } else if let (Some((x, d)), true) = (input.ba_pairs, self.config.ba_feedback) {
            (x.to_vec(), d.to_vec(), ReferenceSource::Ba)
        } else {
            (Vec::new(), Vec::new(), ReferenceSource::None)
        };
        rec.reference = source;
        rec.pairs = xs.len();
        if source != ReferenceSource::None {
            match fit_affine_inverse_depth(
                &xs,
                &ds,
                self.config.huber_k,
                self.config.irls_iters,
                self.config.min_pixels,
            ) {
                Ok(f) => {
                    let beta = self.config.robust_alpha;
                    self.fit = Some(match self.fit {
                        Some((a, b)) => {
                            (beta * a + (1.0 - beta) * f.a, beta * b + (1.0 - beta) * f.b)
                        }
                        None => (f.a, f.b),
                    });
                    rec.inliers = f.inliers;
                    rec.status = FitStatus::Fitted;
                }
                Err(status) => rec.status = status,
            }
        }
        let Some((a, b)) = self.fit else {
            rec.status = if rec.status == FitStatus::Held {
                FitStatus::NoFitYet
            } else {
                rec.status
            };
            return (DepthMap::zeros(input.width, input.height), rec);
        };
        rec.scale = a;
        rec.shift = b;
        let mut out = DepthMap::zeros(input.width, input.height);
        for (o, &r) in out.data.iter_mut().zip(input.rel) {
            if valid_rel(r) {
                let d = a * r as f64 + b;
                if d > 0.0 && d.is_finite() {
                    let z = 1.0 / d;
                    if z < MAX_DEPTH_M {
                        *o = z as f32;
                    }
                }
            }
        }
        (out, rec)
    }
}

/// Median relative depth error `|z − z_true| / z_true` over pixels valid in both maps, and
/// how many pixels entered it; `None` when none did (or the sizes differ).
pub fn median_relative_error(est: &DepthMap, truth: &DepthMap) -> Option<(f64, usize)> {
    if est.width != truth.width || est.height != truth.height {
        return None;
    }
    let mut e: Vec<f64> = est
        .data
        .iter()
        .zip(&truth.data)
        .filter(|(z, t)| DepthMap::is_valid_value(**z) && DepthMap::is_valid_value(**t))
        .map(|(z, t)| ((*z as f64 - *t as f64) / *t as f64).abs())
        .collect();
    if e.is_empty() {
        return None;
    }
    let n = e.len();
    Some((median(&mut e), n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn irls_recovers_an_affine_map_with_outliers() {
        let x: Vec<f64> = (0..200).map(|i| 0.1 + i as f64 * 0.01).collect();
        let mut d: Vec<f64> = x.iter().map(|v| 0.7 * v + 0.05).collect();
        for i in (0..200).step_by(10) {
            d[i] *= 3.0;
        }
        let f = fit_affine_inverse_depth(&x, &d, DEFAULT_HUBER_K, 20, 10).unwrap();
        assert!((f.a - 0.7).abs() < 1e-3, "{f:?}");
        assert!((f.b - 0.05).abs() < 1e-3, "{f:?}");
        assert!(f.inliers >= 180 && f.inliers < 200, "{f:?}");
    }

    #[test]
    fn irls_guards() {
        let x = vec![1.0; 100];
        let d = vec![0.5; 100];
        assert_eq!(
            fit_affine_inverse_depth(&x, &d, 1.345, 5, 10),
            Err(FitStatus::Degenerate)
        );
        let x: Vec<f64> = (0..100).map(|i| i as f64).collect();
        let d: Vec<f64> = x.iter().map(|v| 10.0 - 0.05 * v).collect();
        assert_eq!(
            fit_affine_inverse_depth(&x, &d, 1.345, 5, 10),
            Err(FitStatus::NonPositiveScale)
        );
        assert_eq!(
            fit_affine_inverse_depth(&x[..5], &d[..5], 1.345, 5, 10),
            Err(FitStatus::TooFewPixels)
        );
        let nan = vec![f64::NAN; 100];
        assert_eq!(
            fit_affine_inverse_depth(&nan, &d, 1.345, 5, 10),
            Err(FitStatus::TooFewPixels)
        );
    }

    #[test]
    fn crop_fraction_pixels_stay_inside() {
        assert_eq!(DEFAULT_CROP.pixels(640, 480), (160, 120, 320, 240));
        assert_eq!(CropFraction::FULL.pixels(7, 5), (0, 0, 7, 5));
        let c = CropFraction {
            x0: 1.0,
            y0: 1.0,
            width: 0.0,
            height: 0.0,
        };
        assert_eq!(c.pixels(10, 10), (9, 9, 1, 1));
    }

    #[test]
    fn config_checks_name_the_field() {
        let c = PriorConfig {
            alpha: 1.0,
            ..PriorConfig::default()
        };
        assert_eq!(c.check().unwrap_err().0, "alpha");
        let c = PriorConfig {
            period: 0,
            ..PriorConfig::default()
        };
        assert_eq!(c.check().unwrap_err().0, "period");
        let c = PriorConfig {
            crop: CropFraction {
                x0: 0.6,
                ..DEFAULT_CROP
            },
            ..PriorConfig::default()
        };
        assert_eq!(c.check().unwrap_err().0, "crop");
        assert!(PriorConfig::default().check().is_ok());
    }
}
