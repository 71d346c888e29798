//! The dense bundle adjustment problem, its configuration and its report.
//!
//! Layout (row-major, `N` frames, `E` edges, an `H x W` grid at 1/8 resolution):
//! - `cam_from_world`: `[N]` poses; `disps`: `[N, H, W]` inverse depths of the left images;
//! - `edges`: `[E]`, sorted by `(source, target, target_camera)`;
//! - `targets`: `[E, H, W, 2]` pixel coordinates `p*_ij` (x then y) in the target camera;
//! - `weights`: `[E, H, W, 2]` confidences `w_ij` (the diagonal of `Σ_ij⁻¹`), one per coordinate;
//! - `eta`: `[N, H, W]` per-pixel damping on inverse depth (added to `C`, never to the cost).
//!
//! See the [`super`] module docs for the energy and the solver.

use crate::geometry::{Intrinsics, Se3};
use serde::Serialize;

/// DROID-SLAM's Levenberg–Marquardt factor on the pose diagonal (`lm=1e-4` in
/// `factor_graph.update`): `B_kk ← B_kk (1 + lm) + ep`.
pub const DROID_LM: f64 = 1e-4;
/// DROID-SLAM's constant pose damping (`ep=0.1` in `factor_graph.update`).
pub const DROID_EP: f64 = 0.1;
/// DROID-SLAM's `MIN_DEPTH = 0.2`: a correspondence is valid when the homogeneous z of the
/// transformed point (the ratio `Z_target / Z_source`) exceeds it.
pub const DROID_MIN_DEPTH_RATIO: f64 = 0.2;
/// DROID-SLAM clamps inverse depths at `0.001` after each update.
pub const DROID_MIN_DISP: f64 = 1e-3;
/// DROID-SLAM's weight `alpha = 0.05` of the sensor-depth term (`droid_kernels.cu`).
pub const DROID_RGBD_ALPHA: f64 = 0.05;
/// DROID-SLAM's number of Gauss–Newton iterations per update (`itrs=2`).
pub const DROID_ITERATIONS: usize = 2;
/// Default stop threshold on the largest pose update component (m or rad).
pub const DEFAULT_POSE_STEP_TOLERANCE: f64 = 1e-10;
/// Default stop threshold on the largest inverse-depth update (1/m).
pub const DEFAULT_DISP_STEP_TOLERANCE: f64 = 1e-10;

/// Which camera of the target frame an edge projects into.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub enum Camera {
    /// The left (reference) camera, whose pose is `cam_from_world[j]`.
    #[default]
    Left,
    /// The right camera of the stereo rig: `right_from_world = right_from_left · cam_from_world[j]`.
    Right,
}

/// One edge of the frame graph: pixels of the left image of `source` (with their depths)
/// are projected into camera `target_camera` of frame `target`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub struct Edge {
    /// Source frame `i` (its depths are used).
    pub source: usize,
    /// Target frame `j`.
    pub target: usize,
    /// Camera of the target frame.
    pub target_camera: Camera,
}

impl Edge {
    /// A monocular edge `i → j` into the left camera.
    pub fn new(source: usize, target: usize) -> Self {
        Self {
            source,
            target,
            target_camera: Camera::Left,
        }
    }

    /// An edge `i → j` into the right camera of frame `j` (`j == i` is the stereo pair).
    pub fn right(source: usize, target: usize) -> Self {
        Self {
            source,
            target,
            target_camera: Camera::Right,
        }
    }
}

/// Sensor (or synthetic) inverse depth for the RGB-D term `α (d − d_sensor)²`.
#[derive(Clone, Debug, PartialEq)]
pub struct SensorDepth {
    /// `[N, H, W]` inverse depths; a pixel is valid where the value is finite and `> 0`.
    pub disps: Vec<f64>,
    /// Weight `α ≥ 0` of the term (DROID-SLAM: [`DROID_RGBD_ALPHA`]).
    pub alpha: f64,
}

impl SensorDepth {
    /// True where the sensor inverse depth at flat index `k` is usable.
    pub fn is_valid(&self, k: usize) -> bool {
        self.disps.get(k).is_some_and(|d| d.is_finite() && *d > 0.0)
    }
}

/// A dense bundle adjustment problem (DROID-SLAM §3.3); the solve updates `cam_from_world`
/// and `disps` in place.
#[derive(Clone, Debug, PartialEq)]
pub struct DbaProblem {
    /// Pinhole intrinsics at grid resolution, shared by all cameras.
    pub intrinsics: Intrinsics,
    /// Grid width `W` (pixels at 1/8 resolution).
    pub width: usize,
    /// Grid height `H`.
    pub height: usize,
    /// `[N]` keyframe poses, camera from world (the left camera for stereo).
    pub cam_from_world: Vec<Se3>,
    /// `[N, H, W]` inverse depths of the left images.
    pub disps: Vec<f64>,
    /// `[E]` edges, sorted by `(source, target, target_camera)`.
    pub edges: Vec<Edge>,
    /// `[E, H, W, 2]` target pixel coordinates `(x, y)`.
    pub targets: Vec<f64>,
    /// `[E, H, W, 2]` non-negative confidence weights.
    pub weights: Vec<f64>,
    /// `[N, H, W]` non-negative inverse-depth damping `η`.
    pub eta: Vec<f64>,
    /// `[N]` poses held fixed (the gauge: usually the first `k`, see [`DbaProblem::fix_first`]).
    pub fixed_poses: Vec<bool>,
    /// Hold every inverse depth fixed (motion-only BA).
    pub fix_depths: bool,
    /// Optional `[N, H, W]` validity of source pixels; invalid pixels contribute nothing and
    /// keep their depth.
    pub pixel_mask: Option<Vec<bool>>,
    /// Optional sensor depth for the RGB-D term.
    pub sensor: Option<SensorDepth>,
    /// Optional stereo rig `right_from_left` (fixed, known); needed by [`Camera::Right`] edges.
    pub right_from_left: Option<Se3>,
}

/// Errors of the bundle adjustment module (bad input; numerical failures of a solve are
/// reported in [`BaReport::status`] instead).
#[derive(Debug, thiserror::Error)]
pub enum BaError {
    /// A field of the problem has the wrong size.
    #[error("ba problem: field `{field}` has {actual} values, expected {expected} ({shape})")]
    Shape {
        /// The field name.
        field: &'static str,
        /// The expected number of values.
        expected: usize,
        /// The number given.
        actual: usize,
        /// The expected shape, e.g. `[E, H, W, 2]`.
        shape: &'static str,
    },
    /// A value of the problem or the configuration is out of range.
    #[error("ba {context}: `{field}` at index {index}: expected {expected}, got {value}")]
    InvalidValue {
        /// `problem` or `config`.
        context: &'static str,
        /// The field name.
        field: &'static str,
        /// Flat index of the value (0 for scalars).
        index: usize,
        /// What was expected.
        expected: &'static str,
        /// The value given, formatted.
        value: String,
    },
    /// An edge is malformed or the edge list is not sorted.
    #[error("ba problem: edge {index} ({edge:?}): {message}")]
    InvalidEdge {
        /// The edge index.
        index: usize,
        /// The edge.
        edge: Edge,
        /// What is wrong.
        message: String,
    },
    /// The operation does not support this problem or configuration.
    #[error("ba: {0}")]
    Unsupported(String),
    /// The Hessian at the solution is not positive definite (an unfixed gauge, e.g. the scale
    /// of a monocular problem, or not a minimum), so the implicit gradient does not exist.
    #[error(
        "ba gradient: the Hessian at the solution is not positive definite (pivot {pivot}); fix the gauge (two poses, stereo or RGB-D) and converge first"
    )]
    SingularHessian {
        /// Row of the failed pivot in the reduced pose system (`usize::MAX`: a depth pivot).
        pivot: usize,
    },
    /// The wgpu backend failed (device, buffers, pipelines or readback).
    #[error("ba wgpu backend: {0}")]
    Gpu(#[from] crate::gpu::GpuError),
}

fn check_len(
    field: &'static str,
    actual: usize,
    expected: usize,
    shape: &'static str,
) -> Result<(), BaError> {
    if actual == expected {
        Ok(())
    } else {
        Err(BaError::Shape {
            field,
            expected,
            actual,
            shape,
        })
    }
}

fn check_values(
    field: &'static str,
    values: &[f64],
    expected: &'static str,
    ok: impl Fn(f64) -> bool,
) -> Result<(), BaError> {
    match values.iter().position(|v| !ok(*v)) {
        None => Ok(()),
        Some(index) => Err(BaError::InvalidValue {
            context: "problem",
            field,
            index,
            expected,
            value: format!("{}", values[index]),
        }),
    }
}

impl DbaProblem {
    /// Number of frames `N`.
    pub fn num_frames(&self) -> usize {
        self.cam_from_world.len()
    }

    /// Pixels per frame `H · W`.
    pub fn pixels(&self) -> usize {
        self.width * self.height
    }

    /// Fixes exactly the first `k` poses (and frees the others).
    pub fn fix_first(&mut self, k: usize) {
        self.fixed_poses = (0..self.num_frames()).map(|i| i < k).collect();
    }

    /// `right_from_left` for a target camera (identity for the left one).
    pub fn camera_from_left(&self, camera: Camera) -> Option<Se3> {
        match camera {
            Camera::Left => Some(Se3::IDENTITY),
            Camera::Right => self.right_from_left,
        }
    }

    /// True when source pixel `k` (flat `[N, H, W]` index) takes part.
    pub fn pixel_valid(&self, k: usize) -> bool {
        self.pixel_mask
            .as_ref()
            .is_none_or(|m| m.get(k).copied().unwrap_or(false))
    }

    /// Checks sizes, ranges and edge order; the error names the field, the index and what
    /// was expected.
    pub fn validate(&self) -> Result<(), BaError> {
        let n = self.num_frames();
        let hw = self.pixels();
        let e = self.edges.len();
        if !self.intrinsics.is_valid() {
            return Err(BaError::InvalidValue {
                context: "problem",
                field: "intrinsics",
                index: 0,
                expected: "finite values and positive focal lengths",
                value: format!("{:?}", self.intrinsics),
            });
        }
        if hw == 0 {
            return Err(BaError::InvalidValue {
                context: "problem",
                field: "width x height",
                index: 0,
                expected: "a non-empty grid",
                value: format!("{}x{}", self.width, self.height),
            });
        }
        check_len("disps", self.disps.len(), n * hw, "[N, H, W]")?;
        check_len("targets", self.targets.len(), e * hw * 2, "[E, H, W, 2]")?;
        check_len("weights", self.weights.len(), e * hw * 2, "[E, H, W, 2]")?;
        check_len("eta", self.eta.len(), n * hw, "[N, H, W]")?;
        check_len("fixed_poses", self.fixed_poses.len(), n, "[N]")?;
        if let Some(m) = &self.pixel_mask {
            check_len("pixel_mask", m.len(), n * hw, "[N, H, W]")?;
        }
        for (index, pose) in self.cam_from_world.iter().enumerate() {
            let s = pose.to_storage();
            if !s.iter().all(|v| v.is_finite()) {
                return Err(BaError::InvalidValue {
                    context: "problem",
                    field: "cam_from_world",
                    index,
                    expected: "finite pose",
                    value: format!("{s:?}"),
                });
            }
        }
        check_values(
            "disps",
            &self.disps,
            "a finite inverse depth",
            f64::is_finite,
        )?;
        check_values(
            "targets",
            &self.targets,
            "a finite pixel coordinate",
            f64::is_finite,
        )?;
        check_values("weights", &self.weights, "a finite weight >= 0", |v| {
            v.is_finite() && v >= 0.0
        })?;
        check_values("eta", &self.eta, "a finite damping >= 0", |v| {
            v.is_finite() && v >= 0.0
        })?;
        if let Some(s) = &self.sensor {
            check_len("sensor.disps", s.disps.len(), n * hw, "[N, H, W]")?;
            if !(s.alpha.is_finite() && s.alpha >= 0.0) {
                return Err(BaError::InvalidValue {
                    context: "problem",
                    field: "sensor.alpha",
                    index: 0,
                    expected: "a finite weight >= 0",
                    value: format!("{}", s.alpha),
                });
            }
        }
        for (index, edge) in self.edges.iter().enumerate() {
            let bad = |message: String| BaError::InvalidEdge {
                index,
                edge: *edge,
                message,
            };
            if edge.source >= n || edge.target >= n {
                return Err(bad(format!("frame index out of range (N = {n})")));
            }
            match edge.target_camera {
                Camera::Left if edge.source == edge.target => {
                    return Err(bad("a left-camera edge needs source != target".into()));
                }
                Camera::Right if self.right_from_left.is_none() => {
                    return Err(bad("a right-camera edge needs `right_from_left`".into()));
                }
                _ => {}
            }
            if index > 0 && self.edges[index - 1] > *edge {
                return Err(bad(
                    "edges must be sorted by (source, target, target_camera)".into(),
                ));
            }
        }
        Ok(())
    }
}

/// Configuration of a solve (the `[ba]` section of the configuration). Defaults follow
/// DROID-SLAM (see each constant); the SLAM configuration's default sets [`Self::huber_px`]
/// (`config::DEFAULT_HUBER_PX`).
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct BaConfig {
    /// Gauss–Newton iterations at most, per update. Default [`DROID_ITERATIONS`] (2:
    /// `factor_graph.py`, `update(itrs=2)`).
    pub iterations: usize,
    /// Relative Levenberg–Marquardt damping of the pose diagonal, `B_kk ← B_kk (1 + lm) + ep`,
    /// dimensionless. Default [`DROID_LM`] (1e-4: `factor_graph.py`, `lm=1e-4`).
    pub lm: f64,
    /// Constant damping added to the pose diagonal, in the units of `B_kk`. Default
    /// [`DROID_EP`] (0.1: `factor_graph.py`, `ep=0.1`).
    pub ep: f64,
    /// Huber threshold on the whitened residual norm `sqrt(Σ_c w_c r_c²)`, grid pixels;
    /// unset is plain weighted least squares, as DROID-SLAM solves. Default unset here; the
    /// SLAM configuration's default is `config::DEFAULT_HUBER_PX` (0.1).
    pub huber_px: Option<f64>,
    /// Smallest inverse depth after a retraction, 1/m. Default [`DROID_MIN_DISP`] (0.001:
    /// DROID-SLAM's clamp after each update).
    pub min_disp: f64,
    /// Validity threshold on `Z_target / Z_source`, dimensionless. Default
    /// [`DROID_MIN_DEPTH_RATIO`] (0.2: DROID-SLAM's `MIN_DEPTH`).
    pub min_depth_ratio: f64,
    /// Stop when every pose update component is below this, m or rad. Default
    /// [`DEFAULT_POSE_STEP_TOLERANCE`] (1e-10).
    pub pose_step_tolerance: f64,
    /// ... and every inverse-depth update is below this, 1/m. Default
    /// [`DEFAULT_DISP_STEP_TOLERANCE`] (1e-10).
    pub disp_step_tolerance: f64,
}

impl Default for BaConfig {
    fn default() -> Self {
        Self {
            iterations: DROID_ITERATIONS,
            lm: DROID_LM,
            ep: DROID_EP,
            huber_px: None,
            min_disp: DROID_MIN_DISP,
            min_depth_ratio: DROID_MIN_DEPTH_RATIO,
            pose_step_tolerance: DEFAULT_POSE_STEP_TOLERANCE,
            disp_step_tolerance: DEFAULT_DISP_STEP_TOLERANCE,
        }
    }
}

impl BaConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), BaError> {
        let bad = |field: &'static str, expected: &'static str, v: f64| BaError::InvalidValue {
            context: "config",
            field,
            index: 0,
            expected,
            value: format!("{v}"),
        };
        let non_negative = |v: f64| v.is_finite() && v >= 0.0;
        if !non_negative(self.lm) {
            return Err(bad("lm", "a finite value >= 0", self.lm));
        }
        if !non_negative(self.ep) {
            return Err(bad("ep", "a finite value >= 0", self.ep));
        }
        if let Some(h) = self.huber_px
            && !(h.is_finite() && h > 0.0)
        {
            return Err(bad("huber_px", "a finite threshold > 0", h));
        }
        if !non_negative(self.min_disp) {
            return Err(bad("min_disp", "a finite value >= 0", self.min_disp));
        }
        if !self.min_depth_ratio.is_finite() {
            return Err(bad(
                "min_depth_ratio",
                "a finite value",
                self.min_depth_ratio,
            ));
        }
        if !non_negative(self.pose_step_tolerance) {
            return Err(bad(
                "pose_step_tolerance",
                "a finite value >= 0",
                self.pose_step_tolerance,
            ));
        }
        if !non_negative(self.disp_step_tolerance) {
            return Err(bad(
                "disp_step_tolerance",
                "a finite value >= 0",
                self.disp_step_tolerance,
            ));
        }
        Ok(())
    }
}

/// How a solve ended.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub enum BaStatus {
    /// The last update was below both step tolerances.
    Converged,
    /// The iteration budget ran out (the usual outcome with DROID's 2 iterations).
    MaxIterations,
    /// The reduced pose system was not positive definite; the estimate of the last completed
    /// iteration is kept (no zero update is applied silently).
    CholeskyFailed {
        /// The 0-based iteration whose factorisation failed.
        iteration: usize,
        /// Row of the non-positive pivot in the reduced system.
        pivot: usize,
    },
    /// The linear system or its solution held a NaN or an infinity; the estimate of the last
    /// completed iteration is kept.
    NonFinite {
        /// The 0-based iteration that produced it.
        iteration: usize,
    },
}

impl BaStatus {
    /// True for [`BaStatus::Converged`] and [`BaStatus::MaxIterations`].
    pub fn is_ok(&self) -> bool {
        matches!(self, BaStatus::Converged | BaStatus::MaxIterations)
    }
}

/// Wall time of each stage, summed over the iterations, milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct BaTimings {
    /// Per edge and pixel residuals and Jacobians, per-edge blocks.
    pub linearize_ms: f64,
    /// Sum of the per-edge blocks into `B`, `v`, `C`, `w`, and the Schur complement.
    pub reduce_ms: f64,
    /// Cholesky factorisation and solve of the reduced pose system (f64, faer).
    pub solve_ms: f64,
    /// Depth back-substitution and retraction of poses and depths.
    pub backsub_ms: f64,
    /// Part of `reduce_ms` spent on the host mapping edge blocks to pose-pair blocks in f64
    /// (`A_aᵀ H_K A_b`, `A_sᵀ M_ab A_t`, [`super::solver::BaKernels::assemble`]). The CPU
    /// backend fuses the mapping with the sums, so there it stays near 0.
    pub host_assemble_ms: f64,
}

/// The outcome of one solve.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BaReport {
    /// How the solve ended.
    pub status: BaStatus,
    /// Iterations whose update was applied.
    pub iterations: usize,
    /// Cost `E(G, d)` at the start (robustified, with the RGB-D term).
    pub initial_cost: f64,
    /// Cost at the returned estimate.
    pub final_cost: f64,
    /// Stage timings.
    pub timings: BaTimings,
}
