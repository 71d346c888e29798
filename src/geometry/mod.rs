//! Geometry: the Lie groups SO(3), SE(3), Sim(3) in f64 and the pinhole camera.
//!
//! | item | storage | tangent | retraction |
//! |---|---|---|---|
//! | [`So3`] | `[qx, qy, qz, qw]` | `φ` | `Exp(φ) · R` |
//! | [`Se3`] | `[tx, ty, tz, qx, qy, qz, qw]` | `[τ; φ]` | `Exp(ξ) · T` |
//! | [`Sim3`] | `[tx, ty, tz, qx, qy, qz, qw, s]` | `[τ; φ; σ]` | `Exp(ξ) · T` |
//!
//! Poses are named `a_from_b` and compose right to left
//! (`c_from_a = c_from_b * b_from_a`). The shaders use the f32 twins in
//! `shaders/common/se3.wgsl` and `shaders/common/proj.wgsl`.

pub mod camera;
pub mod grid;
pub mod se3;
pub mod sim3;
pub mod so3;

pub use camera::Intrinsics;
pub use grid::{CellStats, cell_stats, reproject_grid, transfer};
pub use se3::Se3;
pub use sim3::Sim3;
pub use so3::So3;

/// A 6-vector, e.g. an SE(3) tangent `[τ; φ]`.
pub type Vec6 = [f64; 6];
/// A 6x6 row-major matrix.
pub type Mat6 = [[f64; 6]; 6];

/// `m · v` for a 6x6 row-major matrix.
pub fn mat6_mul_vec(m: &Mat6, v: &Vec6) -> Vec6 {
    let mut out = [0.0; 6];
    for (o, row) in out.iter_mut().zip(m) {
        *o = row.iter().zip(v).map(|(a, b)| a * b).sum();
    }
    out
}
