//! Depth priors ("synthetic depth"): monocular depth networks and the conversion of their
//! output to metric depth that feeds the RGB-D term of dense BA (`--mode prior`).
//!
//! A [`DepthModel`] predicts one map per image; what the values mean is its
//! [`PriorOutput`]: relative inverse depth (Depth Anything, MiDaS: affine-invariant, larger =
//! nearer) or metric depth (ZoeDepth). Relative output is turned into metric depth by a scale
//! recovery ([`scale`]), against a periodic metric reference or against BA's own depths.
//!
//! [`DepthPrior`] is what the engine holds in `--mode prior`: a relative (or metric) model,
//! an optional metric model run every `prior.period`-th call on the crop `prior.crop`, and the
//! scale recovery. Per call it returns a metric [`DepthMap`] (holes = 0) and a
//! [`ScaleRecord`]. The engine calls it once per keyframe and passes the previous keyframe's
//! BA inverse depths carried into the new keyframe ([`BaDepths`]), so the robust fit can
//! follow the map's own scale between metric references.
//!
//! Models are named by a [`ModelSpec`]: `simulated[:seed]` ([`simulated`], degrading the
//! frame's true depth; tests and demos only) or a path to an ONNX file.

pub mod onnx;
pub mod scale;
pub mod simulated;

pub use scale::{
    CropFraction, FitStatus, PriorConfig, ReferenceSource, ReviewReference, ScaleMethod,
    ScaleRecord, ScaleRecovery,
};

use crate::io::{DepthMap, Frame, RowTiming};
use std::path::PathBuf;

/// What the values of a depth model's output mean.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PriorOutput {
    /// Relative inverse depth, known only up to an unknown scale and shift (`a · 1/z + b`).
    RelativeInverseDepth,
    /// Metric depth in metres.
    MetricDepth,
}

/// One prediction at the input image's resolution: row-major `data[y * width + x]`; `0.0` or
/// a non-finite value marks a pixel without a prediction.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthPrediction {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// The values, meaning given by `output`.
    pub data: Vec<f32>,
    /// What the values mean.
    pub output: PriorOutput,
}

/// Errors of depth priors.
#[derive(Debug, thiserror::Error)]
pub enum PriorError {
    /// A network could not be loaded or run.
    #[error(transparent)]
    Net(#[from] crate::net::NetError),
    /// The input cannot be used (names the frame and what was expected).
    #[error("depth prior: {0}")]
    Input(String),
}

/// A monocular depth predictor (a network, or a simulated one for tests).
pub trait DepthModel: Send {
    /// A short name for logs and summaries.
    fn name(&self) -> &str;
    /// What the predicted values mean.
    fn output(&self) -> PriorOutput;
    /// Predicts the map for `frame` (its image, at the frame's resolution).
    fn predict(&mut self, frame: &Frame) -> Result<DepthPrediction, PriorError>;
}

impl DepthPrediction {
    /// As a metric depth map (only for [`PriorOutput::MetricDepth`]; invalid values → 0).
    pub fn to_depth_map(&self) -> Option<DepthMap> {
        (self.output == PriorOutput::MetricDepth).then(|| DepthMap {
            width: self.width,
            height: self.height,
            data: self
                .data
                .iter()
                .map(|&d| if DepthMap::is_valid_value(d) { d } else { 0.0 })
                .collect(),
        })
    }
}

/// Which model to load: a simulated one (seeded) or an ONNX file.
#[derive(Clone, Debug, PartialEq)]
pub enum ModelSpec {
    /// [`simulated::SimulatedRelative`] (as the depth model) or
    /// [`simulated::SimulatedMetric`] (as the metric model), with default parameters.
    Simulated {
        /// RNG seed.
        seed: u64,
    },
    /// An ONNX depth network.
    Onnx(PathBuf),
}

/// The default seed of `simulated`.
pub const DEFAULT_SIM_SEED: u64 = 0;
/// Added to the depth model's seed for the default simulated metric model.
const METRIC_SEED_OFFSET: u64 = 0x5eed;

impl std::str::FromStr for ModelSpec {
    type Err = PriorError;
    /// `simulated`, `simulated:SEED` or a file path.
    fn from_str(s: &str) -> Result<Self, PriorError> {
        let t = s.trim();
        if t.is_empty() {
            return Err(PriorError::Input(
                "empty model name: expected simulated[:seed] or an .onnx file".into(),
            ));
        }
        if t == "simulated" {
            return Ok(Self::Simulated {
                seed: DEFAULT_SIM_SEED,
            });
        }
        if let Some(seed) = t.strip_prefix("simulated:") {
            let seed = seed.parse().map_err(|_| {
                PriorError::Input(format!(
                    "model `{t}`: the seed after `simulated:` must be an unsigned integer"
                ))
            })?;
            return Ok(Self::Simulated { seed });
        }
        Ok(Self::Onnx(PathBuf::from(t)))
    }
}

impl std::fmt::Display for ModelSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Simulated { seed } => write!(f, "simulated:{seed}"),
            Self::Onnx(p) => write!(f, "{}", p.display()),
        }
    }
}

/// The models of a prior run (`--depth-model`, `--metric-model`).
#[derive(Clone, Debug, PartialEq)]
pub struct PriorSpec {
    /// The per-frame model (relative, or metric).
    pub depth_model: ModelSpec,
    /// The periodic metric reference; `None` with a simulated depth model gives the
    /// simulated metric model (seed offset), with an ONNX depth model no reference.
    pub metric_model: Option<ModelSpec>,
}

/// BA's inverse depths for the new keyframe on the engine's grid (`stride` input pixels per
/// cell), where `known` (the previous keyframe's depths carried over).
#[derive(Clone, Copy, Debug)]
pub struct BaDepths<'a> {
    /// Grid width.
    pub width: usize,
    /// Grid height.
    pub height: usize,
    /// Input pixels per grid cell along each axis.
    pub stride: usize,
    /// Inverse depth per cell, 1/m.
    pub disp: &'a [f64],
    /// Cells whose inverse depth comes from BA.
    pub known: &'a [bool],
}

/// One call's output.
#[derive(Clone, Debug)]
pub struct PriorEstimate {
    /// Metric depth at the frame's resolution, 0 = hole.
    pub depth: DepthMap,
    /// The call's record.
    pub record: ScaleRecord,
}

/// What summary.json records of a prior run.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PriorSummary {
    /// The scale recovery method (`metric` when the depth model is metric itself).
    pub method: String,
    /// The depth model's name.
    pub depth_model: String,
    /// The metric model's name, when there is one.
    pub metric_model: Option<String>,
    /// The configuration used.
    pub config: PriorConfig,
    /// One record per call.
    pub fits: Vec<ScaleRecord>,
}

/// The crop `rect = (x0, y0, w, h)` (pixels) of a frame: image, right image, depth and
/// intrinsics (principal point shifted).
pub fn crop_frame(frame: &Frame, rect: (u32, u32, u32, u32)) -> Frame {
    let (x0, y0, w, h) = rect;
    let image = image::imageops::crop_imm(&frame.image, x0, y0, w, h).to_image();
    let right = frame
        .right
        .as_ref()
        .map(|r| image::imageops::crop_imm(r, x0, y0, w, h).to_image());
    let (cw, ch) = image.dimensions();
    let depth_m = frame.depth_m.as_ref().map(|d| {
        let mut out = DepthMap::zeros(cw, ch);
        for y in 0..ch {
            for x in 0..cw {
                out.data[(y * cw + x) as usize] = d.get(x0 + x, y0 + y).unwrap_or(0.0);
            }
        }
        out
    });
    let mut intrinsics = frame.intrinsics;
    intrinsics.cx -= x0 as f64;
    intrinsics.cy -= y0 as f64;
    Frame {
        index: frame.index,
        tstamp_secs: frame.tstamp_secs,
        image,
        right,
        intrinsics,
        depth_m,
        depth_tstamp_secs: frame.depth_tstamp_secs,
        rolling_shutter: frame.rolling_shutter.map(|t| RowTiming {
            mid_row: t.mid_row - y0 as f64,
            ..t
        }),
    }
}

/// The median of each cell's valid relative values (more than half valid), else NaN
/// ([`crate::geometry::cell_stats`]).
fn grid_rel(rel: &[f32], width: u32, height: u32, ba: &BaDepths<'_>) -> Vec<f64> {
    crate::geometry::cell_stats(
        rel,
        width as usize,
        height as usize,
        ba.stride,
        ba.width,
        ba.height,
        scale::valid_rel,
    )
    .into_iter()
    .map(|cell| cell.map_or(f64::NAN, |c| f64::from(c.median)))
    .collect()
}

/// A depth prior: models plus scale recovery (see the module docs).
pub struct DepthPrior {
    depth_model: Box<dyn DepthModel>,
    metric_model: Option<Box<dyn DepthModel>>,
    recovery: ScaleRecovery,
    records: Vec<ScaleRecord>,
}

impl std::fmt::Debug for DepthPrior {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DepthPrior")
            .field("depth_model", &self.depth_model.name())
            .field(
                "metric_model",
                &self.metric_model.as_ref().map(|m| m.name().to_string()),
            )
            .field("config", self.recovery.config())
            .finish()
    }
}

impl DepthPrior {
    /// A prior from loaded models. The review method needs a metric model, and a metric
    /// model must output metric depth.
    pub fn new(
        depth_model: Box<dyn DepthModel>,
        metric_model: Option<Box<dyn DepthModel>>,
        config: PriorConfig,
    ) -> Result<Self, PriorError> {
        if let Some(m) = &metric_model
            && m.output() != PriorOutput::MetricDepth
        {
            return Err(PriorError::Input(format!(
                "metric model `{}` outputs relative inverse depth; expected metric depth \
                 (e.g. ZoeDepth)",
                m.name()
            )));
        }
        if depth_model.output() == PriorOutput::RelativeInverseDepth
            && config.method == ScaleMethod::Review
            && metric_model.is_none()
        {
            return Err(PriorError::Input(format!(
                "prior.method = review needs a metric model (--metric-model) for the \
                 relative model `{}`",
                depth_model.name()
            )));
        }
        Ok(Self {
            recovery: ScaleRecovery::new(config)?,
            depth_model,
            metric_model,
            records: Vec::new(),
        })
    }

    /// Loads the models named by `spec` (see [`PriorSpec::metric_model`] for the default).
    pub fn from_spec(spec: &PriorSpec, config: PriorConfig) -> Result<Self, PriorError> {
        let depth_model: Box<dyn DepthModel> = match &spec.depth_model {
            ModelSpec::Simulated { seed } => Box::new(simulated::SimulatedRelative::new(
                *seed,
                simulated::RelativeParams::default(),
            )),
            ModelSpec::Onnx(path) => Self::load_onnx(path)?,
        };
        let metric_model: Option<Box<dyn DepthModel>> =
            match (&spec.metric_model, &spec.depth_model) {
                (Some(ModelSpec::Simulated { seed }), _) => Some(Box::new(
                    simulated::SimulatedMetric::new(*seed, simulated::MetricParams::default()),
                )),
                (Some(ModelSpec::Onnx(path)), _) => Some(Self::load_onnx(path)?),
                (None, ModelSpec::Simulated { seed }) => {
                    Some(Box::new(simulated::SimulatedMetric::new(
                        seed.wrapping_add(METRIC_SEED_OFFSET),
                        simulated::MetricParams::default(),
                    )))
                }
                (None, ModelSpec::Onnx(_)) => None,
            };
        Self::new(depth_model, metric_model, config)
    }

    fn load_onnx(path: &std::path::Path) -> Result<Box<dyn DepthModel>, PriorError> {
        Ok(Box::new(onnx::OnnxDepthModel::from_file(path)?))
    }

    /// The configuration.
    pub fn config(&self) -> &PriorConfig {
        self.recovery.config()
    }

    /// The records so far.
    pub fn records(&self) -> &[ScaleRecord] {
        &self.records
    }

    /// The summary for summary.json.
    pub fn summary(&self) -> PriorSummary {
        PriorSummary {
            method: if self.depth_model.output() == PriorOutput::MetricDepth {
                "metric".into()
            } else {
                self.recovery.config().method.as_str().into()
            },
            depth_model: self.depth_model.name().to_string(),
            metric_model: self.metric_model.as_ref().map(|m| m.name().to_string()),
            config: *self.recovery.config(),
            fits: self.records.clone(),
        }
    }

    /// Metric depth for `frame`; `ba` are BA's inverse depths for it, when the engine has
    /// them (used by the robust method between metric references).
    pub fn estimate(
        &mut self,
        frame: &Frame,
        ba: Option<BaDepths<'_>>,
    ) -> Result<PriorEstimate, PriorError> {
        let (w, h) = frame.size();
        let pred = self.depth_model.predict(frame)?;
        if pred.width != w || pred.height != h || pred.data.len() != (w * h) as usize {
            return Err(PriorError::Input(format!(
                "frame {}: model `{}` returned {}x{} ({} values) for a {w}x{h} image",
                frame.index,
                self.depth_model.name(),
                pred.width,
                pred.height,
                pred.data.len()
            )));
        }
        if pred.output == PriorOutput::MetricDepth {
            let depth = pred.to_depth_map().unwrap_or_else(|| DepthMap::zeros(w, h));
            let record = ScaleRecord {
                call: self.records.len(),
                tstamp_secs: frame.tstamp_secs,
                method: self.recovery.config().method,
                reference: ReferenceSource::None,
                scale: 1.0,
                shift: 0.0,
                pairs: 0,
                inliers: 0,
                status: FitStatus::Fitted,
                valid_fraction: depth.valid_fraction(),
            };
            self.records.push(record);
            return Ok(PriorEstimate { depth, record });
        }
        let metric = match (&mut self.metric_model, self.recovery.wants_metric()) {
            (Some(m), true) => {
                let rect = self.recovery.config().crop.pixels(w, h);
                let crop = crop_frame(frame, rect);
                let p = m.predict(&crop)?;
                let map = p.to_depth_map().ok_or_else(|| {
                    PriorError::Input(format!("metric model `{}`: not metric", m.name()))
                })?;
                if map.width != rect.2 || map.height != rect.3 {
                    return Err(PriorError::Input(format!(
                        "frame {}: metric model `{}` returned {}x{} for a {}x{} crop",
                        frame.index,
                        m.name(),
                        map.width,
                        map.height,
                        rect.2,
                        rect.3
                    )));
                }
                Some((rect, map))
            }
            _ => None,
        };
        let pairs = ba.map(|b| {
            let g = grid_rel(&pred.data, w, h, &b);
            let (xs, ds): (Vec<f64>, Vec<f64>) = g
                .iter()
                .zip(b.disp)
                .zip(b.known)
                .filter(|((x, d), k)| **k && x.is_finite() && d.is_finite() && **d > 0.0)
                .map(|((x, d), _)| (*x, *d))
                .unzip();
            (xs, ds)
        });
        let input = scale::ScaleInput {
            rel: &pred.data,
            width: w,
            height: h,
            tstamp_secs: frame.tstamp_secs,
            metric: metric.as_ref().map(|(r, m)| (*r, m)),
            ba_pairs: pairs.as_ref().map(|(x, d)| (x.as_slice(), d.as_slice())),
        };
        let (depth, record) = self.recovery.apply(&input)?;
        self.records.push(record);
        Ok(PriorEstimate { depth, record })
    }
}
