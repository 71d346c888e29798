//! Scale recovery of depth priors: the review paper's method (§3.1, eqs. 1-4) and the robust
//! inverse-depth fit, side by side, on `sim` frames and (under `DENSA_DATA`) on TUM fr1/rpy,
//! with the simulated relative model (unknown scale and shift in inverse depth, a smooth
//! distortion, noise, holes) and the simulated metric reference (2 % scale error, 2 % noise).
//! Each test prints both methods' median relative errors.

mod common;

use densa::io::{Dataset, DepthMap, Frame};
use densa::prior::scale::{ScaleInput, median_relative_error};
use densa::prior::simulated::{MetricParams, RelativeParams, SimulatedMetric, SimulatedRelative};
use densa::prior::{
    BaDepths, DepthModel, DepthPrior, FitStatus, ModelSpec, PriorConfig, PriorSpec,
    ReferenceSource, ReviewReference, ScaleMethod, ScaleRecovery,
};
use densa::sim::{SimConfig, SimDataset, SimScene};

/// The largest median relative error of recovered metric depth that the tests accept.
const MAX_MEDIAN_REL_ERROR: f64 = 0.10;

fn sim_frames(n: usize) -> Vec<Frame> {
    let scene = SimScene::new(&SimConfig {
        width: 160,
        height: 120,
        frames: n,
        supersample: false,
        ..SimConfig::default()
    })
    .unwrap();
    let ds = SimDataset::new(scene, false);
    (0..n).map(|i| ds.frame(i).unwrap()).collect()
}

fn spec(seed: u64) -> PriorSpec {
    PriorSpec {
        depth_model: ModelSpec::Simulated { seed },
        metric_model: None,
    }
}

/// Median relative error over all pixels of all frames, and the records.
fn run_method(frames: &[Frame], config: PriorConfig) -> (f64, Vec<densa::prior::ScaleRecord>) {
    let mut prior = DepthPrior::from_spec(&spec(7), config).unwrap();
    let mut all = Vec::new();
    for f in frames {
        let est = prior.estimate(f, None).unwrap();
        let truth = f.depth_m.as_ref().unwrap();
        assert!(est.depth.data.iter().all(|v| v.is_finite()));
        for (z, t) in est.depth.data.iter().zip(&truth.data) {
            if DepthMap::is_valid_value(*z) && DepthMap::is_valid_value(*t) {
                all.push(((*z - *t) / *t).abs() as f64);
            }
        }
    }
    assert!(!all.is_empty());
    let mid = all.len() / 2;
    all.select_nth_unstable_by(mid, f64::total_cmp);
    (all[mid], prior.records().to_vec())
}

fn side_by_side(frames: &[Frame], what: &str) -> (f64, f64, f64) {
    let robust = run_method(
        frames,
        PriorConfig {
            method: ScaleMethod::Robust,
            ..PriorConfig::default()
        },
    );
    let review = run_method(
        frames,
        PriorConfig {
            method: ScaleMethod::Review,
            ..PriorConfig::default()
        },
    );
    let review_max = run_method(
        frames,
        PriorConfig {
            method: ScaleMethod::Review,
            review_reference: ReviewReference::Max,
            ..PriorConfig::default()
        },
    );
    println!(
        "{what}: median relative depth error over {} frames: robust {:.2} % | review (eq. 2 range) {:.2} % | review (crop max) {:.2} %",
        frames.len(),
        100.0 * robust.0,
        100.0 * review.0,
        100.0 * review_max.0
    );
    // Every call of the robust method had a fit (the first call is a metric reference).
    assert!(robust.1.iter().all(|r| r.status != FitStatus::NoFitYet));
    assert_eq!(robust.1[0].reference, ReferenceSource::Metric);
    (robust.0, review.0, review_max.0)
}

#[test]
fn sim_both_methods_side_by_side() {
    let frames = sim_frames(24);
    let (robust, review, review_max) = side_by_side(&frames, "sim 160x120");
    assert!(
        robust <= MAX_MEDIAN_REL_ERROR,
        "robust median relative error {robust}"
    );
    // The review method is linear in relative inverse depth (module docs of prior::scale):
    // it cannot be metric over a room whose depth range is comparable to its distance. It is
    // reported, and checked to be finite and worse than the robust fit, not held to 10 %.
    assert!(review.is_finite() && review > robust, "review {review}");
    assert!(review_max.is_finite() && review_max > robust);
}

#[test]
fn tum_both_methods_side_by_side() {
    let Some(root) = common::data_root("tum_both_methods_side_by_side") else {
        return;
    };
    let opts = densa::io::LoadOptions {
        stride: 4,
        max_frames: Some(20),
        ..Default::default()
    };
    let ds = densa::io::open_dataset(
        &root.join("tum_rgbd_fr1_rpy"),
        densa::io::DatasetFormat::Tum,
        &opts,
    )
    .unwrap();
    let frames: Vec<Frame> = (0..ds.len()).map(|i| ds.frame(i).unwrap()).collect();
    let (robust, review, _) = side_by_side(&frames, "TUM fr1/rpy 640x480");
    assert!(
        robust <= MAX_MEDIAN_REL_ERROR,
        "robust median relative error {robust}"
    );
    assert!(review.is_finite() && review > robust, "review {review}");
}

/// Why the review method is not metric, with exact inputs: with `rel = 1/z` and the true
/// depth as the reference, eqs. 2-4 give `z' = (d_max − d)/(d_max − d_min) · dr`, a linear
/// function of the inverse depth `d`, not `1/d`. On two planes at 1 m and 3 m (and one pixel
/// at 2 m) the near plane comes out at 0 m (a hole), the far one at `dr` = 2 m.
#[test]
fn review_method_is_linear_in_inverse_depth() {
    let (w, h) = (20u32, 10u32);
    let mut z = vec![3.0f32; (w * h) as usize];
    for v in z.iter_mut().take((w * h / 2) as usize) {
        *v = 1.0;
    }
    z[150] = 2.0;
    let rel: Vec<f32> = z.iter().map(|v| 1.0 / v).collect();
    let metric = DepthMap {
        width: w,
        height: h,
        data: z.clone(),
    };
    let mut rec = ScaleRecovery::new(PriorConfig {
        method: ScaleMethod::Review,
        min_pixels: 10,
        ..PriorConfig::default()
    })
    .unwrap();
    let (out, record) = rec
        .apply(&ScaleInput {
            rel: &rel,
            width: w,
            height: h,
            tstamp_secs: 0.0,
            metric: Some(((0, 0, w, h), &metric)),
            ba_pairs: None,
        })
        .unwrap();
    assert_eq!(record.status, FitStatus::Fitted);
    assert!(
        (record.scale - 2.0).abs() < 1e-6,
        "depth_max {}",
        record.scale
    );
    assert_eq!(out.data[0], 0.0, "the nearest plane becomes a hole");
    assert!((out.data[(w * h - 1) as usize] - 2.0).abs() < 1e-6);
    // d = 0.5: norm = round(255 · (0.5 − 1/3)/(2/3)) = 64 → (1 − 64/255) · 2 m.
    let expected = (1.0 - 64.0 / 255.0) * 2.0;
    assert!(
        (out.data[150] as f64 - expected).abs() < 1e-5,
        "{}",
        out.data[150]
    );
    // The same inputs through the robust fit are metric.
    let mut robust = ScaleRecovery::new(PriorConfig {
        min_pixels: 10,
        ..PriorConfig::default()
    })
    .unwrap();
    let (out, _) = robust
        .apply(&ScaleInput {
            rel: &rel,
            width: w,
            height: h,
            tstamp_secs: 0.0,
            metric: Some(((0, 0, w, h), &metric)),
            ba_pairs: None,
        })
        .unwrap();
    let (err, n) = median_relative_error(&out, &metric).unwrap();
    assert_eq!(n, (w * h) as usize);
    assert!(err < 1e-5, "{err}");
}

/// Between metric references the robust fit follows BA's depths: with one reference at the
/// start and the true inverse depth per grid cell standing in for BA, every later call fits
/// against BA and stays within the bound, though the model's scale drifts by 10 %.
#[test]
fn robust_fit_follows_ba_depths() {
    let frames = sim_frames(16);
    let stride = 8usize;
    let mut prior = DepthPrior::from_spec(
        &spec(3),
        PriorConfig {
            period: 1000,
            ..PriorConfig::default()
        },
    )
    .unwrap();
    let mut worst: f64 = 0.0;
    for (i, f) in frames.iter().enumerate() {
        let truth = f.depth_m.as_ref().unwrap();
        let (gw, gh) = (
            truth.width as usize / stride,
            truth.height as usize / stride,
        );
        let disp: Vec<f64> = (0..gw * gh)
            .map(|k| {
                let (x, y) = (
                    (k % gw) * stride + stride / 2,
                    (k / gw) * stride + stride / 2,
                );
                1.0 / truth.data[y * truth.width as usize + x] as f64
            })
            .collect();
        let known = vec![true; gw * gh];
        let ba = (i > 0).then_some(BaDepths {
            width: gw,
            height: gh,
            stride,
            disp: &disp,
            known: &known,
        });
        let est = prior.estimate(f, ba).unwrap();
        let expected = if i == 0 {
            ReferenceSource::Metric
        } else {
            ReferenceSource::Ba
        };
        assert_eq!(est.record.reference, expected, "call {i}");
        assert_eq!(est.record.status, FitStatus::Fitted, "call {i}");
        let (err, _) = median_relative_error(&est.depth, truth).unwrap();
        worst = worst.max(err);
    }
    println!("robust with BA feedback: worst per-frame median relative error {worst:.4}");
    assert!(worst <= MAX_MEDIAN_REL_ERROR, "{worst}");
}

/// Degenerate inputs: errors or a kept fit, never a panic or NaN.
#[test]
fn guards_keep_the_previous_fit() {
    let (w, h) = (16u32, 12u32);
    let n = (w * h) as usize;
    let z: Vec<f32> = (0..n)
        .map(|i| 1.0 + (i % w as usize) as f32 * 0.1)
        .collect();
    let rel: Vec<f32> = z.iter().map(|v| 2.0 / v + 0.3).collect();
    let metric = DepthMap {
        width: w,
        height: h,
        data: z.clone(),
    };
    let mut rec = ScaleRecovery::new(PriorConfig {
        min_pixels: 10,
        ..PriorConfig::default()
    })
    .unwrap();
    // No reference yet: an empty map and `no_fit_yet`.
    let (out, r) = rec
        .apply(&ScaleInput {
            rel: &rel,
            width: w,
            height: h,
            tstamp_secs: 0.0,
            metric: None,
            ba_pairs: None,
        })
        .unwrap();
    assert_eq!(r.status, FitStatus::NoFitYet);
    assert_eq!(out.valid_fraction(), 0.0);
    // A good fit.
    let (_, r) = rec
        .apply(&ScaleInput {
            rel: &rel,
            width: w,
            height: h,
            tstamp_secs: 0.1,
            metric: Some(((0, 0, w, h), &metric)),
            ba_pairs: None,
        })
        .unwrap();
    assert_eq!(r.status, FitStatus::Fitted);
    let good = rec.robust_fit().unwrap();
    assert!(
        (good.0 - 0.5).abs() < 1e-4 && (good.1 + 0.15).abs() < 1e-4,
        "{good:?}"
    );
    // Constant relative values, all holes, a reversed (far = large) model, NaN: each keeps
    // the fit and says why.
    let constant = vec![1.0f32; n];
    let holes = vec![0.0f32; n];
    let reversed: Vec<f32> = z.clone();
    let nan = vec![f32::NAN; n];
    for (what, r_in, status) in [
        ("constant", &constant, FitStatus::Degenerate),
        ("holes", &holes, FitStatus::TooFewPixels),
        ("reversed", &reversed, FitStatus::NonPositiveScale),
        ("nan", &nan, FitStatus::TooFewPixels),
    ] {
        let (out, r) = rec
            .apply(&ScaleInput {
                rel: r_in,
                width: w,
                height: h,
                tstamp_secs: 0.2,
                metric: Some(((0, 0, w, h), &metric)),
                ba_pairs: None,
            })
            .unwrap();
        assert_eq!(r.status, status, "{what}");
        assert_eq!(rec.robust_fit(), Some(good), "{what}: the fit is kept");
        assert!(
            out.data.iter().all(|v| v.is_finite() && *v >= 0.0),
            "{what}"
        );
    }
    // A relative map of the wrong size is an error.
    let err = rec
        .apply(&ScaleInput {
            rel: &rel[..10],
            width: w,
            height: h,
            tstamp_secs: 0.3,
            metric: None,
            ba_pairs: None,
        })
        .unwrap_err();
    assert!(err.to_string().contains("16x12"), "{err}");
    // The review method: a flat reference (dr = 0) is degenerate, not a division by zero.
    let mut review = ScaleRecovery::new(PriorConfig {
        method: ScaleMethod::Review,
        min_pixels: 10,
        ..PriorConfig::default()
    })
    .unwrap();
    let flat = DepthMap {
        width: w,
        height: h,
        data: vec![2.0; n],
    };
    let (out, r) = review
        .apply(&ScaleInput {
            rel: &rel,
            width: w,
            height: h,
            tstamp_secs: 0.0,
            metric: Some(((0, 0, w, h), &flat)),
            ba_pairs: None,
        })
        .unwrap();
    assert_eq!(r.status, FitStatus::NoFitYet);
    assert!(out.data.iter().all(|v| *v == 0.0));
}

#[test]
fn setup_errors_are_reported() {
    // The review method needs a metric model.
    let err = DepthPrior::new(
        Box::new(SimulatedRelative::new(0, RelativeParams::default())),
        None,
        PriorConfig {
            method: ScaleMethod::Review,
            ..PriorConfig::default()
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("metric model"), "{err}");
    // A relative model is no metric reference.
    let err = DepthPrior::new(
        Box::new(SimulatedRelative::new(0, RelativeParams::default())),
        Some(Box::new(SimulatedRelative::new(
            1,
            RelativeParams::default(),
        ))),
        PriorConfig::default(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("metric depth"), "{err}");
    // A bad configuration names the field.
    let err = DepthPrior::from_spec(
        &spec(0),
        PriorConfig {
            robust_alpha: -0.5,
            ..PriorConfig::default()
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("prior.robust_alpha"), "{err}");
    // A frame without true depth cannot feed a simulated model.
    let mut f = sim_frames(1).remove(0);
    f.depth_m = None;
    let mut prior = DepthPrior::from_spec(&spec(0), PriorConfig::default()).unwrap();
    let err = prior.estimate(&f, None).unwrap_err();
    assert!(err.to_string().contains("true depth"), "{err}");
    // Model names.
    assert_eq!(
        "simulated:42".parse::<ModelSpec>().unwrap(),
        ModelSpec::Simulated { seed: 42 }
    );
    assert!("simulated:x".parse::<ModelSpec>().is_err());
    assert!("".parse::<ModelSpec>().is_err());
}

/// The simulated models are deterministic per (seed, frame) and wrong in the documented way:
/// the relative output is an affine map of inverse depth with the model's scale and shift.
#[test]
fn simulated_models_are_seeded_and_affine() {
    let f = sim_frames(3).remove(2);
    let mut a = SimulatedRelative::new(5, RelativeParams::default());
    let mut b = SimulatedRelative::new(5, RelativeParams::default());
    let pa = a.predict(&f).unwrap();
    assert_eq!(pa, b.predict(&f).unwrap());
    let mut c = SimulatedRelative::new(6, RelativeParams::default());
    assert_ne!(pa.data, c.predict(&f).unwrap().data);
    // Without distortion, noise and holes the output is exactly s·d + o.
    let clean = RelativeParams {
        distortion: 0.0,
        noise: 0.0,
        hole_fraction: 0.0,
        ..RelativeParams::default()
    };
    let mut m = SimulatedRelative::new(5, clean);
    let p = m.predict(&f).unwrap();
    let truth = f.depth_m.as_ref().unwrap();
    let (s, o) = m.affine(f.index, 1.0 / truth.median_valid().unwrap() as f64);
    for (r, z) in p.data.iter().zip(&truth.data) {
        let want = s / *z as f64 + o;
        assert!((*r as f64 - want).abs() < 1e-4 * want, "{r} vs {want}");
    }
    // The metric model's scale error shows in the median ratio.
    let mut metric = SimulatedMetric::new(
        1,
        MetricParams {
            scale_error: 0.05,
            noise: 0.01,
        },
    );
    let mp = metric.predict(&f).unwrap().to_depth_map().unwrap();
    let mut ratios: Vec<f64> = mp
        .data
        .iter()
        .zip(&truth.data)
        .map(|(m, t)| (*m / *t) as f64)
        .collect();
    let mid = ratios.len() / 2;
    ratios.select_nth_unstable_by(mid, f64::total_cmp);
    assert!((ratios[mid] - 1.05).abs() < 0.005, "{}", ratios[mid]);
}
