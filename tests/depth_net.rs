//! The depth network trained in this repository (`models/depth/densa_stereo_depth.onnx`,
//! `tools/train_depth/`) on a held-out KITTI frame: it opens through its manifest (sha256,
//! contract), its output has the frame's size, is finite and within the documented metric
//! range, and after median scaling it agrees with the SGBM stereo reference of that frame
//! (`tests/fixtures/depth_net/`, written by `tools/train_depth/evaluate.py --fixture`; a
//! classical-stereo reference, not LiDAR) better than a bound set from the measured value.
//!
//! Skips with "skipping: ..." when ONNX Runtime is missing (fails with `DENSA_REQUIRE_ORT=1`)
//! and when the shared data is missing (fails with `DENSA_DATA` set or `DENSA_REQUIRE_DATA=1`).

mod common;

use densa::io::{DatasetFormat, LoadOptions, open_dataset};
use densa::prior::onnx::OnnxDepthModel;
use densa::prior::{DepthModel, PriorOutput};
use std::path::Path;

/// Held-out frame of KITTI 00 (the network trained on frames 0-79 only).
const FRAME: usize = 90;
/// The fixture samples the reference every `STRIDE` pixels from `STRIDE / 2`.
const STRIDE: usize = 8;
/// The documented clamp of the exported depth, metres.
const DEPTH_RANGE: (f32, f32) = (0.5, 80.0);
/// Median-scaled abs-rel bound: measured 0.193 on these samples (0.191 on all valid pixels of
/// the frame in `evaluate.py`), plus a margin for retrained models; a constant depth map scores
/// 0.50 (models/README.md, "Depth network trained here").
const ABS_REL_BOUND: f64 = 0.30;

fn model_path() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/depth/densa_stereo_depth.onnx")
}

fn reference() -> Vec<f32> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!(
        "tests/fixtures/depth_net/kitti00_{FRAME:06}_sgbm_depth.bin"
    ));
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Mean |s·p − g| / g with s = median(g) / median(p), over the pairs.
fn median_scaled_abs_rel(pairs: &[(f64, f64)]) -> f64 {
    let mut p: Vec<f64> = pairs.iter().map(|(p, _)| *p).collect();
    let mut g: Vec<f64> = pairs.iter().map(|(_, g)| *g).collect();
    let s = median(&mut g) / median(&mut p);
    pairs
        .iter()
        .map(|(p, g)| (s * p - g).abs() / g)
        .sum::<f64>()
        / pairs.len() as f64
}

#[test]
fn trained_depth_net_on_a_held_out_kitti_frame() {
    if !common::ort_available() {
        return;
    }
    let Some(dir) = common::shared_dataset("depth_net", "kitti_odometry_00_first100") else {
        return;
    };
    let mut model = OnnxDepthModel::from_file(&model_path()).unwrap();
    assert_eq!(model.output(), PriorOutput::MetricDepth);
    assert_eq!(model.input_size(), (128, 416));
    let ds = open_dataset(&dir, DatasetFormat::Kitti, &LoadOptions::default()).unwrap();
    let frame = ds.frame(FRAME).unwrap();
    let (w, h) = frame.size();
    assert_eq!((w, h), (1241, 376));
    let pred = model.predict(&frame).unwrap();
    assert_eq!((pred.width, pred.height), (w, h));
    assert_eq!(pred.data.len(), (w * h) as usize);
    let (lo, hi) = DEPTH_RANGE;
    for v in &pred.data {
        assert!(
            v.is_finite() && *v >= lo - 1e-3 && *v <= hi + 1e-3,
            "depth {v}"
        );
    }

    let reference = reference();
    let (w, h) = (w as usize, h as usize);
    let xs: Vec<usize> = (STRIDE / 2..w).step_by(STRIDE).collect();
    let ys: Vec<usize> = (STRIDE / 2..h).step_by(STRIDE).collect();
    assert_eq!(reference.len(), xs.len() * ys.len());
    let mut pairs = Vec::new();
    for (j, y) in ys.iter().enumerate() {
        for (i, x) in xs.iter().enumerate() {
            let g = reference[j * xs.len() + i];
            if g > 0.0 {
                pairs.push((f64::from(pred.data[y * w + x]), f64::from(g)));
            }
        }
    }
    assert!(
        pairs.len() > 1000,
        "{} valid reference samples",
        pairs.len()
    );
    let abs_rel = median_scaled_abs_rel(&pairs);
    // The same metric for a constant depth map: the bound must reject it.
    let constant: Vec<(f64, f64)> = pairs.iter().map(|(_, g)| (1.0, *g)).collect();
    let constant_abs_rel = median_scaled_abs_rel(&constant);
    println!(
        "frame {FRAME}: median-scaled abs-rel {abs_rel:.4} (constant depth {constant_abs_rel:.4}, bound {ABS_REL_BOUND}) on {} samples",
        pairs.len()
    );
    assert!(
        constant_abs_rel > ABS_REL_BOUND,
        "the bound accepts a constant map"
    );
    assert!(
        abs_rel < ABS_REL_BOUND,
        "abs-rel {abs_rel} ≥ {ABS_REL_BOUND}"
    );
}
