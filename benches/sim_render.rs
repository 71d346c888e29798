//! Criterion benchmark of the synthetic scene renderer (`densa::sim`): one frame at the
//! default 320x240, with and without 2x2 supersampling, and with the right stereo image.
//! Frames per second = 1 / (time per iteration).

use criterion::{Criterion, criterion_group, criterion_main};
use densa::sim::{RenderOptions, SimConfig, SimScene};
use std::hint::black_box;

/// Frame rendered in every iteration (mid-sequence, typical content).
const FRAME: usize = 50;

fn bench_render(c: &mut Criterion) {
    let mut group = c.benchmark_group("sim_render_320x240");
    group.sample_size(20);
    for (name, supersample, right) in [
        ("no_supersample", false, false),
        ("supersample", true, false),
        ("supersample_stereo", true, true),
    ] {
        let cfg = SimConfig {
            supersample,
            ..SimConfig::default()
        };
        let scene = match SimScene::new(&cfg) {
            Ok(s) => s,
            Err(e) => panic!("default config must be valid: {e}"),
        };
        group.bench_function(name, |b| {
            b.iter(|| black_box(scene.render_with(black_box(FRAME), RenderOptions { right })))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_render);
criterion_main!(benches);
