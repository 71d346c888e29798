//! Trajectory error metrics, as evo's `metrics.APE` and `metrics.RPE` (evo 1.38).
//!
//! Poses are `world_from_cam`, already associated (index `i` of the reference and of the
//! estimate are the same instant) and, for APE, already aligned. With reference `Q_i` and
//! estimate `P_i`:
//! - **APE translation** (ATE): `e_i = |t(P_i) − t(Q_i)|` in metres.
//! - **APE rotation**: `e_i = ∠(R(P_i)⁻¹ R(Q_i))` in degrees (evo `-r angle_deg`; the angle of
//!   evo's error pose `P_i⁻¹ Q_i`).
//! - **RPE** over a frame delta `δ`: pairs `(i, j)` are consecutive entries of
//!   `0, δ, 2δ, …` (evo's default, not all pairs); `Q_rel = Q_i⁻¹ Q_j`, `P_rel = P_i⁻¹ P_j`,
//!   error pose `E = Q_rel⁻¹ P_rel`; translation error `|t(E)|` (m), rotation error `∠R(E)`
//!   (deg). RPE is unchanged by an SE(3) alignment; a Sim(3) alignment rescales `t(P_rel)`.
//!
//! Statistics ([`ErrorStats`]) are numpy's: `rmse = √(mean e²)`, `sse = Σ e²`, `median` the
//! mean of the two middle values for even counts, `std` the population standard deviation.

use super::EvalError;
use crate::geometry::Se3;
use serde::Serialize;

/// Summary statistics of an error sequence (units of the errors: metres or degrees).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ErrorStats {
    /// Root mean square error.
    pub rmse: f64,
    /// Mean error.
    pub mean: f64,
    /// Median error.
    pub median: f64,
    /// Population standard deviation of the errors.
    pub std: f64,
    /// Smallest error.
    pub min: f64,
    /// Largest error.
    pub max: f64,
    /// Sum of squared errors.
    pub sse: f64,
    /// Number of errors.
    pub count: usize,
}

impl ErrorStats {
    /// Statistics of `errors`; an empty sequence is an error naming `what`.
    pub fn from_errors(errors: &[f64], what: &'static str) -> Result<Self, EvalError> {
        if errors.is_empty() {
            return Err(EvalError::TooFewPoses {
                what,
                needed: 1,
                found: 0,
            });
        }
        let n = errors.len() as f64;
        let sse: f64 = errors.iter().map(|e| e * e).sum();
        let mean = errors.iter().sum::<f64>() / n;
        let var = errors.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / n;
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let mid = sorted.len() / 2;
        let median = if sorted.len() % 2 == 1 {
            sorted[mid]
        } else {
            0.5 * (sorted[mid - 1] + sorted[mid])
        };
        Ok(Self {
            rmse: (sse / n).sqrt(),
            mean,
            median,
            std: var.sqrt(),
            min: sorted[0],
            max: sorted[sorted.len() - 1],
            sse,
            count: errors.len(),
        })
    }
}

fn check_same_len(
    reference: &[Se3],
    estimate: &[Se3],
    what: &'static str,
) -> Result<(), EvalError> {
    if reference.len() != estimate.len() {
        return Err(EvalError::InvalidInput {
            context: what,
            message: format!(
                "{} reference poses but {} estimated poses (associate them first)",
                reference.len(),
                estimate.len()
            ),
        });
    }
    Ok(())
}

/// Per-pose APE translation errors `|t(P_i) − t(Q_i)|` in metres.
pub fn ape_translation_errors(reference: &[Se3], estimate: &[Se3]) -> Result<Vec<f64>, EvalError> {
    check_same_len(reference, estimate, "APE")?;
    Ok(reference
        .iter()
        .zip(estimate)
        .map(|(q, p)| (p.translation - q.translation).length())
        .collect())
}

/// Per-pose APE rotation errors `∠(R(P_i)⁻¹ R(Q_i))` in degrees.
pub fn ape_rotation_errors_deg(reference: &[Se3], estimate: &[Se3]) -> Result<Vec<f64>, EvalError> {
    check_same_len(reference, estimate, "APE")?;
    Ok(reference
        .iter()
        .zip(estimate)
        .map(|(q, p)| (p.rotation.inverse() * q.rotation).angle().to_degrees())
        .collect())
}

/// ATE: statistics of [`ape_translation_errors`] (metres).
pub fn ape_translation(reference: &[Se3], estimate: &[Se3]) -> Result<ErrorStats, EvalError> {
    ErrorStats::from_errors(&ape_translation_errors(reference, estimate)?, "APE")
}

/// Statistics of [`ape_rotation_errors_deg`] (degrees).
pub fn ape_rotation_deg(reference: &[Se3], estimate: &[Se3]) -> Result<ErrorStats, EvalError> {
    ErrorStats::from_errors(&ape_rotation_errors_deg(reference, estimate)?, "APE")
}

/// RPE index pairs for `num_poses` poses and a frame delta: consecutive entries of
/// `0, δ, 2δ, …` (evo's `filter_pairs_by_index` without `all_pairs`).
pub fn rpe_pairs(num_poses: usize, delta_frames: usize) -> Vec<(usize, usize)> {
    if delta_frames == 0 {
        return Vec::new();
    }
    let ids: Vec<usize> = (0..num_poses).step_by(delta_frames).collect();
    ids.windows(2).map(|w| (w[0], w[1])).collect()
}

/// Per-pair RPE error poses `E = (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j)` over [`rpe_pairs`].
pub fn rpe_error_poses(
    reference: &[Se3],
    estimate: &[Se3],
    delta_frames: usize,
) -> Result<Vec<Se3>, EvalError> {
    check_same_len(reference, estimate, "RPE")?;
    if delta_frames == 0 {
        return Err(EvalError::InvalidOptions {
            field: "rpe_delta_frames",
            message: "must be at least 1".into(),
        });
    }
    let pairs = rpe_pairs(reference.len(), delta_frames);
    if pairs.is_empty() {
        return Err(EvalError::TooFewPoses {
            what: "RPE",
            needed: delta_frames + 1,
            found: reference.len(),
        });
    }
    Ok(pairs
        .into_iter()
        .map(|(i, j)| {
            let q_rel = reference[i].inverse() * reference[j];
            let p_rel = estimate[i].inverse() * estimate[j];
            q_rel.inverse() * p_rel
        })
        .collect())
}

/// RPE translation: statistics of `|t(E)|` (metres) over [`rpe_pairs`].
pub fn rpe_translation(
    reference: &[Se3],
    estimate: &[Se3],
    delta_frames: usize,
) -> Result<ErrorStats, EvalError> {
    let errors: Vec<f64> = rpe_error_poses(reference, estimate, delta_frames)?
        .iter()
        .map(|e| e.translation.length())
        .collect();
    ErrorStats::from_errors(&errors, "RPE")
}

/// RPE rotation: statistics of `∠R(E)` (degrees) over [`rpe_pairs`].
pub fn rpe_rotation_deg(
    reference: &[Se3],
    estimate: &[Se3],
    delta_frames: usize,
) -> Result<ErrorStats, EvalError> {
    let errors: Vec<f64> = rpe_error_poses(reference, estimate, delta_frames)?
        .iter()
        .map(|e| e.rotation.angle().to_degrees())
        .collect();
    ErrorStats::from_errors(&errors, "RPE")
}

/// Per-pose rotation angles (degrees) after the rotation-only alignment fitted to the
/// orientations: `R* = argmin_R Σ_k ‖R_ref,k − R · R_est,k‖_F`, the chordal mean of
/// `R_ref,k R_est,kᵀ` (computed as the normalised, sign-consistent sum of their
/// quaternions, which is the chordal L2 mean for the quaternion metric), then
/// `angle(R_ref,kᵀ R* R_est,k)`.
pub fn orientation_aligned_rotation_errors_deg(reference: &[Se3], estimate: &[Se3]) -> Vec<f64> {
    let offsets: Vec<glam::DQuat> = reference
        .iter()
        .zip(estimate)
        .map(|(r, e)| (r.rotation * e.rotation.inverse()).quat())
        .collect();
    let Some(first) = offsets.first().copied() else {
        return Vec::new();
    };
    let mut sum = glam::DQuat::from_xyzw(0.0, 0.0, 0.0, 0.0);
    for q in &offsets {
        let q = if q.dot(first) < 0.0 { -*q } else { *q };
        sum += q;
    }
    let mean = crate::geometry::So3::from_quat(if sum.length() > 0.0 { sum } else { first });
    reference
        .iter()
        .zip(estimate)
        .map(|(r, e)| {
            (r.rotation.inverse() * mean * e.rotation)
                .angle()
                .to_degrees()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_match_numpy_definitions() {
        // numpy: rmse=sqrt(30/4), mean 2.5, median 2.5, std sqrt(1.25), sse 30.
        let s = ErrorStats::from_errors(&[4.0, 1.0, 3.0, 2.0], "test").unwrap();
        assert_eq!(s.sse, 30.0);
        assert_eq!(s.rmse, 7.5f64.sqrt());
        assert_eq!(s.mean, 2.5);
        assert_eq!(s.median, 2.5);
        assert_eq!(s.std, 1.25f64.sqrt());
        assert_eq!((s.min, s.max, s.count), (1.0, 4.0, 4));
        let odd = ErrorStats::from_errors(&[5.0, 1.0, 3.0], "test").unwrap();
        assert_eq!(odd.median, 3.0);
        assert!(ErrorStats::from_errors(&[], "test").is_err());
    }

    #[test]
    fn rpe_pairs_are_consecutive_multiples_of_delta() {
        assert_eq!(rpe_pairs(5, 1), vec![(0, 1), (1, 2), (2, 3), (3, 4)]);
        assert_eq!(rpe_pairs(6, 2), vec![(0, 2), (2, 4)]);
        assert_eq!(rpe_pairs(7, 3), vec![(0, 3), (3, 6)]);
        assert!(rpe_pairs(2, 2).is_empty());
    }
}
