//! Pinhole camera: projection and back-projection of (pixel, inverse depth), with Jacobians.
//!
//! - Pixel coordinates put the centre of the top-left pixel at (0, 0).
//! - `proj(P) = (fx X/Z + cx, fy Y/Z + cy)` for a point `P = (X, Y, Z)` in the camera frame.
//!   It is scale-invariant, so it also projects homogeneous points `[X, Y, Z, W]` (W ignored).
//! - `iproj(u, v, d) = [(u − cx)/fx, (v − cy)/fy, 1, d]`, the homogeneous point at inverse depth
//!   `d` (DROID-SLAM §3.3): `d = 0` is a point at infinity and stays well defined.
//!   [`Intrinsics::backproject`] gives the Euclidean point `[x, y, 1] / d`.
//! - Resizing an image by factors `(sx, sy)` maps intrinsics as `f' = s f`,
//!   `c' = s (c + ½) − ½` ([`Intrinsics::scaled`]), which keeps pixel centres aligned; at 1/8
//!   resolution the grid cell `k` covers full-resolution pixels `8k .. 8k+7`.
//!
//! Jacobians are optional out-parameters (gtsam's `OptionalJacobian` pattern), row-major.

use glam::{DMat3, DVec2, DVec3, DVec4};

/// A 2x3 row-major Jacobian.
pub type Jac2x3 = [[f64; 3]; 2];
/// A 3x2 row-major Jacobian.
pub type Jac3x2 = [[f64; 2]; 3];

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// From `fx, fy, cx, cy`.
    pub const fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self { fx, fy, cx, cy }
    }

    /// From `[fx, fy, cx, cy]`.
    pub fn from_array(a: [f64; 4]) -> Self {
        Self::new(a[0], a[1], a[2], a[3])
    }

    /// As `[fx, fy, cx, cy]`.
    pub fn to_array(&self) -> [f64; 4] {
        [self.fx, self.fy, self.cx, self.cy]
    }

    /// True when every value is finite and both focal lengths are positive.
    pub fn is_valid(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite()) && self.fx > 0.0 && self.fy > 0.0
    }

    /// The 3x3 calibration matrix `K`.
    pub fn matrix(&self) -> DMat3 {
        DMat3::from_cols(
            DVec3::new(self.fx, 0.0, 0.0),
            DVec3::new(0.0, self.fy, 0.0),
            DVec3::new(self.cx, self.cy, 1.0),
        )
    }

    /// Intrinsics of the image resized by `(sx, sy)` (see the module docs).
    pub fn scaled(&self, sx: f64, sy: f64) -> Self {
        Self::new(
            self.fx * sx,
            self.fy * sy,
            sx * (self.cx + 0.5) - 0.5,
            sy * (self.cy + 0.5) - 0.5,
        )
    }

    /// Intrinsics of the image cropped so that pixel `(x0, y0)` becomes the origin.
    pub fn cropped(&self, x0: f64, y0: f64) -> Self {
        Self::new(self.fx, self.fy, self.cx - x0, self.cy - y0)
    }

    /// Projects a camera-frame point; `jac` receives `∂uv/∂P`.
    pub fn proj(&self, p: DVec3, jac: Option<&mut Jac2x3>) -> DVec2 {
        let inv_z = 1.0 / p.z;
        let x = p.x * inv_z;
        let y = p.y * inv_z;
        if let Some(j) = jac {
            *j = [
                [self.fx * inv_z, 0.0, -self.fx * x * inv_z],
                [0.0, self.fy * inv_z, -self.fy * y * inv_z],
            ];
        }
        DVec2::new(self.fx * x + self.cx, self.fy * y + self.cy)
    }

    /// Projects a homogeneous point `[X, Y, Z, W]` (W is ignored: projection is scale-free).
    pub fn proj_homogeneous(&self, p: DVec4, jac: Option<&mut Jac2x3>) -> DVec2 {
        self.proj(p.truncate(), jac)
    }

    /// The homogeneous point `[x, y, 1, d]` at pixel `uv` and inverse depth `disp`.
    /// Its Jacobian is constant: `∂/∂u = [1/fx, 0, 0, 0]`, `∂/∂v = [0, 1/fy, 0, 0]`,
    /// `∂/∂d = [0, 0, 0, 1]`.
    pub fn iproj(&self, uv: DVec2, disp: f64) -> DVec4 {
        DVec4::new(
            (uv.x - self.cx) / self.fx,
            (uv.y - self.cy) / self.fy,
            1.0,
            disp,
        )
    }

    /// The Euclidean point `[x, y, 1] / disp`; `jac_uv` receives `∂P/∂uv` and `jac_disp`
    /// `∂P/∂disp`. `disp` must be non-zero.
    pub fn backproject(
        &self,
        uv: DVec2,
        disp: f64,
        jac_uv: Option<&mut Jac3x2>,
        jac_disp: Option<&mut DVec3>,
    ) -> DVec3 {
        let ray = DVec3::new((uv.x - self.cx) / self.fx, (uv.y - self.cy) / self.fy, 1.0);
        let depth = 1.0 / disp;
        if let Some(j) = jac_uv {
            *j = [[depth / self.fx, 0.0], [0.0, depth / self.fy], [0.0, 0.0]];
        }
        if let Some(j) = jac_disp {
            *j = -ray * depth * depth;
        }
        ray * depth
    }
}
