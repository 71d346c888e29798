//! Update operators: from correlation features and the current flow to a flow revision, a
//! confidence and a depth damping (DROID-SLAM §3.2, "update operator").
//!
//! For an edge `(i, j)` and a source pixel `p` of frame `i`, the system reprojects `p` with
//! the current poses and inverse depths to `coords = Π(G_ij ∘ Π⁻¹(p, d_i))` (grid pixels of
//! frame `j`), samples the correlation pyramid there (`corr`, `[E, H, W, C]`, see
//! [`crate::corr`]) and asks the operator for
//! - a revision `r_ij` (grid pixels): the BA target is `p*_ij = coords + r_ij`;
//! - a confidence `w_ij ≥ 0` per coordinate (the diagonal of `Σ_ij⁻¹` in the BA energy);
//! - a damping `η ≥ 0` on the inverse depth of `p` (added to the diagonal `C` of the BA Hessian).
//!
//! Every operator feeds the same dense BA ([`crate::ba`]). [`classical::ClassicalOperator`] is
//! weight-free and works out of the box; [`learned::LearnedOperator`] runs DROID-SLAM's
//! ConvGRU from ONNX and keeps a hidden state per edge (keyed by [`EdgeFrames`]).

pub mod classical;
pub mod learned;
pub mod photometric;

pub use classical::{ClassicalConfig, ClassicalOperator};
pub use learned::{LearnedOperator, OperatorKind, UpdateSettings};
pub use photometric::Luma;

use crate::corr::CorrConfig;

/// Errors of an update operator (bad input shapes, missing inputs, network failures).
#[derive(Debug, thiserror::Error)]
pub enum UpdateError {
    /// An input has the wrong size.
    #[error("update operator: `{field}` has {actual} values, expected {expected} ({shape})")]
    Shape {
        /// The input name.
        field: &'static str,
        /// Values expected.
        expected: usize,
        /// Values given.
        actual: usize,
        /// The expected shape.
        shape: &'static str,
    },
    /// An input the operator needs was not given.
    #[error("update operator `{operator}`: {message}")]
    Missing {
        /// The operator.
        operator: &'static str,
        /// What is missing.
        message: String,
    },
    /// A network failed (learned operator).
    #[error(transparent)]
    Net(#[from] crate::net::NetError),
    /// A configuration value is out of range.
    #[error("update operator config: `{field}`: expected {expected}, got {value}")]
    Config {
        /// The field.
        field: &'static str,
        /// What was expected.
        expected: &'static str,
        /// The value given.
        value: String,
    },
}

/// The images of one edge, for operators that refine photometrically.
#[derive(Clone, Copy, Debug)]
pub struct EdgeImages<'a> {
    /// Luma of the source frame `i` at input resolution.
    pub source: &'a Luma,
    /// Luma of the target frame `j` at input resolution.
    pub target: &'a Luma,
}

/// The frames of one edge, for operators that keep state per edge.
#[derive(Clone, Copy, Debug)]
pub struct EdgeFrames<'a> {
    /// Stable id of the source frame `i` (its input frame index).
    pub source_id: u64,
    /// Stable id of the target frame `j`.
    pub target_id: u64,
    /// Whether the target is `j`'s right (stereo) image.
    pub target_right: bool,
    /// The source frame's context from cnet (`net`, `inp`), when the system runs networks.
    pub context: Option<&'a crate::net::ContextMaps>,
}

/// What an operator sees for a batch of `E` edges on an `H x W` grid.
#[derive(Clone, Copy, Debug)]
pub struct UpdateInput<'a> {
    /// Number of edges `E`.
    pub edges: usize,
    /// Grid height `H`.
    pub height: usize,
    /// Grid width `W`.
    pub width: usize,
    /// Pyramid levels and lookup radius the correlation features were sampled with.
    pub corr_config: CorrConfig,
    /// Feature dimension `D` of the correlated features (unit vectors, so `√D · C` is a
    /// cosine).
    pub feature_dim: usize,
    /// `[E, H, W, C]` correlation features at `coords` (channel order of [`crate::corr`]).
    pub corr: &'a [f32],
    /// `[E, H, W, 2]` current reprojections `(x, y)` in grid pixels of the target frame.
    pub coords: &'a [f32],
    /// `[E, H, W]` validity of each reprojection (in front of both cameras).
    pub valid: &'a [bool],
    /// Image pixels per grid cell (8 by default).
    pub stride: usize,
    /// Per edge images, when the operator may refine photometrically.
    pub images: Option<&'a [EdgeImages<'a>]>,
    /// Per edge frame ids and source context, when the caller has them (the learned
    /// operator needs them).
    pub edge_frames: Option<&'a [EdgeFrames<'a>]>,
}

/// What an operator returns for a batch of edges.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct UpdateOutput {
    /// `[E, H, W, 2]` flow revisions `r_ij` (grid pixels).
    pub delta: Vec<f32>,
    /// `[E, H, W, 2]` confidences `w_ij ≥ 0`.
    pub weight: Vec<f32>,
    /// `[E, H, W]` inverse-depth damping `η ≥ 0` of the source pixel.
    pub eta: Vec<f32>,
}

impl UpdateOutput {
    /// Appends the edges of `next` after this output's (the outputs of consecutive edge
    /// chunks of one batch).
    pub fn append(&mut self, next: UpdateOutput) {
        let UpdateOutput { delta, weight, eta } = next;
        self.delta.extend(delta);
        self.weight.extend(weight);
        self.eta.extend(eta);
    }
}

/// An update operator (weight-free or learned).
pub trait UpdateOperator: Send {
    /// A short name (`classical`, `learned`).
    fn name(&self) -> &str;
    /// Revisions, confidences and dampings for a batch of edges.
    fn update(&mut self, input: &UpdateInput<'_>) -> Result<UpdateOutput, UpdateError>;
    /// The correlation levels this operator reads per pixel; the caller may leave the others
    /// 0 (default: all of them).
    fn alt_levels(&self) -> crate::corr::AltLevels {
        crate::corr::AltLevels::All
    }
    /// True when a pixel's output depends only on that pixel's inputs (its correlation
    /// window, reprojection and validity) and the edge's images, not on the other pixels nor
    /// on earlier calls, so that a caller may evaluate a subset of the pixels and reuse
    /// earlier outputs for the rest ([`crate::slam`]'s target cache). Default false (the
    /// learned operator's ConvGRU mixes neighbouring pixels and keeps a hidden state).
    fn pixelwise(&self) -> bool {
        false
    }
    /// The scale of the correlation this operator reads (default `1/√D`, the weight-free
    /// descriptor's; DROID-SLAM's `1/16` for the learned operator, see [`crate::corr`]).
    fn corr_scale(&self) -> crate::corr::CorrScale {
        crate::corr::CorrScale::InverseSqrtDim
    }
}

pub(crate) fn check_len(
    field: &'static str,
    actual: usize,
    expected: usize,
    shape: &'static str,
) -> Result<(), UpdateError> {
    if actual == expected {
        Ok(())
    } else {
        Err(UpdateError::Shape {
            field,
            expected,
            actual,
            shape,
        })
    }
}
