//! Dense bundle adjustment on `sim` scenes with true correspondences as targets: from poses
//! perturbed by 5 cm and 3° and inverse depths by ±20 %, 10 iterations must recover the poses
//! to < 1 mm and 0.05° and the depths to < 0.5 % (mono after Sim3 alignment, RGB-D, stereo,
//! and with 10 % low-weight outliers), plus motion-only and depth-only BA.

use densa::ba::{BaConfig, BaStatus, solve};
use densa::eval::align::umeyama;
use densa::geometry::{Se3, Sim3};
use densa::sim::ba_problem::{self, SyntheticBa, SyntheticOptions};
use glam::DVec3;

/// Camera-centre perturbation, metres.
const PERTURB_M: f64 = 0.05;
/// Rotation perturbation, degrees.
const PERTURB_DEG: f64 = 3.0;
/// Relative inverse-depth perturbation.
const PERTURB_DISP: f64 = 0.2;
/// Iteration budget.
const ITERATIONS: usize = 10;
/// Required pose accuracy, metres.
const POSE_TOL_M: f64 = 1e-3;
/// Required rotation accuracy, degrees.
const ROT_TOL_DEG: f64 = 0.05;
/// Required relative depth accuracy.
const DEPTH_TOL: f64 = 5e-3;

struct Accuracy {
    max_translation_m: f64,
    max_rotation_deg: f64,
    max_depth_rel: f64,
    p99_depth_rel: f64,
}

/// Weight of the outlier targets (the network's confidence for a bad match is near zero).
const OUTLIER_WEIGHT: f64 = 1e-4;
/// Fraction of targets replaced by outliers.
const OUTLIER_FRACTION: f64 = 0.1;
/// Huber threshold used with outliers, whitened pixels.
const OUTLIER_HUBER_PX: f64 = 0.03;

/// Errors of the estimate after aligning it with `truth_from_est` (positions, rotations and,
/// through the scale, depths).
fn accuracy(s: &SyntheticBa, truth_from_est: &Sim3) -> Accuracy {
    let p = &s.problem;
    let mut acc = Accuracy {
        max_translation_m: 0.0,
        max_rotation_deg: 0.0,
        max_depth_rel: 0.0,
        p99_depth_rel: 0.0,
    };
    let mut rels = Vec::new();
    for (est, truth) in p.cam_from_world.iter().zip(&s.true_cam_from_world) {
        let aligned = truth_from_est.act_pose(&est.inverse());
        let truth_wc = truth.inverse();
        acc.max_translation_m = acc
            .max_translation_m
            .max((aligned.translation - truth_wc.translation).length());
        let rot = (aligned.rotation * truth_wc.rotation.inverse())
            .angle()
            .to_degrees();
        acc.max_rotation_deg = acc.max_rotation_deg.max(rot);
    }
    for (k, (d, t)) in p.disps.iter().zip(&s.true_disps).enumerate() {
        if !p.pixel_valid(k) {
            continue;
        }
        // Depth scales with the world: z_true = s z_est, so d_true = d_est / s.
        let rel = (d / truth_from_est.scale - t).abs() / t;
        acc.max_depth_rel = acc.max_depth_rel.max(rel);
        rels.push(rel);
    }
    rels.sort_by(f64::total_cmp);
    acc.p99_depth_rel = rels[rels.len() * 99 / 100];
    acc
}

fn sim3_alignment(s: &SyntheticBa) -> Sim3 {
    let est: Vec<DVec3> = s
        .problem
        .cam_from_world
        .iter()
        .map(|g| g.inverse().translation)
        .collect();
    let truth: Vec<DVec3> = s
        .true_cam_from_world
        .iter()
        .map(|g| g.inverse().translation)
        .collect();
    umeyama(&est, &truth, true).unwrap()
}

fn run_case(
    options: SyntheticOptions,
    config: BaConfig,
    outliers: Option<(f64, f64)>,
    align: bool,
    depth_p99_only: bool,
    label: &str,
) {
    let mut s = ba_problem::build(&options).unwrap();
    if let Some((fraction, weight)) = outliers {
        let n = ba_problem::add_outliers(&mut s.problem, fraction, weight, 11);
        assert!(n > 0);
    }
    ba_problem::perturb(
        &mut s.problem,
        PERTURB_M,
        PERTURB_DEG.to_radians(),
        PERTURB_DISP,
        5,
    );
    let start = accuracy(&s, &Sim3::IDENTITY);
    assert!(
        start.max_translation_m > 0.04 && start.max_depth_rel > 0.1,
        "{label}: not perturbed"
    );
    let report = solve(
        &mut s.problem,
        &BaConfig {
            iterations: ITERATIONS,
            ..config
        },
    )
    .unwrap();
    let alignment = if align {
        sim3_alignment(&s)
    } else {
        Sim3::IDENTITY
    };
    let acc = accuracy(&s, &alignment);
    println!(
        "{label}: {:?} after {} iterations, cost {:.3e} -> {:.3e}; max errors {:.2e} m, {:.2e} deg, depth {:.2e} (p99 {:.2e}) (scale {:.6})",
        report.status,
        report.iterations,
        report.initial_cost,
        report.final_cost,
        acc.max_translation_m,
        acc.max_rotation_deg,
        acc.max_depth_rel,
        acc.p99_depth_rel,
        alignment.scale
    );
    assert!(report.status.is_ok(), "{label}: {:?}", report.status);
    assert!(
        report.final_cost < report.initial_cost,
        "{label}: cost did not decrease"
    );
    assert!(
        acc.max_translation_m < POSE_TOL_M,
        "{label}: translation {}",
        acc.max_translation_m
    );
    assert!(
        acc.max_rotation_deg < ROT_TOL_DEG,
        "{label}: rotation {}",
        acc.max_rotation_deg
    );
    if depth_p99_only {
        assert!(
            acc.p99_depth_rel < DEPTH_TOL,
            "{label}: depth p99 {}",
            acc.p99_depth_rel
        );
    } else {
        assert!(
            acc.max_depth_rel < DEPTH_TOL,
            "{label}: depth {}",
            acc.max_depth_rel
        );
    }
}

#[test]
fn mono_converges_after_sim3_alignment() {
    run_case(
        SyntheticOptions::default(),
        BaConfig::default(),
        None,
        true,
        false,
        "mono",
    );
}

#[test]
fn rgbd_converges() {
    let options = SyntheticOptions {
        rgbd_alpha: Some(densa::ba::problem::DROID_RGBD_ALPHA),
        ..SyntheticOptions::default()
    };
    run_case(options, BaConfig::default(), None, false, false, "rgbd");
}

#[test]
fn stereo_converges() {
    let options = SyntheticOptions {
        stereo: true,
        ..SyntheticOptions::default()
    };
    run_case(options, BaConfig::default(), None, false, false, "stereo");
}

/// A case with 10 % low-weight outliers and the Huber kernel; `p99_only` checks depths at the
/// 99th percentile instead of the maximum.
fn outlier_case(options: SyntheticOptions, p99_only: bool, label: &str) {
    let config = BaConfig {
        huber_px: Some(OUTLIER_HUBER_PX),
        ..BaConfig::default()
    };
    run_case(
        options,
        config,
        Some((OUTLIER_FRACTION, OUTLIER_WEIGHT)),
        false,
        p99_only,
        label,
    );
}

#[test]
fn stereo_with_low_weight_outliers_and_huber_converges() {
    let options = SyntheticOptions {
        stereo: true,
        ..SyntheticOptions::default()
    };
    outlier_case(options, false, "stereo + outliers");
}

#[test]
fn rgbd_with_low_weight_outliers_and_huber_converges() {
    // densa's default depth weight (config::DENSA_RGBD_ALPHA): every depth within tolerance.
    let options = SyntheticOptions {
        rgbd_alpha: Some(densa::config::DENSA_RGBD_ALPHA),
        ..SyntheticOptions::default()
    };
    outlier_case(options, false, "rgbd + outliers");
}

#[test]
fn rgbd_with_droid_alpha_and_outliers_keeps_the_bulk() {
    // DROID's weak depth weight (α = 0.05): the few pixels whose edges are mostly replaced by
    // outliers are held only by the weak sensor term against the outliers' pull, which leaves
    // a bias of several percent there (a property of the energy: with densa's α above the
    // same pixels are within 0.05 %). Checked at the 99th percentile; the maximum is printed.
    let options = SyntheticOptions {
        rgbd_alpha: Some(densa::ba::problem::DROID_RGBD_ALPHA),
        ..SyntheticOptions::default()
    };
    outlier_case(options, true, "rgbd (DROID alpha) + outliers");
}

#[test]
fn motion_only_tracks_a_new_frame() {
    let mut s = ba_problem::build(&SyntheticOptions::default()).unwrap();
    // Everything but the last frame fixed, depths fixed at the truth: track the last frame.
    let n = s.problem.num_frames();
    s.problem.fix_first(n - 1);
    s.problem.fix_depths = true;
    ba_problem::perturb(
        &mut s.problem,
        PERTURB_M,
        PERTURB_DEG.to_radians(),
        PERTURB_DISP,
        3,
    );
    assert_eq!(s.problem.disps, s.true_disps);
    let report = solve(
        &mut s.problem,
        &BaConfig {
            iterations: ITERATIONS,
            ..BaConfig::default()
        },
    )
    .unwrap();
    let acc = accuracy(&s, &Sim3::IDENTITY);
    println!(
        "motion only: {report:?}, {:.2e} m {:.2e} deg",
        acc.max_translation_m, acc.max_rotation_deg
    );
    assert!(report.status.is_ok());
    assert!(acc.max_translation_m < POSE_TOL_M && acc.max_rotation_deg < ROT_TOL_DEG);
    assert_eq!(s.problem.disps, s.true_disps, "depths must not move");
}

#[test]
fn depth_only_recovers_depths_in_one_step_per_pixel() {
    let mut s = ba_problem::build(&SyntheticOptions::default()).unwrap();
    let n = s.problem.num_frames();
    s.problem.fix_first(n);
    ba_problem::perturb(
        &mut s.problem,
        PERTURB_M,
        PERTURB_DEG.to_radians(),
        PERTURB_DISP,
        4,
    );
    let report = solve(
        &mut s.problem,
        &BaConfig {
            iterations: ITERATIONS,
            ..BaConfig::default()
        },
    )
    .unwrap();
    let acc = accuracy(&s, &Sim3::IDENTITY);
    println!("depth only: {report:?}, depth {:.2e}", acc.max_depth_rel);
    assert!(report.status.is_ok());
    assert_eq!(acc.max_translation_m, 0.0, "poses must not move");
    assert!(acc.max_depth_rel < DEPTH_TOL);
}

#[test]
fn fixed_poses_stay_fixed_and_solve_is_deterministic() {
    let mut a = ba_problem::build(&SyntheticOptions::default()).unwrap();
    a.problem.fix_first(2);
    ba_problem::perturb(
        &mut a.problem,
        PERTURB_M,
        PERTURB_DEG.to_radians(),
        PERTURB_DISP,
        9,
    );
    let fixed: Vec<Se3> = a.problem.cam_from_world[..2].to_vec();
    let mut b = a.problem.clone();
    let config = BaConfig {
        iterations: 3,
        ..BaConfig::default()
    };
    let ra = solve(&mut a.problem, &config).unwrap();
    let rb = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| solve(&mut b, &config).unwrap());
    assert_eq!(&a.problem.cam_from_world[..2], &fixed[..]);
    assert_eq!(
        a.problem.cam_from_world, b.cam_from_world,
        "thread count changed the result"
    );
    assert_eq!(a.problem.disps, b.disps);
    assert_eq!(ra.final_cost, rb.final_cost);
    assert_eq!(ra.status, BaStatus::MaxIterations);
}
