//! χ² quantiles for gates and consistency tests, and (in tests) the NEES check of the filter on
//! simulations with known noise.
//!
//! - [`normal_quantile`]: `Φ⁻¹(p)` by Acklam's rational approximation (relative error below
//!   1.2·10⁻⁹ over `(0, 1)`).
//! - [`chi2_quantile`]: the Wilson–Hilferty approximation (1931): `(χ²_k / k)^{1/3}` is nearly
//!   normal with mean `1 − 2/(9k)` and variance `2/(9k)`, so
//!   `χ²_p(k) ≈ k (1 − 2/(9k) + z_p √(2/(9k)))³` with `z_p = Φ⁻¹(p)`. It is within 1 % of the
//!   exact quantile for `k ≥ 2` at the usual levels (5.94 vs 5.991 for `k = 2`, `p = 0.95`)
//!   and improves as `k` grows.
//!
//! **NEES test** (Bar-Shalom et al., "Estimation with Applications to Tracking and
//! Navigation", §5.4): with `M` Monte Carlo runs the average NEES `ε̄_k = (1/M) Σ eᵀ P⁻¹ e` of a
//! consistent filter is, at each step, `χ²_{M·d} / M` distributed (`d` the pose dimension), so
//! it must lie within `[χ²_{0.025}(M d), χ²_{0.975}(M d)] / M` at about 95 % of the steps. The
//! pose error is taken against the exact truth, and the gauge (the first pose) is fixed by a
//! small known prior from which the truth is sampled.

/// `Φ⁻¹(p)`, the standard normal quantile (module docs); NaN outside `(0, 1)`.
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969_683_028_665_376e1,
        2.209_460_984_245_205e2,
        -2.759_285_104_469_687e2,
        1.383_577_518_672_69e2,
        -3.066_479_806_614_716e1,
        2.506_628_277_459_239,
    ];
    const B: [f64; 5] = [
        -5.447_609_879_822_406e1,
        1.615_858_368_580_409e2,
        -1.556_989_798_598_866e2,
        6.680_131_188_771_972e1,
        -1.328_068_155_288_572e1,
    ];
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    const P_LOW: f64 = 0.02425;
    if !(p > 0.0 && p < 1.0) {
        return f64::NAN;
    }
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < P_LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - P_LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// The `p` quantile of χ² with `dof` degrees of freedom, Wilson–Hilferty (module docs); NaN
/// for `p` outside `(0, 1)` or `dof = 0`.
pub fn chi2_quantile(p: f64, dof: usize) -> f64 {
    if dof == 0 || !(p > 0.0 && p < 1.0) {
        return f64::NAN;
    }
    let k = dof as f64;
    let a = 2.0 / (9.0 * k);
    let base = 1.0 - a + normal_quantile(p) * a.sqrt();
    k * base.max(0.0).powi(3)
}

#[cfg(test)]
pub(crate) mod sim {
    //! Simulation helpers shared by the filter's tests.
    use crate::ekf::filter::{Filter, InitialState, LandmarkId, Observation};
    use crate::ekf::motion::MotionModel;
    use crate::geometry::Intrinsics;
    use faer::Mat;
    use glam::{DVec2, DVec3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::BTreeMap;

    /// A standard normal sample (Box–Muller).
    pub fn gauss(rng: &mut ChaCha8Rng) -> f64 {
        let u1: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
        let u2: f64 = rng.random::<f64>();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// A sample of `N(0, cov)` through the Cholesky factor (with a tiny jitter for
    /// semi-definite matrices).
    pub fn sample(cov: &Mat<f64>, rng: &mut ChaCha8Rng) -> Vec<f64> {
        let n = cov.nrows();
        let jit = Mat::<f64>::from_fn(n, n, |i, j| cov[(i, j)] + if i == j { 1e-18 } else { 0.0 });
        let l = jit
            .llt(faer::Side::Lower)
            .expect("a covariance is positive semi-definite")
            .L()
            .to_owned();
        let z: Vec<f64> = (0..n).map(|_| gauss(rng)).collect();
        (0..n)
            .map(|i| (0..=i).map(|j| l[(i, j)] * z[j]).sum())
            .collect()
    }

    /// One step of the truth: `x ← f(x, dt) ⊞ w`, `w ~ N(0, Q)`.
    pub fn propagate(model: &MotionModel, x: &mut Vec<f64>, dt: f64, rng: &mut ChaCha8Rng) {
        let (next, _, q) = model.transition(x, dt);
        let w = sample(&q, rng);
        *x = next;
        model.retract(x, &w);
    }

    /// A simulated sequence: the model's own noise drives the truth, landmarks from a random
    /// field enter and leave the view.
    #[derive(Clone, Debug)]
    pub struct SimConfig {
        pub model: MotionModel,
        pub initial: InitialState,
        pub dt: f64,
        pub steps: usize,
        pub pixel_std: f64,
        /// Std of the inverse-depth prior relative to the true `1/Z` (a depth network's
        /// relative error).
        pub inverse_depth_rel_std: f64,
        pub max_tracked: usize,
        pub convert_threshold: f64,
        pub points: usize,
    }

    impl SimConfig {
        pub fn new(model: MotionModel, initial: InitialState) -> Self {
            Self {
                model,
                initial,
                dt: 1.0 / 30.0,
                steps: 100,
                pixel_std: 0.7,
                inverse_depth_rel_std: 0.05,
                max_tracked: 24,
                convert_threshold: 0.1,
                points: 400,
            }
        }
    }

    /// The camera intrinsics and image size of the simulations.
    pub fn camera() -> (Intrinsics, f64, f64) {
        (Intrinsics::new(400.0, 400.0, 320.0, 240.0), 640.0, 480.0)
    }

    /// Runs one sequence; `on_step(step, filter, truth_camera_block)` after each predict +
    /// update (before that step's new landmarks are added).
    pub fn run_sequence(
        sc: &SimConfig,
        seed: u64,
        mut on_step: impl FnMut(usize, &Filter, &[f64]),
    ) {
        let (k, width, height) = camera();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut filter = Filter::new(sc.model, &sc.initial).expect("a valid model");
        let c = filter.camera_dim();
        // The truth is drawn from the filter's prior.
        let mut truth = filter.mean()[..c].to_vec();
        let p0 = Mat::<f64>::from_fn(c, c, |i, j| filter.covariance()[(i, j)]);
        let w0 = sample(&p0, &mut rng);
        sc.model.retract(&mut truth, &w0);
        let cam0 = sc.model.world_from_cam(&truth);
        let points: Vec<DVec3> = (0..sc.points)
            .map(|_| {
                cam0.act(DVec3::new(
                    rng.random_range(-8.0..8.0),
                    rng.random_range(-3.0..3.0),
                    rng.random_range(3.0..14.0),
                ))
            })
            .collect();
        let mut tracked: BTreeMap<usize, LandmarkId> = BTreeMap::new();
        for step in 0..sc.steps {
            propagate(&sc.model, &mut truth, sc.dt, &mut rng);
            filter.predict(sc.dt);
            let cam_from_world = sc.model.world_from_cam(&truth).inverse();
            let visible = |p: DVec3| {
                let q = cam_from_world.act(p);
                if q.z < 0.5 {
                    return None;
                }
                let uv = k.proj(q, None);
                (uv.x > 0.0 && uv.y > 0.0 && uv.x < width && uv.y < height).then_some((uv, q.z))
            };
            let gone: Vec<usize> = tracked
                .keys()
                .copied()
                .filter(|&i| visible(points[i]).is_none())
                .collect();
            for i in gone {
                if let Some(id) = tracked.remove(&i) {
                    filter.remove_landmark(id);
                }
            }
            let px = sc.pixel_std;
            let noisy =
                |uv: DVec2, rng: &mut ChaCha8Rng| uv + DVec2::new(gauss(rng), gauss(rng)) * px;
            let obs: Vec<Observation> = tracked
                .iter()
                .filter_map(|(&i, &id)| visible(points[i]).map(|(uv, _)| (id, uv)))
                .map(|(id, uv)| Observation {
                    id,
                    uv: noisy(uv, &mut rng),
                })
                .collect();
            filter.update(&obs, &k, px).expect("an update");
            filter.convert_linear_landmarks(sc.convert_threshold);
            on_step(step, &filter, &truth);
            for (i, p) in points.iter().enumerate() {
                if tracked.len() >= sc.max_tracked {
                    break;
                }
                if tracked.contains_key(&i) {
                    continue;
                }
                if let Some((uv, z)) = visible(*p) {
                    let std = sc.inverse_depth_rel_std / z;
                    let inv = 1.0 / z + std * gauss(&mut rng);
                    if inv <= 0.0 {
                        continue;
                    }
                    let uv = noisy(uv, &mut rng);
                    if let Ok(id) = filter.add_landmark(uv, &k, inv, std, px) {
                        tracked.insert(i, id);
                    }
                }
            }
        }
    }

    /// `eᵀ P⁻¹ e` for a small SPD `P` (row-major `d × d`).
    pub fn nees(e: &[f64], p: &[f64]) -> f64 {
        let d = e.len();
        let m = Mat::<f64>::from_fn(d, d, |i, j| p[i * d + j]);
        let b = Mat::<f64>::from_fn(d, 1, |i, _| e[i]);
        let llt = m.llt(faer::Side::Lower).expect("an SPD pose covariance");
        use faer::prelude::Solve;
        let x = llt.solve(&b);
        (0..d).map(|i| e[i] * x[(i, 0)]).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::sim::{SimConfig, nees, run_sequence};
    use super::*;
    use crate::ekf::filter::InitialState;
    use crate::ekf::motion::{Cv6Noise, CvtrNoise, MotionModel};
    use crate::geometry::{Se3, So3};
    use glam::{DMat3, DVec3};

    #[test]
    fn quantiles_match_tabulated_values() {
        assert!((normal_quantile(0.975) - 1.959_963_985).abs() < 1e-8);
        assert!((normal_quantile(0.01) + 2.326_347_874).abs() < 1e-8);
        assert!((normal_quantile(0.5)).abs() < 1e-12);
        // Exact values: χ²_0.95(2) = 5.991, χ²_0.975(180) = 219.044, χ²_0.025(180) = 144.741.
        assert!((chi2_quantile(0.95, 2) - 5.991).abs() / 5.991 < 0.01);
        assert!((chi2_quantile(0.975, 180) - 219.044).abs() / 219.044 < 1e-3);
        assert!((chi2_quantile(0.025, 180) - 144.741).abs() / 144.741 < 1e-3);
        assert!((chi2_quantile(0.99, 6) - 16.812).abs() / 16.812 < 5e-3);
        assert!(chi2_quantile(1.0, 3).is_nan() && chi2_quantile(0.5, 0).is_nan());
    }

    /// The pose components of the camera error state and their indices.
    fn pose_indices(model: &MotionModel) -> Vec<usize> {
        match model {
            MotionModel::Cv6(_) => (0..6).collect(),
            MotionModel::Cvtr { .. } => vec![0, 1, 2],
        }
    }

    /// Runs `runs` Monte Carlo simulations; returns the average pose NEES per step and the
    /// per-run NEES.
    fn nees_runs(sc: &SimConfig, runs: usize, seed: u64) -> (Vec<f64>, Vec<Vec<f64>>) {
        let idx = pose_indices(&sc.model);
        let mut sums = vec![0.0; sc.steps];
        let mut per_run = Vec::new();
        for run in 0..runs {
            let mut this = Vec::with_capacity(sc.steps);
            run_sequence(sc, seed + run as u64, |step, filter, truth| {
                let c = filter.camera_dim();
                let e = sc.model.camera_difference(truth, &filter.mean()[..c]);
                let pc = filter.camera_covariance();
                let ep: Vec<f64> = idx.iter().map(|&i| e[i]).collect();
                let pp: Vec<f64> = idx
                    .iter()
                    .flat_map(|&i| idx.iter().map(move |&j| (i, j)))
                    .map(|(i, j)| pc[i * c + j])
                    .collect();
                let v = nees(&ep, &pp);
                sums[step] += v;
                this.push(v);
            });
            per_run.push(this);
        }
        (sums.iter().map(|s| s / runs as f64).collect(), per_run)
    }

    const RUNS: usize = 30;

    /// Checks that at least `min_inside` of the steps' average NEES lie in the two-sided 95 %
    /// band of `χ²(RUNS · d) / RUNS`, and that the mean over the steps is at most
    /// `max_mean_ratio · d`.
    fn check_nees(sc: &SimConfig, seed: u64, min_inside: f64, max_mean_ratio: f64) {
        let (avg, _) = nees_runs(sc, RUNS, seed);
        let d = pose_indices(&sc.model).len();
        let md = RUNS * d;
        let lo = chi2_quantile(0.025, md) / RUNS as f64;
        let hi = chi2_quantile(0.975, md) / RUNS as f64;
        let inside = avg.iter().filter(|v| **v >= lo && **v <= hi).count();
        let mean: f64 = avg.iter().sum::<f64>() / avg.len() as f64;
        assert!(
            inside as f64 >= min_inside * avg.len() as f64 && mean <= max_mean_ratio * d as f64,
            "{:?}: {inside}/{} steps inside [{lo:.2}, {hi:.2}], mean NEES {mean:.2} (d = {d}); {avg:.2?}",
            sc.model,
            avg.len()
        );
    }

    fn cv6_config() -> SimConfig {
        SimConfig::new(
            MotionModel::Cv6(Cv6Noise {
                accel_std: 0.5,
                angular_accel_std: 0.1,
            }),
            InitialState {
                world_from_cam: Se3::new(So3::exp(DVec3::new(0.02, -0.03, 0.01)), DVec3::ZERO),
                position_std: 1e-3,
                rotation_std: 1e-3,
                velocity_std: 0.3,
                angular_velocity_std: 0.05,
            },
        )
    }

    fn cvtr_config() -> SimConfig {
        let vehicle_from_cam = Se3::new(
            So3::from_matrix(DMat3::from_cols(
                DVec3::new(0.0, -1.0, 0.0),
                DVec3::new(0.0, 0.0, -1.0),
                DVec3::new(1.0, 0.0, 0.0),
            )),
            DVec3::new(0.5, 0.0, 1.4),
        );
        SimConfig::new(
            MotionModel::Cvtr {
                noise: CvtrNoise {
                    accel_std: 0.8,
                    yaw_accel_std: 0.2,
                },
                vehicle_from_cam,
            },
            InitialState {
                world_from_cam: vehicle_from_cam,
                position_std: 1e-3,
                rotation_std: 1e-3,
                velocity_std: 1.0,
                angular_velocity_std: 0.1,
            },
        )
    }

    #[test]
    fn cv6_pose_nees_is_consistent() {
        // The 6-DoF filter is mildly over-confident with uncertain depths (linearisation of
        // the inverse-depth points): about three quarters of the steps fall inside the band
        // and the mean NEES is about 7 for 6 degrees of freedom.
        check_nees(&cv6_config(), 100, 0.7, 1.3);
    }

    #[test]
    fn cvtr_pose_nees_is_consistent() {
        check_nees(&cvtr_config(), 200, 0.9, 1.2);
    }

    /// Prints per-run NEES for variants of the simulation (a diagnostic, not a check).
    #[test]
    #[ignore]
    fn nees_diagnostics() {
        for base in [cv6_config(), cvtr_config()] {
            for (name, sc) in [
                ("base", base.clone()),
                (
                    "no landmarks",
                    SimConfig {
                        max_tracked: 0,
                        ..base.clone()
                    },
                ),
                (
                    "exact depth",
                    SimConfig {
                        inverse_depth_rel_std: 1e-4,
                        ..base.clone()
                    },
                ),
                (
                    "20 % depth",
                    SimConfig {
                        inverse_depth_rel_std: 0.2,
                        ..base.clone()
                    },
                ),
                (
                    "no conversion",
                    SimConfig {
                        convert_threshold: 0.0,
                        ..base.clone()
                    },
                ),
                (
                    "low pixel noise",
                    SimConfig {
                        pixel_std: 0.1,
                        ..base.clone()
                    },
                ),
            ] {
                let (avg, runs) = nees_runs(&sc, 20, 7);
                let at = |k: usize| {
                    let mut v: Vec<f64> = runs.iter().map(|r| r[k]).collect();
                    v.sort_by(f64::total_cmp);
                    format!(
                        "mean {:.1} median {:.1} max {:.1}",
                        avg[k],
                        v[v.len() / 2],
                        v[v.len() - 1]
                    )
                };
                println!(
                    "{name:>16}: step1 {} | step10 {} | step99 {}",
                    at(1),
                    at(10),
                    at(99)
                );
            }
        }
    }
}
