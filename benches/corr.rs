//! Criterion benches of the correlation backends (`cargo bench --bench corr`).
//!
//! First prints the `densa::app::bench::corr::run` table and JSON (all shapes: 1, 8, 32 edges at
//! 48×64 and 30×40, D = 128; skip with `DENSA_CORR_BENCH_REPORT=0`), then runs criterion on a
//! subset: CPU volume, pooling, lookup and on-the-fly lookup at 8 edges of 48×64, the lookup
//! at 32 edges, and the GPU volume / lookup when an adapter works (wall time per call,
//! including submit and readback; the report above gives GPU timestamp times).
//!
//! Environment: `DENSA_CORR_BENCH_SHAPES=32x48x64,1x30x40` (report shapes),
//! `DENSA_CORR_BENCH_REPEATS=N`, `DENSA_CORR_BENCH_GPU=0` (CPU only),
//! `DENSA_CORR_BENCH_SWEEP=0` (no volume-kernel sweep), `DENSA_CORR_BENCH_CRITERION=0` (the
//! report only).

use criterion::{BenchmarkId, Criterion, Throughput};
use densa::app::bench::corr::{BenchOptions, parse_shapes, run};
use densa::corr::reference::bench_coords;
use densa::corr::{
    CorrBackend, CorrConfig, CorrPyramid, CpuCorr, Edge, FeatureMaps, GpuCorr, GpuCorrOptions,
    reference,
};
use densa::gpu::{GpuContext, GpuOptions};
use std::hint::black_box;
use std::time::Duration;

const H: usize = 48;
const W: usize = 64;
const D: usize = 128;
const FRAMES: usize = 4;

fn edges(n: usize) -> Vec<Edge> {
    (0..n)
        .map(|k| Edge::new(k % FRAMES, (k + 1) % FRAMES))
        .collect()
}

/// True when the environment variable `name` is set to `0`.
fn env_off(name: &str) -> bool {
    std::env::var(name).is_ok_and(|v| v.trim() == "0")
}

fn print_report() {
    if env_off("DENSA_CORR_BENCH_REPORT") {
        return;
    }
    let mut options = BenchOptions::default();
    if let Ok(list) = std::env::var("DENSA_CORR_BENCH_SHAPES") {
        match parse_shapes(&list) {
            Ok(shapes) => options.shapes = shapes,
            Err(e) => {
                eprintln!("DENSA_CORR_BENCH_SHAPES: {e}");
                return;
            }
        }
    }
    if let Some(r) = std::env::var("DENSA_CORR_BENCH_REPEATS")
        .ok()
        .and_then(|v| v.trim().parse().ok())
    {
        options.repeats = r;
    }
    options.gpu = !env_off("DENSA_CORR_BENCH_GPU");
    if env_off("DENSA_CORR_BENCH_SWEEP") {
        options.volume_sweep.clear();
    }
    match run(&options) {
        Ok(report) => {
            println!("{}", report.table());
            match serde_json::to_string_pretty(&report) {
                Ok(json) => println!("{json}"),
                Err(e) => eprintln!("corr bench report: {e}"),
            }
        }
        Err(e) => eprintln!("corr bench report failed: {e}"),
    }
}

fn cpu_benches(c: &mut Criterion) {
    let config = CorrConfig::default();
    let cpu = CpuCorr::new(config).unwrap();
    let feats = reference::random_features(1, FRAMES, H, W, D);
    let fmaps = FeatureMaps::new(&feats, FRAMES, H, W, D).unwrap();
    let mut g = c.benchmark_group("corr_cpu");
    g.sample_size(10).measurement_time(Duration::from_secs(4));
    for n in [1usize, 8, 32] {
        let e = edges(n);
        let coords = bench_coords(n, H, W);
        let mut pyr = CorrPyramid::zeros(0, H, W, config);
        cpu.build_into(&fmaps, &e, &mut pyr).unwrap();
        if n != 1 {
            g.throughput(Throughput::Elements(n as u64));
            let mut out = vec![0.0; n * H * W * config.channels()];
            g.bench_function(BenchmarkId::new("alt_lookup", n), |b| {
                b.iter(|| cpu.lookup_alt_into(&fmaps, &e, &coords, &mut out).unwrap())
            });
        }
        if n == 8 {
            let p = (H * W) as u64;
            g.throughput(Throughput::Elements(2 * p * p * D as u64 * n as u64));
            g.bench_function(BenchmarkId::new("volume", n), |b| {
                b.iter(|| cpu.volume_into(&fmaps, &e, &mut pyr).unwrap())
            });
            g.throughput(Throughput::Elements(n as u64));
            g.bench_function(BenchmarkId::new("pyramid", n), |b| {
                b.iter(|| cpu.pool_into(&mut pyr))
            });
        }
        g.throughput(Throughput::Elements(n as u64));
        let mut out = vec![0.0; n * H * W * config.channels()];
        g.bench_function(BenchmarkId::new("lookup", n), |b| {
            b.iter(|| cpu.lookup_into(black_box(&pyr), &coords, &mut out).unwrap())
        });
    }
    g.finish();
}

fn gpu_benches(c: &mut Criterion) {
    if env_off("DENSA_CORR_BENCH_GPU") {
        eprintln!("skipping GPU corr benches: DENSA_CORR_BENCH_GPU=0");
        return;
    }
    let ctx = match GpuContext::new(&GpuOptions::default()) {
        Ok(ctx) => ctx,
        Err(e) => {
            eprintln!("skipping GPU corr benches: {e}");
            return;
        }
    };
    println!("GPU corr benches on: {}", ctx.report().short());
    let config = CorrConfig::default();
    let gpu = GpuCorr::new(&ctx, config, GpuCorrOptions::default()).unwrap();
    let feats = reference::random_features(1, FRAMES, H, W, D);
    let fmaps = FeatureMaps::new(&feats, FRAMES, H, W, D).unwrap();
    let e = edges(1);
    let coords = bench_coords(1, H, W);
    let mut g = c.benchmark_group("corr_gpu");
    g.sample_size(10).measurement_time(Duration::from_secs(4));
    g.bench_function("build/1", |b| b.iter(|| gpu.build(&fmaps, &e).unwrap()));
    let pyr = gpu.build(&fmaps, &e).unwrap();
    g.bench_function("lookup/1", |b| {
        b.iter(|| gpu.lookup(&pyr, &coords).unwrap())
    });
    g.finish();
}

fn main() {
    print_report();
    if env_off("DENSA_CORR_BENCH_CRITERION") {
        return;
    }
    let mut c = Criterion::default().configure_from_args();
    cpu_benches(&mut c);
    gpu_benches(&mut c);
    c.final_summary();
}
