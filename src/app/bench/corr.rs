//! `densa bench corr`: throughput of the correlation backends on fixed synthetic shapes.
//!
//! Per shape (edges × H × W, D): the CPU volume (faer GEMM with the scale folded into alpha,
//! into a reused pyramid), faer's raw GEMM of the same shape in the same run (column-major
//! `Mat<f32>`, alpha 1, same thread count), the CPU pooling, lookup and on-the-fly lookup,
//! and the same stages on the GPU when an adapter works (GPU times from timestamp queries
//! when the device has them, else wall time around submit-and-wait; the lookup time excludes
//! the readback). Each figure is the minimum over [`BenchOptions::repeats`] runs after one
//! warm-up. GFLOP/s count `2·P²·D` flops per edge (`P = H·W`).
//!
//! Features are uniform in `[−1, 1)` (seeded); coordinates are each pixel plus a
//! deterministic sub-pixel flow within ±[`crate::corr::reference::FLOW_PX`].

use crate::corr::gpu::tex_kernel_supported;
use crate::corr::reference::bench_coords;
use crate::corr::{
    CorrBackend, CorrConfig, CorrError, CorrPyramid, CpuCorr, Edge, FeatureMaps, GpuCorr,
    GpuCorrOptions, VolumeKernelKind, VolumeStorage, reference,
};
use crate::gpu::{GpuContext, GpuOptions};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use serde::Serialize;
use std::time::Instant;

/// Default number of timed runs per figure (the minimum is reported).
pub const DEFAULT_REPEATS: usize = 3;
/// Default edge counts.
pub const DEFAULT_EDGES: [usize; 3] = [1, 8, 32];
/// Default map sizes `(H, W)` (1/8 of 384×512 and 240×320).
pub const DEFAULT_SIZES: [(usize, usize); 2] = [(48, 64), (30, 40)];
/// Default feature dimension (DROID-SLAM's fnet).
pub const DEFAULT_DIM: usize = 128;
/// The shape of the volume-kernel sweep (small, so slow kernels stay affordable on lavapipe).
pub const DEFAULT_SWEEP_SHAPE: BenchShape = BenchShape {
    edges: 1,
    h: 30,
    w: 40,
    d: DEFAULT_DIM,
};
/// Volume kernels and workgroups the sweep compares by default (entries the adapter cannot
/// run, e.g. [`VolumeKernelKind::TexRows32x8`] without subgroups, are skipped with a note).
pub const DEFAULT_SWEEP: [(VolumeKernelKind, [u32; 2]); 10] = [
    (VolumeKernelKind::Block4x4, [8, 8]),
    (VolumeKernelKind::Block4x4, [64, 1]),
    (VolumeKernelKind::Rows8x4, [16, 1]),
    (VolumeKernelKind::Rows8x4, [64, 1]),
    (VolumeKernelKind::Rows8x4, [128, 1]),
    (VolumeKernelKind::Rows8x4, [8, 8]),
    (VolumeKernelKind::TexRows32x8, [8, 1]),
    (VolumeKernelKind::TexRows32x8, [16, 1]),
    (VolumeKernelKind::TexRows32x8, [32, 1]),
    (VolumeKernelKind::TexRows32x8, [64, 1]),
];
/// Clock ticks per second of `/proc/self/stat` (Linux `USER_HZ`).
const USER_HZ: f64 = 100.0;
/// Frames the benchmark edges are drawn from.
const BENCH_FRAMES: usize = 4;
/// Seed of the synthetic features.
const BENCH_SEED: u64 = 3;
/// Milliseconds per second.
const MS_PER_SEC: f64 = 1e3;
/// Flops per giga-flop.
const FLOPS_PER_GFLOP: f64 = 1e9;

/// One benchmark shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct BenchShape {
    /// Edges E.
    pub edges: usize,
    /// Map height H.
    pub h: usize,
    /// Map width W.
    pub w: usize,
    /// Feature dimension D.
    pub d: usize,
}

/// What to run.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// Shapes (default: [`DEFAULT_EDGES`] × [`DEFAULT_SIZES`], D = [`DEFAULT_DIM`]).
    pub shapes: Vec<BenchShape>,
    /// Timed runs per figure (default [`DEFAULT_REPEATS`]).
    pub repeats: usize,
    /// Try the GPU backend (skipped with a note when no adapter works).
    pub gpu: bool,
    /// GPU backend options (f32 storage by default; f16 is measured separately).
    pub gpu_options: GpuCorrOptions,
    /// Levels and radius.
    pub config: CorrConfig,
    /// Volume kernels and workgroups to compare on the GPU (default [`DEFAULT_SWEEP`]; empty:
    /// no sweep).
    pub volume_sweep: Vec<(VolumeKernelKind, [u32; 2])>,
    /// The shape of the sweep (default [`DEFAULT_SWEEP_SHAPE`]).
    pub sweep_shape: BenchShape,
}

impl Default for BenchOptions {
    fn default() -> Self {
        let shapes = DEFAULT_SIZES
            .iter()
            .flat_map(|&(h, w)| {
                DEFAULT_EDGES.iter().map(move |&edges| BenchShape {
                    edges,
                    h,
                    w,
                    d: DEFAULT_DIM,
                })
            })
            .collect();
        Self {
            shapes,
            repeats: DEFAULT_REPEATS,
            gpu: true,
            gpu_options: GpuCorrOptions::default(),
            config: CorrConfig::default(),
            volume_sweep: DEFAULT_SWEEP.to_vec(),
            sweep_shape: DEFAULT_SWEEP_SHAPE,
        }
    }
}

/// Figures of one shape. GPU fields are None without an adapter.
#[derive(Clone, Debug, Serialize)]
pub struct ShapeReport {
    /// Edges E.
    pub edges: usize,
    /// Map height H.
    pub h: usize,
    /// Map width W.
    pub w: usize,
    /// Feature dimension D.
    pub d: usize,
    /// CPU volume throughput, GFLOP/s.
    pub cpu_gflops: f64,
    /// faer's raw GEMM of the same shape, GFLOP/s.
    pub faer_gemm_gflops: f64,
    /// `cpu_gflops / faer_gemm_gflops`.
    pub cpu_vs_faer: f64,
    /// CPU volume (level 0), ms.
    pub cpu_volume_ms: f64,
    /// CPU pooling of levels 1.., ms.
    pub cpu_pyramid_ms: f64,
    /// CPU lookup, ms.
    pub cpu_lookup_ms: f64,
    /// CPU on-the-fly lookup, ms.
    pub cpu_alt_lookup_ms: f64,
    /// Process CPU time (all threads) per CPU lookup, ms: the mean over the timed runs (None
    /// where `/proc/self/stat` is not available; 10 ms tick resolution over all the runs).
    pub cpu_lookup_cpu_ms: Option<f64>,
    /// Process CPU time per CPU on-the-fly lookup, ms (as above).
    pub cpu_alt_lookup_cpu_ms: Option<f64>,
    /// GPU volume throughput, GFLOP/s.
    pub gpu_gflops: Option<f64>,
    /// GPU volume, ms.
    pub gpu_volume_ms: Option<f64>,
    /// GPU pooling, ms.
    pub gpu_pyramid_ms: Option<f64>,
    /// GPU lookup, ms.
    pub gpu_lookup_ms: Option<f64>,
    /// GPU on-the-fly lookup (feature pooling + windows), ms.
    pub gpu_alt_lookup_ms: Option<f64>,
    /// GPU volume with f16 storage, ms.
    pub gpu_f16_volume_ms: Option<f64>,
    /// Largest `|f16 lookup − CPU f32 lookup|` over this shape.
    pub f16_lookup_max_abs_err: Option<f64>,
    /// Largest `|CPU f32 lookup|` (scale of the error above).
    pub lookup_max_abs: f64,
}

/// One volume kernel / workgroup of the sweep.
#[derive(Clone, Debug, Serialize)]
pub struct SweepReport {
    /// The kernel.
    pub kernel: VolumeKernelKind,
    /// Its workgroup `[WG_X, WG_Y]`.
    pub workgroup: [u32; 2],
    /// Volume time (minimum over the runs), ms.
    pub volume_ms: f64,
    /// Volume throughput, GFLOP/s.
    pub gflops: f64,
}

/// The whole benchmark.
#[derive(Clone, Debug, Serialize)]
pub struct CorrBenchReport {
    /// The adapter (`name (backend, type)`), or None when the GPU was skipped.
    pub adapter: Option<String>,
    /// Why the GPU was skipped, if it was.
    pub gpu_note: Option<String>,
    /// `timestamps` or `wall`.
    pub gpu_timing: Option<String>,
    /// rayon threads of the CPU backend.
    pub cpu_threads: usize,
    /// Levels and radius.
    pub config: CorrConfig,
    /// Best CPU volume GFLOP/s over the shapes.
    pub cpu_gflops: f64,
    /// Best raw faer GEMM GFLOP/s over the shapes.
    pub faer_gemm_gflops: f64,
    /// Best GPU volume GFLOP/s over the shapes.
    pub gpu_gflops: Option<f64>,
    /// The volume kernel and workgroup of the per-shape GPU figures (the adapter's default
    /// unless the options name one).
    pub gpu_volume_kernel: Option<(VolumeKernelKind, [u32; 2])>,
    /// The shape of [`Self::volume_sweep`].
    pub sweep_shape: BenchShape,
    /// GPU volume throughput per kernel and workgroup (empty without an adapter).
    pub volume_sweep: Vec<SweepReport>,
    /// Sweep entries the adapter cannot run, with the reason.
    pub sweep_skipped: Vec<String>,
    /// Per shape.
    pub shapes: Vec<ShapeReport>,
}

/// Process CPU time (user + system, all threads) in seconds, from `/proc/self/stat`.
pub fn process_cpu_secs() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the `(comm)` field; utime and stime are fields 14 and 15 of the line.
    let rest = stat.get(stat.rfind(')')? + 2..)?;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / USER_HZ)
}

/// Like [`min_secs`], also returning the mean process CPU time per timed run.
fn min_secs_cpu<T>(
    repeats: usize,
    mut f: impl FnMut() -> Result<T, CorrError>,
) -> Result<(f64, Option<f64>), CorrError> {
    f()?;
    let runs = repeats.max(1);
    let mut best = f64::INFINITY;
    let cpu0 = process_cpu_secs();
    for _ in 0..runs {
        let t0 = Instant::now();
        f()?;
        best = best.min(t0.elapsed().as_secs_f64());
    }
    let cpu = match (cpu0, process_cpu_secs()) {
        (Some(a), Some(b)) => Some((b - a) / runs as f64),
        _ => None,
    };
    Ok((best, cpu))
}

fn min_secs<T>(
    repeats: usize,
    mut f: impl FnMut() -> Result<T, CorrError>,
) -> Result<f64, CorrError> {
    f()?;
    let mut best = f64::INFINITY;
    for _ in 0..repeats.max(1) {
        let t0 = Instant::now();
        f()?;
        best = best.min(t0.elapsed().as_secs_f64());
    }
    Ok(best)
}

fn min_by<T>(
    repeats: usize,
    mut f: impl FnMut() -> Result<(T, f64), CorrError>,
) -> Result<(T, f64), CorrError> {
    let (mut out, _) = f()?;
    let mut best = f64::INFINITY;
    for _ in 0..repeats.max(1) {
        let (o, s) = f()?;
        if s < best {
            best = s;
        }
        out = o;
    }
    Ok((out, best))
}

fn gflops(shape: &BenchShape, secs: f64) -> f64 {
    let p = (shape.h * shape.w) as f64;
    2.0 * p * p * shape.d as f64 * shape.edges as f64 / secs / FLOPS_PER_GFLOP
}

/// Parses a shape list `EDGESxHxW[xD],...` (D defaults to [`DEFAULT_DIM`]), e.g.
/// `32x48x64,1x30x40`.
pub fn parse_shapes(list: &str) -> Result<Vec<BenchShape>, CorrError> {
    list.split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| {
            let bad = || CorrError::Config {
                field: "bench shape",
                value: t.to_string(),
                expected: "EDGESxHxW or EDGESxHxWxD with positive integers (D a multiple of 4)"
                    .to_string(),
            };
            let v: Vec<usize> = t
                .split('x')
                .map(|n| n.trim().parse::<usize>().map_err(|_| bad()))
                .collect::<Result<_, _>>()?;
            let shape = match v[..] {
                [edges, h, w] => BenchShape {
                    edges,
                    h,
                    w,
                    d: DEFAULT_DIM,
                },
                [edges, h, w, d] => BenchShape { edges, h, w, d },
                _ => return Err(bad()),
            };
            let ok = shape.edges > 0
                && shape.h > 0
                && shape.w > 0
                && shape.d > 0
                && shape.d.is_multiple_of(crate::corr::FEATURE_DIM_MULTIPLE);
            if ok { Ok(shape) } else { Err(bad()) }
        })
        .collect()
}

/// Runs the benchmark.
pub fn run(options: &BenchOptions) -> Result<CorrBenchReport, CorrError> {
    let cpu = CpuCorr::new(options.config)?;
    let (ctx, gpu_note) = if options.gpu {
        match GpuContext::new(&GpuOptions::default()) {
            Ok(c) => (Some(c), None),
            Err(e) => (None, Some(e.to_string())),
        }
    } else {
        (None, Some("GPU not requested".to_string()))
    };
    let gpu = match &ctx {
        Some(c) => Some(GpuCorr::new(
            c,
            options.config,
            options.gpu_options.clone(),
        )?),
        None => None,
    };
    let gpu_f16 = match &ctx {
        Some(c) => Some(GpuCorr::new(
            c,
            options.config,
            GpuCorrOptions {
                storage: VolumeStorage::F16,
                ..options.gpu_options.clone()
            },
        )?),
        None => None,
    };
    let mut timing = None;
    let mut shapes = Vec::with_capacity(options.shapes.len());
    for shape in &options.shapes {
        let (h, w, d) = (shape.h, shape.w, shape.d);
        let p = h * w;
        let feats = reference::random_features(BENCH_SEED, BENCH_FRAMES, h, w, d);
        let fmaps = FeatureMaps::new(&feats, BENCH_FRAMES, h, w, d)?;
        let edges: Vec<Edge> = (0..shape.edges)
            .map(|n| Edge::new(n % BENCH_FRAMES, (n + 1) % BENCH_FRAMES))
            .collect();
        let coords = bench_coords(shape.edges, h, w);
        // CPU.
        let mut pyr = CorrPyramid::zeros(0, h, w, options.config);
        let cpu_volume = min_secs(options.repeats, || {
            cpu.volume_into(&fmaps, &edges, &mut pyr)
        })?;
        let cpu_pool = min_secs(options.repeats, || {
            cpu.pool_into(&mut pyr);
            Ok(())
        })?;
        let mut out = vec![0.0f32; shape.edges * p * options.config.channels()];
        let (cpu_lookup, cpu_lookup_cpu) =
            min_secs_cpu(options.repeats, || cpu.lookup_into(&pyr, &coords, &mut out))?;
        let mut alt_out = vec![0.0f32; out.len()];
        let (cpu_alt, cpu_alt_cpu) = min_secs_cpu(options.repeats, || {
            cpu.lookup_alt_into(&fmaps, &edges, &coords, &mut alt_out)
        })?;
        drop(pyr);
        // faer's raw GEMM, same shape, same threads.
        let a = Mat::<f32>::from_fn(p, d, |r, c| feats[r * d + c]);
        let b = Mat::<f32>::from_fn(d, p, |r, c| feats[p * d + c * d + r]);
        let mut dst = Mat::<f32>::zeros(p, p);
        let faer_secs = min_secs(options.repeats, || {
            for _ in 0..shape.edges {
                matmul(
                    dst.as_mut(),
                    Accum::Replace,
                    a.as_ref(),
                    b.as_ref(),
                    1.0,
                    Par::rayon(0),
                );
            }
            Ok(())
        })?;
        drop(dst);
        let lookup_max_abs = out.iter().fold(0.0f64, |m, &v| m.max(f64::from(v).abs()));
        let mut report = ShapeReport {
            edges: shape.edges,
            h,
            w,
            d,
            cpu_gflops: gflops(shape, cpu_volume),
            faer_gemm_gflops: gflops(shape, faer_secs),
            cpu_vs_faer: faer_secs / cpu_volume,
            cpu_volume_ms: cpu_volume * MS_PER_SEC,
            cpu_pyramid_ms: cpu_pool * MS_PER_SEC,
            cpu_lookup_ms: cpu_lookup * MS_PER_SEC,
            cpu_alt_lookup_ms: cpu_alt * MS_PER_SEC,
            cpu_lookup_cpu_ms: cpu_lookup_cpu.map(|s| s * MS_PER_SEC),
            cpu_alt_lookup_cpu_ms: cpu_alt_cpu.map(|s| s * MS_PER_SEC),
            gpu_gflops: None,
            gpu_volume_ms: None,
            gpu_pyramid_ms: None,
            gpu_lookup_ms: None,
            gpu_alt_lookup_ms: None,
            gpu_f16_volume_ms: None,
            f16_lookup_max_abs_err: None,
            lookup_max_abs,
        };
        if let (Some(g), Some(g16)) = (&gpu, &gpu_f16) {
            let mut vol = f64::INFINITY;
            let mut pool = f64::INFINITY;
            let mut stamps = false;
            for _ in 0..=options.repeats.max(1) {
                let (pyr, t) = g.build_profiled(&fmaps, &edges)?;
                drop(pyr);
                vol = vol.min(t.volume_secs);
                pool = pool.min(t.pool_secs);
                stamps = t.from_timestamps;
            }
            let gpyr = g.build(&fmaps, &edges)?;
            let (_, look) = min_by(options.repeats, || {
                g.lookup_profiled(&gpyr, &coords)
                    .map(|(o, t)| (o, t.lookup_secs))
            })?;
            drop(gpyr);
            let (_, alt) = min_by(options.repeats, || {
                g.lookup_alt_profiled(&fmaps, &edges, &coords)
                    .map(|(o, t)| (o, t.pool_secs + t.lookup_secs))
            })?;
            let mut vol16 = f64::INFINITY;
            for _ in 0..=options.repeats.max(1) {
                let (pyr, t) = g16.build_profiled(&fmaps, &edges)?;
                drop(pyr);
                vol16 = vol16.min(t.volume_secs);
            }
            let p16 = g16.build(&fmaps, &edges)?;
            let out16 = g16.lookup(&p16, &coords)?;
            let err16 = out16
                .iter()
                .zip(&out)
                .fold(0.0f64, |m, (&x, &y)| m.max(f64::from(x - y).abs()));
            timing = Some(if stamps { "timestamps" } else { "wall" }.to_string());
            report.gpu_gflops = Some(gflops(shape, vol));
            report.gpu_volume_ms = Some(vol * MS_PER_SEC);
            report.gpu_pyramid_ms = Some(pool * MS_PER_SEC);
            report.gpu_lookup_ms = Some(look * MS_PER_SEC);
            report.gpu_alt_lookup_ms = Some(alt * MS_PER_SEC);
            report.gpu_f16_volume_ms = Some(vol16 * MS_PER_SEC);
            report.f16_lookup_max_abs_err = Some(err16);
        }
        tracing::info!(?report, "corr bench shape done");
        shapes.push(report);
    }
    let mut volume_sweep = Vec::new();
    let mut sweep_skipped = Vec::new();
    if let Some(c) = &ctx {
        let shape = &options.sweep_shape;
        let (h, w, d) = (shape.h, shape.w, shape.d);
        let feats = reference::random_features(BENCH_SEED, BENCH_FRAMES, h, w, d);
        let fmaps = FeatureMaps::new(&feats, BENCH_FRAMES, h, w, d)?;
        let edges: Vec<Edge> = (0..shape.edges)
            .map(|n| Edge::new(n % BENCH_FRAMES, (n + 1) % BENCH_FRAMES))
            .collect();
        for &(kernel, workgroup) in &options.volume_sweep {
            if kernel == VolumeKernelKind::TexRows32x8 && !tex_kernel_supported(c) {
                sweep_skipped.push(format!(
                    "{kernel:?} {workgroup:?}: the adapter has no subgroups of at least 8 lanes"
                ));
                continue;
            }
            let g = GpuCorr::new(
                c,
                options.config,
                GpuCorrOptions {
                    volume_kernel: kernel,
                    volume_workgroup: Some(workgroup),
                    ..options.gpu_options.clone()
                },
            )?;
            let mut vol = f64::INFINITY;
            for _ in 0..=options.repeats.max(1) {
                let (pyr, t) = g.build_profiled(&fmaps, &edges)?;
                drop(pyr);
                vol = vol.min(t.volume_secs);
            }
            let report = SweepReport {
                kernel,
                workgroup,
                volume_ms: vol * MS_PER_SEC,
                gflops: gflops(shape, vol),
            };
            tracing::info!(?report, "corr bench sweep done");
            volume_sweep.push(report);
        }
    }
    let best = |f: fn(&ShapeReport) -> Option<f64>| {
        shapes
            .iter()
            .filter_map(f)
            .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))))
    };
    Ok(CorrBenchReport {
        adapter: ctx.as_ref().map(|c| c.report().short()),
        gpu_note,
        gpu_timing: timing,
        cpu_threads: cpu.threads(),
        config: options.config,
        cpu_gflops: best(|s| Some(s.cpu_gflops)).unwrap_or(0.0),
        faer_gemm_gflops: best(|s| Some(s.faer_gemm_gflops)).unwrap_or(0.0),
        gpu_gflops: best(|s| s.gpu_gflops),
        gpu_volume_kernel: gpu.as_ref().map(|g| g.volume_kernel()),
        sweep_shape: options.sweep_shape,
        volume_sweep,
        sweep_skipped,
        shapes,
    })
}

impl CorrBenchReport {
    /// A plain-text table, one line per shape.
    pub fn table(&self) -> String {
        let mut s = format!(
            "corr bench: cpu threads {}, adapter {}, gpu timing {}\n",
            self.cpu_threads,
            self.adapter.as_deref().unwrap_or("none"),
            self.gpu_timing.as_deref().unwrap_or("-"),
        );
        s.push_str(
            "  E   HxW     D | cpu GF/s faer GF/s ratio | cpu vol  pyr   look   alt (ms) | gpu GF/s  vol    pyr    look   alt   f16vol (ms) f16 err\n",
        );
        let o = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1}"));
        for r in &self.shapes {
            s.push_str(&format!(
                "{:3} {:2}x{:<3} {:4} | {:8.1} {:9.1} {:5.2} | {:7.1} {:5.1} {:6.2} {:6.1} | {:>8} {:>6} {:>6} {:>6} {:>6} {:>6} {}\n",
                r.edges,
                r.h,
                r.w,
                r.d,
                r.cpu_gflops,
                r.faer_gemm_gflops,
                r.cpu_vs_faer,
                r.cpu_volume_ms,
                r.cpu_pyramid_ms,
                r.cpu_lookup_ms,
                r.cpu_alt_lookup_ms,
                o(r.gpu_gflops),
                o(r.gpu_volume_ms),
                o(r.gpu_pyramid_ms),
                o(r.gpu_lookup_ms),
                o(r.gpu_alt_lookup_ms),
                o(r.gpu_f16_volume_ms),
                r.f16_lookup_max_abs_err.map_or("-".to_string(), |v| format!("{v:.2e}")),
            ));
        }
        if let Some((k, wg)) = self.gpu_volume_kernel {
            s.push_str(&format!("gpu volume kernel {k:?} workgroup {wg:?}\n"));
        }
        if !self.volume_sweep.is_empty() {
            let sh = &self.sweep_shape;
            s.push_str(&format!(
                "volume kernel sweep at {} x {}x{}, D {}:\n",
                sh.edges, sh.h, sh.w, sh.d
            ));
            for note in &self.sweep_skipped {
                s.push_str(&format!("  skipped {note}\n"));
            }
            for r in &self.volume_sweep {
                s.push_str(&format!(
                    "  {:<11} {:>9} {:9.1} ms {:7.2} GFLOP/s\n",
                    format!("{:?}", r.kernel),
                    format!("{:?}", r.workgroup),
                    r.volume_ms,
                    r.gflops
                ));
            }
        }
        s
    }
}
