//! SO(3): rotations as unit quaternions, in f64.
//!
//! - Storage: a unit quaternion `[qx, qy, qz, qw]` (Hamilton convention, the one glam and
//!   lietorch use). `q` and `-q` are the same rotation; [`So3::log`] picks the shortest one.
//! - Tangent: `φ ∈ R³` (axis · angle), `Exp(φ) = exp(φ^)` where `φ^` is the skew matrix
//!   ([`hat`]).
//! - Left Jacobian: `J_l(φ) = I + (1 − cos θ)/θ² φ^ + (θ − sin θ)/θ³ φ^²`, θ = |φ|, with
//!   `Exp(φ + δ) ≈ Exp(J_l(φ) δ) · Exp(φ)`.
//!
//! Near θ = 0 the closed forms switch to their Taylor series; near θ = π `log` stays accurate
//! because it is computed from the quaternion with `atan2`.

use glam::{DMat3, DQuat, DVec3};
use std::ops::Mul;

/// Below this angle (radians) the closed forms switch to Taylor series.
pub const SMALL_ANGLE: f64 = 1e-6;

/// `|‖q‖² − 1|` below which a quaternion is taken as unit and kept as given.
const UNIT_NORM_TOL: f64 = 4.0 * f64::EPSILON;

/// A rotation in 3D, stored as a unit quaternion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct So3 {
    q: DQuat,
}

impl Default for So3 {
    fn default() -> Self {
        Self::IDENTITY
    }
}

/// The skew-symmetric matrix `v^` with `v^ · w = v × w`.
pub fn hat(v: DVec3) -> DMat3 {
    DMat3::from_cols(
        DVec3::new(0.0, v.z, -v.y),
        DVec3::new(-v.z, 0.0, v.x),
        DVec3::new(v.y, -v.x, 0.0),
    )
}

/// The inverse of [`hat`]: reads the vector out of a (nearly) skew matrix.
pub fn vee(m: DMat3) -> DVec3 {
    0.5 * DVec3::new(
        m.y_axis.z - m.z_axis.y,
        m.z_axis.x - m.x_axis.z,
        m.x_axis.y - m.y_axis.x,
    )
}

/// Left Jacobian of SO(3), `J_l(φ)` (see the module docs).
pub fn left_jacobian(phi: DVec3) -> DMat3 {
    let theta2 = phi.length_squared();
    let theta = theta2.sqrt();
    let w = hat(phi);
    let (a, b) = if theta < SMALL_ANGLE {
        (0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        (
            (1.0 - theta.cos()) / theta2,
            (theta - theta.sin()) / (theta2 * theta),
        )
    };
    DMat3::IDENTITY + a * w + b * (w * w)
}

/// Inverse of the left Jacobian, `J_l(φ)⁻¹ = I − ½ φ^ + (1/θ² − cot(θ/2)/(2θ)) φ^²`.
pub fn left_jacobian_inv(phi: DVec3) -> DMat3 {
    let theta2 = phi.length_squared();
    let theta = theta2.sqrt();
    let w = hat(phi);
    let c = if theta < SMALL_ANGLE {
        1.0 / 12.0 + theta2 / 720.0
    } else {
        1.0 / theta2 - (0.5 * theta).cos() / (0.5 * theta).sin() / (2.0 * theta)
    };
    DMat3::IDENTITY - 0.5 * w + c * (w * w)
}

impl So3 {
    /// The identity rotation.
    pub const IDENTITY: Self = Self { q: DQuat::IDENTITY };

    /// From any non-zero quaternion (normalised here, unless it is already unit to within a
    /// few ulp, so that storage round trips are bit-exact).
    pub fn from_quat(q: DQuat) -> Self {
        if (q.length_squared() - 1.0).abs() <= UNIT_NORM_TOL {
            Self { q }
        } else {
            Self { q: q.normalize() }
        }
    }

    /// From a quaternion `[qx, qy, qz, qw]` that is already unit, taken as is (neither checked
    /// nor normalised): for `const` rotations, whose norm a test should check.
    pub const fn from_unit_xyzw(q_xyzw: [f64; 4]) -> Self {
        Self {
            q: DQuat::from_xyzw(q_xyzw[0], q_xyzw[1], q_xyzw[2], q_xyzw[3]),
        }
    }

    /// From storage order `[qx, qy, qz, qw]` (normalised here).
    pub fn from_xyzw(q_xyzw: [f64; 4]) -> Self {
        Self::from_quat(DQuat::from_xyzw(q_xyzw[0], q_xyzw[1], q_xyzw[2], q_xyzw[3]))
    }

    /// From a rotation matrix (orthonormalised through the quaternion).
    pub fn from_matrix(m: DMat3) -> Self {
        Self::from_quat(DQuat::from_mat3(&m))
    }

    /// The unit quaternion.
    pub fn quat(&self) -> DQuat {
        self.q
    }

    /// Storage order `[qx, qy, qz, qw]`.
    pub fn to_xyzw(&self) -> [f64; 4] {
        [self.q.x, self.q.y, self.q.z, self.q.w]
    }

    /// The rotation matrix.
    pub fn matrix(&self) -> DMat3 {
        DMat3::from_quat(self.q)
    }

    /// `Exp(φ)`.
    pub fn exp(phi: DVec3) -> Self {
        let theta2 = phi.length_squared();
        let theta = theta2.sqrt();
        let (imag, real) = if theta < SMALL_ANGLE {
            (0.5 - theta2 / 48.0, 1.0 - theta2 / 8.0)
        } else {
            let half = 0.5 * theta;
            (half.sin() / theta, half.cos())
        };
        let v = imag * phi;
        Self::from_quat(DQuat::from_xyzw(v.x, v.y, v.z, real))
    }

    /// `Log(R)`, with angle in `[0, π]`.
    pub fn log(&self) -> DVec3 {
        let mut q = self.q;
        if q.w < 0.0 {
            q = -q;
        }
        let v = DVec3::new(q.x, q.y, q.z);
        let n = v.length();
        if n < SMALL_ANGLE {
            // θ ≈ 2 n, so φ ≈ 2 v (1 + n²/(6 w²)) for small n.
            return 2.0 * v / q.w * (1.0 - n * n / (3.0 * q.w * q.w));
        }
        let theta = 2.0 * n.atan2(q.w);
        v * (theta / n)
    }

    /// The inverse rotation.
    pub fn inverse(&self) -> Self {
        Self {
            q: self.q.conjugate(),
        }
    }

    /// Rotates a point.
    pub fn act(&self, p: DVec3) -> DVec3 {
        self.q * p
    }

    /// The adjoint, `Ad_R = R`: `R · Exp(φ) · R⁻¹ = Exp(R φ)`.
    pub fn adjoint(&self) -> DMat3 {
        self.matrix()
    }

    /// The rotation angle in radians, in `[0, π]`.
    pub fn angle(&self) -> f64 {
        self.log().length()
    }
}

impl Mul for So3 {
    type Output = So3;
    fn mul(self, rhs: So3) -> So3 {
        So3::from_quat(self.q * rhs.q)
    }
}
