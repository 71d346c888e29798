//! Criterion benchmark of the per-frame image work before tracking: the weight-free
//! descriptor ([`densa::features`]) of a 320x240 frame (the TUM preset's input size) at D = 128
//! and D = 64, and its rolling-shutter rectification ([`densa::slam::rolling_shutter`]).

use criterion::{Criterion, criterion_group, criterion_main};
use densa::features::{FeatureConfig, FeatureExtractor};
use densa::sim::{SimConfig, SimScene};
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
}

criterion_group!(benches, bench_features);
criterion_main!(benches);
