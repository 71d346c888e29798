//! The wgpu dense-BA backend against the CPU backend (f32 kernels vs f64). Skips without an
//! adapter unless `DENSA_REQUIRE_GPU=1`; on lavapipe:
//! `VK_DRIVER_FILES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json DENSA_REQUIRE_GPU=1 cargo test --test ba_gpu`.

use densa::ba::gpu::{Reduction, WgpuBackend};
use densa::ba::{BaBackend, BaConfig, BaStatus, CpuBackend, DbaProblem, Edge};
use densa::gpu::test_support::context_or_skip;
use densa::sim::ba_problem::{self, SyntheticBa, SyntheticOptions};

/// One GPU step vs one CPU step: pose difference (m or rad, per tangent component).
const STEP_POSE_TOL: f64 = 5e-5;
/// One GPU step vs one CPU step: relative inverse-depth difference.
const STEP_DISP_TOL: f64 = 3e-4;
/// Required accuracy after 10 GPU iterations (as for the CPU backend).
const POSE_TOL_M: f64 = 1e-3;
/// Required rotation accuracy, degrees.
const ROT_TOL_DEG: f64 = 0.05;
/// Required relative depth accuracy.
const DEPTH_TOL: f64 = 5e-3;

fn perturbed(options: SyntheticOptions, seed: u64) -> SyntheticBa {
    let mut s = ba_problem::build(&options).unwrap();
    ba_problem::perturb(&mut s.problem, 0.05, 3f64.to_radians(), 0.2, seed);
    s
}

fn pose_and_disp_diff(a: &DbaProblem, b: &DbaProblem) -> (f64, f64) {
    let mut dp = 0.0_f64;
    for (ga, gb) in a.cam_from_world.iter().zip(&b.cam_from_world) {
        let xi = (*ga * gb.inverse()).log();
        dp = xi.iter().fold(dp, |m, v| m.max(v.abs()));
    }
    let dd = a.disps.iter().zip(&b.disps).fold(0.0_f64, |m, (x, y)| {
        m.max((x - y).abs() / y.abs().max(1e-3))
    });
    (dp, dd)
}

fn max_errors(s: &SyntheticBa) -> (f64, f64, f64) {
    let p = &s.problem;
    let (mut t, mut r, mut d) = (0.0_f64, 0.0_f64, 0.0_f64);
    for (e, g) in p.cam_from_world.iter().zip(&s.true_cam_from_world) {
        t = t.max((e.inverse().translation - g.inverse().translation).length());
        r = r.max((e.rotation * g.rotation.inverse()).angle().to_degrees());
    }
    for (k, (x, y)) in p.disps.iter().zip(&s.true_disps).enumerate() {
        if p.pixel_valid(k) {
            d = d.max((x - y).abs() / y);
        }
    }
    (t, r, d)
}

#[test]
fn gpu_steps_match_cpu_steps() {
    let Some(ctx) = context_or_skip("gpu_steps_match_cpu_steps") else {
        return;
    };
    // Both workgroup reductions; the subgroup one wherever the adapter has SUBGROUP
    // (lavapipe does, with subgroups of 8).
    let mut reductions = vec![Reduction::Tree];
    if ctx.has_features(wgpu::Features::SUBGROUP) {
        reductions.push(Reduction::Subgroup);
    } else {
        assert!(
            Reduction::Subgroup.resolve(&ctx).is_err(),
            "an explicit subgroup reduction must be refused without SUBGROUP"
        );
        println!("adapter has no SUBGROUP: the subgroup reduction is not exercised");
    }
    let cases = [
        (
            "stereo",
            SyntheticOptions {
                stereo: true,
                ..SyntheticOptions::default()
            },
        ),
        (
            "rgbd",
            SyntheticOptions {
                rgbd_alpha: Some(0.05),
                ..SyntheticOptions::default()
            },
        ),
        // 7x5 grid: pixel counts that are not multiples of the workgroup size.
        (
            "mono 7x5",
            SyntheticOptions {
                width: 7,
                height: 5,
                ..SyntheticOptions::default()
            },
        ),
    ];
    for (reduction, (label, options)) in reductions
        .iter()
        .flat_map(|r| cases.iter().map(move |c| (*r, c.clone())))
    {
        let gpu = WgpuBackend::with_reduction(&ctx, reduction);
        let label = format!("{label} ({})", reduction.as_str());
        let label = label.as_str();
        for config in [
            BaConfig {
                iterations: 1,
                ..BaConfig::default()
            },
            BaConfig {
                iterations: 1,
                huber_px: Some(0.5),
                ..BaConfig::default()
            },
        ] {
            let s = perturbed(options.clone(), 3);
            let mut c = s.problem.clone();
            let mut g = s.problem.clone();
            let rc = CpuBackend.solve(&mut c, &config).unwrap();
            let rg = gpu.solve(&mut g, &config).unwrap();
            let (dp, dd) = pose_and_disp_diff(&g, &c);
            let (sp, sd) = pose_and_disp_diff(&c, &s.problem);
            println!(
                "{label} huber {:?}: gpu-cpu pose {dp:.2e} disp {dd:.2e} (step {sp:.2e} / {sd:.2e})",
                config.huber_px
            );
            assert_eq!(rg.status, rc.status, "{label}");
            assert!(
                sp > 1e-2 && sd > 1e-2,
                "{label}: the step is trivially small"
            );
            assert!(dp < STEP_POSE_TOL, "{label}: pose differs by {dp}");
            assert!(dd < STEP_DISP_TOL, "{label}: disp differs by {dd}");
            assert_eq!(
                rg.initial_cost, rc.initial_cost,
                "{label}: costs are both f64 host costs"
            );
        }
    }
}

#[test]
fn gpu_converges_on_sim_scenes() {
    let Some(ctx) = context_or_skip("gpu_converges_on_sim_scenes") else {
        return;
    };
    let gpu = WgpuBackend::new(&ctx);
    let config = BaConfig {
        iterations: 10,
        ..BaConfig::default()
    };
    for (label, options) in [
        (
            "stereo",
            SyntheticOptions {
                stereo: true,
                ..SyntheticOptions::default()
            },
        ),
        (
            "rgbd",
            SyntheticOptions {
                rgbd_alpha: Some(0.05),
                ..SyntheticOptions::default()
            },
        ),
    ] {
        let mut s = perturbed(options, 5);
        let report = gpu.solve(&mut s.problem, &config).unwrap();
        let (t, r, d) = max_errors(&s);
        println!(
            "gpu {label}: {:?} {} its, cost {:.3e} -> {:.3e}; {t:.2e} m {r:.2e} deg depth {d:.2e}",
            report.status, report.iterations, report.initial_cost, report.final_cost
        );
        assert!(report.status.is_ok());
        assert!(
            t < POSE_TOL_M && r < ROT_TOL_DEG && d < DEPTH_TOL,
            "{label}: {t} m {r} deg {d}"
        );
    }
}

#[test]
fn gpu_motion_only_depth_only_and_failure() {
    let Some(ctx) = context_or_skip("gpu_motion_only_depth_only_and_failure") else {
        return;
    };
    let gpu = WgpuBackend::new(&ctx);
    let config = BaConfig {
        iterations: 10,
        ..BaConfig::default()
    };
    // Motion only: depths fixed at the truth.
    let mut s = ba_problem::build(&SyntheticOptions::default()).unwrap();
    let n = s.problem.num_frames();
    s.problem.fix_first(n - 1);
    s.problem.fix_depths = true;
    ba_problem::perturb(&mut s.problem, 0.05, 3f64.to_radians(), 0.2, 3);
    let r = gpu.solve(&mut s.problem, &config).unwrap();
    let (t, rot, _) = max_errors(&s);
    assert!(
        r.status.is_ok() && t < POSE_TOL_M && rot < ROT_TOL_DEG,
        "{r:?} {t} {rot}"
    );
    assert_eq!(s.problem.disps, s.true_disps);
    // Depth only.
    let mut s = ba_problem::build(&SyntheticOptions::default()).unwrap();
    s.problem.fix_first(n);
    ba_problem::perturb(&mut s.problem, 0.05, 3f64.to_radians(), 0.2, 4);
    let r = gpu.solve(&mut s.problem, &config).unwrap();
    let (t, _, d) = max_errors(&s);
    assert!(r.status.is_ok() && t == 0.0 && d < DEPTH_TOL, "{r:?} {d}");
    // An unconstrained free pose without damping: the failure is reported, nothing moves.
    let mut s = ba_problem::build(&SyntheticOptions::default()).unwrap();
    let keep: Vec<usize> = (0..s.problem.edges.len())
        .filter(|&e| s.problem.edges[e].source != 4 && s.problem.edges[e].target != 4)
        .collect();
    let hw = s.problem.pixels();
    let p = &mut s.problem;
    p.targets = keep
        .iter()
        .flat_map(|&e| p.targets[e * hw * 2..(e + 1) * hw * 2].to_vec())
        .collect();
    p.weights = keep
        .iter()
        .flat_map(|&e| p.weights[e * hw * 2..(e + 1) * hw * 2].to_vec())
        .collect();
    p.edges = keep.iter().map(|&e| p.edges[e]).collect::<Vec<Edge>>();
    let before = p.clone();
    let undamped = BaConfig {
        lm: 0.0,
        ep: 0.0,
        ..config
    };
    let r = gpu.solve(p, &undamped).unwrap();
    assert!(
        matches!(r.status, BaStatus::CholeskyFailed { iteration: 0, .. }),
        "{r:?}"
    );
    assert_eq!(p.cam_from_world, before.cam_from_world);
    assert_eq!(p.disps, before.disps);
}
