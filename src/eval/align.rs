//! Trajectory alignment: Umeyama's least-squares similarity (Umeyama 1991, eqs. 34–43), as
//! evo's `geometry.umeyama_alignment` and `PosePath3D.align`.
//!
//! For matched positions `x_i` (estimate) and `y_i` (reference), `i = 1..n`:
//! - means `μx, μy`; variance `σx² = (1/n) Σ |x_i − μx|²`;
//! - covariance `Σxy = (1/n) Σ (y_i − μy)(x_i − μx)ᵀ = U D Vᵀ` (SVD, `D` non-increasing);
//! - `S = diag(1, 1, −1)` when `det U · det V < 0` (a reflection would fit better: it is
//!   replaced by the best proper rotation, as Kabsch), else `I`;
//! - `R = U S Vᵀ`, `s = tr(D S) / σx²` (or 1 without scale), `t = μy − s R μx`.
//!
//! The result is `ref_from_est`: `y ≈ s R x + t`. It is applied to estimated poses with
//! [`Sim3::act_pose`] (rotation `R · R_i`, position `s R p_i + t`), which is evo's
//! `scale(s)` followed by `transform(se3(R, t))`.
//!
//! Degeneracy follows evo: fewer than two singular values above `f64::EPSILON` (collinear or
//! coincident points) is an error, for SE(3) and Sim(3) alike.

use super::EvalError;
use crate::geometry::{Se3, Sim3, So3};
use glam::{DMat3, DVec3};
use serde::Serialize;
use std::fmt;
use std::str::FromStr;

/// Fewest matched poses that can fix a rotation (two centred points are always collinear).
pub const MIN_ALIGNMENT_POSES: usize = 3;

/// Singular values of the covariance at or below this are treated as zero (evo uses numpy's
/// `finfo(float64).eps` as an absolute threshold).
pub const SINGULAR_VALUE_EPS: f64 = f64::EPSILON;

/// How the estimate is aligned to the reference before computing errors.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Alignment {
    /// No alignment (evo without `-a`).
    None,
    /// Rigid Umeyama alignment (evo `-a`).
    #[default]
    Se3,
    /// Similarity Umeyama alignment, rotation, translation and scale (evo `-as`).
    Sim3,
}

impl Alignment {
    /// The name used on the command line and in reports: `none`, `se3` or `sim3`.
    pub fn as_str(&self) -> &'static str {
        match self {
            Alignment::None => "none",
            Alignment::Se3 => "se3",
            Alignment::Sim3 => "sim3",
        }
    }
}

impl fmt::Display for Alignment {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Alignment {
    type Err = EvalError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "none" => Ok(Alignment::None),
            "se3" => Ok(Alignment::Se3),
            "sim3" => Ok(Alignment::Sim3),
            _ => Err(EvalError::InvalidOptions {
                field: "alignment",
                message: format!("expected `none`, `se3` or `sim3`, found `{s}`"),
            }),
        }
    }
}

/// Umeyama alignment of `src` onto `dst` (see the module docs): the `dst_from_src` similarity
/// minimising `Σ |dst_i − (s R src_i + t)|²`, with `s = 1` unless `with_scale`.
pub fn umeyama(src: &[DVec3], dst: &[DVec3], with_scale: bool) -> Result<Sim3, EvalError> {
    if src.len() != dst.len() {
        return Err(EvalError::InvalidInput {
            context: "umeyama",
            message: format!(
                "{} source points but {} target points",
                src.len(),
                dst.len()
            ),
        });
    }
    let n = src.len();
    if n < MIN_ALIGNMENT_POSES {
        return Err(EvalError::TooFewPoses {
            what: "Umeyama alignment",
            needed: MIN_ALIGNMENT_POSES,
            found: n,
        });
    }
    let inv_n = 1.0 / n as f64;
    let mean_x = src.iter().copied().sum::<DVec3>() * inv_n;
    let mean_y = dst.iter().copied().sum::<DVec3>() * inv_n;
    let sigma_x = inv_n
        * src
            .iter()
            .map(|x| (*x - mean_x).length_squared())
            .sum::<f64>();

    let mut cov = faer::Mat::<f64>::zeros(3, 3);
    for (x, y) in src.iter().zip(dst) {
        let dx = *x - mean_x;
        let dy = *y - mean_y;
        for r in 0..3 {
            for c in 0..3 {
                cov[(r, c)] += dy[r] * dx[c];
            }
        }
    }
    for r in 0..3 {
        for c in 0..3 {
            cov[(r, c)] *= inv_n;
        }
    }
    let svd = cov.svd().map_err(|e| EvalError::DegenerateAlignment {
        reason: format!("SVD of the 3x3 covariance failed: {e:?}"),
    })?;
    let d = svd.S().column_vector();
    let nonzero = (0..3).filter(|&i| d[i] > SINGULAR_VALUE_EPS).count();
    if nonzero < 2 {
        return Err(EvalError::DegenerateAlignment {
            reason: format!(
                "covariance rank {nonzero} < 2 (the {n} positions are collinear or coincident; \
                 singular values {:.3e}, {:.3e}, {:.3e})",
                d[0], d[1], d[2]
            ),
        });
    }
    let u = to_dmat3(svd.U());
    let v = to_dmat3(svd.V());
    let reflect = u.determinant() * v.determinant() < 0.0;
    let s_diag = DVec3::new(1.0, 1.0, if reflect { -1.0 } else { 1.0 });
    let rotation = u * DMat3::from_diagonal(s_diag) * v.transpose();
    let scale = if with_scale {
        if sigma_x <= 0.0 {
            return Err(EvalError::DegenerateAlignment {
                reason: "source positions have zero variance".into(),
            });
        }
        (d[0] * s_diag.x + d[1] * s_diag.y + d[2] * s_diag.z) / sigma_x
    } else {
        1.0
    };
    if !(scale.is_finite() && scale > 0.0) {
        return Err(EvalError::DegenerateAlignment {
            reason: format!("non-positive scale {scale}"),
        });
    }
    let translation = mean_y - scale * (rotation * mean_x);
    Ok(Sim3::new(So3::from_matrix(rotation), translation, scale))
}

fn to_dmat3(m: faer::MatRef<'_, f64>) -> DMat3 {
    DMat3::from_cols(
        DVec3::new(m[(0, 0)], m[(1, 0)], m[(2, 0)]),
        DVec3::new(m[(0, 1)], m[(1, 1)], m[(2, 1)]),
        DVec3::new(m[(0, 2)], m[(1, 2)], m[(2, 2)]),
    )
}

/// The `ref_from_est` transform that aligns matched `estimate` poses to `reference` poses
/// (Umeyama on the positions; identity for [`Alignment::None`]).
pub fn align(reference: &[Se3], estimate: &[Se3], alignment: Alignment) -> Result<Sim3, EvalError> {
    if reference.len() != estimate.len() {
        return Err(EvalError::InvalidInput {
            context: "align",
            message: format!(
                "{} reference poses but {} estimated poses (associate them first)",
                reference.len(),
                estimate.len()
            ),
        });
    }
    let with_scale = match alignment {
        Alignment::None => return Ok(Sim3::IDENTITY),
        Alignment::Se3 => false,
        Alignment::Sim3 => true,
    };
    let src: Vec<DVec3> = estimate.iter().map(|p| p.translation).collect();
    let dst: Vec<DVec3> = reference.iter().map(|p| p.translation).collect();
    umeyama(&src, &dst, with_scale)
}

/// Applies `ref_from_est` to every estimated pose ([`Sim3::act_pose`]).
pub fn apply_alignment(ref_from_est: &Sim3, estimate: &[Se3]) -> Vec<Se3> {
    estimate.iter().map(|p| ref_from_est.act_pose(p)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_alignment_names() {
        assert_eq!("SIM3".parse::<Alignment>().unwrap(), Alignment::Sim3);
        assert_eq!("se3".parse::<Alignment>().unwrap(), Alignment::Se3);
        assert_eq!(" none ".parse::<Alignment>().unwrap(), Alignment::None);
        assert!("se(3)".parse::<Alignment>().is_err());
        for a in [Alignment::None, Alignment::Se3, Alignment::Sim3] {
            assert_eq!(a.to_string().parse::<Alignment>().unwrap(), a);
        }
    }

    #[test]
    fn collinear_points_are_degenerate() {
        let src: Vec<DVec3> = (0..5)
            .map(|i| DVec3::new(i as f64, 2.0 * i as f64, 0.5))
            .collect();
        let err = umeyama(&src, &src, true).unwrap_err();
        assert!(
            matches!(err, EvalError::DegenerateAlignment { .. }),
            "{err}"
        );
        let two = &src[..2];
        assert!(matches!(
            umeyama(two, two, false),
            Err(EvalError::TooFewPoses {
                needed: 3,
                found: 2,
                ..
            })
        ));
    }
}
