//! EKF SLAM: the numerical core of a monocular extended Kalman filter in the style of
//! MonoSLAM / MonoDepth-vSLAM (Civera, Davison & Montiel 2008, "Inverse depth parametrization
//! for monocular SLAM", IEEE T-RO 24(5); Civera, Grasa, Davison & Montiel 2010, "1-point
//! RANSAC for EKF filtering. Application to real-time structure from motion and visual
//! odometry", JFR 27(5)).
//!
//! ## State
//! One Gaussian over `x = [x_c; y_1; …; y_N]`, dense covariance `P` (`n × n`, `faer::Mat<f64>`):
//! - `x_c`: the camera block of the motion model ([`motion`]):
//!   - `cv6` (12-d): `[p (world, m), φ (3), v (world, m/s), ω (world, rad/s)]`; the mean stores
//!     `φ = Log(R_world_from_cam)` but the covariance is over the *error state* `δφ` of the left
//!     retraction `R = Exp(δφ) · R̂` (the same convention as [`crate::geometry`]);
//!   - `cvtr` (5-d): the planar vehicle `[x, y, θ, v, ω]` (m, m, rad, m/s, rad/s), additive.
//! - `y_i`: landmarks ([`landmark`]), inverse depth `[x0, y0, z0, θ, φ, ρ]` (6) or Euclidean
//!   `[X, Y, Z]` (3), in state order; `n = c + 6 N_id + 3 N_e`.
//!
//! ## Cycle
//! - Predict ([`Filter::predict`]): `x_c ← f(x_c, dt)`, `P_cc ← F P_cc Fᵀ + Q`, `P_cl ← F P_cl`
//!   (landmarks are static), `O(n c)`.
//! - Measure ([`observe`]): `h = proj(K, R_cw (ρ (a − c) + m(θ, φ)))` for inverse depth,
//!   `proj(K, R_cw (p − c))` for Euclidean points, with analytic Jacobians.
//! - Update ([`Filter::update`], [`ransac::one_point_ransac_update`]): stacked EKF update in
//!   Joseph form over the `m = 2k` measured coordinates, `O(n² m)`.
//! - Landmark management: initialisation with the full cross-covariance (Civera 2008 §IV),
//!   the inverse-depth → Euclidean switch by the linearity index (Civera 2008 §VI), removal.
//!
//! Everything is deterministic: the only randomness (1-point RANSAC) is seeded.

pub mod config;
pub mod consistency;
pub mod filter;
pub mod landmark;
pub mod loops;
pub mod motion;
pub mod observe;
pub mod ransac;
pub mod system;

pub use config::{EkfConfig, MotionKind};
pub use consistency::{chi2_quantile, normal_quantile};
pub use filter::{Filter, InitialState, LandmarkId, Observation, Prediction, UpdateReport};
pub use landmark::LandmarkKind;
pub use motion::{Cv6Noise, CvtrNoise, MotionModel};
pub use ransac::{OnePointRansac, RansacReport, one_point_ransac_update};

/// Errors of the EKF core.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EkfError {
    /// A parameter was non-finite or outside its valid range.
    #[error("invalid parameter {name}: {value}")]
    InvalidParameter {
        /// The parameter's name.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The intrinsics are not finite or have a non-positive focal length.
    #[error("invalid intrinsics")]
    InvalidIntrinsics,
    /// No landmark with this id is in the state.
    #[error("unknown landmark {0}")]
    UnknownLandmark(u64),
    /// The viewing ray of a new landmark is parallel to the bearing frame's polar axis, where
    /// azimuth and elevation are undefined.
    #[error("degenerate bearing (along the polar axis of the bearing frame)")]
    DegenerateBearing,
    /// For the planar model: the pose or transform does not keep the plane `z = 0`.
    #[error("not a planar pose or transform (rotation must be about z, z translation 0)")]
    NotPlanar,
    /// The innovation covariance `S` is not positive-definite.
    #[error("innovation covariance not positive-definite")]
    NotPositiveDefinite,
    /// A computation produced a non-finite value; the state was left unchanged.
    #[error("non-finite value in the filter")]
    NonFinite,
}
