//! Simulated depth models for tests and `--depth-model simulated[:seed]`: the frame's true
//! depth (`Frame::depth_m`, from `sim` or an RGB-D dataset) degraded the way real networks
//! are wrong. Only these models read the true depth; the engine never does in prior mode.
//!
//! **Relative model** ([`SimulatedRelative`]), with `d = 1/z` the true inverse depth of pixel
//! `(x, y)` in frame `t` (`u = x/W`, `v = y/H`):
//! `rel = s_t · d · (1 + g(u, v)) + o_t + n`, where
//! - `s_t = s₀ (1 + δ_s sin(2π t / T))` and `o_t = s_t · c · median(d)` are the unknown
//!   scale and shift in inverse depth, `s₀` and `c ∈ [c_min, c_max]` drawn from the seed, and
//!   the drift `δ_s` (period `T` frames) makes them vary slowly over time as a network's
//!   affine ambiguity does between video frames;
//! - `g(u, v) = γ cos(π (u + φ_u)) cos(π (v + φ_v))` a smooth low-frequency distortion
//!   (phases from the seed), the kind of bias a network has over the image;
//! - `n ~ N(0, (σ_rel · s_t · d)²)` pixel noise;
//! - holes: a fraction `h` of pixels, and every pixel without a true depth, output 0.
//!
//! **Metric model** ([`SimulatedMetric`]), for the periodic reference:
//! `z_m = z · (1 + ε) · (1 + n)` with a fixed scale error `ε` and `n ~ N(0, σ_m²)`.
//!
//! Both are deterministic: the noise of frame `t` comes from a ChaCha8 stream seeded with
//! `(seed, t)`, so the output does not depend on call order.

use super::{DepthModel, DepthPrediction, PriorError, PriorOutput};
use crate::io::{DepthMap, Frame};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Parameters of [`SimulatedRelative`]; the defaults are documented per field.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RelativeParams {
    /// Smallest and largest base scale `s₀` (default 2 to 8).
    pub scale_range: (f64, f64),
    /// Range of the shift `c` in units of `s_t · median(d)` (default 0.1 to 0.5).
    pub shift_range: (f64, f64),
    /// Relative amplitude `δ_s` of the scale drift over time (default 0.1).
    pub scale_drift: f64,
    /// Period `T` of the drift, frames (default 60).
    pub drift_period_frames: f64,
    /// Amplitude `γ` of the smooth distortion (default 0.03).
    pub distortion: f64,
    /// Relative noise `σ_rel` (default 0.01).
    pub noise: f64,
    /// Fraction `h` of pixels turned into holes (default 0.02).
    pub hole_fraction: f64,
}

impl Default for RelativeParams {
    fn default() -> Self {
        Self {
            scale_range: (2.0, 8.0),
            shift_range: (0.1, 0.5),
            scale_drift: 0.1,
            drift_period_frames: 60.0,
            distortion: 0.03,
            noise: 0.01,
            hole_fraction: 0.02,
        }
    }
}

/// Parameters of [`SimulatedMetric`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MetricParams {
    /// Fixed relative scale error `ε` (default 0.02).
    pub scale_error: f64,
    /// Relative noise `σ_m` (default 0.02).
    pub noise: f64,
}

impl Default for MetricParams {
    fn default() -> Self {
        Self {
            scale_error: 0.02,
            noise: 0.02,
        }
    }
}

/// Mixes the seed and the frame index into one stream seed (splitmix64 finaliser).
fn stream_seed(seed: u64, index: usize) -> u64 {
    let mut z = seed ^ (index as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A standard normal sample (Box–Muller).
fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn true_depth<'a>(frame: &'a Frame, who: &str) -> Result<&'a DepthMap, PriorError> {
    let d = frame.depth_m.as_ref().ok_or_else(|| {
        PriorError::Input(format!(
            "frame {}: the {who} simulated depth model needs the frame's true depth \
             (a sim or RGB-D dataset)",
            frame.index
        ))
    })?;
    let (w, h) = frame.size();
    if d.width != w || d.height != h || d.data.len() != (w * h) as usize {
        return Err(PriorError::Input(format!(
            "frame {}: depth map {}x{} does not match the {w}x{h} image",
            frame.index, d.width, d.height
        )));
    }
    Ok(d)
}

/// A relative inverse depth model simulated from the true depth.
#[derive(Clone, Debug)]
pub struct SimulatedRelative {
    name: String,
    seed: u64,
    params: RelativeParams,
    s0: f64,
    c: f64,
    phase: (f64, f64),
}

impl SimulatedRelative {
    /// The model for `seed` with `params`.
    pub fn new(seed: u64, params: RelativeParams) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pick = |rng: &mut ChaCha8Rng, (lo, hi): (f64, f64)| {
            if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            }
        };
        let s0 = pick(&mut rng, params.scale_range);
        let c = pick(&mut rng, params.shift_range);
        let phase = (rng.random::<f64>(), rng.random::<f64>());
        Self {
            name: format!("simulated-relative:{seed}"),
            seed,
            params,
            s0,
            c,
            phase,
        }
    }

    /// The true affine map of frame `index`: `rel = s · d + o` before distortion and noise,
    /// given the frame's median true inverse depth.
    pub fn affine(&self, index: usize, median_disp: f64) -> (f64, f64) {
        let p = &self.params;
        let s = self.s0
            * (1.0
                + p.scale_drift
                    * (std::f64::consts::TAU * index as f64 / p.drift_period_frames).sin());
        (s, s * self.c * median_disp)
    }
}

impl DepthModel for SimulatedRelative {
    fn name(&self) -> &str {
        &self.name
    }

    fn output(&self) -> PriorOutput {
        PriorOutput::RelativeInverseDepth
    }

    fn predict(&mut self, frame: &Frame) -> Result<DepthPrediction, PriorError> {
        let depth = true_depth(frame, "relative")?;
        let (w, h) = (depth.width, depth.height);
        let Some(median_z) = depth.median_valid() else {
            return Ok(DepthPrediction {
                width: w,
                height: h,
                data: vec![0.0; (w * h) as usize],
                output: PriorOutput::RelativeInverseDepth,
            });
        };
        let (s, o) = self.affine(frame.index, 1.0 / median_z as f64);
        let p = self.params;
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(self.seed, frame.index));
        let mut data = Vec::with_capacity((w * h) as usize);
        for y in 0..h {
            for x in 0..w {
                let z = depth.data[(y * w + x) as usize];
                // Draw every pixel's samples so holes do not shift the stream.
                let n = normal(&mut rng);
                let hole = rng.random::<f64>() < p.hole_fraction;
                if hole || !DepthMap::is_valid_value(z) {
                    data.push(0.0);
                    continue;
                }
                let d = 1.0 / z as f64;
                let (u, v) = (x as f64 / w as f64, y as f64 / h as f64);
                let g = p.distortion
                    * (std::f64::consts::PI * (u + self.phase.0)).cos()
                    * (std::f64::consts::PI * (v + self.phase.1)).cos();
                let rel = s * d * (1.0 + g) + o + p.noise * s * d * n;
                data.push(if rel > 0.0 { rel as f32 } else { 0.0 });
            }
        }
        Ok(DepthPrediction {
            width: w,
            height: h,
            data,
            output: PriorOutput::RelativeInverseDepth,
        })
    }
}

/// A metric depth model simulated from the true depth (the periodic reference).
#[derive(Clone, Debug)]
pub struct SimulatedMetric {
    name: String,
    seed: u64,
    params: MetricParams,
}

impl SimulatedMetric {
    /// The model for `seed` with `params`.
    pub fn new(seed: u64, params: MetricParams) -> Self {
        Self {
            name: format!("simulated-metric:{seed}"),
            seed,
            params,
        }
    }
}

impl DepthModel for SimulatedMetric {
    fn name(&self) -> &str {
        &self.name
    }

    fn output(&self) -> PriorOutput {
        PriorOutput::MetricDepth
    }

    fn predict(&mut self, frame: &Frame) -> Result<DepthPrediction, PriorError> {
        let depth = true_depth(frame, "metric")?;
        let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(self.seed, frame.index));
        let k = 1.0 + self.params.scale_error;
        let data = depth
            .data
            .iter()
            .map(|&z| {
                let n = normal(&mut rng);
                if DepthMap::is_valid_value(z) {
                    let v = z as f64 * k * (1.0 + self.params.noise * n);
                    if v > 0.0 { v as f32 } else { 0.0 }
                } else {
                    0.0
                }
            })
            .collect();
        Ok(DepthPrediction {
            width: depth.width,
            height: depth.height,
            data,
            output: PriorOutput::MetricDepth,
        })
    }
}
