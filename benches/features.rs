//! Criterion benchmark of the per-frame image work before tracking: the weight-free
//! descriptor ([`densa::features`]) of a 320x240 frame (the TUM preset's input size) at D = 128
//! and D = 64, and its rolling-shutter rectification ([`densa::slam::rolling_shutter`]).

use criterion::{Criterion, criterion_group, criterion_main};
use densa::features::{FeatureConfig, FeatureExtractor};
use densa::geometry::Intrinsics;
use densa::io::RowTiming;
use densa::io::preprocess::{remap_bilinear, remap_depth_nearest};
use densa::sim::{SimConfig, SimScene};
use densa::slam::rolling_shutter::rectify_map;
use glam::DVec3;
use std::hint::black_box;

/// Frame rendered once and reused (mid-sequence, typical content).
const FRAME: usize = 50;

fn bench_features(c: &mut Criterion) {
    let scene = match SimScene::new(&SimConfig::default()) {
        Ok(s) => s,
        Err(e) => panic!("default config must be valid: {e}"),
    };
    let frame = match scene.render(FRAME) {
        Ok(f) => f,
        Err(e) => panic!("frame {FRAME} must render: {e}"),
    };
    let mut group = c.benchmark_group("features_320x240");
    group.sample_size(20);
    for dim in [128, 64] {
        let extractor = match FeatureExtractor::new(&FeatureConfig {
            dim,
            ..FeatureConfig::default()
        }) {
            Ok(e) => e,
            Err(e) => panic!("D = {dim} must be valid: {e}"),
        };
        group.bench_function(format!("extract_d{dim}"), |b| {
            b.iter(|| black_box(extractor.extract_rgb(black_box(&frame.rgb))))
        });
    }
    group.finish();

    // The rectification of one frame at TUM's readout (30 ms over 240 rows) and a fast turn.
    let (w, h) = frame.rgb.dimensions();
    let k = Intrinsics::new(260.0, 260.0, 159.5, 119.5);
    let timing = RowTiming {
        secs_per_row: 0.03 / f64::from(h),
        mid_row: 0.5 * f64::from(h - 1),
    };
    let omega = DVec3::new(0.8, -1.1, 0.4);
    let map = rectify_map(&k, w, h, &timing, omega);
    let mut group = c.benchmark_group(format!("rectify_{w}x{h}"));
    group.sample_size(30);
    group.bench_function("map", |b| {
        b.iter(|| black_box(rectify_map(&k, w, h, &timing, black_box(omega))))
    });
    group.bench_function("remap_rgb", |b| {
        b.iter(|| black_box(remap_bilinear(black_box(&frame.rgb), &map)))
    });
    group.bench_function("remap_depth", |b| {
        b.iter(|| black_box(remap_depth_nearest(black_box(&frame.depth), &map)))
    });
    group.finish();
}

criterion_group!(benches, bench_features);
criterion_main!(benches);
