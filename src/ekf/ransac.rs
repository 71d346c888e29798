//! 1-point RANSAC for EKF filtering (Civera, Grasa, Davison & Montiel 2010, Algorithm 1).
//!
//! The prior `p(x_k | z_{1:k−1})` is informative enough that one match fixes the remaining
//! degrees of freedom, so a hypothesis needs a single match:
//!
//! 1. For each hypothesis, draw one candidate `z_i` (seeded), apply the EKF *mean* update with
//!    it alone, `x_i = x̂ + K_i (z_i − h_i(x̂))`, predict every candidate from `x_i` and count
//!    those within `inlier_px` of their measurement (the hypothesis' support). The number of
//!    hypotheses adapts as `n = ⌈log(1 − p) / log(1 − ε)⌉` with `p` = [`RANSAC_CONFIDENCE`]
//!    and `ε` the best support ratio so far, capped at `hypotheses`.
//! 2. The best support (the *low-innovation inliers*) gets a full EKF update (partial update).
//! 3. Every other candidate is re-predicted with the updated mean and covariance; those with
//!    `νᵀ S⁻¹ ν < rescue_chi2` (2 dof) are *rescued* (high-innovation inliers) and get a second
//!    update; the rest are rejected.

use super::EkfError;
use super::filter::{Filter, LandmarkId, Observation};
use crate::geometry::Intrinsics;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Probability that at least one hypothesis is outlier-free (Civera 2010 uses 0.99).
pub const RANSAC_CONFIDENCE: f64 = 0.99;

/// Settings of [`one_point_ransac_update`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OnePointRansac {
    /// Cap on the adaptive number of hypotheses. Default: 100.
    pub hypotheses: usize,
    /// Inlier threshold on the pixel distance to a hypothesis' prediction, px. Default: 2.0.
    pub inlier_px: f64,
    /// χ² gate (2 dof) of the rescue step. Default: 5.991 (95 %).
    pub rescue_chi2: f64,
    /// Seed of the hypothesis draws. Default: 0.
    pub seed: u64,
}

impl Default for OnePointRansac {
    fn default() -> Self {
        Self {
            hypotheses: 100,
            inlier_px: 2.0,
            rescue_chi2: 5.991,
            seed: 0,
        }
    }
}

/// The outcome of [`one_point_ransac_update`]; each list in the candidates' order.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct RansacReport {
    /// Low-innovation inliers (support of the best hypothesis), used in the first update.
    pub low_innovation: Vec<LandmarkId>,
    /// High-innovation inliers recovered by the χ² gate, used in the second update.
    pub rescued: Vec<LandmarkId>,
    /// Rejected matches (including those not predictable, e.g. behind the camera).
    pub rejected: Vec<LandmarkId>,
    /// Hypotheses evaluated.
    pub hypotheses_tried: usize,
}

/// The number of hypotheses for an inlier ratio `eps` (module docs), capped.
fn adaptive_count(eps: f64, cap: usize) -> usize {
    if eps >= 1.0 {
        return 1;
    }
    if eps <= 0.0 {
        return cap;
    }
    let n = ((1.0 - RANSAC_CONFIDENCE).ln() / (1.0 - eps).ln()).ceil();
    if n.is_finite() {
        (n.max(1.0) as usize).min(cap)
    } else {
        cap
    }
}

/// 1-point RANSAC with the two-stage update (module docs). Errors are those of
/// [`Filter::update`] (an unknown id, a non-finite pixel, bad parameters) and an invalid
/// `cfg`; the filter is unchanged when the first stage fails.
pub fn one_point_ransac_update(
    filter: &mut Filter,
    candidates: &[Observation],
    intrinsics: &Intrinsics,
    pixel_std: f64,
    cfg: &OnePointRansac,
) -> Result<RansacReport, EkfError> {
    for (name, v) in [
        ("inlier_px", cfg.inlier_px),
        ("rescue_chi2", cfg.rescue_chi2),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(EkfError::InvalidParameter { name, value: v });
        }
    }
    if !intrinsics.is_valid() {
        return Err(EkfError::InvalidIntrinsics);
    }
    let mut report = RansacReport::default();
    // Candidates predictable at the prior.
    let mut usable = Vec::with_capacity(candidates.len());
    for o in candidates {
        if filter.landmark_block(o.id).is_none() {
            return Err(EkfError::UnknownLandmark(o.id.0));
        }
        if !o.uv.is_finite() {
            return Err(EkfError::NonFinite);
        }
        match filter.predict_observation(o.id, intrinsics, pixel_std) {
            Some(_) => usable.push(*o),
            None => report.rejected.push(o.id),
        }
    }
    if usable.is_empty() {
        return Ok(report);
    }
    let slots: Vec<usize> = usable
        .iter()
        .filter_map(|o| filter.slot_index(o.id))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut best: Vec<bool> = vec![false; usable.len()];
    let mut best_count = 0usize;
    let mut needed = cfg.hypotheses.max(1);
    let mut tried = 0;
    while tried < needed {
        tried += 1;
        let i = rng.random_range(0..usable.len());
        let mean = filter.corrected_mean(&usable[i..=i], intrinsics, pixel_std)?;
        let support: Vec<bool> = usable
            .iter()
            .zip(&slots)
            .map(|(o, &s)| {
                filter
                    .predict_uv_at(&mean, s, intrinsics)
                    .is_some_and(|uv| (uv - o.uv).length() < cfg.inlier_px)
            })
            .collect();
        let count = support.iter().filter(|b| **b).count();
        if count > best_count {
            best_count = count;
            best = support;
            needed = adaptive_count(count as f64 / usable.len() as f64, cfg.hypotheses.max(1));
        }
    }
    report.hypotheses_tried = tried;
    let inliers: Vec<Observation> = usable
        .iter()
        .zip(&best)
        .filter_map(|(o, b)| b.then_some(*o))
        .collect();
    filter.update(&inliers, intrinsics, pixel_std)?;
    report.low_innovation = inliers.iter().map(|o| o.id).collect();
    let mut rescued = Vec::new();
    for (o, b) in usable.iter().zip(&best) {
        if *b {
            continue;
        }
        let gated = filter
            .predict_observation(o.id, intrinsics, pixel_std)
            .and_then(|p| {
                let nu = o.uv - p.uv;
                let [[a, b], [_, d]] = p.innovation_cov;
                let det = a * d - b * b;
                (det > 0.0)
                    .then(|| (d * nu.x * nu.x - 2.0 * b * nu.x * nu.y + a * nu.y * nu.y) / det)
            })
            .is_some_and(|chi2| chi2 < cfg.rescue_chi2);
        if gated {
            rescued.push(*o);
        } else {
            report.rejected.push(o.id);
        }
    }
    if !rescued.is_empty() {
        filter.update(&rescued, intrinsics, pixel_std)?;
    }
    report.rescued = rescued.iter().map(|o| o.id).collect();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ekf::consistency::sim::gauss;
    use crate::ekf::filter::InitialState;
    use crate::ekf::motion::{Cv6Noise, MotionModel};
    use crate::geometry::{Se3, So3};
    use glam::{DVec2, DVec3};

    #[test]
    fn one_point_ransac_rejects_gross_outliers() {
        let k = Intrinsics::new(400.0, 400.0, 320.0, 240.0);
        let px = 0.5;
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let mut f = Filter::new(
            MotionModel::Cv6(Cv6Noise {
                accel_std: 1.0,
                angular_accel_std: 0.5,
            }),
            &InitialState {
                world_from_cam: Se3::IDENTITY,
                position_std: 1e-3,
                rotation_std: 1e-3,
                velocity_std: 0.2,
                angular_velocity_std: 0.2,
            },
        )
        .expect("valid");
        // Points with well-known depths (as after some tracking).
        let mut points = Vec::new();
        for _ in 0..40 {
            let p = DVec3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(3.0..8.0),
            );
            let uv = k.proj(p, None);
            let id = f
                .add_landmark(uv, &k, 1.0 / p.z, 0.002, px)
                .expect("a landmark");
            points.push((id, p));
        }
        // The camera moves and turns; the filter only predicts.
        let truth = Se3::new(
            So3::exp(DVec3::new(0.0, 0.01, 0.004)),
            DVec3::new(0.01, 0.0, 0.03),
        );
        f.predict(1.0 / 15.0);
        let cam_from_world = truth.inverse();
        let mut outliers = Vec::new();
        let candidates: Vec<Observation> = points
            .iter()
            .enumerate()
            .map(|(i, &(id, p))| {
                let mut uv = k.proj(cam_from_world.act(p), None)
                    + DVec2::new(gauss(&mut rng), gauss(&mut rng)) * px;
                if i % 10 < 3 {
                    let a = rng.random_range(0.0..std::f64::consts::TAU);
                    uv += DVec2::new(a.cos(), a.sin()) * rng.random_range(15.0..60.0);
                    outliers.push(id);
                }
                Observation { id, uv }
            })
            .collect();
        let report =
            one_point_ransac_update(&mut f, &candidates, &k, px, &OnePointRansac::default())
                .expect("ransac");
        for id in &outliers {
            assert!(report.rejected.contains(id), "outlier {id:?} accepted");
        }
        let accepted = report.low_innovation.len() + report.rescued.len();
        assert!(accepted >= 26, "{report:?}");
        assert!(report.hypotheses_tried < 100);
        let est = f.world_from_cam();
        assert!(
            (est.translation - truth.translation).length() < 0.01,
            "{est:?}"
        );
        let rot_err = (est.rotation * truth.rotation.inverse()).angle();
        assert!(rot_err < 3e-3, "rotation error {rot_err} rad");
        // Deterministic for a seed.
        let again = {
            let mut g = Filter::new(
                *f.model(),
                &InitialState {
                    world_from_cam: Se3::IDENTITY,
                    position_std: 1e-3,
                    rotation_std: 1e-3,
                    velocity_std: 0.2,
                    angular_velocity_std: 0.2,
                },
            )
            .expect("valid");
            for &(_, p) in &points {
                g.add_landmark(k.proj(p, None), &k, 1.0 / p.z, 0.002, px)
                    .expect("a landmark");
            }
            g.predict(1.0 / 15.0);
            one_point_ransac_update(&mut g, &candidates, &k, px, &OnePointRansac::default())
                .expect("ransac")
        };
        assert_eq!(again, report);
    }
}
