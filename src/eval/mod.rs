//! Trajectory evaluation that agrees with evo (`evo_ape` / `evo_rpe`, evo 1.38) to 1e-6.
//!
//! Pipeline of [`evaluate`] (reference = ground truth, poses `world_from_cam`):
//! 1. [`associate`](mod@associate): match timestamps (nearest within `max_diff_secs`, estimate stamps shifted
//!    by `offset_secs`), exactly as evo's `associate_trajectories`.
//! 2. [`align`](mod@align): Umeyama on the matched positions gives `ref_from_est` (identity, SE(3) or
//!    Sim(3)); it is applied to the estimate, the scale acting on positions only.
//! 3. [`metrics`]: APE translation (ATE, m) and rotation (deg) on the aligned estimate; RPE
//!    translation (m) and rotation (deg) over `rpe_delta_frames`, also on the aligned
//!    estimate, i.e. `evo_rpe` with the same `-a` / `-as` flag (an SE(3) alignment leaves RPE
//!    unchanged; a Sim(3) one corrects the scale of the relative translations).
//!
//! Equivalent evo commands for [`Alignment::Sim3`]: `evo_ape tum GT EST -as`,
//! `evo_ape tum GT EST -as -r angle_deg`, `evo_rpe tum GT EST -as [-r angle_deg]`.

pub mod align;
pub mod associate;
pub mod metrics;

pub use align::{Alignment, align, apply_alignment, umeyama};
pub use associate::{DEFAULT_MAX_DIFF_SECS, associate};
pub use metrics::ErrorStats;

use crate::Trajectory;
use crate::geometry::Se3;
use serde::Serialize;
use std::fmt::Write as _;

/// evo's default RPE frame delta (`--delta 1 --delta_unit f`).
pub const DEFAULT_RPE_DELTA_FRAMES: usize = 1;

/// Errors of trajectory evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// No reference timestamp is close enough to any estimated one.
    #[error(
        "no matching timestamps between the reference ({reference_poses} poses) and the \
         estimate ({estimate_poses} poses) with max_diff {max_diff_secs} s and offset \
         {offset_secs} s"
    )]
    NoMatches {
        /// Poses in the reference.
        reference_poses: usize,
        /// Poses in the estimate.
        estimate_poses: usize,
        /// The association window used.
        max_diff_secs: f64,
        /// The time offset added to the estimate.
        offset_secs: f64,
    },
    /// Too few (matched) poses for a step.
    #[error("{what}: needs at least {needed} matched poses, found {found}")]
    TooFewPoses {
        /// The step (alignment, RPE, ...).
        what: &'static str,
        /// The minimum.
        needed: usize,
        /// What there was.
        found: usize,
    },
    /// The alignment is not unique (collinear or coincident positions) or failed.
    #[error("degenerate alignment: {reason}")]
    DegenerateAlignment {
        /// What went wrong.
        reason: String,
    },
    /// An [`EvalOptions`] field (or an alignment name) is invalid.
    #[error("invalid evaluation option `{field}`: {message}")]
    InvalidOptions {
        /// The option.
        field: &'static str,
        /// What was expected and what was found.
        message: String,
    },
    /// Inputs that do not fit together (e.g. pose lists of different lengths).
    #[error("{context}: {message}")]
    InvalidInput {
        /// The function.
        context: &'static str,
        /// What is wrong.
        message: String,
    },
}

/// Options of [`evaluate`]; the defaults are evo's.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EvalOptions {
    /// Alignment of the estimate to the reference (default SE(3), evo `-a`).
    pub alignment: Alignment,
    /// Largest timestamp difference for association, seconds (evo `--t_max_diff`, 0.01).
    pub max_diff_secs: f64,
    /// Added to the estimate's timestamps before association, seconds (evo `--t_offset`, 0).
    pub offset_secs: f64,
    /// Frame delta of the RPE (evo `--delta`, unit frames, 1).
    pub rpe_delta_frames: usize,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            alignment: Alignment::default(),
            max_diff_secs: DEFAULT_MAX_DIFF_SECS,
            offset_secs: 0.0,
            rpe_delta_frames: DEFAULT_RPE_DELTA_FRAMES,
        }
    }
}

impl EvalOptions {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), EvalError> {
        if !(self.max_diff_secs.is_finite() && self.max_diff_secs >= 0.0) {
            return Err(EvalError::InvalidOptions {
                field: "max_diff_secs",
                message: format!("expected a finite value >= 0, found {}", self.max_diff_secs),
            });
        }
        if !self.offset_secs.is_finite() {
            return Err(EvalError::InvalidOptions {
                field: "offset_secs",
                message: format!("expected a finite value, found {}", self.offset_secs),
            });
        }
        if self.rpe_delta_frames == 0 {
            return Err(EvalError::InvalidOptions {
                field: "rpe_delta_frames",
                message: "expected at least 1, found 0".into(),
            });
        }
        Ok(())
    }
}

/// The result of [`evaluate`] (serialisable, e.g. for `densa eval --json`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalReport {
    /// The alignment used.
    pub alignment: Alignment,
    /// The options used.
    pub options: EvalOptions,
    /// Poses in the reference.
    pub reference_poses: usize,
    /// Poses in the estimate.
    pub estimate_poses: usize,
    /// Matched `(reference, estimate)` pose pairs.
    pub matched_pairs: usize,
    /// ATE: APE translation after alignment, metres.
    pub ate: ErrorStats,
    /// APE rotation angle after alignment, degrees.
    pub ape_rot_deg: ErrorStats,
    /// RMSE of the APE rotation angle, degrees (`ape_rot_deg.rmse`).
    pub rotation_rmse_deg: f64,
    /// RMSE of the rotation angle, degrees, after the rotation-only alignment that fits the
    /// orientations themselves ([`metrics::orientation_aligned_rotation_errors_deg`]). Unlike
    /// [`EvalReport::rotation_rmse_deg`] it does not depend on the position fit, which leaves
    /// the orientation unconstrained on rotation-dominated or straight paths. densa's own
    /// metric; evo has no counterpart.
    pub rotation_rmse_deg_orientation_aligned: f64,
    /// RPE translation, metres.
    pub rpe_trans: ErrorStats,
    /// RPE rotation angle, degrees.
    pub rpe_rot_deg: ErrorStats,
    /// The alignment `ref_from_est` as storage `[tx, ty, tz, qx, qy, qz, qw, s]`.
    pub ref_from_est: [f64; 8],
    /// RMS distance of the matched reference positions from their mean, metres: what fixes
    /// the rotation of an SE3 or Sim3 alignment.
    pub reference_spread_m: f64,
    /// What makes the figures less reliable than they look (see [`alignment_warning`]).
    pub warnings: Vec<String>,
}

/// Below this [`EvalReport::reference_spread_m`] (metres) the rotation of a position
/// alignment is poorly determined, and the report warns.
pub const MIN_ALIGNMENT_SPREAD_M: f64 = 0.1;

/// The warning for an SE3 or Sim3 alignment fitted to positions that spread less than
/// [`MIN_ALIGNMENT_SPREAD_M`]: position errors of `ate_m` over a spread of `spread_m` can
/// turn the fitted rotation by about `atan(ate_m / spread_m)`, which then goes into the APE
/// rotation. `None` when the alignment has no rotation or the positions spread enough.
pub fn alignment_warning(alignment: Alignment, spread_m: f64, ate_m: f64) -> Option<String> {
    if alignment == Alignment::None || spread_m >= MIN_ALIGNMENT_SPREAD_M {
        return None;
    }
    let turn_deg = ate_m.atan2(spread_m).to_degrees();
    Some(format!(
        "the matched reference positions spread only {spread_m:.3} m (RMS about their mean, \
         under {MIN_ALIGNMENT_SPREAD_M} m): the rotation of the {alignment} alignment is poorly \
         determined (position errors of {ate_m:.3} m can turn it by about {turn_deg:.1}°), and \
         so is the APE rotation; the orientation-only rotation RMSE does not depend on it"
    ))
}

impl EvalReport {
    /// A human-readable table for the terminal.
    pub fn to_table(&self) -> String {
        let mut out = String::new();
        let o = &self.options;
        let _ = writeln!(
            out,
            "matched {} of {} reference / {} estimated poses (max_diff {} s, offset {} s)",
            self.matched_pairs,
            self.reference_poses,
            self.estimate_poses,
            o.max_diff_secs,
            o.offset_secs
        );
        let a = &self.ref_from_est;
        let _ = writeln!(
            out,
            "alignment {}: t = [{:.6}, {:.6}, {:.6}], q_xyzw = [{:.6}, {:.6}, {:.6}, {:.6}], s = {:.6}",
            self.alignment, a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]
        );
        let _ = writeln!(
            out,
            "{:<22} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>6}",
            "metric", "rmse", "mean", "median", "std", "min", "max", "n"
        );
        let rows = [
            ("ATE [m]".to_string(), &self.ate),
            ("APE rot [deg]".to_string(), &self.ape_rot_deg),
            (
                format!("RPE trans [m] d={}", o.rpe_delta_frames),
                &self.rpe_trans,
            ),
            (
                format!("RPE rot [deg] d={}", o.rpe_delta_frames),
                &self.rpe_rot_deg,
            ),
        ];
        for (name, s) in rows {
            let _ = writeln!(
                out,
                "{:<22} {:>10.6} {:>10.6} {:>10.6} {:>10.6} {:>10.6} {:>10.6} {:>6}",
                name, s.rmse, s.mean, s.median, s.std, s.min, s.max, s.count
            );
        }
        let _ = writeln!(
            out,
            "rotation RMSE after orientation-only alignment [deg]: {:.6}",
            self.rotation_rmse_deg_orientation_aligned
        );
        for w in &self.warnings {
            let _ = writeln!(out, "warning: {w}");
        }
        out
    }
}

/// Matched pose lists `(reference, estimate)` for the `(reference, estimate)` index pairs of
/// [`associate`](fn@associate).
pub fn matched_poses(
    reference: &Trajectory,
    estimate: &Trajectory,
    pairs: &[(usize, usize)],
) -> Result<(Vec<Se3>, Vec<Se3>), EvalError> {
    let mut r = Vec::with_capacity(pairs.len());
    let mut e = Vec::with_capacity(pairs.len());
    for &(i, j) in pairs {
        match (
            reference.world_from_cam.get(i),
            estimate.world_from_cam.get(j),
        ) {
            (Some(a), Some(b)) => {
                r.push(*a);
                e.push(*b);
            }
            _ => {
                return Err(EvalError::InvalidInput {
                    context: "matched_poses",
                    message: format!(
                        "pair ({i}, {j}) is out of range for {} reference / {} estimated poses",
                        reference.world_from_cam.len(),
                        estimate.world_from_cam.len()
                    ),
                });
            }
        }
    }
    Ok((r, e))
}

/// Evaluates `estimate` against the ground truth `reference` (see the module docs).
pub fn evaluate(
    reference: &Trajectory,
    estimate: &Trajectory,
    opts: &EvalOptions,
) -> Result<EvalReport, EvalError> {
    opts.validate()?;
    let pairs = associate(reference, estimate, opts.max_diff_secs, opts.offset_secs);
    if pairs.is_empty() {
        return Err(EvalError::NoMatches {
            reference_poses: reference.len(),
            estimate_poses: estimate.len(),
            max_diff_secs: opts.max_diff_secs,
            offset_secs: opts.offset_secs,
        });
    }
    let (ref_poses, est_poses) = matched_poses(reference, estimate, &pairs)?;
    let ref_from_est = align(&ref_poses, &est_poses, opts.alignment)?;
    let aligned = apply_alignment(&ref_from_est, &est_poses);
    let ate = metrics::ape_translation(&ref_poses, &aligned)?;
    let ape_rot_deg = metrics::ape_rotation_deg(&ref_poses, &aligned)?;
    let rpe_trans = metrics::rpe_translation(&ref_poses, &aligned, opts.rpe_delta_frames)?;
    let rpe_rot_deg = metrics::rpe_rotation_deg(&ref_poses, &aligned, opts.rpe_delta_frames)?;
    let orient = metrics::orientation_aligned_rotation_errors_deg(&ref_poses, &est_poses);
    let rotation_rmse_deg_orientation_aligned =
        (orient.iter().map(|e| e * e).sum::<f64>() / orient.len().max(1) as f64).sqrt();
    let reference_spread_m = position_spread_m(&ref_poses);
    let warnings = alignment_warning(opts.alignment, reference_spread_m, ate.rmse)
        .into_iter()
        .collect();
    Ok(EvalReport {
        reference_spread_m,
        warnings,
        rotation_rmse_deg_orientation_aligned,
        alignment: opts.alignment,
        options: *opts,
        reference_poses: reference.len(),
        estimate_poses: estimate.len(),
        matched_pairs: pairs.len(),
        ate,
        rotation_rmse_deg: ape_rot_deg.rmse,
        ape_rot_deg,
        rpe_trans,
        rpe_rot_deg,
        ref_from_est: ref_from_est.to_storage(),
    })
}

/// RMS distance of the poses' positions from their mean, metres.
fn position_spread_m(poses: &[Se3]) -> f64 {
    if poses.is_empty() {
        return 0.0;
    }
    let n = poses.len() as f64;
    let mean = poses.iter().map(|p| p.translation).sum::<glam::DVec3>() / n;
    (poses
        .iter()
        .map(|p| (p.translation - mean).length_squared())
        .sum::<f64>()
        / n)
        .sqrt()
}
