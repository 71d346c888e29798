//! Group laws of SO(3), SE(3) and Sim(3) as property tests, with rotations near 0 and near π.

mod common;

use densa::geometry::se3::join_tangent;
use densa::geometry::sim3::Vec7;
use densa::geometry::{Mat6, Se3, Sim3, So3, Vec6, mat6_mul_vec};
use glam::{DVec3, DVec4};
use proptest::prelude::*;
use std::f64::consts::PI;

const TOL: f64 = 1e-9;

fn rot_close(a: &So3, b: &So3, tol: f64) -> bool {
    (a.matrix() - b.matrix())
        .to_cols_array()
        .iter()
        .all(|v| v.abs() < tol)
}

fn se3_close(a: &Se3, b: &Se3, tol: f64) -> bool {
    rot_close(&a.rotation, &b.rotation, tol) && (a.translation - b.translation).length() < tol
}

fn sim3_close(a: &Sim3, b: &Sim3, tol: f64) -> bool {
    rot_close(&a.rotation, &b.rotation, tol)
        && (a.translation - b.translation).length() < tol
        && (a.scale - b.scale).abs() < tol
}

/// Rotation tangents: random axis, angle from a mixture that stresses 0 and π.
fn rot_tangent() -> impl Strategy<Value = DVec3> {
    let angle = prop_oneof![
        Just(0.0),
        0.0..1e-6,
        1e-6..1e-3,
        0.0..PI,
        (PI - 1e-3)..(PI - 1e-9),
    ];
    (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64, angle).prop_filter_map(
        "axis too short",
        |(x, y, z, a)| {
            let v = DVec3::new(x, y, z);
            (v.length() > 0.1).then(|| v.normalize() * a)
        },
    )
}

fn vec3(range: f64) -> impl Strategy<Value = DVec3> {
    (-range..range, -range..range, -range..range).prop_map(|(x, y, z)| DVec3::new(x, y, z))
}

fn se3_tangent() -> impl Strategy<Value = Vec6> {
    (vec3(3.0), rot_tangent()).prop_map(|(t, r)| join_tangent(t, r))
}

fn se3() -> impl Strategy<Value = Se3> {
    (rot_tangent(), vec3(3.0)).prop_map(|(r, t)| Se3::new(So3::exp(r), t))
}

fn sim3() -> impl Strategy<Value = Sim3> {
    (rot_tangent(), vec3(3.0), -1.5..1.5f64)
        .prop_map(|(r, t, ls)| Sim3::new(So3::exp(r), t, ls.exp()))
}

fn sim3_tangent() -> impl Strategy<Value = Vec7> {
    (
        vec3(2.0),
        rot_tangent(),
        prop_oneof![Just(0.0), -1e-8..1e-8, -1.5..1.5f64],
    )
        .prop_map(|(t, r, s)| [t.x, t.y, t.z, r.x, r.y, r.z, s])
}

fn mat6_apply(m: &Mat6, v: &Vec6) -> Vec6 {
    mat6_mul_vec(m, v)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, rng_algorithm: proptest::test_runner::RngAlgorithm::ChaCha, ..ProptestConfig::default() })]

    #[test]
    fn so3_exp_log_roundtrip(phi in rot_tangent()) {
        let r = So3::exp(phi);
        let back = r.log();
        // Near π the axis sign is ambiguous: compare as rotations, and as vectors away from π.
        prop_assert!(rot_close(&So3::exp(back), &r, TOL));
        if phi.length() < PI - 1e-6 {
            prop_assert!((back - phi).length() < 1e-8 * phi.length().max(1.0), "{back} vs {phi}");
        }
        prop_assert!((r.quat().length() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn so3_inverse_and_associativity(a in rot_tangent(), b in rot_tangent(), c in rot_tangent()) {
        let (ra, rb, rc) = (So3::exp(a), So3::exp(b), So3::exp(c));
        prop_assert!(rot_close(&(ra * ra.inverse()), &So3::IDENTITY, TOL));
        prop_assert!(rot_close(&((ra * rb) * rc), &(ra * (rb * rc)), TOL));
        prop_assert!(rot_close(&So3::from_matrix(ra.matrix()), &ra, TOL));
        let p = DVec3::new(0.3, -1.2, 2.0);
        prop_assert!(((ra * rb).act(p) - ra.act(rb.act(p))).length() < TOL);
    }

    #[test]
    fn so3_adjoint_identity(a in rot_tangent(), phi in rot_tangent()) {
        let r = So3::exp(a);
        let lhs = r * So3::exp(phi) * r.inverse();
        let rhs = So3::exp(r.adjoint() * phi);
        prop_assert!(rot_close(&lhs, &rhs, TOL));
    }

    #[test]
    fn se3_exp_log_roundtrip(xi in se3_tangent()) {
        let t = Se3::exp(&xi);
        let back = Se3::exp(&t.log());
        // Near π, J_l⁻¹ grows like 1/(π − θ): scale the tolerance with it.
        let theta = DVec3::new(xi[3], xi[4], xi[5]).length();
        let tol = TOL * (1.0 / (PI - theta).max(1e-3)).max(1.0) * 10.0;
        prop_assert!(se3_close(&back, &t, tol));
        if theta < PI - 1e-6 {
            let l = t.log();
            for k in 0..6 {
                prop_assert!((l[k] - xi[k]).abs() < 1e-7 * (1.0 / (PI - theta)).max(1.0));
            }
        }
    }

    #[test]
    fn se3_group_laws(a in se3(), b in se3(), c in se3()) {
        prop_assert!(se3_close(&(a * a.inverse()), &Se3::IDENTITY, TOL));
        prop_assert!(se3_close(&(a.inverse() * a), &Se3::IDENTITY, TOL));
        prop_assert!(se3_close(&((a * b) * c), &(a * (b * c)), TOL));
        let p = DVec3::new(-0.4, 0.7, 1.9);
        prop_assert!(((a * b).act(p) - a.act(b.act(p))).length() < TOL);
        prop_assert!((a.inverse().act(a.act(p)) - p).length() < TOL);
        // Homogeneous action agrees with the Euclidean one, and scales with W.
        let h = a.act_homogeneous(DVec4::new(p.x * 2.0, p.y * 2.0, p.z * 2.0, 2.0));
        prop_assert!((h.truncate() / h.w - a.act(p)).length() < TOL);
    }

    #[test]
    fn se3_matrix_and_storage_roundtrip(a in se3()) {
        prop_assert!(se3_close(&Se3::from_matrix(a.matrix()), &a, TOL));
        prop_assert!(se3_close(&Se3::from_storage(a.to_storage()), &a, 1e-14));
        prop_assert!(se3_close(&Se3::from_rows_3x4(a.to_rows_3x4()), &a, TOL));
        // The matrix acts like the transform.
        let p = DVec3::new(1.0, 2.0, 3.0);
        prop_assert!((a.matrix().transform_point3(p) - a.act(p)).length() < TOL);
    }

    #[test]
    fn se3_adjoint_identity(a in se3(), xi in se3_tangent()) {
        let lhs = a * Se3::exp(&xi) * a.inverse();
        let rhs = Se3::exp(&mat6_apply(&a.adjoint(), &xi));
        prop_assert!(se3_close(&lhs, &rhs, 1e-8));
    }

    #[test]
    fn se3_left_retraction(a in se3(), xi in se3_tangent()) {
        prop_assert!(se3_close(&a.retract(&xi), &(Se3::exp(&xi) * a), 1e-15));
    }

    #[test]
    fn sim3_exp_log_roundtrip(xi in sim3_tangent()) {
        let t = Sim3::exp(&xi);
        let back = Sim3::exp(&t.log());
        let theta = DVec3::new(xi[3], xi[4], xi[5]).length();
        let tol = TOL * (1.0 / (PI - theta).max(1e-3)).max(1.0) * 10.0;
        prop_assert!(sim3_close(&back, &t, tol), "{t:?} vs {back:?}");
    }

    #[test]
    fn sim3_group_laws(a in sim3(), b in sim3(), c in sim3()) {
        prop_assert!(sim3_close(&(a * a.inverse()), &Sim3::IDENTITY, TOL));
        prop_assert!(sim3_close(&((a * b) * c), &(a * (b * c)), 1e-8));
        let p = DVec3::new(0.2, -0.9, 1.1);
        prop_assert!(((a * b).act(p) - a.act(b.act(p))).length() < 1e-8);
        prop_assert!((a.inverse().act(a.act(p)) - p).length() < 1e-8);
        prop_assert!(sim3_close(&Sim3::from_storage(a.to_storage()), &a, 1e-14));
    }

    #[test]
    fn sim3_adjoint_identity(a in sim3(), xi in sim3_tangent()) {
        let lhs = a * Sim3::exp(&xi) * a.inverse();
        let ad = a.adjoint();
        let mut v = [0.0; 7];
        for (r, row) in ad.iter().enumerate() {
            v[r] = row.iter().zip(&xi).map(|(m, x)| m * x).sum();
        }
        let rhs = Sim3::exp(&v);
        prop_assert!(sim3_close(&lhs, &rhs, 1e-7), "{lhs:?} vs {rhs:?}");
    }
}

/// Sim(3) with zero scale change reduces to SE(3).
#[test]
fn sim3_reduces_to_se3() {
    let mut rng = common::rng(7);
    for pose in common::edge_poses(&mut rng) {
        let xi = pose.log();
        let sim = Sim3::exp(&[xi[0], xi[1], xi[2], xi[3], xi[4], xi[5], 0.0]);
        assert!(se3_close(&sim.rigid(), &Se3::exp(&xi), 1e-9));
    }
}

/// The quaternion storage order is `[qx, qy, qz, qw]`: 90° about z is `[0, 0, s, s]`.
#[test]
fn quaternion_storage_order_is_xyzw() {
    let r = So3::exp(DVec3::new(0.0, 0.0, PI / 2.0));
    let q = r.to_xyzw();
    let s = std::f64::consts::FRAC_1_SQRT_2;
    assert!((q[0]).abs() < 1e-15 && (q[1]).abs() < 1e-15);
    assert!((q[2] - s).abs() < 1e-15 && (q[3] - s).abs() < 1e-15);
    // It maps x to y.
    assert!((r.act(DVec3::X) - DVec3::Y).length() < 1e-15);
    let t = Se3::new(r, DVec3::new(1.0, 2.0, 3.0)).to_storage();
    assert_eq!(&t[..3], &[1.0, 2.0, 3.0]);
    assert!((t[5] - s).abs() < 1e-15 && (t[6] - s).abs() < 1e-15);
}

/// Exactly π: log picks an angle of π about the right axis (up to sign).
#[test]
fn so3_log_at_pi() {
    for axis in [
        DVec3::X,
        DVec3::Y,
        DVec3::Z,
        DVec3::new(1.0, 1.0, 0.0).normalize(),
    ] {
        let r = So3::exp(axis * PI);
        let phi = r.log();
        assert!((phi.length() - PI).abs() < 1e-12);
        assert!(phi.normalize().dot(axis).abs() > 1.0 - 1e-12);
    }
}
