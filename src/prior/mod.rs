//! Depth priors ("synthetic depth"): monocular depth networks and the conversion of their
//! output to metric depth that feeds the RGB-D term of dense BA (`--mode prior`).
//!
//! A [`DepthModel`] predicts one map per image; what the values mean is its
//! [`PriorOutput`]: relative inverse depth (Depth Anything, MiDaS: affine-invariant, larger =
//! nearer) or metric depth (ZoeDepth). Relative output is turned into metric depth by a scale
//! recovery (see the submodules), against a periodic metric reference or against BA's own
//! depths.

use crate::io::{DepthMap, Frame};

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
