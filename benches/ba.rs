//! Criterion benchmarks of one dense-BA Gauss–Newton iteration (`cargo bench --bench ba`):
//! windows of 8, 16 and 32 keyframes with 4 edges per keyframe, at 40x30 and 64x48, on the
//! CPU backend and, when an adapter is available, the wgpu backend (wall time, including
//! the per-solve buffer setup). The adapter is printed.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use densa::app::bench::ba::{BENCH_FRAME_STRIDE, EDGES_PER_KEYFRAME};
use densa::ba::{BaConfig, DbaProblem, solve};
use densa::gpu::{GpuContext, GpuOptions};
use densa::sim::ba_problem::{self, SyntheticOptions};

/// Criterion samples per CPU case.
const CPU_SAMPLES: usize = 50;
/// Criterion samples per GPU case.
const GPU_SAMPLES: usize = 10;

fn window(frames: usize, width: u32, height: u32) -> DbaProblem {
    let mut s = ba_problem::build(&SyntheticOptions {
        frames,
        frame_stride: BENCH_FRAME_STRIDE,
        width,
        height,
        edge_count: Some(EDGES_PER_KEYFRAME * frames),
        ..SyntheticOptions::default()
    })
    .expect("synthetic window");
    ba_problem::perturb(&mut s.problem, 0.05, 3f64.to_radians(), 0.2, 17);
    s.problem
}

fn gn_iteration(c: &mut Criterion) {
    let config = BaConfig {
        iterations: 1,
        pose_step_tolerance: 0.0,
        disp_step_tolerance: 0.0,
        ..BaConfig::default()
    };
    // The `densa bench ba` report (median of 5 solves of 2 iterations, stage split).
    match densa::app::bench::ba::run(&densa::app::bench::ba::BaBenchOptions::default()) {
        Ok(report) => {
            println!("{}", report.table());
            println!("{}", serde_json::to_string(&report).unwrap_or_default());
        }
        Err(e) => println!("densa bench ba failed: {e}"),
    }
    let ctx = GpuContext::new(&GpuOptions::default());
    match &ctx {
        Ok(ctx) => println!("adapter: {}", ctx.report().short()),
        Err(e) => println!("adapter: none ({e})"),
    }
    println!("cpu threads: {}", rayon::current_num_threads());
    let mut group = c.benchmark_group("ba_gn_iteration");
    // Software adapters (lavapipe) take ~0.1–1 s per solve: GPU cases use fewer samples.
    for (width, height) in [(40u32, 30u32), (64, 48)] {
        for frames in [8usize, 16, 32] {
            let problem = window(frames, width, height);
            let id = format!("{frames}kf_{}e_{width}x{height}", problem.edges.len());
            group.sample_size(CPU_SAMPLES);
            group.bench_with_input(BenchmarkId::new("cpu", &id), &problem, |b, p| {
                b.iter_batched(
                    || p.clone(),
                    |mut p| solve(&mut p, &config).expect("cpu solve"),
                    criterion::BatchSize::LargeInput,
                )
            });
            if let Ok(ctx) = &ctx {
                group.sample_size(GPU_SAMPLES);
                group.bench_with_input(BenchmarkId::new("gpu", &id), &problem, |b, p| {
                    b.iter_batched(
                        || p.clone(),
                        |mut p| densa::ba::gpu::solve(ctx, &mut p, &config).expect("gpu solve"),
                        criterion::BatchSize::LargeInput,
                    )
                });
            }
        }
    }
    group.finish();
}

criterion_group!(benches, gn_iteration);
criterion_main!(benches);
