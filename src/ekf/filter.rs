//! The EKF: state bookkeeping, prediction, stacked Joseph-form update, landmark
//! initialisation, conversion and removal, and re-anchoring of the world frame.
//!
//! ## Layout
//! `mean = [x_c; y_1; …; y_N]` as described in [`super`]: the camera block first (its rotation
//! stored as `φ = Log(R_world_from_cam)` for `cv6`, the covariance over the left error `δφ`),
//! then the landmarks in [`Filter::landmark_ids`] order. `mean().len() == dim()`.
//!
//! ## Update
//! For `k` observations, `H` (`m × n`, `m = 2k`) is nonzero only in the camera columns and the
//! observed landmark's columns, so `P Hᵀ` (`n × m`) is assembled from those column blocks of
//! `P` in `O(n m (c + 6))`. Then
//!
//! ```text
//! S = H P Hᵀ + σ² I            (m × m, Cholesky; not positive-definite → error)
//! K = P Hᵀ S⁻¹                 (from S Kᵀ = H P)
//! δx = K (z − h(x̂)),           x ← x̂ ⊞ δx  (left retraction of the rotation)
//! P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ
//!   = P − K (H P) − (P Hᵀ) Kᵀ + K (H P Hᵀ + R) Kᵀ
//!   = P − (P Hᵀ) Kᵀ + K (S Kᵀ − H P)
//! ```
//! The Joseph form is evaluated in this expanded form, which is exact for any gain (multiply
//! it out; `S Kᵀ − H P` is the residual of the solve, zero only for the exact optimal gain, so
//! nothing is dropped) and costs two `O(n² m)` products and one `O(n m²)` instead of the
//! `O(n³)` of forming `I − K H`; the result is symmetrised `(P + Pᵀ)/2`. The report carries the normalised innovation
//! squared `NIS = νᵀ S⁻¹ ν` with `m` degrees of freedom.
//!
//! ## Landmark initialisation (Civera 2008 §IV)
//! From a pixel `uv`, the current camera `(R, c)` and a depth prior `1/Z`:
//! `y = [c; θ(R r), φ(R r); (1/Z)/‖r‖]` with `r = K⁻¹ (u, v, 1)` (the state's `ρ` is the inverse
//! of the distance along the ray, so the prior's inverse *depth* is divided by `‖r‖`), and
//!
//! ```text
//! P_yy = J_c P_cc J_cᵀ + J_uv σ_px² J_uvᵀ + J_ρ σ_ρ² J_ρᵀ,   P_yx = J_c P_c·
//! ```
//! with `J_c = ∂y/∂x_c` (through [`MotionModel::pose_jacobian`]), `J_uv = ∂y/∂uv`.

use super::EkfError;
use super::landmark::{
    EUCLIDEAN_DIM, INVERSE_DEPTH_DIM, LandmarkKind, bearing, bearing_angles, inverse_depth_point,
    inverse_depth_to_euclidean, linearity_index,
};
use super::motion::{MAX_CAMERA_DIM, MotionModel, planar_pose};
use super::observe::{Projection, observe_euclidean, observe_inverse_depth};
use crate::geometry::so3::hat;
use crate::geometry::{Intrinsics, Se3};
use faer::linalg::matmul::matmul;
use faer::prelude::*;
use faer::{Accum, Mat, Par, Side};
use glam::{DMat3, DVec2, DVec3};

/// A landmark's handle, unique over the filter's lifetime.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
pub struct LandmarkId(pub u64);

/// The prior of the first camera: its pose and the standard deviations of the error state.
/// For `cvtr`, `position_std` is that of x and y, `rotation_std` of θ, `velocity_std` of the
/// forward speed and `angular_velocity_std` of the yaw rate. Velocities start at zero.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InitialState {
    /// The first camera's pose.
    pub world_from_cam: Se3,
    /// Position, m.
    pub position_std: f64,
    /// Rotation (per axis of `δφ`, or heading), rad.
    pub rotation_std: f64,
    /// Velocity (per axis, or forward speed), m/s.
    pub velocity_std: f64,
    /// Angular velocity (per axis, or yaw rate), rad/s.
    pub angular_velocity_std: f64,
}

/// A predicted measurement.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prediction {
    /// The predicted pixel.
    pub uv: DVec2,
    /// `S = H P Hᵀ + σ² I` (px², row-major): the search ellipse is `νᵀ S⁻¹ ν ≤ χ²`.
    pub innovation_cov: [[f64; 2]; 2],
    /// The point's depth `z` in the camera frame, m (`f64::INFINITY` for `ρ ≤ 0`).
    pub depth: f64,
}

/// A measured pixel of a landmark.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    /// The landmark.
    pub id: LandmarkId,
    /// The measured pixel.
    pub uv: DVec2,
}

/// What an update did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpdateReport {
    /// Observations used (the others were not predictable: behind the camera).
    pub used: usize,
    /// Normalised innovation squared `νᵀ S⁻¹ ν` of the stacked innovation.
    pub nis: f64,
    /// Its degrees of freedom, `2 · used`.
    pub dof: usize,
}

#[derive(Clone, Copy, Debug)]
struct Slot {
    id: LandmarkId,
    offset: usize,
    kind: LandmarkKind,
}

/// One linearised observation.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Linearised {
    pub(crate) uv: DVec2,
    pub(crate) depth: f64,
    /// `∂uv/∂x_c` (the first `c` columns).
    pub(crate) h_cam: [[f64; MAX_CAMERA_DIM]; 2],
    /// `∂uv/∂y` (the first `dim` columns).
    pub(crate) h_lm: [[f64; INVERSE_DEPTH_DIM]; 2],
    pub(crate) offset: usize,
    pub(crate) dim: usize,
}

/// A block of the state in a covariance re-mapping: kept, dropped or mapped by a Jacobian.
enum BlockOp {
    Keep,
    Drop,
    /// `new_dim × old_dim`, row-major.
    Map {
        new_dim: usize,
        jac: Vec<f64>,
    },
}

struct Block {
    offset: usize,
    dim: usize,
    op: BlockOp,
}

impl Block {
    fn new_dim(&self) -> usize {
        match &self.op {
            BlockOp::Keep => self.dim,
            BlockOp::Drop => 0,
            BlockOp::Map { new_dim, .. } => *new_dim,
        }
    }
}

/// `P' = J P Jᵀ` for a block-diagonal `J` described by `blocks` (covering the state in order),
/// `O(n² b)` with `b` the largest block.
fn map_covariance(cov: &Mat<f64>, blocks: &[Block]) -> Mat<f64> {
    let n_old = cov.nrows();
    let n_new: usize = blocks.iter().map(Block::new_dim).sum();
    let mut t = Mat::<f64>::zeros(n_new, n_old);
    for j in 0..n_old {
        let mut r = 0;
        for b in blocks {
            match &b.op {
                BlockOp::Keep => {
                    for i in 0..b.dim {
                        t[(r + i, j)] = cov[(b.offset + i, j)];
                    }
                }
                BlockOp::Drop => {}
                BlockOp::Map { new_dim, jac } => {
                    for i in 0..*new_dim {
                        t[(r + i, j)] = (0..b.dim)
                            .map(|k| jac[i * b.dim + k] * cov[(b.offset + k, j)])
                            .sum();
                    }
                }
            }
            r += b.new_dim();
        }
    }
    let mut out = Mat::<f64>::zeros(n_new, n_new);
    let mut c = 0;
    for b in blocks {
        match &b.op {
            BlockOp::Keep => {
                for k in 0..b.dim {
                    for i in 0..n_new {
                        out[(i, c + k)] = t[(i, b.offset + k)];
                    }
                }
            }
            BlockOp::Drop => {}
            BlockOp::Map { new_dim, jac } => {
                for a in 0..*new_dim {
                    for i in 0..n_new {
                        out[(i, c + a)] = (0..b.dim)
                            .map(|k| jac[a * b.dim + k] * t[(i, b.offset + k)])
                            .sum();
                    }
                }
            }
        }
        c += b.new_dim();
    }
    symmetrise(&mut out);
    out
}

/// `P ← (P + Pᵀ)/2`.
fn symmetrise(p: &mut Mat<f64>) {
    let n = p.nrows();
    for j in 0..n {
        for i in (j + 1)..n {
            let v = 0.5 * (p[(i, j)] + p[(j, i)]);
            p[(i, j)] = v;
            p[(j, i)] = v;
        }
    }
}

fn check_std(name: &'static str, v: f64) -> Result<(), EkfError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(EkfError::InvalidParameter { name, value: v })
    }
}

fn check_pixel_std(v: f64) -> Result<(), EkfError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(EkfError::InvalidParameter {
            name: "pixel_std",
            value: v,
        })
    }
}

/// `M (3×3 glam) → row-major`, placed into a `new × old` row-major Jacobian at `(r0, c0)`.
fn put3(jac: &mut [f64], stride: usize, r0: usize, c0: usize, m: &DMat3) {
    for i in 0..3 {
        for j in 0..3 {
            jac[(r0 + i) * stride + c0 + j] = m.col(j)[i];
        }
    }
}

/// An EKF SLAM filter (module docs).
#[derive(Clone, Debug)]
pub struct Filter {
    model: MotionModel,
    world_from_bearing: DMat3,
    mean: Vec<f64>,
    cov: Mat<f64>,
    slots: Vec<Slot>,
    next_id: u64,
}

impl Filter {
    /// A filter with the camera at `initial.world_from_cam` (velocities zero) and no landmarks.
    /// For `cvtr` the vehicle pose is `world_from_cam · vehicle_from_cam⁻¹`, which must be
    /// planar ([`EkfError::NotPlanar`] otherwise).
    pub fn new(model: MotionModel, initial: &InitialState) -> Result<Self, EkfError> {
        model.validate()?;
        check_std("position_std", initial.position_std)?;
        check_std("rotation_std", initial.rotation_std)?;
        check_std("velocity_std", initial.velocity_std)?;
        check_std("angular_velocity_std", initial.angular_velocity_std)?;
        let t = initial.world_from_cam;
        if !t.translation.is_finite() || !t.rotation.quat().is_finite() {
            return Err(EkfError::NonFinite);
        }
        let (mean, std) = model.initial_camera(
            &t,
            [
                initial.position_std,
                initial.rotation_std,
                initial.velocity_std,
                initial.angular_velocity_std,
            ],
        )?;
        let c = mean.len();
        let cov = Mat::<f64>::from_fn(c, c, |i, j| if i == j { std[i] * std[i] } else { 0.0 });
        Ok(Self {
            model,
            world_from_bearing: model.world_from_bearing(),
            mean,
            cov,
            slots: Vec::new(),
            next_id: 0,
        })
    }

    /// The motion model.
    pub fn model(&self) -> &MotionModel {
        &self.model
    }

    /// The rotation `B` of the inverse-depth bearings ([`super::landmark`]).
    pub fn world_from_bearing(&self) -> DMat3 {
        self.world_from_bearing
    }

    /// Propagates the camera block by `dt_secs` (landmarks are static); `O(n c)`. A negative
    /// or non-finite `dt_secs` leaves the filter unchanged ([`Filter::try_predict`] reports it).
    pub fn predict(&mut self, dt_secs: f64) {
        // The only failure is a bad dt, documented as a no-op.
        let _ = self.try_predict(dt_secs);
    }

    /// [`Filter::predict`], with an error for a negative or non-finite `dt_secs`.
    pub fn try_predict(&mut self, dt_secs: f64) -> Result<(), EkfError> {
        if !(dt_secs.is_finite() && dt_secs >= 0.0) {
            return Err(EkfError::InvalidParameter {
                name: "dt_secs",
                value: dt_secs,
            });
        }
        let c = self.camera_dim();
        let n = self.dim();
        let (cam, f, q) = self.model.transition(&self.mean[..c], dt_secs);
        if !cam.iter().all(|v| v.is_finite()) {
            return Err(EkfError::NonFinite);
        }
        let pcc = self.cov.as_ref().submatrix(0, 0, c, c).to_owned();
        let new_cc = &f * &pcc * f.transpose() + &q;
        let rest = n - c;
        if rest > 0 {
            let pcl = self.cov.as_ref().submatrix(0, c, c, rest).to_owned();
            let new_cl = &f * &pcl;
            for j in 0..rest {
                for i in 0..c {
                    self.cov[(i, c + j)] = new_cl[(i, j)];
                    self.cov[(c + j, i)] = new_cl[(i, j)];
                }
            }
        }
        for i in 0..c {
            for j in 0..c {
                self.cov[(i, j)] = 0.5 * (new_cc[(i, j)] + new_cc[(j, i)]);
            }
        }
        self.mean[..c].copy_from_slice(&cam);
        Ok(())
    }

    /// The camera pose.
    pub fn world_from_cam(&self) -> Se3 {
        self.model.world_from_cam(&self.mean[..self.camera_dim()])
    }

    /// Size of the camera block (12 for `cv6`, 5 for `cvtr`).
    pub fn camera_dim(&self) -> usize {
        self.model.camera_dim()
    }

    /// Size of the (error) state, `n`.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// The state vector as stored (module docs): the `cv6` rotation entries hold
    /// `Log(R_world_from_cam)`, while the covariance is over the left error `δφ`.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// The covariance `P` (`n × n`).
    pub fn covariance(&self) -> &Mat<f64> {
        &self.cov
    }

    /// The camera block of `P`, row-major `c × c`.
    pub fn camera_covariance(&self) -> Vec<f64> {
        let c = self.camera_dim();
        (0..c * c).map(|k| self.cov[(k / c, k % c)]).collect()
    }

    pub(crate) fn slot_index(&self, id: LandmarkId) -> Option<usize> {
        self.slots.iter().position(|s| s.id == id)
    }

    /// A new inverse-depth landmark seen at `uv` from the current camera, with the depth prior
    /// `inverse_depth = 1/Z` (1/m, the inverse of the camera-frame z; 0 for a point at infinity)
    /// and its standard deviation, and the pixel noise `pixel_std` (px). The covariance gets
    /// the landmark's rows with the full cross-covariance (module docs). `O(n²)` (the matrix
    /// grows).
    pub fn add_landmark(
        &mut self,
        uv: DVec2,
        intrinsics: &Intrinsics,
        inverse_depth: f64,
        inverse_depth_std: f64,
        pixel_std: f64,
    ) -> Result<LandmarkId, EkfError> {
        if !intrinsics.is_valid() {
            return Err(EkfError::InvalidIntrinsics);
        }
        if !uv.is_finite() {
            return Err(EkfError::NonFinite);
        }
        check_std("inverse_depth", inverse_depth)?;
        check_std("inverse_depth_std", inverse_depth_std)?;
        check_std("pixel_std", pixel_std)?;
        let (y, j_pose, j_uv, j_rho) = self.initialisation(uv, intrinsics, inverse_depth)?;
        let c = self.camera_dim();
        let n = self.dim();
        let pj = self.model.pose_jacobian(&self.mean[..c]);
        // J_c = ∂y/∂[δc, δφ] · ∂[δc, δφ]/∂x_c (6 × c).
        let mut j_cam = [[0.0; MAX_CAMERA_DIM]; 6];
        for (r, row) in j_cam.iter_mut().enumerate() {
            for (k, v) in row.iter_mut().enumerate().take(c) {
                *v = (0..6).map(|i| j_pose[r][i] * pj[i][k]).sum();
            }
        }
        let mut cov = Mat::<f64>::zeros(n + 6, n + 6);
        cov.as_mut().submatrix_mut(0, 0, n, n).copy_from(&self.cov);
        // P_yx = J_c P_c· (6 × n).
        for j in 0..n {
            for (r, row) in j_cam.iter().enumerate() {
                let v: f64 = (0..c).map(|k| row[k] * self.cov[(k, j)]).sum();
                cov[(n + r, j)] = v;
                cov[(j, n + r)] = v;
            }
        }
        // P_yy = J_c P_cc J_cᵀ + σ_px² J_uv J_uvᵀ + σ_ρ² J_ρ J_ρᵀ.
        let var_px = pixel_std * pixel_std;
        for a in 0..6 {
            for b in 0..6 {
                let mut v: f64 = (0..c).map(|k| cov[(n + a, k)] * j_cam[b][k]).sum();
                v += var_px * (j_uv[a][0] * j_uv[b][0] + j_uv[a][1] * j_uv[b][1]);
                v += inverse_depth_std * inverse_depth_std * j_rho[a] * j_rho[b];
                cov[(n + a, n + b)] = v;
            }
        }
        symmetrise(&mut cov);
        if !y.iter().all(|v| v.is_finite()) || !(0..6).all(|a| cov[(n + a, n + a)].is_finite()) {
            return Err(EkfError::NonFinite);
        }
        self.cov = cov;
        self.mean.extend_from_slice(&y);
        let id = LandmarkId(self.next_id);
        self.next_id += 1;
        self.slots.push(Slot {
            id,
            offset: n,
            kind: LandmarkKind::InverseDepth,
        });
        Ok(id)
    }

    /// The inverse-depth parameters of a new landmark and their Jacobians with respect to the
    /// pose error `[δc, δφ]` (6×6), the pixel (6×2) and the prior `1/Z` (6).
    #[allow(clippy::type_complexity)]
    pub(crate) fn initialisation(
        &self,
        uv: DVec2,
        intrinsics: &Intrinsics,
        inverse_depth: f64,
    ) -> Result<([f64; 6], [[f64; 6]; 6], [[f64; 2]; 6], [f64; 6]), EkfError> {
        let t = self.world_from_cam();
        let r = t.rotation.matrix();
        let ray = DVec3::new(
            (uv.x - intrinsics.cx) / intrinsics.fx,
            (uv.y - intrinsics.cy) / intrinsics.fy,
            1.0,
        );
        let h = r * ray;
        let ((theta, phi), j_ang) =
            bearing_angles(h, &self.world_from_bearing).ok_or(EkfError::DegenerateBearing)?;
        let norm = ray.length();
        let rho = inverse_depth / norm;
        let c = t.translation;
        let y = [c.x, c.y, c.z, theta, phi, rho];
        let mut j_pose = [[0.0; 6]; 6];
        for (i, row) in j_pose.iter_mut().enumerate().take(3) {
            row[i] = 1.0;
        }
        // ∂h/∂δφ = −[h]×.
        let dh = -hat(h);
        for a in 0..2 {
            for k in 0..3 {
                let col = dh.col(k);
                j_pose[3 + a][3 + k] =
                    j_ang[a][0] * col.x + j_ang[a][1] * col.y + j_ang[a][2] * col.z;
            }
        }
        let mut j_uv = [[0.0; 2]; 6];
        let du = r.col(0) / intrinsics.fx;
        let dv = r.col(1) / intrinsics.fy;
        for a in 0..2 {
            j_uv[3 + a][0] = j_ang[a][0] * du.x + j_ang[a][1] * du.y + j_ang[a][2] * du.z;
            j_uv[3 + a][1] = j_ang[a][0] * dv.x + j_ang[a][1] * dv.y + j_ang[a][2] * dv.z;
        }
        // ρ = (1/Z)/‖r‖: ∂ρ/∂u = −(1/Z) r_x / (‖r‖³ f_x).
        let n3 = norm * norm * norm;
        j_uv[5][0] = -inverse_depth * ray.x / (n3 * intrinsics.fx);
        j_uv[5][1] = -inverse_depth * ray.y / (n3 * intrinsics.fy);
        let mut j_rho = [0.0; 6];
        j_rho[5] = 1.0 / norm;
        Ok((y, j_pose, j_uv, j_rho))
    }

    /// Removes a landmark (its rows and columns); false when it is unknown. `O(n²)`.
    pub fn remove_landmark(&mut self, id: LandmarkId) -> bool {
        let Some(idx) = self.slot_index(id) else {
            return false;
        };
        let slot = self.slots[idx];
        let mut blocks = vec![Block {
            offset: 0,
            dim: slot.offset,
            op: BlockOp::Keep,
        }];
        blocks.push(Block {
            offset: slot.offset,
            dim: slot.kind.dim(),
            op: BlockOp::Drop,
        });
        let end = slot.offset + slot.kind.dim();
        blocks.push(Block {
            offset: end,
            dim: self.dim() - end,
            op: BlockOp::Keep,
        });
        self.cov = map_covariance(&self.cov, &blocks);
        self.mean.drain(slot.offset..end);
        self.slots.remove(idx);
        self.reindex();
        true
    }

    fn reindex(&mut self) {
        let mut off = self.camera_dim();
        for s in &mut self.slots {
            s.offset = off;
            off += s.kind.dim();
        }
    }

    /// The landmarks, in state order.
    pub fn landmark_ids(&self) -> Vec<LandmarkId> {
        self.slots.iter().map(|s| s.id).collect()
    }

    /// How many landmarks the state holds.
    pub fn num_landmarks(&self) -> usize {
        self.slots.len()
    }

    /// The state offset and parameterisation of a landmark.
    pub fn landmark_block(&self, id: LandmarkId) -> Option<(usize, LandmarkKind)> {
        self.slot_index(id)
            .map(|i| (self.slots[i].offset, self.slots[i].kind))
    }

    /// The landmark's Euclidean position (world, m); `None` when unknown or at or beyond
    /// infinity (`ρ ≤ 0`).
    pub fn landmark_world(&self, id: LandmarkId) -> Option<DVec3> {
        let s = self.slots[self.slot_index(id)?];
        let y = &self.mean[s.offset..s.offset + s.kind.dim()];
        match s.kind {
            LandmarkKind::Euclidean => Some(DVec3::new(y[0], y[1], y[2])),
            LandmarkKind::InverseDepth => {
                let y6: [f64; 6] = y.try_into().ok()?;
                inverse_depth_point(&y6, &self.world_from_bearing)
            }
        }
    }

    /// Whether the landmark is in inverse depth (`Some(false)`: Euclidean; `None`: unknown).
    pub fn landmark_is_inverse_depth(&self, id: LandmarkId) -> Option<bool> {
        self.slot_index(id)
            .map(|i| self.slots[i].kind == LandmarkKind::InverseDepth)
    }

    /// Linearises landmark `slot` at the state `mean` (the filter's own or a hypothesis).
    pub(crate) fn linearise_at(
        &self,
        mean: &[f64],
        slot_idx: usize,
        intrinsics: &Intrinsics,
    ) -> Option<Linearised> {
        let s = self.slots[slot_idx];
        let c = self.camera_dim();
        let cam = &mean[..c];
        let t = self.model.world_from_cam(cam);
        let y = &mean[s.offset..s.offset + s.kind.dim()];
        let pr: Projection = match s.kind {
            LandmarkKind::InverseDepth => {
                let y6: [f64; 6] = y.try_into().ok()?;
                observe_inverse_depth(&t, &y6, &self.world_from_bearing, intrinsics)?
            }
            LandmarkKind::Euclidean => {
                observe_euclidean(&t, DVec3::new(y[0], y[1], y[2]), intrinsics)?
            }
        };
        let pj = self.model.pose_jacobian(cam);
        let mut h_cam = [[0.0; MAX_CAMERA_DIM]; 2];
        for (r, row) in h_cam.iter_mut().enumerate() {
            for (k, v) in row.iter_mut().enumerate().take(c) {
                *v = (0..6).map(|i| pr.d_pose[r][i] * pj[i][k]).sum();
            }
        }
        Some(Linearised {
            uv: pr.uv,
            depth: pr.depth,
            h_cam,
            h_lm: pr.d_landmark,
            offset: s.offset,
            dim: s.kind.dim(),
        })
    }

    /// Just the predicted pixel of landmark `slot_idx` at the state `mean`.
    pub(crate) fn predict_uv_at(
        &self,
        mean: &[f64],
        slot_idx: usize,
        intrinsics: &Intrinsics,
    ) -> Option<DVec2> {
        self.linearise_at(mean, slot_idx, intrinsics).map(|l| l.uv)
    }

    /// `P Hᵀ` (`n × 2k`) from the camera and landmark column blocks.
    fn p_ht(&self, lins: &[Linearised]) -> Mat<f64> {
        let n = self.dim();
        let c = self.camera_dim();
        let mut out = Mat::<f64>::zeros(n, 2 * lins.len());
        for (o, l) in lins.iter().enumerate() {
            for r in 0..2 {
                let dst = out.col_as_slice_mut(2 * o + r);
                for k in 0..c {
                    let w = l.h_cam[r][k];
                    if w != 0.0 {
                        for (d, p) in dst.iter_mut().zip(self.cov.col_as_slice(k)) {
                            *d += w * p;
                        }
                    }
                }
                for k in 0..l.dim {
                    let w = l.h_lm[r][k];
                    for (d, p) in dst.iter_mut().zip(self.cov.col_as_slice(l.offset + k)) {
                        *d += w * p;
                    }
                }
            }
        }
        out
    }

    /// `S = H (P Hᵀ) + σ² I` (`2k × 2k`), symmetrised.
    fn innovation_cov(&self, lins: &[Linearised], pht: &Mat<f64>, var_px: f64) -> Mat<f64> {
        let m = 2 * lins.len();
        let c = self.camera_dim();
        let mut s = Mat::<f64>::zeros(m, m);
        for j in 0..m {
            let col = pht.col_as_slice(j);
            for (o, l) in lins.iter().enumerate() {
                for r in 0..2 {
                    let mut v: f64 = (0..c).map(|k| l.h_cam[r][k] * col[k]).sum();
                    v += (0..l.dim)
                        .map(|k| l.h_lm[r][k] * col[l.offset + k])
                        .sum::<f64>();
                    s[(2 * o + r, j)] = v;
                }
            }
        }
        symmetrise(&mut s);
        for i in 0..m {
            s[(i, i)] += var_px;
        }
        s
    }

    /// The predicted pixel of a landmark with its innovation covariance; `None` when unknown
    /// or behind the camera (or for a non-positive `pixel_std`).
    pub fn predict_observation(
        &self,
        id: LandmarkId,
        intrinsics: &Intrinsics,
        pixel_std: f64,
    ) -> Option<Prediction> {
        if check_pixel_std(pixel_std).is_err() || !intrinsics.is_valid() {
            return None;
        }
        let l = self.linearise_at(&self.mean, self.slot_index(id)?, intrinsics)?;
        let c = self.camera_dim();
        // Gather the (c + d) rows and columns of P that H touches.
        let idx: Vec<usize> = (0..c).chain(l.offset..l.offset + l.dim).collect();
        let h = |r: usize, k: usize| {
            if k < c {
                l.h_cam[r][k]
            } else {
                l.h_lm[r][k - c]
            }
        };
        let mut ph = vec![[0.0; 2]; idx.len()];
        for (a, &ia) in idx.iter().enumerate() {
            for (r, v) in ph[a].iter_mut().enumerate() {
                *v = idx
                    .iter()
                    .enumerate()
                    .map(|(b, &ib)| self.cov[(ia, ib)] * h(r, b))
                    .sum();
            }
        }
        let mut s = [[0.0; 2]; 2];
        for (r, row) in s.iter_mut().enumerate() {
            for (q, v) in row.iter_mut().enumerate() {
                *v = (0..idx.len()).map(|a| h(r, a) * ph[a][q]).sum();
            }
        }
        let off = 0.5 * (s[0][1] + s[1][0]);
        s[0][1] = off;
        s[1][0] = off;
        s[0][0] += pixel_std * pixel_std;
        s[1][1] += pixel_std * pixel_std;
        Some(Prediction {
            uv: l.uv,
            innovation_cov: s,
            depth: l.depth,
        })
    }

    /// Resolves observations to linearisations at the current mean, skipping those behind the
    /// camera; errors on unknown ids or non-finite pixels.
    pub(crate) fn linearise_observations(
        &self,
        obs: &[Observation],
        intrinsics: &Intrinsics,
    ) -> Result<(Vec<Linearised>, Vec<DVec2>), EkfError> {
        let mut lins = Vec::with_capacity(obs.len());
        let mut meas = Vec::with_capacity(obs.len());
        for o in obs {
            let idx = self
                .slot_index(o.id)
                .ok_or(EkfError::UnknownLandmark(o.id.0))?;
            if !o.uv.is_finite() {
                return Err(EkfError::NonFinite);
            }
            if let Some(l) = self.linearise_at(&self.mean, idx, intrinsics) {
                lins.push(l);
                meas.push(o.uv);
            }
        }
        Ok((lins, meas))
    }

    /// The mean correction `δx = P Hᵀ S⁻¹ ν` of the given observations, without touching the
    /// covariance: the state after it (for 1-point RANSAC hypotheses), `O(n k + k³)`.
    pub(crate) fn corrected_mean(
        &self,
        obs: &[Observation],
        intrinsics: &Intrinsics,
        pixel_std: f64,
    ) -> Result<Vec<f64>, EkfError> {
        check_pixel_std(pixel_std)?;
        let (lins, meas) = self.linearise_observations(obs, intrinsics)?;
        let mut mean = self.mean.clone();
        if lins.is_empty() {
            return Ok(mean);
        }
        let pht = self.p_ht(&lins);
        let s = self.innovation_cov(&lins, &pht, pixel_std * pixel_std);
        let llt = s
            .llt(Side::Lower)
            .map_err(|_| EkfError::NotPositiveDefinite)?;
        let nu = Mat::<f64>::from_fn(2 * lins.len(), 1, |i, _| {
            (meas[i / 2] - lins[i / 2].uv)[i % 2]
        });
        let w = llt.solve(&nu);
        let delta: Vec<f64> = (0..self.dim())
            .map(|i| (0..nu.nrows()).map(|j| pht[(i, j)] * w[(j, 0)]).sum())
            .collect();
        if !delta.iter().all(|v| v.is_finite()) {
            return Err(EkfError::NonFinite);
        }
        self.apply_correction(&mut mean, &delta);
        Ok(mean)
    }

    fn apply_correction(&self, mean: &mut [f64], delta: &[f64]) {
        let c = self.camera_dim();
        self.model.retract(&mut mean[..c], &delta[..c]);
        for (m, d) in mean[c..].iter_mut().zip(&delta[c..]) {
            *m += d;
        }
    }

    /// The stacked EKF update with all predictable observations, in Joseph form (module
    /// docs), `O(n² m)`. Observations of landmarks behind the camera are skipped; unknown ids,
    /// non-finite pixels, a non-positive `pixel_std` or a `S` that is not positive-definite are
    /// errors, and leave the filter unchanged.
    pub fn update(
        &mut self,
        obs: &[Observation],
        intrinsics: &Intrinsics,
        pixel_std: f64,
    ) -> Result<UpdateReport, EkfError> {
        check_pixel_std(pixel_std)?;
        if !intrinsics.is_valid() {
            return Err(EkfError::InvalidIntrinsics);
        }
        let (lins, meas) = self.linearise_observations(obs, intrinsics)?;
        if lins.is_empty() {
            return Ok(UpdateReport {
                used: 0,
                nis: 0.0,
                dof: 0,
            });
        }
        let m = 2 * lins.len();
        let n = self.dim();
        let pht = self.p_ht(&lins);
        let s = self.innovation_cov(&lins, &pht, pixel_std * pixel_std);
        if !(0..m).all(|j| s.col_as_slice(j).iter().all(|v| v.is_finite())) {
            return Err(EkfError::NonFinite);
        }
        let llt = s
            .llt(Side::Lower)
            .map_err(|_| EkfError::NotPositiveDefinite)?;
        let nu = Mat::<f64>::from_fn(m, 1, |i, _| (meas[i / 2] - lins[i / 2].uv)[i % 2]);
        let w = llt.solve(&nu);
        let nis: f64 = (0..m).map(|i| nu[(i, 0)] * w[(i, 0)]).sum();
        // Kᵀ = S⁻¹ H P (m × n).
        let hp = pht.transpose().to_owned();
        let kt = llt.solve(&hp);
        let delta: Vec<f64> = (0..n)
            .map(|i| (0..m).map(|j| pht[(i, j)] * w[(j, 0)]).sum())
            .collect();
        if !nis.is_finite()
            || !delta.iter().all(|v| v.is_finite())
            || !(0..n).all(|j| kt.col_as_slice(j).iter().all(|v| v.is_finite()))
        {
            return Err(EkfError::NonFinite);
        }
        // P ← P − (P Hᵀ) Kᵀ + K (S Kᵀ − H P)  (the Joseph form, module docs).
        let mut residual = Mat::<f64>::zeros(m, n);
        matmul(
            residual.as_mut(),
            Accum::Replace,
            s.as_ref(),
            kt.as_ref(),
            1.0,
            Par::Seq,
        );
        residual -= &hp;
        matmul(
            self.cov.as_mut(),
            Accum::Add,
            pht.as_ref(),
            kt.as_ref(),
            -1.0,
            Par::Seq,
        );
        matmul(
            self.cov.as_mut(),
            Accum::Add,
            kt.transpose(),
            residual.as_ref(),
            1.0,
            Par::Seq,
        );
        symmetrise(&mut self.cov);
        let mut mean = std::mem::take(&mut self.mean);
        self.apply_correction(&mut mean, &delta);
        self.mean = mean;
        Ok(UpdateReport {
            used: lins.len(),
            nis,
            dof: m,
        })
    }

    /// The linearity index of an inverse-depth landmark from the current camera
    /// ([`super::landmark::linearity_index`]); `None` when unknown or Euclidean.
    pub fn linearity_index(&self, id: LandmarkId) -> Option<f64> {
        let s = self.slots[self.slot_index(id)?];
        if s.kind != LandmarkKind::InverseDepth {
            return None;
        }
        let y: [f64; 6] = self.mean[s.offset..s.offset + 6].try_into().ok()?;
        let var = self.cov[(s.offset + 5, s.offset + 5)];
        Some(linearity_index(
            &y,
            var.max(0.0).sqrt(),
            self.world_from_cam().translation,
            &self.world_from_bearing,
        ))
    }

    /// Converts every inverse-depth landmark whose linearity index is below `threshold`
    /// (Civera: 0.1) to Euclidean, mapping its covariance rows with the 3×6 Jacobian
    /// ([`super::landmark`]); returns how many were converted. `O(n²)` when any is.
    pub fn convert_linear_landmarks(&mut self, threshold: f64) -> usize {
        if !threshold.is_finite() {
            return 0;
        }
        let c = self.camera_dim();
        let mut blocks = vec![Block {
            offset: 0,
            dim: c,
            op: BlockOp::Keep,
        }];
        let mut new_mean = self.mean[..c].to_vec();
        let mut converted = 0;
        for i in 0..self.slots.len() {
            let s = self.slots[i];
            let y = &self.mean[s.offset..s.offset + s.kind.dim()];
            let conversion = match s.kind {
                LandmarkKind::Euclidean => None,
                LandmarkKind::InverseDepth => self
                    .linearity_index(s.id)
                    .filter(|l| *l < threshold)
                    .and_then(|_| {
                        let y6: [f64; 6] = y.try_into().ok()?;
                        inverse_depth_to_euclidean(&y6, &self.world_from_bearing)
                    }),
            };
            match conversion {
                Some((p, j)) => {
                    new_mean.extend_from_slice(&p.to_array());
                    blocks.push(Block {
                        offset: s.offset,
                        dim: INVERSE_DEPTH_DIM,
                        op: BlockOp::Map {
                            new_dim: EUCLIDEAN_DIM,
                            jac: j.concat(),
                        },
                    });
                    self.slots[i].kind = LandmarkKind::Euclidean;
                    converted += 1;
                }
                None => {
                    new_mean.extend_from_slice(y);
                    blocks.push(Block {
                        offset: s.offset,
                        dim: s.kind.dim(),
                        op: BlockOp::Keep,
                    });
                }
            }
        }
        if converted > 0 {
            self.cov = map_covariance(&self.cov, &blocks);
            self.mean = new_mean;
            self.reindex();
        }
        converted
    }

    /// Re-expresses the whole state (camera, velocities, landmarks) and its covariance in the
    /// world frame `new`, given `new_from_old`. The Jacobian is block-diagonal: `R` on every
    /// position, velocity, rotation error and angular velocity (world-frame quantities), the
    /// bearing angles through `m' = R m`, `ρ` unchanged. For `cvtr` the transform must be
    /// planar (a yaw and an xy translation; [`EkfError::NotPlanar`] otherwise). `O(n²)`.
    pub fn transform_world(&mut self, new_from_old: &Se3) -> Result<(), EkfError> {
        if !new_from_old.translation.is_finite() || !new_from_old.rotation.quat().is_finite() {
            return Err(EkfError::NonFinite);
        }
        let rt = new_from_old.rotation.matrix();
        let c = self.camera_dim();
        let mut new_mean = Vec::with_capacity(self.dim());
        let mut blocks = Vec::with_capacity(self.slots.len() + 1);
        match self.model {
            MotionModel::Cv6(_) => {
                let t = self.world_from_cam();
                let t2 = *new_from_old * t;
                let v = rt * DVec3::new(self.mean[6], self.mean[7], self.mean[8]);
                let w = rt * DVec3::new(self.mean[9], self.mean[10], self.mean[11]);
                new_mean.extend_from_slice(&t2.translation.to_array());
                new_mean.extend_from_slice(&t2.rotation.log().to_array());
                new_mean.extend_from_slice(&v.to_array());
                new_mean.extend_from_slice(&w.to_array());
                let mut jac = vec![0.0; c * c];
                for b in 0..4 {
                    put3(&mut jac, c, 3 * b, 3 * b, &rt);
                }
                blocks.push(Block {
                    offset: 0,
                    dim: c,
                    op: BlockOp::Map { new_dim: c, jac },
                });
            }
            MotionModel::Cvtr { .. } => {
                let (tx, ty, yaw) = planar_pose(new_from_old)?;
                let (s, co) = yaw.sin_cos();
                let (x, y) = (self.mean[0], self.mean[1]);
                new_mean.extend_from_slice(&[
                    co * x - s * y + tx,
                    s * x + co * y + ty,
                    super::motion::wrap_angle(self.mean[2] + yaw),
                    self.mean[3],
                    self.mean[4],
                ]);
                let mut jac = vec![0.0; c * c];
                jac[0] = co;
                jac[1] = -s;
                jac[c] = s;
                jac[c + 1] = co;
                for i in 2..c {
                    jac[i * c + i] = 1.0;
                }
                blocks.push(Block {
                    offset: 0,
                    dim: c,
                    op: BlockOp::Map { new_dim: c, jac },
                });
            }
        }
        for s in &self.slots {
            let y = &self.mean[s.offset..s.offset + s.kind.dim()];
            let p = new_from_old.act(DVec3::new(y[0], y[1], y[2]));
            new_mean.extend_from_slice(&p.to_array());
            let d = s.kind.dim();
            let mut jac = vec![0.0; d * d];
            put3(&mut jac, d, 0, 0, &rt);
            if s.kind == LandmarkKind::InverseDepth {
                let (m, dm_t, dm_p) = bearing(y[3], y[4], &self.world_from_bearing);
                let ((th, ph), j_ang) = bearing_angles(rt * m, &self.world_from_bearing)
                    .ok_or(EkfError::DegenerateBearing)?;
                new_mean.extend_from_slice(&[th, ph, y[5]]);
                for (col, dm) in [(3, dm_t), (4, dm_p)] {
                    let v = rt * dm;
                    for a in 0..2 {
                        jac[(3 + a) * d + col] =
                            j_ang[a][0] * v.x + j_ang[a][1] * v.y + j_ang[a][2] * v.z;
                    }
                }
                jac[5 * d + 5] = 1.0;
            }
            blocks.push(Block {
                offset: s.offset,
                dim: d,
                op: BlockOp::Map { new_dim: d, jac },
            });
        }
        if !new_mean.iter().all(|v| v.is_finite()) {
            return Err(EkfError::NonFinite);
        }
        self.cov = map_covariance(&self.cov, &blocks);
        self.mean = new_mean;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ekf::consistency::sim::gauss;
    use crate::ekf::motion::{Cv6Noise, CvtrNoise};
    use crate::geometry::So3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn intrinsics() -> Intrinsics {
        Intrinsics::new(450.0, 440.0, 320.0, 240.0)
    }

    fn cvtr_model() -> MotionModel {
        MotionModel::Cvtr {
            noise: CvtrNoise {
                accel_std: 0.5,
                yaw_accel_std: 0.2,
            },
            vehicle_from_cam: Se3::new(
                So3::exp(DVec3::new(0.0, 0.05, 0.0))
                    * So3::from_matrix(DMat3::from_cols(
                        DVec3::new(0.0, -1.0, 0.0),
                        DVec3::new(0.0, 0.0, -1.0),
                        DVec3::new(1.0, 0.0, 0.0),
                    )),
                DVec3::new(0.3, 0.1, 1.5),
            ),
        }
    }

    fn cv6_model() -> MotionModel {
        MotionModel::Cv6(Cv6Noise {
            accel_std: 0.5,
            angular_accel_std: 0.2,
        })
    }

    /// A filter that has moved a little, with `n_lm` landmarks (some converted to Euclidean).
    fn busy_filter(model: MotionModel, n_lm: usize, seed: u64) -> Filter {
        let start = match model {
            MotionModel::Cv6(_) => Se3::new(So3::exp(DVec3::new(0.3, -0.8, 0.2)), DVec3::ONE),
            MotionModel::Cvtr {
                vehicle_from_cam, ..
            } => vehicle_from_cam,
        };
        let mut f = Filter::new(
            model,
            &InitialState {
                world_from_cam: start,
                position_std: 0.01,
                rotation_std: 0.01,
                velocity_std: 0.3,
                angular_velocity_std: 0.1,
            },
        )
        .expect("valid");
        let k = intrinsics();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for i in 0..n_lm {
            let uv = DVec2::new(rng.random_range(20.0..620.0), rng.random_range(20.0..460.0));
            let inv = if i % 7 == 3 {
                0.0
            } else {
                rng.random_range(0.05..0.5)
            };
            f.add_landmark(uv, &k, inv, 0.1, 1.0).expect("a landmark");
            if i % 5 == 0 {
                f.predict(0.05);
            }
        }
        f.predict(0.1);
        f
    }

    /// `retract(mean, δ)` over the whole state.
    fn retract_all(f: &Filter, delta: &[f64]) -> Vec<f64> {
        let mut m = f.mean().to_vec();
        f.apply_correction(&mut m, delta);
        m
    }

    fn min_eigenvalue(p: &Mat<f64>) -> f64 {
        p.self_adjoint_eigenvalues(Side::Lower)
            .expect("eigenvalues")
            .first()
            .copied()
            .unwrap_or(f64::NAN)
    }

    fn asymmetry(p: &Mat<f64>) -> f64 {
        let n = p.nrows();
        let mut worst: f64 = 0.0;
        for i in 0..n {
            for j in 0..n {
                worst = worst.max((p[(i, j)] - p[(j, i)]).abs());
            }
        }
        worst
    }

    #[test]
    fn landmark_initialisation_covariance_matches_the_differenced_jacobian() {
        let k = intrinsics();
        for model in [cv6_model(), cvtr_model()] {
            let f = busy_filter(model, 4, 1);
            let n = f.dim();
            let c = f.camera_dim();
            let (uv, inv, inv_std, px) = (DVec2::new(400.0, 150.0), 0.2, 0.05, 0.8);
            let mut g = f.clone();
            g.add_landmark(uv, &k, inv, inv_std, px)
                .expect("a landmark");
            let eps = 1e-6;
            // ∂y/∂x (camera block) and ∂y/∂(u, v, 1/Z) by central differences.
            let y_at = |f: &Filter, uv: DVec2, inv: f64| {
                f.initialisation(uv, &k, inv).expect("off the pole").0
            };
            let mut jx = vec![[0.0; 6]; c];
            for (j, col) in jx.iter_mut().enumerate() {
                let mut d = vec![0.0; n];
                d[j] = eps;
                let mut fp = f.clone();
                fp.mean = retract_all(&f, &d);
                d[j] = -eps;
                let mut fm = f.clone();
                fm.mean = retract_all(&f, &d);
                let (yp, ym) = (y_at(&fp, uv, inv), y_at(&fm, uv, inv));
                for r in 0..6 {
                    col[r] = (yp[r] - ym[r]) / (2.0 * eps);
                }
            }
            let mut ju = [[0.0; 6]; 3];
            for (a, col) in ju.iter_mut().enumerate() {
                let e = [DVec2::X, DVec2::Y, DVec2::ZERO][a] * eps;
                let de = if a == 2 { eps } else { 0.0 };
                let (yp, ym) = (y_at(&f, uv + e, inv + de), y_at(&f, uv - e, inv - de));
                for r in 0..6 {
                    col[r] = (yp[r] - ym[r]) / (2.0 * eps);
                }
            }
            let p = f.covariance();
            for a in 0..6 {
                for j in 0..n {
                    let expect: f64 = (0..c).map(|q| jx[q][a] * p[(q, j)]).sum();
                    let got = g.covariance()[(n + a, j)];
                    assert!(
                        (got - expect).abs() < 1e-7 * (1.0 + expect.abs()),
                        "P_yx {a} {j}"
                    );
                }
                for b in 0..6 {
                    let mut expect = 0.0;
                    for q in 0..c {
                        for r in 0..c {
                            expect += jx[q][a] * p[(q, r)] * jx[r][b];
                        }
                    }
                    expect += px * px * (ju[0][a] * ju[0][b] + ju[1][a] * ju[1][b]);
                    expect += inv_std * inv_std * ju[2][a] * ju[2][b];
                    let got = g.covariance()[(n + a, n + b)];
                    assert!(
                        (got - expect).abs() < 1e-7 * (1.0 + expect.abs()),
                        "P_yy {a} {b}"
                    );
                }
            }
            // The new landmark reprojects onto its pixel.
            let id = *g.landmark_ids().last().expect("one");
            let pr = g.predict_observation(id, &k, px).expect("visible");
            assert!((pr.uv - uv).length() < 1e-9);
            assert!((pr.depth - 1.0 / inv).abs() < 1e-9);
        }
    }

    #[test]
    fn update_matches_a_dense_textbook_joseph_update() {
        let k = intrinsics();
        let px = 1.5;
        for model in [cv6_model(), cvtr_model()] {
            let mut f = busy_filter(model, 8, 2);
            f.convert_linear_landmarks(1e9);
            let g = busy_filter(model, 3, 3);
            let _ = g;
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let ids = f.landmark_ids();
            let obs: Vec<Observation> = ids
                .iter()
                .step_by(2)
                .filter_map(|&id| {
                    let p = f.predict_observation(id, &k, px)?;
                    Some(Observation {
                        id,
                        uv: p.uv + DVec2::new(3.0 * gauss(&mut rng), 3.0 * gauss(&mut rng)),
                    })
                })
                .collect();
            assert!(obs.len() >= 3);
            let n = f.dim();
            let m = 2 * obs.len();
            // H by central differences over the error state.
            let eps = 1e-6;
            let mut h = Mat::<f64>::zeros(m, n);
            let slots: Vec<usize> = obs
                .iter()
                .map(|o| f.slot_index(o.id).expect("known"))
                .collect();
            for j in 0..n {
                let mut d = vec![0.0; n];
                d[j] = eps;
                let mp = retract_all(&f, &d);
                d[j] = -eps;
                let mm = retract_all(&f, &d);
                for (o, &s) in slots.iter().enumerate() {
                    let up = f.predict_uv_at(&mp, s, &k).expect("visible");
                    let um = f.predict_uv_at(&mm, s, &k).expect("visible");
                    let dd = (up - um) / (2.0 * eps);
                    h[(2 * o, j)] = dd.x;
                    h[(2 * o + 1, j)] = dd.y;
                }
            }
            let p = f.covariance().clone();
            let r = Mat::<f64>::from_fn(m, m, |i, j| if i == j { px * px } else { 0.0 });
            let s = &h * &p * h.transpose() + &r;
            let s_inv = s
                .llt(Side::Lower)
                .expect("spd")
                .solve(Mat::<f64>::identity(m, m));
            let kk = &p * h.transpose() * &s_inv;
            let ikh = Mat::<f64>::identity(n, n) - &kk * &h;
            let p_ref = &ikh * &p * ikh.transpose() + &kk * &r * kk.transpose();
            let nu = Mat::<f64>::from_fn(m, 1, |i, _| {
                let pr = f
                    .predict_uv_at(f.mean(), slots[i / 2], &k)
                    .expect("visible");
                (obs[i / 2].uv - pr)[i % 2]
            });
            let delta = &kk * &nu;
            let nis_ref = (nu.transpose() * &s_inv * &nu)[(0, 0)];
            let mean_ref = retract_all(&f, &(0..n).map(|i| delta[(i, 0)]).collect::<Vec<_>>());
            let report = f.update(&obs, &k, px).expect("an update");
            assert_eq!(report.used, obs.len());
            assert_eq!(report.dof, m);
            assert!(
                (report.nis - nis_ref).abs() < 1e-5 * nis_ref,
                "{} {nis_ref}",
                report.nis
            );
            for i in 0..n {
                assert!((f.mean()[i] - mean_ref[i]).abs() < 1e-6, "mean {i}");
                for j in 0..n {
                    let e = p_ref[(i, j)];
                    assert!(
                        (f.covariance()[(i, j)] - e).abs()
                            < 1e-6 * (1e-6 + p[(i, i)].max(p[(j, j)])),
                        "P {i} {j}: {} vs {e}",
                        f.covariance()[(i, j)]
                    );
                }
            }
        }
    }

    #[test]
    fn covariance_stays_symmetric_and_positive_definite_over_a_long_sequence() {
        use crate::ekf::consistency::sim::{SimConfig, run_sequence};
        for model in [cv6_model(), cvtr_model()] {
            let start = match model {
                MotionModel::Cvtr {
                    vehicle_from_cam, ..
                } => vehicle_from_cam,
                MotionModel::Cv6(_) => Se3::IDENTITY,
            };
            let sc = SimConfig {
                steps: 400,
                points: 1500,
                max_tracked: 30,
                ..SimConfig::new(
                    model,
                    InitialState {
                        world_from_cam: start,
                        position_std: 1e-3,
                        rotation_std: 1e-3,
                        velocity_std: 0.5,
                        angular_velocity_std: 0.05,
                    },
                )
            };
            // Checked after each predict + update. Landmarks first seen in the same frame
            // share their anchor (the camera centre then) exactly, and a cvtr anchor's
            // height is the camera's fixed height, so until they turn Euclidean P is
            // positive semi-definite by construction of the parameterisation: the camera
            // block must be positive-definite, and no eigenvalue of P or of a landmark's
            // block may be negative beyond rounding.
            let mut seen = std::collections::BTreeSet::new();
            let mut removed_some = false;
            let mut last_ids: Vec<LandmarkId> = Vec::new();
            run_sequence(&sc, 42, |step, f, _| {
                let p = f.covariance();
                assert!(asymmetry(p) == 0.0, "step {step}: not symmetric");
                let c = f.camera_dim();
                let mut blocks = vec![(0, c)];
                for id in f.landmark_ids() {
                    let (off, kind) = f.landmark_block(id).expect("known");
                    blocks.push((off, kind.dim()));
                }
                let camera = Mat::<f64>::from_fn(c, c, |i, j| p[(i, j)]);
                assert!(
                    camera.llt(Side::Lower).is_ok(),
                    "step {step}: camera block not PD"
                );
                for (off, d) in blocks.into_iter().skip(1) {
                    // A cvtr anchor's height is the camera's fixed height: zero variance.
                    let b = Mat::<f64>::from_fn(d, d, |i, j| p[(off + i, off + j)]);
                    let scale = (0..d).map(|i| b[(i, i)]).fold(0.0, f64::max);
                    let e = min_eigenvalue(&b);
                    assert!(
                        e > -1e-9 * scale,
                        "step {step}: block at {off}: eigenvalue {e}"
                    );
                }
                if step % 20 == 0 {
                    let e = min_eigenvalue(p);
                    let scale = (0..p.nrows()).map(|i| p[(i, i)]).fold(0.0, f64::max);
                    assert!(e > -1e-9 * scale, "step {step}: min eigenvalue {e}");
                }
                let ids = f.landmark_ids();
                removed_some |= last_ids.iter().any(|id| !ids.contains(id));
                seen.extend(ids.iter().copied());
                last_ids = ids;
            });
            assert!(
                removed_some && seen.len() > 2 * sc.max_tracked,
                "{model:?}: {}",
                seen.len()
            );
        }
    }

    #[test]
    fn removal_conversion_and_world_transforms_keep_predictions() {
        let k = intrinsics();
        for model in [cv6_model(), cvtr_model()] {
            let mut f = busy_filter(model, 9, 4);
            let ids = f.landmark_ids();
            let before: Vec<Option<Prediction>> = ids
                .iter()
                .map(|&id| f.predict_observation(id, &k, 1.0))
                .collect();
            // Removing one landmark deletes its rows; the others keep their marginals.
            let gone = ids[4];
            let (off, kind) = f.landmark_block(ids[5]).expect("known");
            let block = |f: &Filter, off: usize, d: usize| {
                (0..d * d)
                    .map(|q| f.covariance()[(off + q / d, off + q % d)])
                    .collect::<Vec<_>>()
            };
            let b5 = block(&f, off, kind.dim());
            assert!(f.remove_landmark(gone) && !f.remove_landmark(gone));
            assert_eq!(f.num_landmarks(), 8);
            assert_eq!(f.dim(), f.camera_dim() + 6 * 8);
            let (off2, _) = f.landmark_block(ids[5]).expect("known");
            assert_eq!(off2, off - 6);
            assert_eq!(block(&f, off2, 6), b5);
            // Conversion keeps the point and its predicted pixel; the covariance maps exactly.
            let target = ids[2];
            let world = f.landmark_world(target).expect("finite");
            let converted = f.convert_linear_landmarks(1e9);
            assert!(converted >= 1);
            assert_eq!(f.landmark_is_inverse_depth(target), Some(false));
            assert!((f.landmark_world(target).expect("finite") - world).length() < 1e-12);
            for (&id, b) in ids.iter().zip(&before) {
                if id == gone {
                    continue;
                }
                let now = f.predict_observation(id, &k, 1.0);
                let (Some(b), Some(now)) = (b, now) else {
                    assert_eq!(b.is_some(), now.is_some());
                    continue;
                };
                assert!((b.uv - now.uv).length() < 1e-9);
                for r in 0..2 {
                    for c in 0..2 {
                        let d = (b.innovation_cov[r][c] - now.innovation_cov[r][c]).abs();
                        assert!(d < 1e-8 * (1.0 + b.innovation_cov[r][r]), "{id:?}");
                    }
                }
            }
            // A world transform changes nothing observable.
            let new_from_old = match model {
                MotionModel::Cv6(_) => Se3::new(
                    So3::exp(DVec3::new(0.4, -2.0, 1.0)),
                    DVec3::new(3.0, -1.0, 2.0),
                ),
                MotionModel::Cvtr { .. } => Se3::new(
                    So3::exp(DVec3::new(0.0, 0.0, 2.5)),
                    DVec3::new(3.0, -1.0, 0.0),
                ),
            };
            let g_before: Vec<_> = f
                .landmark_ids()
                .iter()
                .map(|&id| f.predict_observation(id, &k, 1.0))
                .collect();
            let cam_before = f.world_from_cam();
            let mut g = f.clone();
            g.transform_world(&new_from_old).expect("a valid transform");
            let cam_after = g.world_from_cam();
            assert!(
                ((new_from_old * cam_before).translation - cam_after.translation).length() < 1e-9
            );
            for (&id, b) in f.landmark_ids().iter().zip(&g_before) {
                let a = g.predict_observation(id, &k, 1.0);
                let (Some(a), Some(b)) = (a, b) else {
                    continue;
                };
                assert!((a.uv - b.uv).length() < 1e-8);
                for r in 0..2 {
                    for c in 0..2 {
                        let d = (a.innovation_cov[r][c] - b.innovation_cov[r][c]).abs();
                        assert!(d < 1e-7 * (1.0 + b.innovation_cov[r][r]), "{id:?} {d}");
                    }
                }
            }
            if let MotionModel::Cvtr { .. } = model {
                let tilted = Se3::new(So3::exp(DVec3::new(0.1, 0.0, 0.0)), DVec3::ZERO);
                assert_eq!(g.transform_world(&tilted), Err(EkfError::NotPlanar));
            }
        }
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        let k = intrinsics();
        let mut f = busy_filter(cv6_model(), 2, 5);
        let id = f.landmark_ids()[0];
        let nan = f64::NAN;
        assert!(
            f.add_landmark(DVec2::new(nan, 1.0), &k, 0.1, 0.1, 1.0)
                .is_err()
        );
        assert!(f.add_landmark(DVec2::ONE, &k, -0.1, 0.1, 1.0).is_err());
        assert!(
            f.add_landmark(
                DVec2::ONE,
                &Intrinsics::new(0.0, 1.0, 0.0, 0.0),
                0.1,
                0.1,
                1.0
            )
            .is_err()
        );
        let obs = [Observation { id, uv: DVec2::ONE }];
        assert!(f.update(&obs, &k, 0.0).is_err());
        assert_eq!(
            f.update(
                &[Observation {
                    id: LandmarkId(999),
                    uv: DVec2::ONE
                }],
                &k,
                1.0
            ),
            Err(EkfError::UnknownLandmark(999))
        );
        assert!(f.try_predict(-1.0).is_err());
        let before = f.mean().to_vec();
        f.predict(nan);
        assert_eq!(f.mean(), &before[..]);
        assert!(f.predict_observation(LandmarkId(999), &k, 1.0).is_none());
        assert_eq!(f.update(&[], &k, 1.0).map(|r| r.used), Ok(0));
        let bad = MotionModel::Cv6(Cv6Noise {
            accel_std: -1.0,
            angular_accel_std: 0.1,
        });
        assert!(
            Filter::new(
                bad,
                &InitialState {
                    world_from_cam: Se3::IDENTITY,
                    position_std: 0.0,
                    rotation_std: 0.0,
                    velocity_std: 0.0,
                    angular_velocity_std: 0.0
                }
            )
            .is_err()
        );
    }

    /// The cost of one stacked update with k = 40 observations (run with `--ignored
    /// --nocapture`).
    #[test]
    #[ignore]
    fn update_timing() {
        let k = intrinsics();
        for n_lm in [50usize, 100] {
            let f0 = busy_filter(cv6_model(), n_lm, 6);
            let ids = f0.landmark_ids();
            let obs: Vec<Observation> = ids
                .iter()
                .filter_map(|&id| {
                    f0.predict_observation(id, &k, 1.0).map(|p| Observation {
                        id,
                        uv: p.uv + DVec2::new(0.5, -0.3),
                    })
                })
                .take(40)
                .collect();
            let reps = 50;
            let mut filters: Vec<Filter> = (0..reps).map(|_| f0.clone()).collect();
            let t = std::time::Instant::now();
            for f in &mut filters {
                f.update(&obs, &k, 1.0).expect("an update");
            }
            let per = t.elapsed().as_secs_f64() / reps as f64;
            let mut g = f0.clone();
            let t = std::time::Instant::now();
            for _ in 0..reps {
                g.predict(0.033);
            }
            let per_predict = t.elapsed().as_secs_f64() / reps as f64;
            println!(
                "{n_lm} landmarks (n = {}), k = {}: update {:.3} ms, predict {:.3} ms",
                f0.dim(),
                obs.len(),
                per * 1e3,
                per_predict * 1e3
            );
        }
    }
}
