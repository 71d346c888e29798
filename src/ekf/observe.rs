//! The measurement model: pixel projections of landmarks and their analytic Jacobians.
//!
//! With the camera pose `world_from_cam = (R, c)` (`R = R_world_from_cam`, `c` the centre):
//! - inverse depth (Civera 2008 eq. 9): `h_c = Rᵀ (ρ (a − c) + m(θ, φ))`, a direction
//!   proportional to the point in the camera frame, valid at `ρ → 0` (a point at infinity) since
//!   nothing is divided by `ρ`;
//! - Euclidean: `h_c = Rᵀ (p − c)`;
//! - `uv = proj(K, h_c) = (f_x h_x/h_z + c_x, f_y h_y/h_z + c_y)` ([`Intrinsics::proj`]).
//!
//! Jacobians with respect to the pose error `[δc, δφ]` of `R = Exp(δφ) R̂`, `c = ĉ + δc`
//! (see [`super::motion`]), with `g = ρ (a − c) + m` (inverse depth) or `g = p − c`:
//!
//! ```text
//! ∂h_c/∂δc = −ρ Rᵀ (−Rᵀ for Euclidean),   ∂h_c/∂δφ = Rᵀ [g]×,
//! ∂h_c/∂a  =  ρ Rᵀ,  ∂h_c/∂(θ, φ) = Rᵀ ∂m/∂(θ, φ),  ∂h_c/∂ρ = Rᵀ (a − c),  ∂h_c/∂p = Rᵀ,
//! ```
//! each chained with the 2×3 projection Jacobian. A landmark is visible only when
//! `h_z > MIN_FORWARD · ‖h_c‖` (in front of the camera).
//!
//! ## The planar special case: the optical-flow relation
//! For a camera moving forward along its own z at speed `V_z` while turning about its own y
//! axis (pointing **down**) at `ω_y`, a static point at depth `Z` seen at `(u, v)` (pixels from
//! the principal point, focal `F`) moves in the camera frame as `Ṗ = −V − ω × P`, hence
//!
//! ```text
//! [u̇]   [u/Z   −(F² + u²)/F] [V_z]
//! [v̇] = [v/Z   −u v / F    ] [ω_y]
//! ```
//! A yaw to the left of a z-up vehicle (`ω > 0` in [`super::motion`]'s `cvtr`) is `ω_y = −ω`.
//! The seed prints `[[−u/Z, (F² + u²)/F], [−v/Z, u v/F]]`: the same matrix with the opposite
//! sign, i.e. it holds for the motion of the scene relative to the camera (`V_z` the point's
//! `Ż`, `ω_y` the scene's rotation rate), not for the camera's own velocities. The test
//! `optical_flow_is_the_planar_case` checks the signs above by differencing this model.

use super::landmark::bearing;
use crate::geometry::so3::hat;
use crate::geometry::{Intrinsics, Se3};
use glam::{DMat3, DVec2, DVec3};

/// A point is predicted only when `h_z > MIN_FORWARD · ‖h_c‖` (about 89.9° off axis).
pub const MIN_FORWARD: f64 = 1e-3;

/// A predicted pixel with its Jacobians.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// The predicted pixel.
    pub uv: DVec2,
    /// Depth `z` of the point in the camera frame, m (`f64::INFINITY` for `ρ ≤ 0`).
    pub depth: f64,
    /// `∂uv/∂[δc, δφ]` (2×6, row-major).
    pub d_pose: [[f64; 6]; 2],
    /// `∂uv/∂y` (2×6 for inverse depth; the first 3 columns for Euclidean).
    pub d_landmark: [[f64; 6]; 2],
}

/// `J (2×3) · M (3×3)` with `M` column-major glam.
fn mul23(j: &[[f64; 3]; 2], m: &DMat3) -> [[f64; 3]; 2] {
    let mut out = [[0.0; 3]; 2];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            let col = m.col(c);
            *v = j[r][0] * col.x + j[r][1] * col.y + j[r][2] * col.z;
        }
    }
    out
}

/// `J (2×3) · v`.
fn mul2v(j: &[[f64; 3]; 2], v: DVec3) -> [f64; 2] {
    [
        j[0][0] * v.x + j[0][1] * v.y + j[0][2] * v.z,
        j[1][0] * v.x + j[1][1] * v.y + j[1][2] * v.z,
    ]
}

/// Projects `h_c` and returns the pixel with `∂uv/∂h_c`; `None` behind the camera.
fn project(h: DVec3, intrinsics: &Intrinsics) -> Option<(DVec2, [[f64; 3]; 2])> {
    if !h.is_finite() || h.z <= MIN_FORWARD * h.length() {
        return None;
    }
    let mut j = [[0.0; 3]; 2];
    let uv = intrinsics.proj(h, Some(&mut j));
    uv.is_finite().then_some((uv, j))
}

/// The pose Jacobian `∂uv/∂[δc, δφ]` from `∂uv/∂h_c`, `Rᵀ`, the scale of `δc` and `g`.
fn pose_block(j_h: &[[f64; 3]; 2], r_t: &DMat3, c_scale: f64, g: DVec3) -> [[f64; 6]; 2] {
    let jc = mul23(j_h, &(*r_t * (-c_scale)));
    let jr = mul23(j_h, &(*r_t * hat(g)));
    let mut out = [[0.0; 6]; 2];
    for r in 0..2 {
        out[r][..3].copy_from_slice(&jc[r]);
        out[r][3..].copy_from_slice(&jr[r]);
    }
    out
}

/// Predicts an inverse-depth landmark `y = [x0, y0, z0, θ, φ, ρ]` (module docs); `None` when
/// it is behind the camera.
pub fn observe_inverse_depth(
    world_from_cam: &Se3,
    y: &[f64; 6],
    world_from_bearing: &DMat3,
    intrinsics: &Intrinsics,
) -> Option<Projection> {
    let r_t = world_from_cam.rotation.matrix().transpose();
    let c = world_from_cam.translation;
    let a = DVec3::new(y[0], y[1], y[2]);
    let rho = y[5];
    let (m, dm_t, dm_p) = bearing(y[3], y[4], world_from_bearing);
    let g = rho * (a - c) + m;
    let h = r_t * g;
    let (uv, j_h) = project(h, intrinsics)?;
    let ja = mul23(&j_h, &(r_t * rho));
    let jt = mul2v(&j_h, r_t * dm_t);
    let jp = mul2v(&j_h, r_t * dm_p);
    let jr = mul2v(&j_h, r_t * (a - c));
    let mut d_landmark = [[0.0; 6]; 2];
    for r in 0..2 {
        d_landmark[r] = [ja[r][0], ja[r][1], ja[r][2], jt[r], jp[r], jr[r]];
    }
    let depth = if rho > 0.0 { h.z / rho } else { f64::INFINITY };
    Some(Projection {
        uv,
        depth,
        d_pose: pose_block(&j_h, &r_t, rho, g),
        d_landmark,
    })
}

/// Predicts a Euclidean landmark `p` (world); `None` when it is behind the camera.
pub fn observe_euclidean(
    world_from_cam: &Se3,
    p: DVec3,
    intrinsics: &Intrinsics,
) -> Option<Projection> {
    let r_t = world_from_cam.rotation.matrix().transpose();
    let g = p - world_from_cam.translation;
    let h = r_t * g;
    let (uv, j_h) = project(h, intrinsics)?;
    let jp = mul23(&j_h, &r_t);
    let mut d_landmark = [[0.0; 6]; 2];
    for r in 0..2 {
        d_landmark[r][..3].copy_from_slice(&jp[r]);
    }
    Some(Projection {
        uv,
        depth: h.z,
        d_pose: pose_block(&j_h, &r_t, 1.0, g),
        d_landmark,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ekf::motion::{CvtrNoise, MotionModel};
    use crate::geometry::So3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    const EPS: f64 = 1e-6;

    fn intrinsics() -> Intrinsics {
        Intrinsics::new(500.0, 480.0, 320.0, 240.0)
    }

    fn perturb(t: &Se3, d: &[f64; 6]) -> Se3 {
        Se3::new(
            So3::exp(DVec3::new(d[3], d[4], d[5])) * t.rotation,
            t.translation + DVec3::new(d[0], d[1], d[2]),
        )
    }

    fn assert_close(a: f64, b: f64, what: &str) {
        assert!(
            (a - b).abs() < 1e-5 * (1.0 + b.abs()),
            "{what}: analytic {a} vs differences {b}"
        );
    }

    /// A random camera and an inverse-depth landmark in front of it, anchored elsewhere.
    fn random_case(rng: &mut ChaCha8Rng, rho: f64, b: &DMat3) -> Option<(Se3, [f64; 6])> {
        let angle = rng.random_range(0.0..3.1);
        let axis = DVec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        )
        .normalize();
        let cam = Se3::new(
            So3::exp(axis * angle),
            DVec3::new(
                rng.random_range(-2.0..2.0),
                rng.random_range(-2.0..2.0),
                rng.random_range(-2.0..2.0),
            ),
        );
        // A point in the camera's view, re-expressed from an anchor 0.5 m away.
        let dir = DVec3::new(
            rng.random_range(-0.4..0.4),
            rng.random_range(-0.3..0.3),
            1.0,
        );
        let anchor = cam.translation
            + DVec3::new(
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
            );
        let target = cam.act(dir * rng.random_range(2.0..10.0));
        let ray = if rho < 1e-3 {
            cam.rotation.act(dir)
        } else {
            target - anchor
        };
        let ((theta, phi), _) = crate::ekf::landmark::bearing_angles(ray, b)?;
        Some((cam, [anchor.x, anchor.y, anchor.z, theta, phi, rho]))
    }

    #[test]
    fn inverse_depth_jacobians_match_central_differences() {
        let k = intrinsics();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let frames = [
            DMat3::IDENTITY,
            MotionModel::Cvtr {
                noise: CvtrNoise {
                    accel_std: 1.0,
                    yaw_accel_std: 1.0,
                },
                vehicle_from_cam: Se3::IDENTITY,
            }
            .world_from_bearing(),
        ];
        let mut checked = 0;
        for b in &frames {
            for &rho in &[0.3, 0.05, 1e-9, 0.0] {
                for _ in 0..6 {
                    let Some((cam, y)) = random_case(&mut rng, rho, b) else {
                        continue;
                    };
                    let Some(pr) = observe_inverse_depth(&cam, &y, b, &k) else {
                        continue;
                    };
                    for i in 0..6 {
                        let mut d = [0.0; 6];
                        d[i] = EPS;
                        let up = observe_inverse_depth(&perturb(&cam, &d), &y, b, &k);
                        d[i] = -EPS;
                        let um = observe_inverse_depth(&perturb(&cam, &d), &y, b, &k);
                        let (Some(up), Some(um)) = (up, um) else {
                            panic!("visibility changed under a tiny perturbation");
                        };
                        let fd = (up.uv - um.uv) / (2.0 * EPS);
                        assert_close(pr.d_pose[0][i], fd.x, "pose u");
                        assert_close(pr.d_pose[1][i], fd.y, "pose v");
                        let (mut yp, mut ym) = (y, y);
                        yp[i] += EPS;
                        ym[i] -= EPS;
                        let up = observe_inverse_depth(&cam, &yp, b, &k).expect("visible");
                        let um = observe_inverse_depth(&cam, &ym, b, &k).expect("visible");
                        let fd = (up.uv - um.uv) / (2.0 * EPS);
                        assert_close(pr.d_landmark[0][i], fd.x, "landmark u");
                        assert_close(pr.d_landmark[1][i], fd.y, "landmark v");
                    }
                    checked += 1;
                }
            }
        }
        assert!(checked >= 30, "only {checked} configurations checked");
    }

    #[test]
    fn euclidean_jacobians_match_central_differences_and_agree_with_inverse_depth() {
        let k = intrinsics();
        let b = DMat3::IDENTITY;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut checked = 0;
        for _ in 0..12 {
            let Some((cam, y)) = random_case(&mut rng, 0.2, &b) else {
                continue;
            };
            let p = crate::ekf::landmark::inverse_depth_point(&y, &b).expect("rho > 0");
            let (Some(pe), Some(pi)) = (
                observe_euclidean(&cam, p, &k),
                observe_inverse_depth(&cam, &y, &b, &k),
            ) else {
                continue;
            };
            assert!((pe.uv - pi.uv).length() < 1e-9);
            assert!((pe.depth - pi.depth).abs() < 1e-9);
            for i in 0..6 {
                let mut d = [0.0; 6];
                d[i] = EPS;
                let up = observe_euclidean(&perturb(&cam, &d), p, &k).expect("visible");
                d[i] = -EPS;
                let um = observe_euclidean(&perturb(&cam, &d), p, &k).expect("visible");
                let fd = (up.uv - um.uv) / (2.0 * EPS);
                assert_close(pe.d_pose[0][i], fd.x, "pose u");
                assert_close(pe.d_pose[1][i], fd.y, "pose v");
            }
            for i in 0..3 {
                let mut e = DVec3::ZERO;
                e[i] = EPS;
                let up = observe_euclidean(&cam, p + e, &k).expect("visible");
                let um = observe_euclidean(&cam, p - e, &k).expect("visible");
                let fd = (up.uv - um.uv) / (2.0 * EPS);
                assert_close(pe.d_landmark[0][i], fd.x, "point u");
                assert_close(pe.d_landmark[1][i], fd.y, "point v");
            }
            checked += 1;
        }
        assert!(checked >= 8);
    }

    #[test]
    fn points_behind_the_camera_are_not_predicted() {
        let k = intrinsics();
        assert!(observe_euclidean(&Se3::IDENTITY, DVec3::new(0.0, 0.0, -1.0), &k).is_none());
        let y = [0.0, 0.0, 0.0, std::f64::consts::PI, 0.0, 0.0];
        assert!(observe_inverse_depth(&Se3::IDENTITY, &y, &DMat3::IDENTITY, &k).is_none());
        let y = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let p = observe_inverse_depth(&Se3::IDENTITY, &y, &DMat3::IDENTITY, &k).expect("ahead");
        assert!(p.depth.is_infinite() && (p.uv - DVec2::new(k.cx, k.cy)).length() < 1e-12);
    }

    #[test]
    fn optical_flow_is_the_planar_case() {
        // A vehicle with a level forward-looking camera at its origin (camera z = vehicle x,
        // camera x = −vehicle y, camera y = −vehicle z).
        let vehicle_from_cam = Se3::new(
            So3::from_matrix(DMat3::from_cols(
                DVec3::new(0.0, -1.0, 0.0),
                DVec3::new(0.0, 0.0, -1.0),
                DVec3::new(1.0, 0.0, 0.0),
            )),
            DVec3::ZERO,
        );
        let model = MotionModel::Cvtr {
            noise: CvtrNoise {
                accel_std: 0.0,
                yaw_accel_std: 0.0,
            },
            vehicle_from_cam,
        };
        let k = Intrinsics::new(400.0, 400.0, 320.0, 240.0);
        let f = k.fx;
        let (speed, yaw_rate) = (3.0, 0.4);
        let dt = 1e-5;
        for &(cam_point, heading) in &[
            (DVec3::new(1.0, -0.5, 6.0), 0.0),
            (DVec3::new(-2.0, 0.8, 4.0), 1.1),
            (DVec3::new(0.3, 1.5, 12.0), -2.5),
        ] {
            let x0 = [0.5, -0.2, heading, speed, yaw_rate];
            let world_from_cam = model.world_from_cam(&x0);
            let p = world_from_cam.act(cam_point);
            let at = |t: f64| {
                let (x, _, _) = model.transition(&x0, t);
                observe_euclidean(&model.world_from_cam(&x), p, &k)
                    .expect("visible")
                    .uv
            };
            let flow = (at(dt) - at(-dt)) / (2.0 * dt);
            let uv0 = at(0.0) - DVec2::new(k.cx, k.cy);
            let (u, v, z) = (uv0.x, uv0.y, cam_point.z);
            // The camera turns about its own y (down) at ω_y = −yaw_rate.
            let omega_y = -yaw_rate;
            let u_dot = u / z * speed - (f * f + u * u) / f * omega_y;
            let v_dot = v / z * speed - u * v / f * omega_y;
            assert!(
                (flow.x - u_dot).abs() < 1e-5 * (1.0 + u_dot.abs()),
                "{flow} vs {u_dot}"
            );
            assert!(
                (flow.y - v_dot).abs() < 1e-5 * (1.0 + v_dot.abs()),
                "{flow} vs {v_dot}"
            );
            // The seed's printed signs give the opposite flow.
            let seed_u = -u / z * speed + (f * f + u * u) / f * omega_y;
            assert!((flow.x + seed_u).abs() < 1e-5 * (1.0 + seed_u.abs()));
        }
    }
}
