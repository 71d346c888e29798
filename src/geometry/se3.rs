//! SE(3): rigid transforms, in f64.
//!
//! - Storage: `[tx, ty, tz, qx, qy, qz, qw]` ([`Se3::to_storage`] / [`Se3::from_storage`]).
//! - Action: `T · p = R p + t`.
//! - Tangent: `ξ = [τ; φ]` (translation part first). `Exp(ξ) = (Exp_SO3(φ), J_l(φ) τ)`,
//!   where `J_l` is the SO(3) left Jacobian ([`super::so3::left_jacobian`]).
//! - Retraction is on the left: [`Se3::retract`] gives `Exp(ξ) · T`.
//! - Adjoint: `T · Exp(ξ) · T⁻¹ = Exp(Ad_T ξ)` with `Ad_T = [[R, t^ R], [0, R]]`.

use super::so3::{So3, hat, left_jacobian, left_jacobian_inv};
use super::{Mat6, Vec6};
use glam::{DMat3, DMat4, DVec3, DVec4};
use std::ops::Mul;

/// A rigid transform `p ↦ R p + t`.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Se3 {
    /// Rotation part `R`.
    pub rotation: So3,
    /// Translation part `t`.
    pub translation: DVec3,
}

/// Splits a tangent `[τ; φ]` into its translation and rotation parts.
pub fn split_tangent(xi: &Vec6) -> (DVec3, DVec3) {
    (
        DVec3::new(xi[0], xi[1], xi[2]),
        DVec3::new(xi[3], xi[4], xi[5]),
    )
}

/// Joins translation and rotation parts into a tangent `[τ; φ]`.
pub fn join_tangent(tau: DVec3, phi: DVec3) -> Vec6 {
    [tau.x, tau.y, tau.z, phi.x, phi.y, phi.z]
}

impl Se3 {
    /// The identity transform.
    pub const IDENTITY: Self = Self {
        rotation: So3::IDENTITY,
        translation: DVec3::ZERO,
    };

    /// From a rotation and a translation.
    pub fn new(rotation: So3, translation: DVec3) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// A pure translation.
    pub fn from_translation(translation: DVec3) -> Self {
        Self::new(So3::IDENTITY, translation)
    }

    /// From storage order `[tx, ty, tz, qx, qy, qz, qw]` (the quaternion is normalised).
    pub fn from_storage(s: [f64; 7]) -> Self {
        Self::new(
            So3::from_xyzw([s[3], s[4], s[5], s[6]]),
            DVec3::new(s[0], s[1], s[2]),
        )
    }

    /// Storage order `[tx, ty, tz, qx, qy, qz, qw]`.
    pub fn to_storage(&self) -> [f64; 7] {
        let q = self.rotation.to_xyzw();
        let t = self.translation;
        [t.x, t.y, t.z, q[0], q[1], q[2], q[3]]
    }

    /// From a homogeneous 4x4 matrix (the rotation block is orthonormalised).
    pub fn from_matrix(m: DMat4) -> Self {
        let r = DMat3::from_mat4(m);
        Self::new(So3::from_matrix(r), m.w_axis.truncate())
    }

    /// The homogeneous 4x4 matrix.
    pub fn matrix(&self) -> DMat4 {
        let r = self.rotation.matrix();
        DMat4::from_cols(
            r.x_axis.extend(0.0),
            r.y_axis.extend(0.0),
            r.z_axis.extend(0.0),
            DVec4::new(
                self.translation.x,
                self.translation.y,
                self.translation.z,
                1.0,
            ),
        )
    }

    /// The rows of the upper 3x4 block `[R | t]`, as KITTI stores poses.
    pub fn to_rows_3x4(&self) -> [[f64; 4]; 3] {
        let m = self.matrix();
        let mut rows = [[0.0; 4]; 3];
        for (r, row) in rows.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = m.col(c)[r];
            }
        }
        rows
    }

    /// From the rows of the upper 3x4 block `[R | t]`.
    pub fn from_rows_3x4(rows: [[f64; 4]; 3]) -> Self {
        let col = |c: usize| DVec3::new(rows[0][c], rows[1][c], rows[2][c]);
        Self::new(
            So3::from_matrix(DMat3::from_cols(col(0), col(1), col(2))),
            col(3),
        )
    }

    /// `Exp([τ; φ])`.
    pub fn exp(xi: &Vec6) -> Self {
        let (tau, phi) = split_tangent(xi);
        Self::new(So3::exp(phi), left_jacobian(phi) * tau)
    }

    /// `Log(T) = [τ; φ]`.
    pub fn log(&self) -> Vec6 {
        let phi = self.rotation.log();
        let tau = left_jacobian_inv(phi) * self.translation;
        join_tangent(tau, phi)
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        Self::new(r_inv, -r_inv.act(self.translation))
    }

    /// Applies the transform to a point: `R p + t`.
    pub fn act(&self, p: DVec3) -> DVec3 {
        self.rotation.act(p) + self.translation
    }

    /// Applies the transform to a homogeneous point `[X, Y, Z, W]`: `[R X + t W; W]`.
    pub fn act_homogeneous(&self, p: DVec4) -> DVec4 {
        (self.rotation.act(p.truncate()) + self.translation * p.w).extend(p.w)
    }

    /// Left retraction `Exp(ξ) · T`.
    pub fn retract(&self, xi: &Vec6) -> Self {
        Self::exp(xi) * *self
    }

    /// `∂(Exp(ξ) · q)/∂ξ` at `ξ = 0` for an already transformed homogeneous point
    /// `q = [X, Y, Z, W]`: the 3x6 block `[W·I | −[X Y Z]^]` (row-major), for tangents `[τ; φ]`.
    /// For a Euclidean point use `W = 1`.
    pub fn dx_exp_act_at_0(q: DVec4) -> [[f64; 6]; 3] {
        let h = hat(q.truncate());
        let mut j = [[0.0; 6]; 3];
        for (r, row) in j.iter_mut().enumerate() {
            row[r] = q.w;
            for c in 0..3 {
                row[3 + c] = -h.col(c)[r];
            }
        }
        j
    }

    /// The 6x6 adjoint `[[R, t^ R], [0, R]]` (row-major), for tangents `[τ; φ]`.
    pub fn adjoint(&self) -> Mat6 {
        let r = self.rotation.matrix();
        let tr = hat(self.translation) * r;
        let mut ad = [[0.0; 6]; 6];
        for i in 0..3 {
            for j in 0..3 {
                ad[i][j] = r.col(j)[i];
                ad[i][j + 3] = tr.col(j)[i];
                ad[i + 3][j + 3] = r.col(j)[i];
            }
        }
        ad
    }
}

impl Mul for Se3 {
    type Output = Se3;
    fn mul(self, rhs: Se3) -> Se3 {
        Se3::new(
            self.rotation * rhs.rotation,
            self.rotation.act(rhs.translation) + self.translation,
        )
    }
}
