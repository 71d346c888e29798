//! Landmark parameterisations (Civera, Davison & Montiel 2008).
//!
//! - **Inverse depth** (6-d): `y = [x0, y0, z0, θ, φ, ρ]`: the anchor `a = (x0, y0, z0)` is the
//!   camera centre (world, m) at the first sight, `(θ, φ)` the azimuth and elevation (rad) of
//!   the viewing ray, `ρ` the inverse of the distance along that ray (1/m, Civera eq. 3). The
//!   point is `p = a + m(θ, φ) / ρ` with the unit bearing (Civera eq. 4)
//!
//!   `m(θ, φ) = B · (cos φ sin θ, −sin φ, cos φ cos θ)`
//!
//!   where `B = world_from_bearing` is a fixed rotation chosen by the motion model: the identity
//!   for `cv6` (the world is the first camera's frame, y down, so `B`'s polar axis, where the
//!   angles are singular, is the vertical), and for `cvtr` (world z up) the rotation whose
//!   columns are `(0, −1, 0), (0, 0, −1), (1, 0, 0)`: again the vertical is the polar axis, so a
//!   forward-looking camera never meets the singularity whatever its heading.
//! - **Euclidean** (3-d): `y = [X, Y, Z]` (world, m).
//!
//! **Linearity index** (Civera 2008 §VI, eq. for `L_ρ`): with `h = p − c` the ray from the
//! current camera centre `c`, `d = ‖h‖`, `α` the angle between `m` and `h`, and `σ_ρ` the
//! standard deviation of `ρ`,
//!
//!   `L = 4 σ_ρ / ρ² · |cos α| / d`.
//!
//! Below a threshold (Civera: 0.1) the map `y ↦ p` is close to linear over the uncertainty and
//! the landmark is converted to Euclidean, with the 3×6 Jacobian
//! `J = [I₃ | ∂m/∂θ / ρ | ∂m/∂φ / ρ | −m / ρ²]` applied to the covariance (`P ← J P Jᵀ` on the
//! landmark's rows and columns).

use glam::{DMat3, DVec3};

/// Size of an inverse-depth landmark block.
pub const INVERSE_DEPTH_DIM: usize = 6;
/// Size of a Euclidean landmark block.
pub const EUCLIDEAN_DIM: usize = 3;

/// Below this `√(m_x² + m_z²)` (in the bearing frame) a ray is on the polar axis and its
/// azimuth is undefined.
const POLAR_EPS: f64 = 1e-9;

/// Which parameterisation a landmark uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum LandmarkKind {
    /// `[x0, y0, z0, θ, φ, ρ]`.
    InverseDepth,
    /// `[X, Y, Z]`.
    Euclidean,
}

impl LandmarkKind {
    /// The size of the block in the state.
    pub fn dim(self) -> usize {
        match self {
            LandmarkKind::InverseDepth => INVERSE_DEPTH_DIM,
            LandmarkKind::Euclidean => EUCLIDEAN_DIM,
        }
    }
}

/// The unit bearing in the bearing frame, `(cos φ sin θ, −sin φ, cos φ cos θ)`, and its
/// derivatives `(∂/∂θ, ∂/∂φ)`.
pub fn bearing_local(theta: f64, phi: f64) -> (DVec3, DVec3, DVec3) {
    let (st, ct) = theta.sin_cos();
    let (sp, cp) = phi.sin_cos();
    (
        DVec3::new(cp * st, -sp, cp * ct),
        DVec3::new(cp * ct, 0.0, -cp * st),
        DVec3::new(-sp * st, -cp, -sp * ct),
    )
}

/// The world bearing `m(θ, φ) = B · m_local` and its derivatives `(∂m/∂θ, ∂m/∂φ)`.
pub fn bearing(theta: f64, phi: f64, world_from_bearing: &DMat3) -> (DVec3, DVec3, DVec3) {
    let (m, dt, dp) = bearing_local(theta, phi);
    (
        *world_from_bearing * m,
        *world_from_bearing * dt,
        *world_from_bearing * dp,
    )
}

/// Azimuth and elevation `(θ, φ)` of a direction and their 2×3 Jacobian.
pub type BearingAngles = ((f64, f64), [[f64; 3]; 2]);

/// Azimuth and elevation `(θ, φ)` of a (not necessarily unit) world direction `h`, and the
/// 2×3 Jacobian `∂(θ, φ)/∂h` (row-major): `θ = atan2(h_x, h_z)`, `φ = atan2(−h_y, √(h_x² + h_z²))`
/// in the bearing frame. `None` on the polar axis or for a non-finite `h`.
pub fn bearing_angles(h: DVec3, world_from_bearing: &DMat3) -> Option<BearingAngles> {
    let hb = world_from_bearing.transpose() * h;
    let r2 = hb.x * hb.x + hb.z * hb.z;
    let r = r2.sqrt();
    let n2 = r2 + hb.y * hb.y;
    if !hb.is_finite() || r < POLAR_EPS * n2.sqrt().max(f64::MIN_POSITIVE) {
        return None;
    }
    let theta = hb.x.atan2(hb.z);
    let phi = (-hb.y).atan2(r);
    // Local Jacobians, then rotated: ∂/∂h = ∂/∂h_b · Bᵀ.
    let dt_local = DVec3::new(hb.z / r2, 0.0, -hb.x / r2);
    let dp_local = DVec3::new(hb.y * hb.x / (r * n2), -r / n2, hb.y * hb.z / (r * n2));
    let dt = *world_from_bearing * dt_local;
    let dp = *world_from_bearing * dp_local;
    Some(((theta, phi), [dt.to_array(), dp.to_array()]))
}

/// The Euclidean point `a + m / ρ` of an inverse-depth landmark; `None` when `ρ ≤ 0`.
pub fn inverse_depth_point(y: &[f64; 6], world_from_bearing: &DMat3) -> Option<DVec3> {
    if y[5] <= 0.0 || !y.iter().all(|v| v.is_finite()) {
        return None;
    }
    let (m, _, _) = bearing(y[3], y[4], world_from_bearing);
    Some(DVec3::new(y[0], y[1], y[2]) + m / y[5])
}

/// The Euclidean point of an inverse-depth landmark and the 3×6 Jacobian
/// `[I₃ | ∂m/∂θ / ρ | ∂m/∂φ / ρ | −m / ρ²]` (row-major); `None` when `ρ ≤ 0`.
pub fn inverse_depth_to_euclidean(
    y: &[f64; 6],
    world_from_bearing: &DMat3,
) -> Option<(DVec3, [[f64; 6]; 3])> {
    let p = inverse_depth_point(y, world_from_bearing)?;
    let rho = y[5];
    let (m, dt, dp) = bearing(y[3], y[4], world_from_bearing);
    let mut j = [[0.0; 6]; 3];
    for r in 0..3 {
        j[r][r] = 1.0;
        j[r][3] = dt[r] / rho;
        j[r][4] = dp[r] / rho;
        j[r][5] = -m[r] / (rho * rho);
    }
    Some((p, j))
}

/// The linearity index `L = 4 σ_ρ / ρ² · |cos α| / d` (module docs) of an inverse-depth
/// landmark seen from the camera centre `camera_centre`. `f64::INFINITY` when `ρ ≤ 0` or the
/// camera sits on the point (never linear enough to convert).
pub fn linearity_index(
    y: &[f64; 6],
    sigma_rho: f64,
    camera_centre: DVec3,
    world_from_bearing: &DMat3,
) -> f64 {
    let Some(p) = inverse_depth_point(y, world_from_bearing) else {
        return f64::INFINITY;
    };
    let (m, _, _) = bearing(y[3], y[4], world_from_bearing);
    let h = p - camera_centre;
    let d = h.length();
    if d.is_nan() || d <= 0.0 || !sigma_rho.is_finite() {
        return f64::INFINITY;
    }
    let cos_alpha = m.dot(h) / d;
    4.0 * sigma_rho / (y[5] * y[5]) * cos_alpha.abs() / d
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::So3;

    fn frames() -> Vec<DMat3> {
        vec![
            DMat3::IDENTITY,
            DMat3::from_cols(
                DVec3::new(0.0, -1.0, 0.0),
                DVec3::new(0.0, 0.0, -1.0),
                DVec3::new(1.0, 0.0, 0.0),
            ),
            So3::exp(DVec3::new(0.3, -1.2, 2.0)).matrix(),
        ]
    }

    #[test]
    fn bearing_angles_invert_bearing_and_their_jacobian_matches_differences() {
        for b in frames() {
            for &(theta, phi) in &[(0.3, -0.2), (2.9, 1.2), (-2.0, 0.01), (-3.1, -1.4)] {
                let (m, _, _) = bearing(theta, phi, &b);
                assert!((m.length() - 1.0).abs() < 1e-14);
                let h = 2.5 * m;
                let ((t, p), j) = bearing_angles(h, &b).expect("off the pole");
                assert!((t - theta).abs() < 1e-12 && (p - phi).abs() < 1e-12);
                let eps = 1e-6;
                for k in 0..3 {
                    let mut e = DVec3::ZERO;
                    e[k] = eps;
                    let ((tp, pp), _) = bearing_angles(h + e, &b).expect("off the pole");
                    let ((tm, pm), _) = bearing_angles(h - e, &b).expect("off the pole");
                    assert!((j[0][k] - (tp - tm) / (2.0 * eps)).abs() < 1e-8);
                    assert!((j[1][k] - (pp - pm) / (2.0 * eps)).abs() < 1e-8);
                }
            }
        }
    }

    #[test]
    fn euclidean_jacobian_matches_differences() {
        for b in frames() {
            let y = [0.4, -1.0, 2.0, 0.7, -0.3, 0.25];
            let (p, j) = inverse_depth_to_euclidean(&y, &b).expect("positive rho");
            assert!((p - inverse_depth_point(&y, &b).expect("positive rho")).length() < 1e-15);
            for k in 0..6 {
                let eps = 1e-6;
                let (mut yp, mut ym) = (y, y);
                yp[k] += eps;
                ym[k] -= eps;
                let d = (inverse_depth_point(&yp, &b).expect("rho")
                    - inverse_depth_point(&ym, &b).expect("rho"))
                    / (2.0 * eps);
                for r in 0..3 {
                    assert!((j[r][k] - d[r]).abs() < 1e-6, "{r} {k}");
                }
            }
        }
    }

    #[test]
    fn linearity_index_falls_with_parallax_and_certainty() {
        let b = DMat3::IDENTITY;
        let y = [0.0, 0.0, 0.0, 0.0, 0.0, 0.2];
        let near = linearity_index(&y, 0.05, DVec3::ZERO, &b);
        let with_baseline = linearity_index(&y, 0.05, DVec3::new(2.0, 0.0, 0.0), &b);
        assert!(with_baseline < near);
        assert!(linearity_index(&y, 0.005, DVec3::ZERO, &b) < near);
        // 4 σ / ρ² · 1 / d with d = 5 m.
        assert!((near - 4.0 * 0.05 / 0.04 / 5.0).abs() < 1e-12);
        assert!(
            linearity_index(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], 0.1, DVec3::ONE, &b).is_infinite()
        );
    }
}
