//! `densa::eval` against evo: every case of `tests/fixtures/evo/cases.json` (written by
//! `scripts/make_evo_fixtures.py` from evo's CLI results) must agree to [`EVO_TOL`], plus unit
//! checks of Umeyama, association, zero error on identical trajectories and error cases.

mod common;

use densa::Trajectory;
use densa::eval::{
    Alignment, EvalError, EvalOptions, align, apply_alignment, associate, evaluate, matched_poses,
    metrics, umeyama,
};
use densa::geometry::{Se3, Sim3, So3};
use glam::{DMat3, DVec3};
use rand::Rng;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Agreement required with evo, metres or degrees.
const EVO_TOL: f64 = 1e-6;
/// Agreement required with evo's alignment matrix entries (`s R` and `t`).
const EVO_ALIGN_TOL: f64 = 1e-6;
/// Tolerance for exact recoveries from noiseless data.
const EXACT_TOL: f64 = 1e-9;
/// Statistics compared with evo.
const STATS: [&str; 7] = ["rmse", "mean", "median", "std", "min", "max", "sse"];

fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/evo")
}

fn stat(s: &metrics::ErrorStats, name: &str) -> f64 {
    match name {
        "rmse" => s.rmse,
        "mean" => s.mean,
        "median" => s.median,
        "std" => s.std,
        "min" => s.min,
        "max" => s.max,
        "sse" => s.sse,
        _ => panic!("unknown stat {name}"),
    }
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

#[test]
fn agrees_with_evo_on_all_fixture_cases() {
    let dir = fixture_dir();
    let text = std::fs::read_to_string(dir.join("cases.json")).unwrap();
    let doc: Value = serde_json::from_str(&text).unwrap();
    let cases = doc["cases"].as_array().unwrap();
    assert!(cases.len() >= 5, "expected at least 5 cases");
    // (metric, stat) -> max |densa - evo|
    let mut max_diff: BTreeMap<String, f64> = BTreeMap::new();
    let mut runs_checked = 0;
    let mut failures = Vec::new();

    for case in cases {
        let name = case["name"].as_str().unwrap();
        let gt = Trajectory::read_tum(&dir.join(case["gt"].as_str().unwrap())).unwrap();
        let est = Trajectory::read_tum(&dir.join(case["est"].as_str().unwrap())).unwrap();
        let o = &case["options"];
        let max_diff_secs = f(&o["max_diff_secs"]);
        let offset_secs = f(&o["offset_secs"]);
        let delta = o["rpe_delta_frames"].as_u64().unwrap() as usize;
        let pairs = associate(&gt, &est, max_diff_secs, offset_secs);
        let (ref_poses, est_poses) = matched_poses(&gt, &est, &pairs).unwrap();

        let mut by_name = BTreeMap::new();
        for run in case["runs"].as_array().unwrap() {
            let run_name = run["name"].as_str().unwrap();
            let alignment: Alignment = run["alignment"].as_str().unwrap().parse().unwrap();
            let metric = run["metric"].as_str().unwrap();
            let ref_from_est = align(&ref_poses, &est_poses, alignment).unwrap();
            let aligned = apply_alignment(&ref_from_est, &est_poses);
            let ours = match metric {
                "ape_trans" => metrics::ape_translation(&ref_poses, &aligned),
                "ape_rot_deg" => metrics::ape_rotation_deg(&ref_poses, &aligned),
                "rpe_trans" => metrics::rpe_translation(&ref_poses, &aligned, delta),
                "rpe_rot_deg" => metrics::rpe_rotation_deg(&ref_poses, &aligned, delta),
                _ => panic!("unknown metric {metric}"),
            }
            .unwrap();
            let evo = &run["stats"];
            let evo_count = evo["count"].as_u64().unwrap() as usize;
            if ours.count != evo_count {
                failures.push(format!(
                    "{name}/{run_name}: count {} vs evo {evo_count}",
                    ours.count
                ));
            }
            for s in STATS {
                let d = (stat(&ours, s) - f(&evo[s])).abs();
                // sse grows with the count; compare it relative to its size above 1.
                let d = if s == "sse" {
                    d / f(&evo[s]).abs().max(1.0)
                } else {
                    d
                };
                let key = format!("{metric}.{s}");
                let e = max_diff.entry(key).or_insert(0.0);
                *e = e.max(d);
                if d.is_nan() || d > EVO_TOL {
                    failures.push(format!("{name}/{run_name}: {s} differs by {d:e}"));
                }
            }
            if let Some(m) = run.get("alignment_sim3_matrix") {
                let sr = ref_from_est.scale * ref_from_est.rotation.matrix();
                let t = ref_from_est.translation;
                let mut d_align: f64 = 0.0;
                for r in 0..3 {
                    for c in 0..3 {
                        d_align = d_align.max((sr.col(c)[r] - f(&m[r][c])).abs());
                    }
                    d_align = d_align.max((t[r] - f(&m[r][3])).abs());
                }
                let e = max_diff
                    .entry("alignment_sim3_matrix".into())
                    .or_insert(0.0);
                *e = e.max(d_align);
                if d_align.is_nan() || d_align > EVO_ALIGN_TOL {
                    failures.push(format!(
                        "{name}/{run_name}: alignment differs by {d_align:e}"
                    ));
                }
            }
            by_name.insert(run_name.to_string(), ours);
            runs_checked += 1;
        }

        // `evaluate` reproduces the per-metric runs with the same alignment.
        for alignment in [Alignment::None, Alignment::Se3, Alignment::Sim3] {
            let opts = EvalOptions {
                alignment,
                max_diff_secs,
                offset_secs,
                rpe_delta_frames: delta,
            };
            let report = evaluate(&gt, &est, &opts).unwrap();
            assert_eq!(report.matched_pairs, pairs.len(), "{name}");
            let a = alignment.as_str();
            assert_eq!(report.ate, by_name[&format!("ape_trans_{a}")], "{name} {a}");
            assert_eq!(
                report.ape_rot_deg,
                by_name[&format!("ape_rot_{a}")],
                "{name} {a}"
            );
            assert_eq!(report.rotation_rmse_deg, report.ape_rot_deg.rmse);
            assert_eq!(
                report.rpe_trans,
                by_name[&format!("rpe_trans_{a}")],
                "{name} {a}"
            );
            if let Some(rot) = by_name.get(&format!("rpe_rot_{a}")) {
                assert_eq!(&report.rpe_rot_deg, rot, "{name} {a}");
            }
        }
    }
    println!(
        "evo {}: {runs_checked} runs, max |densa - evo| per metric.stat:",
        doc["evo_version"].as_str().unwrap()
    );
    for (k, v) in &max_diff {
        println!("  {k:<24} {v:.3e}");
    }
    assert!(
        failures.is_empty(),
        "{} mismatches:\n{}",
        failures.len(),
        failures.join("\n")
    );
    assert!(runs_checked >= 50);
}

fn sim3_close(a: &Sim3, b: &Sim3, tol: f64) -> bool {
    let rot = (a.rotation.inverse() * b.rotation).angle();
    rot < tol && (a.translation - b.translation).length() < tol && (a.scale - b.scale).abs() < tol
}

fn random_points(rng: &mut rand_chacha::ChaCha8Rng, n: usize, extent: DVec3) -> Vec<DVec3> {
    (0..n)
        .map(|_| {
            DVec3::new(
                rng.random_range(-1.0..1.0) * extent.x,
                rng.random_range(-1.0..1.0) * extent.y,
                rng.random_range(-1.0..1.0) * extent.z,
            )
        })
        .collect()
}

#[test]
fn umeyama_recovers_known_sim3_from_noiseless_points() {
    let mut rng = common::rng(7);
    let axis = common::random_unit(&mut rng);
    let configs: Vec<(&str, So3, f64, DVec3, usize)> = vec![
        ("generic", So3::exp(axis * 0.7), 1.7, DVec3::ONE, 40),
        (
            "near 180 deg",
            So3::exp(axis * (std::f64::consts::PI - 1e-7)),
            0.3,
            DVec3::ONE,
            25,
        ),
        (
            "exactly 180 deg",
            So3::exp(DVec3::new(0.0, std::f64::consts::PI, 0.0)),
            2.0,
            DVec3::ONE,
            10,
        ),
        // Planar points: the third singular value is zero and the sign of its singular vectors
        // is arbitrary, so det(U)·det(V) may be −1; the fix must still give the true rotation.
        (
            "planar",
            So3::exp(axis * 2.5),
            0.8,
            DVec3::new(3.0, 1.0, 0.0),
            20,
        ),
        (
            "minimal 3 points",
            So3::exp(DVec3::new(0.1, -0.2, 0.3)),
            4.0,
            DVec3::ONE,
            3,
        ),
        (
            "tiny rotation",
            So3::exp(DVec3::new(1e-9, 0.0, 0.0)),
            1e-3,
            DVec3::ONE,
            12,
        ),
    ];
    for (name, rotation, scale, extent, n) in configs {
        let truth = Sim3::new(rotation, DVec3::new(1.5, -20.0, 0.25), scale);
        let src = random_points(&mut rng, n, extent);
        let dst: Vec<DVec3> = src.iter().map(|p| truth.act(*p)).collect();
        let got = umeyama(&src, &dst, true).unwrap();
        assert!(
            sim3_close(&got, &truth, EXACT_TOL),
            "{name}: {got:?} vs {truth:?}"
        );
        // Without scale on scale-free data: the rigid part is recovered exactly too.
        let rigid = Sim3::new(rotation, truth.translation, 1.0);
        let dst: Vec<DVec3> = src.iter().map(|p| rigid.act(*p)).collect();
        let got = umeyama(&src, &dst, false).unwrap();
        assert!(sim3_close(&got, &rigid, EXACT_TOL), "{name} (se3): {got:?}");
    }
}

#[test]
fn umeyama_never_returns_a_reflection() {
    // Nearly planar points mirrored through their plane: the least-squares orthogonal map is
    // the mirror; the best rotation is the identity, with scale tr(D S)/σx² = (a+b−c)/(a+b+c).
    // Points come in pairs (x, y, ±z), so the covariance has no xz / yz terms and the mirror
    // through z = 0 is exactly the best orthogonal map.
    let mut rng = common::rng(11);
    let src: Vec<DVec3> = random_points(&mut rng, 15, DVec3::new(2.0, 1.0, 0.05))
        .into_iter()
        .flat_map(|p| [p, DVec3::new(p.x, p.y, -p.z)])
        .collect();
    let mirror = DMat3::from_diagonal(DVec3::new(1.0, 1.0, -1.0));
    let r0 = So3::exp(DVec3::new(0.3, 1.2, -2.0));
    let dst: Vec<DVec3> = src.iter().map(|p| r0.act(mirror * *p)).collect();
    let got = umeyama(&src, &dst, false).unwrap();
    let rot_err = (got.rotation.inverse() * r0).angle();
    assert!(rot_err < 1e-6, "rotation off by {rot_err} rad");
    assert!(got.rotation.matrix().determinant() > 0.0);
    // The mirrored residual must be no worse than applying r0 alone.
    let res = |t: &Sim3| {
        src.iter()
            .zip(&dst)
            .map(|(s, d)| (t.act(*s) - *d).length_squared())
            .sum::<f64>()
    };
    let r0_only = Sim3::new(r0, got.translation, 1.0);
    assert!(res(&got) <= res(&r0_only) + 1e-12);
}

fn gt_trajectory(n: usize, period_secs: f64) -> Trajectory {
    let mut t = Trajectory::new();
    for k in 0..n {
        let a = k as f64 * 0.05;
        let pose = Se3::new(
            So3::exp(DVec3::new(0.1 * a.sin(), a, 0.02 * a)),
            DVec3::new(a.cos() * 2.0, a.sin(), 0.1 * a),
        );
        t.push(1_305_031_232.0 + k as f64 * period_secs, pose);
    }
    t
}

#[test]
fn association_with_jitter_and_dropped_frames() {
    let gt = gt_trajectory(90, 1.0 / 30.0);
    let mut rng = common::rng(3);
    let mut est = Trajectory::new();
    let mut expected = Vec::new();
    for (k, (stamp, pose)) in gt.iter().enumerate() {
        if k % 7 == 3 || k % 11 == 5 {
            continue; // dropped frame
        }
        let jitter = rng.random_range(-0.009..0.009);
        expected.push((k, est.len()));
        est.push(stamp + jitter, *pose);
    }
    let pairs = associate(&gt, &est, 0.01, 0.0);
    assert_eq!(pairs, expected);
    // A narrower window than the jitter loses some pairs but keeps the rest correct.
    let narrow = associate(&gt, &est, 0.004, 0.0);
    assert!(narrow.len() < expected.len() && !narrow.is_empty());
    assert!(narrow.iter().all(|p| expected.contains(p)));
    // The estimate shifted by 5 s matches again with the offset.
    let mut shifted = est.clone();
    shifted.stamps_secs.iter_mut().for_each(|s| *s += 5.0);
    assert!(associate(&gt, &shifted, 0.01, 0.0).is_empty());
    assert_eq!(associate(&gt, &shifted, 0.01, -5.0), expected);
    // Evaluation over the matched subset: identical poses, zero error.
    let report = evaluate(&gt, &est, &EvalOptions::default()).unwrap();
    assert_eq!(report.matched_pairs, expected.len());
    assert!(report.ate.max < EXACT_TOL);
}

#[test]
fn identical_trajectories_give_zero_error() {
    let gt = gt_trajectory(40, 0.1);
    for alignment in [Alignment::None, Alignment::Se3, Alignment::Sim3] {
        let opts = EvalOptions {
            alignment,
            rpe_delta_frames: 3,
            ..EvalOptions::default()
        };
        let r = evaluate(&gt, &gt, &opts).unwrap();
        assert_eq!(r.matched_pairs, 40);
        for s in [&r.ate, &r.ape_rot_deg, &r.rpe_trans, &r.rpe_rot_deg] {
            assert!(
                s.max < EXACT_TOL && s.rmse < EXACT_TOL,
                "{alignment}: {s:?}"
            );
        }
        assert_eq!(r.rpe_trans.count, 13); // pairs (0,3), (3,6), ..., (36,39)
        assert!((r.ref_from_est[7] - 1.0).abs() < EXACT_TOL);
    }
}

#[test]
fn known_error_is_measured() {
    // Estimate = GT with every position moved by 0.1 m along x and every orientation rotated
    // by 2° about the world z axis: unaligned ATE is 0.1 m everywhere, APE rotation 2°, RPE
    // rotation 0 (a world-frame rotation cancels in relative rotations).
    let gt = gt_trajectory(30, 0.1);
    let bump = So3::exp(DVec3::new(0.0, 0.0, 2f64.to_radians()));
    let est = Trajectory {
        stamps_secs: gt.stamps_secs.clone(),
        world_from_cam: gt
            .world_from_cam
            .iter()
            .map(|p| Se3::new(bump * p.rotation, p.translation + DVec3::X * 0.1))
            .collect(),
    };
    let opts = EvalOptions {
        alignment: Alignment::None,
        ..EvalOptions::default()
    };
    let r = evaluate(&gt, &est, &opts).unwrap();
    assert!((r.ate.mean - 0.1).abs() < EXACT_TOL && r.ate.std < EXACT_TOL);
    assert!((r.rotation_rmse_deg - 2.0).abs() < EXACT_TOL);
    assert!(r.rpe_rot_deg.max < EXACT_TOL);
    assert!(
        r.rpe_trans.max > 1e-4,
        "the rotated frames see the same displacement differently"
    );
    let table = r.to_table();
    assert!(
        table.contains("ATE [m]") && table.contains("RPE rot [deg] d=1"),
        "{table}"
    );
    let json = serde_json::to_value(&r).unwrap();
    assert_eq!(json["alignment"], "none");
    assert!(json["rotation_rmse_deg"].as_f64().unwrap() > 1.99);
    assert_eq!(json["ref_from_est"].as_array().unwrap().len(), 8);
}

#[test]
fn errors_are_reported() {
    let gt = gt_trajectory(20, 0.1);
    let mut late = gt.clone();
    late.stamps_secs.iter_mut().for_each(|s| *s += 100.0);
    let err = evaluate(&gt, &late, &EvalOptions::default()).unwrap_err();
    assert!(matches!(err, EvalError::NoMatches { .. }), "{err}");
    assert!(err.to_string().contains("max_diff 0.01"), "{err}");

    let bad = EvalOptions {
        rpe_delta_frames: 0,
        ..EvalOptions::default()
    };
    assert!(matches!(
        evaluate(&gt, &gt, &bad),
        Err(EvalError::InvalidOptions {
            field: "rpe_delta_frames",
            ..
        })
    ));
    let bad = EvalOptions {
        max_diff_secs: f64::NAN,
        ..EvalOptions::default()
    };
    assert!(matches!(
        evaluate(&gt, &gt, &bad),
        Err(EvalError::InvalidOptions { .. })
    ));

    // Two matched poses cannot be aligned; collinear positions are degenerate.
    let two = Trajectory {
        stamps_secs: gt.stamps_secs[..2].to_vec(),
        world_from_cam: gt.world_from_cam[..2].to_vec(),
    };
    assert!(matches!(
        evaluate(&gt, &two, &EvalOptions::default()),
        Err(EvalError::TooFewPoses { .. })
    ));
    let line = Trajectory {
        stamps_secs: gt.stamps_secs.clone(),
        world_from_cam: (0..20)
            .map(|k| Se3::from_translation(DVec3::X * k as f64))
            .collect(),
    };
    let err = evaluate(&line, &line, &EvalOptions::default()).unwrap_err();
    assert!(
        matches!(err, EvalError::DegenerateAlignment { .. }),
        "{err}"
    );
    // Without alignment the same trajectories evaluate fine.
    let opts = EvalOptions {
        alignment: Alignment::None,
        ..EvalOptions::default()
    };
    assert!(evaluate(&line, &line, &opts).is_ok());
}

/// The orientation-aligned rotation error removes any constant rotation offset between the
/// frames and measures only the per-pose disagreement.
#[test]
fn orientation_aligned_rotation_error_ignores_a_constant_offset() {
    use densa::eval::metrics::orientation_aligned_rotation_errors_deg;
    use densa::geometry::{Se3, So3};
    use glam::DVec3;
    let offset = So3::exp(DVec3::new(0.3, -2.0, 1.1));
    let reference: Vec<Se3> = (0..20)
        .map(|k| {
            Se3::new(
                So3::exp(DVec3::new(0.05 * k as f64, 0.02, -0.01 * k as f64)),
                DVec3::ZERO,
            )
        })
        .collect();
    let same: Vec<Se3> = reference
        .iter()
        .map(|p| Se3::new(offset.inverse() * p.rotation, p.translation))
        .collect();
    let errs = orientation_aligned_rotation_errors_deg(&reference, &same);
    assert!(errs.iter().all(|e| *e < 1e-6), "{errs:?}");
    // A 1 degree wobble on every other pose is measured (about 0.5 deg from the mean).
    let wobbly: Vec<Se3> = same
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let w = if k % 2 == 0 { 1f64.to_radians() } else { 0.0 };
            Se3::new(
                p.rotation * So3::exp(DVec3::new(0.0, 0.0, w)),
                p.translation,
            )
        })
        .collect();
    let errs = orientation_aligned_rotation_errors_deg(&reference, &wobbly);
    let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
    assert!((rms - 0.5).abs() < 0.05, "rms {rms}");
}
