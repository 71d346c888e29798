//! Sim(3): similarity transforms `p ↦ s R p + t`, in f64.
//!
//! - Storage: `[tx, ty, tz, qx, qy, qz, qw, s]`.
//! - Tangent: `[τ; φ; σ]` with scale `s = e^σ`. `Exp = (Exp_SO3(φ), W(φ, σ) τ, e^σ)` where
//!   `W = A φ^ + B φ^² + C I` (θ = |φ|, `C = (e^σ − 1)/σ`, A and B as in [`w_matrix`]).
//! - Adjoint (7x7, row-major): `[[s R, t^ R, −t], [0, R, 0], [0, 0, 1]]`, so that
//!   `T · Exp(ξ) · T⁻¹ = Exp(Ad_T ξ)`.

use super::Se3;
use super::so3::{SMALL_ANGLE, So3, hat};
use glam::{DMat3, DVec3};
use std::ops::Mul;

/// A tangent vector `[τ; φ; σ]` of Sim(3).
pub type Vec7 = [f64; 7];
/// A 7x7 row-major matrix.
pub type Mat7 = [[f64; 7]; 7];

/// A similarity transform `p ↦ s R p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sim3 {
    /// Rotation part `R`.
    pub rotation: So3,
    /// Translation part `t`.
    pub translation: DVec3,
    /// Scale `s > 0`.
    pub scale: f64,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::IDENTITY
    }
}

/// The matrix `W(φ, σ)` that maps the tangent's `τ` to the translation in `Exp`.
pub fn w_matrix(phi: DVec3, sigma: f64) -> DMat3 {
    let theta2 = phi.length_squared();
    let theta = theta2.sqrt();
    let omega = hat(phi);
    let omega2 = omega * omega;
    let scale = sigma.exp();
    let (a, b, c);
    if sigma.abs() < SMALL_ANGLE {
        c = 1.0;
        if theta < SMALL_ANGLE {
            a = 0.5;
            b = 1.0 / 6.0;
        } else {
            a = (1.0 - theta.cos()) / theta2;
            b = (theta - theta.sin()) / (theta2 * theta);
        }
    } else {
        c = (scale - 1.0) / sigma;
        let sigma2 = sigma * sigma;
        if theta < SMALL_ANGLE {
            a = ((sigma - 1.0) * scale + 1.0) / sigma2;
            b = (scale * 0.5 * sigma2 + scale - 1.0 - sigma * scale) / (sigma2 * sigma);
        } else {
            let sa = scale * theta.sin();
            let sb = scale * theta.cos();
            let den = theta2 + sigma2;
            a = (sa * sigma + (1.0 - sb) * theta) / (theta * den);
            b = (c - ((sb - 1.0) * sigma + sa * theta) / den) / theta2;
        }
    }
    a * omega + b * omega2 + c * DMat3::IDENTITY
}

impl Sim3 {
    /// The identity.
    pub const IDENTITY: Self = Self {
        rotation: So3::IDENTITY,
        translation: DVec3::ZERO,
        scale: 1.0,
    };

    /// From parts.
    pub fn new(rotation: So3, translation: DVec3, scale: f64) -> Self {
        Self {
            rotation,
            translation,
            scale,
        }
    }

    /// A rigid transform as a similarity with unit scale.
    pub fn from_se3(t: &Se3) -> Self {
        Self::new(t.rotation, t.translation, 1.0)
    }

    /// The rigid part, dropping the scale.
    pub fn rigid(&self) -> Se3 {
        Se3::new(self.rotation, self.translation)
    }

    /// From storage `[tx, ty, tz, qx, qy, qz, qw, s]`.
    pub fn from_storage(v: [f64; 8]) -> Self {
        Self::new(
            So3::from_xyzw([v[3], v[4], v[5], v[6]]),
            DVec3::new(v[0], v[1], v[2]),
            v[7],
        )
    }

    /// Storage `[tx, ty, tz, qx, qy, qz, qw, s]`.
    pub fn to_storage(&self) -> [f64; 8] {
        let q = self.rotation.to_xyzw();
        let t = self.translation;
        [t.x, t.y, t.z, q[0], q[1], q[2], q[3], self.scale]
    }

    /// `Exp([τ; φ; σ])`.
    pub fn exp(xi: &Vec7) -> Self {
        let tau = DVec3::new(xi[0], xi[1], xi[2]);
        let phi = DVec3::new(xi[3], xi[4], xi[5]);
        let sigma = xi[6];
        Self::new(So3::exp(phi), w_matrix(phi, sigma) * tau, sigma.exp())
    }

    /// `Log(T) = [τ; φ; σ]`.
    pub fn log(&self) -> Vec7 {
        let phi = self.rotation.log();
        let sigma = self.scale.ln();
        let tau = w_matrix(phi, sigma).inverse() * self.translation;
        [tau.x, tau.y, tau.z, phi.x, phi.y, phi.z, sigma]
    }

    /// The inverse.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        let s_inv = 1.0 / self.scale;
        Self::new(r_inv, -s_inv * r_inv.act(self.translation), s_inv)
    }

    /// Applies the transform: `s R p + t`.
    pub fn act(&self, p: DVec3) -> DVec3 {
        self.scale * self.rotation.act(p) + self.translation
    }

    /// Applies the transform to a rigid pose expressed in the source frame:
    /// `target_from_cam = (self · source_from_cam)` with the scale applied to the translation
    /// only, which is how trajectories are aligned (the rotation of a camera is scale-free).
    pub fn act_pose(&self, source_from_cam: &Se3) -> Se3 {
        Se3::new(
            self.rotation * source_from_cam.rotation,
            self.act(source_from_cam.translation),
        )
    }

    /// Left retraction `Exp(ξ) · T`.
    pub fn retract(&self, xi: &Vec7) -> Self {
        Self::exp(xi) * *self
    }

    /// The 7x7 adjoint (row-major), see the module docs.
    pub fn adjoint(&self) -> Mat7 {
        let r = self.rotation.matrix();
        let sr = self.scale * r;
        let tr = hat(self.translation) * r;
        let mut ad = [[0.0; 7]; 7];
        for i in 0..3 {
            for j in 0..3 {
                ad[i][j] = sr.col(j)[i];
                ad[i][j + 3] = tr.col(j)[i];
                ad[i + 3][j + 3] = r.col(j)[i];
            }
            ad[i][6] = -self.translation[i];
        }
        ad[6][6] = 1.0;
        ad
    }
}

impl Mul for Sim3 {
    type Output = Sim3;
    fn mul(self, rhs: Sim3) -> Sim3 {
        Sim3::new(
            self.rotation * rhs.rotation,
            self.scale * self.rotation.act(rhs.translation) + self.translation,
            self.scale * rhs.scale,
        )
    }
}
