//! Motion models: the camera block of the state, its transition `f`, Jacobian `F` and process
//! noise `Q`.
//!
//! Both models are driven by white acceleration noise given as a **continuous-time density**:
//! a field `σ` (named `*_std`) means the acceleration is white with power spectral density `σ²`,
//! so `σ` has units of (m/s²)/√Hz = m/s^{3/2} (rad/s^{3/2} for angular ones) and over a step of
//! `dt` seconds the velocity gains the standard deviation `σ √dt`. The discrete `Q` is the
//! exact integral `∫₀^dt Φ(s) G σ² Gᵀ Φ(s)ᵀ ds` of the model linearised at the start of the
//! step, so two steps of `dt/2` give the same uncertainty as one of `dt` (to the order of the
//! linearisation). This is the continuous-time limit of Davison's impulse model (velocity
//! impulses `V = a Δt` per frame, Civera 2008 §III-A).
//!
//! ## `cv6`: 6-DoF constant velocity (12-d error state)
//! Mean `[c (3), φ (3), v (3), ω (3)]`: `c` the camera centre in the world (m), `φ = Log(R)`
//! with `R = R_world_from_cam`, `v` the linear velocity (world, m/s), `ω` the angular velocity
//! **in the world frame** (rad/s). The covariance is over `[δc, δφ, δv, δω]` with
//! `R = Exp(δφ) · R̂` (left retraction) and the others additive.
//!
//! `c' = c + v dt`, `R' = Exp(ω dt) · R`, `v' = v`, `ω' = ω`, hence
//!
//! ```text
//! F = [ I   0          dt I   0                ]
//!     [ 0   Exp(ω dt)  0      J_l(ω dt) dt     ]
//!     [ 0   0          I      0                ]
//!     [ 0   0          0      I                ]
//! Q = [ q dt³/3  q dt²/2 ] per axis, for (c, v) with q = accel_std² and for (φ, ω) with
//!     [ q dt²/2  q dt    ]                 q = angular_accel_std²
//! ```
//! (`J_l` the SO(3) left Jacobian; the rotational `Q` takes `Exp(ω dt) ≈ I`, exact to first
//! order in `ω dt`).
//!
//! ## `cvtr`: constant turn rate and velocity (5-d)
//! `x_v = [x, y, θ, v, ω]`: the vehicle's position in the world plane (m), heading (rad), forward
//! speed (m/s) and yaw rate (rad/s). Vehicle frame x forward, y left, z up; the world plane is
//! `z = 0`. Exact integration over the circular arc, written with `a = ω dt`,
//! `A(a) = sin a / a`, `B(a) = (1 − cos a)/a` (Taylor series near `a = 0`, so `ω → 0` is
//! smooth and gives the straight line):
//!
//! ```text
//! x' = x + v dt (cos θ A − sin θ B)      ( = x + v/ω (sin(θ + ω dt) − sin θ) )
//! y' = y + v dt (sin θ A + cos θ B)      ( = y + v/ω (cos θ − cos(θ + ω dt)) )
//! θ' = θ + ω dt,  v' = v,  ω' = ω
//! ```
//! Noise enters `v` (density `accel_std²`) and `ω` (`yaw_accel_std²`); `Q` integrates it
//! through the linearised (nilpotent) dynamics at the start heading. The camera pose is
//! `world_from_cam = world_from_vehicle(x, y, θ) · vehicle_from_cam`.
//!
//! ## Camera pose error
//! Observation Jacobians are taken with respect to the pose error `[δc, δφ]` of
//! `world_from_cam = (Exp(δφ) R̂, ĉ + δc)`; [`MotionModel::pose_jacobian`] maps the camera
//! block's error state into it (identity for `cv6`; for `cvtr`
//! `∂c/∂(x, y, θ) = [e_x, e_y, e_z × R_z(θ) t_vc]`, `∂φ/∂θ = e_z`).

use super::EkfError;
use crate::geometry::so3::left_jacobian;
use crate::geometry::{Se3, So3};
use faer::Mat;
use glam::{DMat3, DVec3};

/// Size of the `cv6` camera block.
pub const CV6_DIM: usize = 12;
/// Size of the `cvtr` camera block.
pub const CVTR_DIM: usize = 5;
/// The largest camera block.
pub const MAX_CAMERA_DIM: usize = CV6_DIM;
/// Tolerance on a rotation's tilt (rad) and on the height (m) for a pose or transform to count
/// as planar.
pub const PLANAR_TOL: f64 = 1e-6;
/// Below this `|ω dt|` (rad) the arc functions switch to their Taylor series.
const SMALL_TURN: f64 = 1e-4;

/// `∂[δc; δφ]/∂x_c`: 6 rows, the camera block's columns (only the first
/// [`MotionModel::camera_dim`] are used).
pub type PoseJacobian = [[f64; MAX_CAMERA_DIM]; 6];

/// White acceleration noise of [`MotionModel::Cv6`] (continuous-time densities, module docs).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Cv6Noise {
    /// Linear acceleration, m/s² per √Hz (velocity std grows as `accel_std · √dt`).
    pub accel_std: f64,
    /// Angular acceleration, rad/s² per √Hz.
    pub angular_accel_std: f64,
}

/// White acceleration noise of [`MotionModel::Cvtr`] (continuous-time densities, module docs).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CvtrNoise {
    /// Forward acceleration, m/s² per √Hz.
    pub accel_std: f64,
    /// Yaw acceleration, rad/s² per √Hz.
    pub yaw_accel_std: f64,
}

/// The motion model, which fixes the camera block of the state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MotionModel {
    /// 6-DoF constant velocity (12-d camera block).
    Cv6(Cv6Noise),
    /// Planar constant turn rate and velocity (5-d vehicle block).
    Cvtr {
        /// Process noise.
        noise: CvtrNoise,
        /// The camera's pose on the vehicle (vehicle frame x forward, y left, z up).
        vehicle_from_cam: Se3,
    },
}

/// The planar pose `(x, y, 0)`, yaw `θ` about z.
pub fn world_from_vehicle(x: f64, y: f64, theta: f64) -> Se3 {
    Se3::new(So3::exp(DVec3::new(0.0, 0.0, theta)), DVec3::new(x, y, 0.0))
}

/// `(x, y, θ)` of a planar pose; [`EkfError::NotPlanar`] when it tilts or leaves `z = 0`.
pub fn planar_pose(world_from_vehicle: &Se3) -> Result<(f64, f64, f64), EkfError> {
    let r = world_from_vehicle.rotation.matrix();
    let t = world_from_vehicle.translation;
    if !t.is_finite() || (r.z_axis - DVec3::Z).length() > PLANAR_TOL || t.z.abs() > PLANAR_TOL {
        return Err(EkfError::NotPlanar);
    }
    Ok((t.x, t.y, r.x_axis.y.atan2(r.x_axis.x)))
}

/// Wraps an angle into `(−π, π]`.
pub fn wrap_angle(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

/// `A(a) = sin a / a`, `B(a) = (1 − cos a)/a` and their derivatives.
fn arc_functions(a: f64) -> (f64, f64, f64, f64) {
    if a.abs() < SMALL_TURN {
        let a2 = a * a;
        (
            1.0 - a2 / 6.0,
            a / 2.0 - a * a2 / 24.0,
            -a / 3.0 + a * a2 / 30.0,
            0.5 - a2 / 8.0,
        )
    } else {
        let (s, c) = a.sin_cos();
        (
            s / a,
            (1.0 - c) / a,
            (a * c - s) / (a * a),
            (a * s - (1.0 - c)) / (a * a),
        )
    }
}

fn set_block(m: &mut Mat<f64>, r0: usize, c0: usize, b: &DMat3) {
    for i in 0..3 {
        for j in 0..3 {
            m[(r0 + i, c0 + j)] = b.col(j)[i];
        }
    }
}

impl MotionModel {
    /// Size of the camera block (12 for `cv6`, 5 for `cvtr`).
    pub fn camera_dim(&self) -> usize {
        match self {
            MotionModel::Cv6(_) => CV6_DIM,
            MotionModel::Cvtr { .. } => CVTR_DIM,
        }
    }

    /// The rotation `B = world_from_bearing` of inverse-depth bearings
    /// ([`super::landmark`] docs).
    pub fn world_from_bearing(&self) -> DMat3 {
        match self {
            MotionModel::Cv6(_) => DMat3::IDENTITY,
            MotionModel::Cvtr { .. } => DMat3::from_cols(
                DVec3::new(0.0, -1.0, 0.0),
                DVec3::new(0.0, 0.0, -1.0),
                DVec3::new(1.0, 0.0, 0.0),
            ),
        }
    }

    /// The camera pose of a camera block.
    pub fn world_from_cam(&self, cam: &[f64]) -> Se3 {
        match self {
            MotionModel::Cv6(_) => Se3::new(
                So3::exp(DVec3::new(cam[3], cam[4], cam[5])),
                DVec3::new(cam[0], cam[1], cam[2]),
            ),
            MotionModel::Cvtr {
                vehicle_from_cam, ..
            } => world_from_vehicle(cam[0], cam[1], cam[2]) * *vehicle_from_cam,
        }
    }

    /// `∂[δc; δφ]/∂x_c` at the camera block `cam` (module docs).
    pub fn pose_jacobian(&self, cam: &[f64]) -> PoseJacobian {
        let mut j = [[0.0; MAX_CAMERA_DIM]; 6];
        match self {
            MotionModel::Cv6(_) => {
                for (i, row) in j.iter_mut().enumerate() {
                    row[i] = 1.0;
                }
            }
            MotionModel::Cvtr {
                vehicle_from_cam, ..
            } => {
                let rt = So3::exp(DVec3::new(0.0, 0.0, cam[2])).act(vehicle_from_cam.translation);
                j[0][0] = 1.0;
                j[1][1] = 1.0;
                j[0][2] = -rt.y;
                j[1][2] = rt.x;
                j[5][2] = 1.0;
            }
        }
        j
    }

    /// The camera block for the pose `world_from_cam` at rest (zero velocities), with the
    /// prior standard deviations of its error state (position, rotation, velocity, angular
    /// velocity; for `cvtr`: x and y, θ, v, ω).
    pub fn initial_camera(
        &self,
        world_from_cam: &Se3,
        stds: [f64; 4],
    ) -> Result<(Vec<f64>, Vec<f64>), EkfError> {
        match self {
            MotionModel::Cv6(_) => {
                let c = world_from_cam.translation;
                let phi = world_from_cam.rotation.log();
                let mut mean = vec![0.0; CV6_DIM];
                mean[..3].copy_from_slice(&c.to_array());
                mean[3..6].copy_from_slice(&phi.to_array());
                let std = (0..CV6_DIM).map(|i| stds[i / 3]).collect();
                Ok((mean, std))
            }
            MotionModel::Cvtr {
                vehicle_from_cam, ..
            } => {
                let (x, y, theta) = planar_pose(&(*world_from_cam * vehicle_from_cam.inverse()))?;
                Ok((
                    vec![x, y, theta, 0.0, 0.0],
                    vec![stds[0], stds[0], stds[1], stds[2], stds[3]],
                ))
            }
        }
    }

    /// One step of `dt` seconds: the new camera block, the transition Jacobian `F` and the
    /// process noise `Q` (both `c × c`, module docs).
    pub fn transition(&self, cam: &[f64], dt: f64) -> (Vec<f64>, Mat<f64>, Mat<f64>) {
        let c = self.camera_dim();
        let mut f = Mat::<f64>::identity(c, c);
        let mut q = Mat::<f64>::zeros(c, c);
        match self {
            MotionModel::Cv6(noise) => {
                let v = DVec3::new(cam[6], cam[7], cam[8]);
                let w = DVec3::new(cam[9], cam[10], cam[11]);
                let step = So3::exp(w * dt);
                let r = step * So3::exp(DVec3::new(cam[3], cam[4], cam[5]));
                let p = DVec3::new(cam[0], cam[1], cam[2]) + v * dt;
                let mut out = cam.to_vec();
                out[..3].copy_from_slice(&p.to_array());
                out[3..6].copy_from_slice(&r.log().to_array());
                set_block(&mut f, 0, 6, &(DMat3::IDENTITY * dt));
                set_block(&mut f, 3, 3, &step.matrix());
                set_block(&mut f, 3, 9, &(left_jacobian(w * dt) * dt));
                let (dt2, dt3) = (dt * dt, dt * dt * dt);
                for (off, qd) in [
                    (0, noise.accel_std * noise.accel_std),
                    (3, noise.angular_accel_std * noise.angular_accel_std),
                ] {
                    for i in 0..3 {
                        q[(off + i, off + i)] = qd * dt3 / 3.0;
                        q[(off + i, off + 6 + i)] = qd * dt2 / 2.0;
                        q[(off + 6 + i, off + i)] = qd * dt2 / 2.0;
                        q[(off + 6 + i, off + 6 + i)] = qd * dt;
                    }
                }
                (out, f, q)
            }
            MotionModel::Cvtr { noise, .. } => {
                let (x, y, th, v, w) = (cam[0], cam[1], cam[2], cam[3], cam[4]);
                let a = w * dt;
                let (fa, fb, da, db) = arc_functions(a);
                let (s, co) = th.sin_cos();
                let out = vec![
                    x + v * dt * (co * fa - s * fb),
                    y + v * dt * (s * fa + co * fb),
                    wrap_angle(th + a),
                    v,
                    w,
                ];
                f[(0, 2)] = v * dt * (-s * fa - co * fb);
                f[(0, 3)] = dt * (co * fa - s * fb);
                f[(0, 4)] = v * dt * dt * (co * da - s * db);
                f[(1, 2)] = v * dt * (co * fa - s * fb);
                f[(1, 3)] = dt * (s * fa + co * fb);
                f[(1, 4)] = v * dt * dt * (s * da + co * db);
                f[(2, 4)] = dt;
                let qv = noise.accel_std * noise.accel_std;
                let qw = noise.yaw_accel_std * noise.yaw_accel_std;
                let (dt2, dt3, dt4, dt5) = (dt * dt, dt.powi(3), dt.powi(4), dt.powi(5));
                // Speed noise through a(s) = [cos θ s, sin θ s, 0, 1, 0].
                let mut add = |i: usize, j: usize, val: f64| {
                    q[(i, j)] += val;
                    if i != j {
                        q[(j, i)] += val;
                    }
                };
                add(0, 0, qv * co * co * dt3 / 3.0);
                add(0, 1, qv * co * s * dt3 / 3.0);
                add(1, 1, qv * s * s * dt3 / 3.0);
                add(0, 3, qv * co * dt2 / 2.0);
                add(1, 3, qv * s * dt2 / 2.0);
                add(3, 3, qv * dt);
                // Yaw-rate noise through b(s) = [−v sin θ s²/2, v cos θ s²/2, s, 0, 1].
                add(0, 0, qw * v * v * s * s * dt5 / 20.0);
                add(0, 1, -qw * v * v * s * co * dt5 / 20.0);
                add(1, 1, qw * v * v * co * co * dt5 / 20.0);
                add(0, 2, -qw * v * s * dt4 / 8.0);
                add(1, 2, qw * v * co * dt4 / 8.0);
                add(0, 4, -qw * v * s * dt3 / 6.0);
                add(1, 4, qw * v * co * dt3 / 6.0);
                add(2, 2, qw * dt3 / 3.0);
                add(2, 4, qw * dt2 / 2.0);
                add(4, 4, qw * dt);
                (out, f, q)
            }
        }
    }

    /// Applies an error-state correction `delta` to a camera block (left retraction of the
    /// rotation for `cv6`, additive with the heading wrapped for `cvtr`).
    pub fn retract(&self, cam: &mut [f64], delta: &[f64]) {
        match self {
            MotionModel::Cv6(_) => {
                let r = So3::exp(DVec3::new(delta[3], delta[4], delta[5]))
                    * So3::exp(DVec3::new(cam[3], cam[4], cam[5]));
                for i in (0..3).chain(6..CV6_DIM) {
                    cam[i] += delta[i];
                }
                cam[3..6].copy_from_slice(&r.log().to_array());
            }
            MotionModel::Cvtr { .. } => {
                for (c, d) in cam.iter_mut().zip(delta) {
                    *c += d;
                }
                cam[2] = wrap_angle(cam[2]);
            }
        }
    }

    /// The error state `a ⊖ b` with `a = retract(b, a ⊖ b)` (the rotation part as
    /// `Log(R_a R_bᵀ)`, the heading wrapped).
    pub fn camera_difference(&self, a: &[f64], b: &[f64]) -> Vec<f64> {
        let mut d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
        match self {
            MotionModel::Cv6(_) => {
                let ra = So3::exp(DVec3::new(a[3], a[4], a[5]));
                let rb = So3::exp(DVec3::new(b[3], b[4], b[5]));
                d[3..6].copy_from_slice(&(ra * rb.inverse()).log().to_array());
            }
            MotionModel::Cvtr { .. } => d[2] = wrap_angle(d[2]),
        }
        d
    }

    /// Checks the noise parameters (finite, non-negative).
    pub fn validate(&self) -> Result<(), EkfError> {
        let (vals, names) = match self {
            MotionModel::Cv6(n) => (
                [n.accel_std, n.angular_accel_std],
                ["accel_std", "angular_accel_std"],
            ),
            MotionModel::Cvtr {
                noise,
                vehicle_from_cam,
            } => {
                if !vehicle_from_cam.translation.is_finite()
                    || !vehicle_from_cam.rotation.quat().is_finite()
                {
                    return Err(EkfError::InvalidParameter {
                        name: "vehicle_from_cam",
                        value: f64::NAN,
                    });
                }
                (
                    [noise.accel_std, noise.yaw_accel_std],
                    ["accel_std", "yaw_accel_std"],
                )
            }
        };
        for (v, name) in vals.into_iter().zip(names) {
            if !(v.is_finite() && v >= 0.0) {
                return Err(EkfError::InvalidParameter { name, value: v });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A forward-looking camera on a vehicle: camera z = vehicle x, camera x = −vehicle y,
    /// camera y = −vehicle z, 1.5 m up and 0.3 m ahead of the origin, slightly pitched.
    pub(crate) fn vehicle_from_cam() -> Se3 {
        let r = DMat3::from_cols(
            DVec3::new(0.0, -1.0, 0.0),
            DVec3::new(0.0, 0.0, -1.0),
            DVec3::new(1.0, 0.0, 0.0),
        );
        Se3::new(
            So3::exp(DVec3::new(0.0, 0.05, 0.0)) * So3::from_matrix(r),
            DVec3::new(0.3, 0.1, 1.5),
        )
    }

    fn models() -> Vec<MotionModel> {
        vec![
            MotionModel::Cv6(Cv6Noise {
                accel_std: 0.5,
                angular_accel_std: 0.2,
            }),
            MotionModel::Cvtr {
                noise: CvtrNoise {
                    accel_std: 0.5,
                    yaw_accel_std: 0.2,
                },
                vehicle_from_cam: vehicle_from_cam(),
            },
        ]
    }

    fn states(model: &MotionModel) -> Vec<Vec<f64>> {
        match model {
            MotionModel::Cv6(_) => vec![
                vec![
                    0.1, -0.2, 0.3, 0.2, -0.1, 0.05, 1.0, 0.2, -0.3, 0.3, -0.2, 0.5,
                ],
                vec![
                    1.0, 2.0, -1.0, 2.9, 0.4, -0.3, -0.5, 0.0, 2.0, 1.5, 0.9, -2.0,
                ],
                vec![0.0; 12],
            ],
            MotionModel::Cvtr { .. } => vec![
                vec![0.5, -1.0, 0.4, 2.0, 0.3],
                vec![-3.0, 2.0, 3.0, 10.0, 1e-7],
                vec![0.0, 0.0, -2.5, 1.0, -2.0],
                vec![1.0, 1.0, 1.0, 0.0, 0.0],
            ],
        }
    }

    #[test]
    fn transition_jacobian_matches_central_differences() {
        let eps = 1e-6;
        for model in models() {
            let c = model.camera_dim();
            for x in states(&model) {
                for &dt in &[0.033, 0.5] {
                    let (fx, f, _) = model.transition(&x, dt);
                    for j in 0..c {
                        let mut d = vec![0.0; c];
                        d[j] = eps;
                        let mut xp = x.clone();
                        model.retract(&mut xp, &d);
                        d[j] = -eps;
                        let mut xm = x.clone();
                        model.retract(&mut xm, &d);
                        let (fp, _, _) = model.transition(&xp, dt);
                        let (fm, _, _) = model.transition(&xm, dt);
                        let dp = model.camera_difference(&fp, &fx);
                        let dm = model.camera_difference(&fm, &fx);
                        for i in 0..c {
                            let fd = (dp[i] - dm[i]) / (2.0 * eps);
                            assert!(
                                (f[(i, j)] - fd).abs() < 1e-6 * (1.0 + fd.abs()),
                                "{model:?} x={x:?} dt={dt} F[{i},{j}] = {} vs {fd}",
                                f[(i, j)]
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn cvtr_integrates_the_arc_exactly_and_smoothly_at_zero_turn_rate() {
        let model = models()[1];
        let (v, w, th, dt) = (2.0, 0.7, 0.4, 0.8);
        let (out, _, _) = model.transition(&[1.0, -1.0, th, v, w], dt);
        let x = 1.0 + v / w * ((th + w * dt).sin() - th.sin());
        let y = -1.0 + v / w * (th.cos() - (th + w * dt).cos());
        assert!((out[0] - x).abs() < 1e-12 && (out[1] - y).abs() < 1e-12);
        // Both sides of the Taylor switch agree with the closed form (and ω = 0 is the line).
        for w in [
            0.99 * SMALL_TURN / dt,
            1.01 * SMALL_TURN / dt,
            0.3 * SMALL_TURN / dt,
        ] {
            let (o, _, _) = model.transition(&[0.0, 0.0, th, v, w], dt);
            let x = v / w * ((th + w * dt).sin() - th.sin());
            let y = v / w * (th.cos() - (th + w * dt).cos());
            assert!(
                (o[0] - x).abs() < 1e-10 && (o[1] - y).abs() < 1e-10,
                "{w}: {o:?}"
            );
        }
        let (o, _, _) = model.transition(&[0.0, 0.0, th, v, 0.0], dt);
        assert!(
            (o[0] - v * dt * th.cos()).abs() < 1e-15 && (o[1] - v * dt * th.sin()).abs() < 1e-15
        );
    }

    #[test]
    fn process_noise_is_consistent_in_dt_and_the_camera_pose_follows_the_vehicle() {
        // Zero velocities: F is exact, so two half steps equal one full step.
        for model in models() {
            let c = model.camera_dim();
            let x = vec![0.0; c];
            let (_, f_h, q_h) = model.transition(&x, 0.05);
            let (_, _, q_full) = model.transition(&x, 0.1);
            let two = &f_h * &q_h * f_h.transpose() + &q_h;
            for i in 0..c {
                for j in 0..c {
                    assert!((two[(i, j)] - q_full[(i, j)]).abs() < 1e-12, "{i} {j}");
                }
            }
        }
        let model = models()[1];
        let cam = model.world_from_cam(&[1.0, 2.0, 0.5, 0.0, 0.0]);
        let (mean, _) = model.initial_camera(&cam, [0.1; 4]).expect("a planar pose");
        assert!((mean[0] - 1.0).abs() < 1e-12 && (mean[2] - 0.5).abs() < 1e-12);
        let tilted = Se3::new(So3::exp(DVec3::new(0.1, 0.0, 0.0)), DVec3::ZERO) * cam;
        assert_eq!(
            model.initial_camera(&tilted, [0.1; 4]),
            Err(EkfError::NotPlanar)
        );
    }

    #[test]
    fn cvtr_pose_jacobian_matches_central_differences() {
        let model = models()[1];
        let x = [0.5, -1.0, 2.4, 2.0, 0.3];
        let j = model.pose_jacobian(&x);
        let t0 = model.world_from_cam(&x);
        let eps = 1e-6;
        for k in 0..CVTR_DIM {
            let (mut xp, mut xm) = (x, x);
            xp[k] += eps;
            xm[k] -= eps;
            let (tp, tm) = (model.world_from_cam(&xp), model.world_from_cam(&xm));
            let dc = (tp.translation - tm.translation) / (2.0 * eps);
            let dphi = ((tp.rotation * t0.rotation.inverse()).log()
                - (tm.rotation * t0.rotation.inverse()).log())
                / (2.0 * eps);
            for r in 0..3 {
                assert!((j[r][k] - dc[r]).abs() < 1e-8);
                assert!((j[3 + r][k] - dphi[r]).abs() < 1e-8);
            }
        }
    }
}
