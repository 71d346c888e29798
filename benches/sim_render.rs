//! Criterion benchmark of the synthetic scene renderer (`densa::sim`): one frame at the
//! default 320x240, with and without 2x2 supersampling, and with the right stereo image; the
//! room (handheld path) and the street (vehicle path).
//! Frames per second = 1 / (time per iteration).

use criterion::{Criterion, criterion_group, criterion_main};
use densa::sim::{RenderOptions, SimConfig, SimPath, SimScene};
use std::hint::black_box;

/// Frame rendered in every iteration (mid-sequence, typical content).
const FRAME: usize = 50;

fn bench_render(c: &mut Criterion) {
    let mut group = c.benchmark_group("sim_render_320x240");
    group.sample_size(20);
    for (name, supersample, right, path) in [
        ("no_supersample", false, false, SimPath::Handheld),
        ("supersample", true, false, SimPath::Handheld),
        ("supersample_stereo", true, true, SimPath::Handheld),
        ("street_supersample", true, false, SimPath::Vehicle),
    ] {
        let cfg = SimConfig {
            supersample,
            path,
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
