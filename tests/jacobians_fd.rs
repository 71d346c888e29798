//! Central-difference checks of every analytic Jacobian in `densa::geometry`.

mod common;

use densa::geometry::so3::{left_jacobian, left_jacobian_inv};
use densa::geometry::{Intrinsics, Se3, Sim3, So3};
use glam::{DMat3, DVec2, DVec3, DVec4};

const STEP: f64 = 1e-6;
const TOL: f64 = 1e-6;

fn mat3_rows(m: DMat3) -> Vec<Vec<f64>> {
    (0..3)
        .map(|r| (0..3).map(|c| m.col(c)[r]).collect())
        .collect()
}

fn camera() -> Intrinsics {
    Intrinsics::new(517.3, 516.5, 318.6, 255.3)
}

fn sample_points() -> Vec<DVec3> {
    vec![
        DVec3::new(0.1, -0.2, 1.5),
        DVec3::new(-1.3, 0.8, 4.0),
        DVec3::new(0.0, 0.0, 0.3),
        DVec3::new(2.0, 1.5, 0.9),
    ]
}

#[test]
fn proj_jacobian() {
    let k = camera();
    for p in sample_points() {
        let mut j = [[0.0; 3]; 2];
        k.proj(p, Some(&mut j));
        let f = |x: &[f64]| {
            let uv = k.proj(DVec3::new(x[0], x[1], x[2]), None);
            vec![uv.x, uv.y]
        };
        assert_jacobians!(
            f,
            [p.x, p.y, p.z],
            j.iter().map(|r| r.to_vec()).collect(),
            step = STEP,
            tol = TOL
        );
    }
}

#[test]
fn proj_inverts_backproject() {
    let k = camera();
    for (uv, d) in [
        (DVec2::new(10.0, 20.0), 0.5),
        (DVec2::new(600.0, 400.0), 2.0),
    ] {
        let p = k.backproject(uv, d, None, None);
        assert!((k.proj(p, None) - uv).length() < 1e-9);
        assert!((p.z - 1.0 / d).abs() < 1e-12);
        // The homogeneous point projects to the same pixel and scales to p.
        let h = k.iproj(uv, d);
        assert!((k.proj_homogeneous(h, None) - uv).length() < 1e-9);
        assert!((h.truncate() / h.w - p).length() < 1e-9);
    }
}

#[test]
fn backproject_jacobians() {
    let k = camera();
    for (uv, d) in [
        (DVec2::new(10.0, 20.0), 0.5),
        (DVec2::new(600.5, 401.25), 2.0),
        (DVec2::new(318.6, 255.3), 0.1),
    ] {
        let mut j_uv = [[0.0; 2]; 3];
        let mut j_d = DVec3::ZERO;
        k.backproject(uv, d, Some(&mut j_uv), Some(&mut j_d));
        let f = |x: &[f64]| {
            k.backproject(DVec2::new(x[0], x[1]), x[2], None, None)
                .to_array()
                .to_vec()
        };
        let analytic: Vec<Vec<f64>> = (0..3)
            .map(|r| vec![j_uv[r][0], j_uv[r][1], j_d[r]])
            .collect();
        assert_jacobians!(f, [uv.x, uv.y, d], analytic, step = STEP, tol = TOL);
    }
}

#[test]
fn iproj_jacobian_is_constant() {
    let k = camera();
    let f = |x: &[f64]| k.iproj(DVec2::new(x[0], x[1]), x[2]).to_array().to_vec();
    let analytic = vec![
        vec![1.0 / k.fx, 0.0, 0.0],
        vec![0.0, 1.0 / k.fy, 0.0],
        vec![0.0, 0.0, 0.0],
        vec![0.0, 0.0, 1.0],
    ];
    assert_jacobians!(f, [100.0, 50.0, 0.7], analytic, step = STEP, tol = TOL);
}

/// `Log(Exp(φ + δ) · Exp(φ)⁻¹)` has derivative `J_l(φ)` at δ = 0.
#[test]
fn so3_left_jacobian() {
    let mut rng = common::rng(11);
    for &angle in &common::EDGE_ANGLES[..6] {
        let phi = common::random_unit(&mut rng) * angle.min(3.0);
        let base_inv = So3::exp(phi).inverse();
        let f = |x: &[f64]| {
            (So3::exp(DVec3::new(x[0], x[1], x[2])) * base_inv)
                .log()
                .to_array()
                .to_vec()
        };
        assert_jacobians!(
            f,
            [phi.x, phi.y, phi.z],
            mat3_rows(left_jacobian(phi)),
            step = STEP,
            tol = TOL
        );
        let prod = left_jacobian(phi) * left_jacobian_inv(phi);
        assert!(
            (prod - DMat3::IDENTITY)
                .to_cols_array()
                .iter()
                .all(|v| v.abs() < 1e-9),
            "{prod}"
        );
    }
}

/// `∂(Exp(ξ) · T · p)/∂ξ` at ξ = 0, for Euclidean and homogeneous points, over poses whose
/// rotations are near 0 and near π.
#[test]
fn se3_action_jacobian() {
    let mut rng = common::rng(12);
    for pose in common::edge_poses(&mut rng) {
        for p in sample_points() {
            for w in [1.0, 0.0, 0.37] {
                let ph = DVec4::new(p.x, p.y, p.z, w);
                let q = pose.act_homogeneous(ph);
                let f = |x: &[f64]| {
                    let xi = [x[0], x[1], x[2], x[3], x[4], x[5]];
                    pose.retract(&xi)
                        .act_homogeneous(ph)
                        .truncate()
                        .to_array()
                        .to_vec()
                };
                let j = Se3::dx_exp_act_at_0(q);
                assert_jacobians!(
                    f,
                    [0.0; 6],
                    j.iter().map(|r| r.to_vec()).collect(),
                    step = STEP,
                    tol = TOL
                );
            }
        }
    }
}

/// The full chain used by dense BA: pixel of a point from frame i seen in frame j, derivative
/// with respect to a left perturbation of `cam_from_world[j]`.
#[test]
fn reprojection_chain_jacobian() {
    let k = camera();
    let mut rng = common::rng(13);
    let poses = common::edge_poses(&mut rng);
    let j_from_i = poses[3];
    let h = k.iproj(DVec2::new(200.0, 150.0), 0.4);
    let q = j_from_i.act_homogeneous(h);
    let mut jp = [[0.0; 3]; 2];
    k.proj_homogeneous(q, Some(&mut jp));
    let ja = Se3::dx_exp_act_at_0(q);
    let analytic: Vec<Vec<f64>> = (0..2)
        .map(|r| {
            (0..6)
                .map(|c| (0..3).map(|m| jp[r][m] * ja[m][c]).sum())
                .collect()
        })
        .collect();
    let f = |x: &[f64]| {
        let xi = [x[0], x[1], x[2], x[3], x[4], x[5]];
        let uv = k.proj_homogeneous(j_from_i.retract(&xi).act_homogeneous(h), None);
        vec![uv.x, uv.y]
    };
    assert_jacobians!(f, [0.0; 6], analytic, step = STEP, tol = 1e-5);
}

/// The Sim(3) `W` matrix is continuous across its small-σ and small-θ branches and equals
/// the SO(3) left Jacobian at σ = 0.
#[test]
fn sim3_w_matrix_branches() {
    use densa::geometry::sim3::w_matrix;
    let mut rng = common::rng(14);
    for &angle in &[0.0, 1e-7, 1e-3, 0.5, 3.0] {
        let phi = common::random_unit(&mut rng) * angle;
        let w0 = w_matrix(phi, 0.0);
        assert!(
            (w0 - left_jacobian(phi))
                .to_cols_array()
                .iter()
                .all(|v| v.abs() < 1e-9)
        );
        let w_small = w_matrix(phi, 2e-6);
        assert!(
            (w_small - w0)
                .to_cols_array()
                .iter()
                .all(|v| v.abs() < 1e-5)
        );
        // d/dτ of the translation of Exp([τ; φ; σ]) is W.
        let sigma = 0.3;
        let f = |x: &[f64]| {
            Sim3::exp(&[x[0], x[1], x[2], phi.x, phi.y, phi.z, sigma])
                .translation
                .to_array()
                .to_vec()
        };
        assert_jacobians!(
            f,
            [0.1, -0.2, 0.3],
            mat3_rows(w_matrix(phi, sigma)),
            step = STEP,
            tol = TOL
        );
    }
}
