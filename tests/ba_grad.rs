//! Implicit gradients of a loss on the BA solution with respect to targets and weights,
//! against central differences of re-solved problems (f64, CPU).

use densa::ba::grad::{LossGradient, implicit_gradient};
use densa::ba::{BaConfig, BaError, BaStatus, DbaProblem, solve};
use densa::geometry::Se3;
use densa::sim::ba_problem::{self, SyntheticOptions};

/// Step of the finite differences on targets (px) and weights.
const FD_EPS: f64 = 1e-4;
/// Relative tolerance of the gradient check.
const GRAD_TOL: f64 = 1e-4;

fn tight() -> BaConfig {
    BaConfig {
        iterations: 100,
        pose_step_tolerance: 1e-13,
        disp_step_tolerance: 1e-13,
        ..BaConfig::default()
    }
}

/// A tiny problem with noisy targets and uneven weights, solved to convergence.
fn solved_problem(stereo: bool) -> DbaProblem {
    let mut s = ba_problem::build(&SyntheticOptions {
        frames: 3,
        width: 8,
        height: 6,
        edge_radius: 2,
        stereo,
        rgbd_alpha: (!stereo).then_some(0.05),
        ..SyntheticOptions::default()
    })
    .unwrap();
    let p = &mut s.problem;
    for k in 0..p.targets.len() {
        let u = ((k * 37) % 23) as f64 / 23.0 - 0.5;
        p.targets[k] += 0.2 * u;
        if p.weights[k] > 0.0 {
            p.weights[k] = 0.6 + u * u * 2.0;
        }
    }
    let report = solve(p, &tight()).unwrap();
    assert_eq!(report.status, BaStatus::Converged, "{report:?}");
    assert!(report.final_cost > 1e-3, "residuals must not vanish");
    s.problem
}

/// `L = Σ a_k · Log(G_k G*_k⁻¹) + Σ b_p d_p` with fixed coefficients.
struct Loss {
    reference: Vec<Se3>,
    a: Vec<[f64; 6]>,
    b: Vec<f64>,
}

impl Loss {
    fn new(p: &DbaProblem) -> Self {
        Self {
            reference: p.cam_from_world.clone(),
            a: (0..p.num_frames())
                .map(|k| std::array::from_fn(|c| ((k * 6 + c) % 5) as f64 - 2.0))
                .collect(),
            b: (0..p.disps.len())
                .map(|k| ((k * 13) % 7) as f64 / 7.0 - 0.4)
                .collect(),
        }
    }

    fn value(&self, p: &DbaProblem) -> f64 {
        let mut l = 0.0;
        for ((g, r), a) in p.cam_from_world.iter().zip(&self.reference).zip(&self.a) {
            let xi = (*g * r.inverse()).log();
            l += (0..6).map(|c| a[c] * xi[c]).sum::<f64>();
        }
        l + p.disps.iter().zip(&self.b).map(|(d, b)| d * b).sum::<f64>()
    }

    fn gradient(&self) -> LossGradient {
        LossGradient {
            poses: self.a.clone(),
            disps: self.b.clone(),
        }
    }
}

fn fd(base: &DbaProblem, loss: &Loss, field: &str, index: usize) -> f64 {
    let eval = |sign: f64| {
        let mut p = base.clone();
        match field {
            "targets" => p.targets[index] += sign * FD_EPS,
            _ => p.weights[index] += sign * FD_EPS,
        }
        let report = solve(&mut p, &tight()).unwrap();
        assert_eq!(report.status, BaStatus::Converged);
        loss.value(&p)
    };
    (eval(1.0) - eval(-1.0)) / (2.0 * FD_EPS)
}

fn check(stereo: bool) {
    let base = solved_problem(stereo);
    let loss = Loss::new(&base);
    let g = implicit_gradient(&base, &BaConfig::default(), &loss.gradient()).unwrap();
    let scale = g
        .targets
        .iter()
        .chain(&g.weights)
        .fold(0.0_f64, |m, v| m.max(v.abs()));
    assert!(scale > 1e-2, "gradient is trivially small: {scale}");
    let hw = base.pixels();
    let mut checked = 0;
    for e in [0, base.edges.len() / 2, base.edges.len() - 1] {
        for p in [0, 19, hw - 1] {
            for comp in 0..2 {
                let k = (e * hw + p) * 2 + comp;
                if base.weights[k] == 0.0 {
                    continue;
                }
                for (field, analytic) in [("targets", g.targets[k]), ("weights", g.weights[k])] {
                    let numeric = fd(&base, &loss, field, k);
                    assert!(
                        (analytic - numeric).abs() <= GRAD_TOL * scale,
                        "stereo={stereo} d L / d {field}[{k}]: implicit {analytic} vs fd {numeric} (scale {scale})"
                    );
                    checked += 1;
                }
            }
        }
    }
    assert!(checked >= 16, "only {checked} checked");
}

#[test]
fn implicit_gradient_matches_finite_differences_rgbd() {
    check(false);
}

#[test]
fn implicit_gradient_matches_finite_differences_stereo() {
    check(true);
}

#[test]
fn implicit_gradient_rejects_huber_and_bad_shapes() {
    let base = solved_problem(false);
    let loss = Loss::new(&base);
    let huber = BaConfig {
        huber_px: Some(1.0),
        ..BaConfig::default()
    };
    assert!(matches!(
        implicit_gradient(&base, &huber, &loss.gradient()),
        Err(BaError::Unsupported(_))
    ));
    let short = LossGradient {
        poses: loss.a[..1].to_vec(),
        disps: loss.b.clone(),
    };
    assert!(matches!(
        implicit_gradient(&base, &BaConfig::default(), &short),
        Err(BaError::Shape { .. })
    ));
}
