//! Dense bundle adjustment: Jacobians against central differences, the Schur path against
//! the dense full normal equations, failure reporting and input validation.

use densa::ba::dense_ref::dense_step;
use densa::ba::linearize::{linearize, pixel_jacobians};
use densa::ba::schur::step;
use densa::ba::{BaConfig, BaError, BaStatus, Camera, DbaProblem, Edge, SensorDepth, solve};
use densa::geometry::{Intrinsics, Se3, So3};
use densa::sim::ba_problem::{self, SyntheticOptions};
use glam::DVec3;

/// Central-difference step (tangent units and inverse depth).
const FD_STEP: f64 = 1e-6;
/// Tolerance of Jacobian entries, relative to max(1, |entry|).
const FD_TOL: f64 = 1e-6;
/// Tolerance of the Schur step against the dense step (absolute, f64).
const SCHUR_TOL: f64 = 1e-9;

/// A small hand-made problem whose poses include rotations near 0 and near π.
fn hand_problem() -> DbaProblem {
    let (w, h) = (6, 5);
    let n = 4;
    let axis = DVec3::new(0.3, -0.5, 0.8).normalize();
    let poses = vec![
        Se3::IDENTITY,
        Se3::new(
            So3::exp(DVec3::new(1e-9, -2e-9, 1e-9)),
            DVec3::new(0.1, -0.02, 0.03),
        ),
        Se3::new(
            So3::exp(axis * (std::f64::consts::PI - 1e-4)),
            DVec3::new(-0.2, 0.1, 0.3),
        ),
        Se3::new(
            So3::exp(DVec3::new(0.05, 0.2, -0.1)),
            DVec3::new(0.3, 0.05, -0.1),
        ),
    ];
    let edges = vec![
        Edge::new(0, 1),
        Edge::right(0, 1),
        Edge::new(0, 2),
        Edge::new(1, 0),
        Edge::right(1, 1),
        Edge::new(1, 3),
        Edge::new(2, 3),
        Edge::new(3, 0),
        Edge::right(3, 3),
    ];
    let hw = w * h;
    let disps: Vec<f64> = (0..n * hw)
        .map(|k| 0.3 + 0.05 * ((k * 7) % 11) as f64)
        .collect();
    let ne = edges.len();
    DbaProblem {
        intrinsics: Intrinsics::new(5.0, 5.5, 2.5, 2.0),
        width: w,
        height: h,
        cam_from_world: poses,
        disps,
        edges,
        targets: vec![0.0; ne * hw * 2],
        weights: vec![1.0; ne * hw * 2],
        eta: vec![1e-3; n * hw],
        fixed_poses: vec![true, false, false, false],
        fix_depths: false,
        pixel_mask: None,
        sensor: None,
        right_from_left: Some(Se3::new(
            So3::exp(DVec3::new(0.01, -0.02, 0.005)),
            DVec3::new(-0.1, 0.002, 0.001),
        )),
    }
}

fn proj_of(problem: &DbaProblem, edge: &Edge, x: usize, y: usize) -> [f64; 2] {
    let pj = pixel_jacobians(problem, edge, x, y).unwrap();
    [pj.uv.x, pj.uv.y]
}

fn check_close(analytic: f64, numeric: f64, what: &str) {
    let tol = FD_TOL * analytic.abs().max(1.0);
    assert!(
        (analytic - numeric).abs() <= tol,
        "{what}: analytic {analytic} vs central difference {numeric}"
    );
}

#[test]
fn jacobians_match_central_differences() {
    let base = hand_problem();
    let mut checked = 0;
    for edge in &base.edges {
        for &(x, y) in &[(0, 0), (3, 2), (5, 4)] {
            let pj = pixel_jacobians(&base, edge, x, y).unwrap();
            for c in 0..6 {
                for (frame, jac, name) in
                    [(edge.source, &pj.ji, "J_i"), (edge.target, &pj.jj, "J_j")]
                {
                    let mut xi = [0.0; 6];
                    xi[c] = FD_STEP;
                    let mut plus = base.clone();
                    plus.cam_from_world[frame] = plus.cam_from_world[frame].retract(&xi);
                    xi[c] = -FD_STEP;
                    let mut minus = base.clone();
                    minus.cam_from_world[frame] = minus.cam_from_world[frame].retract(&xi);
                    let (fp, fm) = (proj_of(&plus, edge, x, y), proj_of(&minus, edge, x, y));
                    // For i == j (stereo pair) perturbing the one frame moves both slots:
                    // the total derivative is J_i + J_j, checked separately below.
                    if edge.source == edge.target {
                        continue;
                    }
                    for r in 0..2 {
                        let num = (fp[r] - fm[r]) / (2.0 * FD_STEP);
                        check_close(
                            jac[r][c],
                            num,
                            &format!("{name} {edge:?} ({x},{y}) [{r}][{c}]"),
                        );
                        checked += 1;
                    }
                }
                if edge.source == edge.target {
                    let mut xi = [0.0; 6];
                    xi[c] = FD_STEP;
                    let mut plus = base.clone();
                    plus.cam_from_world[edge.source] =
                        plus.cam_from_world[edge.source].retract(&xi);
                    xi[c] = -FD_STEP;
                    let mut minus = base.clone();
                    minus.cam_from_world[edge.source] =
                        minus.cam_from_world[edge.source].retract(&xi);
                    let (fp, fm) = (proj_of(&plus, edge, x, y), proj_of(&minus, edge, x, y));
                    for r in 0..2 {
                        let num = (fp[r] - fm[r]) / (2.0 * FD_STEP);
                        // The rig is fixed: moving the frame moves both cameras rigidly.
                        assert!(
                            num.abs() < 1e-7,
                            "stereo pair should not depend on the pose"
                        );
                        check_close(pj.ji[r][c] + pj.jj[r][c], num, "J_i + J_j (stereo pair)");
                        checked += 1;
                    }
                }
            }
            let k = edge.source * base.pixels() + y * base.width + x;
            let mut plus = base.clone();
            plus.disps[k] += FD_STEP;
            let mut minus = base.clone();
            minus.disps[k] -= FD_STEP;
            let (fp, fm) = (proj_of(&plus, edge, x, y), proj_of(&minus, edge, x, y));
            for r in 0..2 {
                let num = (fp[r] - fm[r]) / (2.0 * FD_STEP);
                check_close(pj.jz[r], num, &format!("J_z {edge:?} ({x},{y}) [{r}]"));
                checked += 1;
            }
            // The analytic values must not be trivially zero.
            assert!(
                pj.jj.iter().flatten().any(|v| v.abs() > 1e-3)
                    || edge.target_camera == Camera::Right
            );
        }
    }
    assert!(checked > 500, "only {checked} entries checked");
}

/// Targets near (but not at) the current projections, varied weights.
fn with_noisy_targets(mut p: DbaProblem) -> DbaProblem {
    let hw = p.pixels();
    for (ei, edge) in p.edges.clone().iter().enumerate() {
        for y in 0..p.height {
            for x in 0..p.width {
                let off = (ei * hw + y * p.width + x) * 2;
                let uv = proj_of(&p, edge, x, y);
                let s = ((off * 31) % 17) as f64 / 17.0 - 0.5;
                p.targets[off] = uv[0] + 0.7 * s;
                p.targets[off + 1] = uv[1] - 0.4 * s;
                p.weights[off] = 0.5 + s * s;
                p.weights[off + 1] = 1.5 - s;
            }
        }
    }
    p
}

fn assert_steps_agree(p: &DbaProblem, config: &BaConfig, label: &str) {
    let lin = linearize(p, config);
    let s = step(p, config, &lin).unwrap();
    let d = dense_step(p, config).unwrap();
    let mut max_diff = 0.0_f64;
    let mut max_val = 0.0_f64;
    for (a, b) in s.poses.iter().flatten().zip(d.poses.iter().flatten()) {
        max_diff = max_diff.max((a - b).abs());
        max_val = max_val.max(a.abs());
    }
    for (a, b) in s.disps.iter().zip(&d.disps) {
        max_diff = max_diff.max((a - b).abs());
        max_val = max_val.max(a.abs());
    }
    assert!(
        max_val > 1e-4,
        "{label}: the step is trivially small ({max_val})"
    );
    assert!(
        max_diff < SCHUR_TOL,
        "{label}: Schur vs dense differ by {max_diff}"
    );
}

#[test]
fn schur_matches_dense_full_system() {
    let base = with_noisy_targets(hand_problem());
    let config = BaConfig::default();
    assert_steps_agree(&base, &config, "stereo + mono edges");

    let huber = BaConfig {
        huber_px: Some(0.3),
        ..BaConfig::default()
    };
    assert_steps_agree(&base, &huber, "huber");

    let mut rgbd = base.clone();
    rgbd.sensor = Some(SensorDepth {
        disps: rgbd
            .disps
            .iter()
            .enumerate()
            .map(|(k, d)| if k % 3 == 0 { 0.0 } else { d * 1.1 })
            .collect(),
        alpha: 0.05,
    });
    assert_steps_agree(&rgbd, &config, "rgbd");

    let mut masked = base.clone();
    masked.pixel_mask = Some((0..masked.disps.len()).map(|k| k % 5 != 1).collect());
    masked.fixed_poses = vec![true, true, false, false];
    assert_steps_agree(&masked, &config, "masked, two fixed poses");

    let mut motion = base.clone();
    motion.fix_depths = true;
    assert_steps_agree(&motion, &config, "motion only");

    let mut depth_only = base.clone();
    depth_only.fixed_poses = vec![true; 4];
    assert_steps_agree(&depth_only, &config, "depth only");

    let undamped = BaConfig {
        lm: 0.0,
        ep: 0.0,
        ..BaConfig::default()
    };
    assert_steps_agree(&base, &undamped, "no damping");
}

#[test]
fn schur_matches_dense_on_sim_scene() {
    let mut s = ba_problem::build(&SyntheticOptions {
        frames: 3,
        width: 8,
        height: 6,
        edge_radius: 2,
        stereo: true,
        ..SyntheticOptions::default()
    })
    .unwrap();
    ba_problem::perturb(&mut s.problem, 0.05, 0.05, 0.2, 7);
    assert_steps_agree(&s.problem, &BaConfig::default(), "sim stereo");
}

#[test]
fn failed_cholesky_is_reported_and_keeps_the_estimate() {
    let mut p = with_noisy_targets(hand_problem());
    // Frame 2 is only a source of edge (2,3) and a target of (0,2); drop both so its pose is
    // unconstrained, and remove all damping: the reduced system is singular.
    let keep: Vec<usize> = (0..p.edges.len())
        .filter(|&e| p.edges[e] != Edge::new(0, 2) && p.edges[e] != Edge::new(2, 3))
        .collect();
    let hw = p.pixels();
    let mut targets = Vec::new();
    let mut weights = Vec::new();
    for &e in &keep {
        targets.extend_from_slice(&p.targets[e * hw * 2..(e + 1) * hw * 2]);
        weights.extend_from_slice(&p.weights[e * hw * 2..(e + 1) * hw * 2]);
    }
    p.edges = keep.iter().map(|&e| p.edges[e]).collect();
    p.targets = targets;
    p.weights = weights;
    let before = p.clone();
    let config = BaConfig {
        lm: 0.0,
        ep: 0.0,
        iterations: 3,
        ..BaConfig::default()
    };
    let report = solve(&mut p, &config).unwrap();
    assert!(
        matches!(report.status, BaStatus::CholeskyFailed { iteration: 0, .. }),
        "{:?}",
        report.status
    );
    assert_eq!(report.iterations, 0);
    assert_eq!(p.cam_from_world, before.cam_from_world);
    assert_eq!(p.disps, before.disps);
    assert_eq!(report.initial_cost, report.final_cost);
}

#[test]
fn invalid_input_is_an_error_naming_the_field() {
    let mut p = hand_problem();
    p.weights.pop();
    let err = solve(&mut p, &BaConfig::default()).unwrap_err();
    assert!(
        matches!(
            err,
            BaError::Shape {
                field: "weights",
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("[E, H, W, 2]"), "{err}");

    let mut p = hand_problem();
    p.edges.swap(0, 2);
    let err = solve(&mut p, &BaConfig::default()).unwrap_err();
    assert!(err.to_string().contains("sorted"), "{err}");

    let mut p = hand_problem();
    p.eta[7] = -1.0;
    let err = solve(&mut p, &BaConfig::default()).unwrap_err();
    assert!(
        matches!(
            err,
            BaError::InvalidValue {
                field: "eta",
                index: 7,
                ..
            }
        ),
        "{err}"
    );

    let mut p = hand_problem();
    p.right_from_left = None;
    assert!(
        solve(&mut p, &BaConfig::default())
            .unwrap_err()
            .to_string()
            .contains("right_from_left")
    );

    let mut p = hand_problem();
    let bad = BaConfig {
        huber_px: Some(-1.0),
        ..BaConfig::default()
    };
    assert!(
        solve(&mut p, &bad)
            .unwrap_err()
            .to_string()
            .contains("huber_px")
    );
}
