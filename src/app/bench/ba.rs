//! `densa bench ba`: timings of Gauss–Newton iterations on synthetic windows (DROID-style
//! local windows of 8, 16 and 32 keyframes with 4 edges per keyframe, at 40x30 and 64x48).
//!
//! Each case renders a [`crate::sim`] window, perturbs it (5 cm, 3°, ±20 % depth) and times
//! `iterations` Gauss–Newton iterations, `repeats` times from the same start; per-stage times
//! are the solver's own ([`crate::ba::BaTimings`]), the wall time includes everything. The median
//! over repeats is reported. With `gpu` set and an adapter available (`DENSA_ADAPTER` picks
//! one), the same solves run on the wgpu backend ([`crate::ba::gpu`]); GPU stage times are wall
//! times around each stage (dispatch, wait and readback), and `gpu_ms_per_iter` includes the
//! per-solve buffer setup. Without an adapter `gpu_ms_per_iter` is `null` and `adapter` says
//! why.

use crate::ba::cpu::solve;
use crate::ba::gpu::Reduction;
use crate::ba::problem::{BaConfig, BaError, BaTimings, DbaProblem};
use crate::gpu::{GpuContext, GpuOptions};
use crate::sim::ba_problem::{self, SyntheticOptions};
use serde::Serialize;
use std::time::Instant;

/// Edges per keyframe of the benchmark windows.
pub const EDGES_PER_KEYFRAME: usize = 4;
/// Sim frames between benchmark keyframes.
pub const BENCH_FRAME_STRIDE: usize = 3;
/// Seed of the perturbation.
const PERTURB_SEED: u64 = 17;
/// Camera-centre perturbation of the start, metres.
const PERTURB_M: f64 = 0.05;
/// Rotation perturbation of the start, degrees.
const PERTURB_DEG: f64 = 3.0;
/// Relative inverse-depth perturbation of the start.
const PERTURB_DISP: f64 = 0.2;
/// Milliseconds per second.
const MS_PER_SEC: f64 = 1e3;
/// The headline case: 16 keyframes at 40x30 (target: < 5 ms per iteration on 2 cores).
pub const HEADLINE: (usize, u32, u32) = (16, 40, 30);

/// One benchmark window.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct BaBenchCase {
    /// Keyframes.
    pub frames: usize,
    /// Grid width, pixels.
    pub width: u32,
    /// Grid height, pixels.
    pub height: u32,
}

/// What to run.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BaBenchOptions {
    /// Windows to time (default: 8, 16, 32 keyframes at 40x30 and 64x48).
    pub cases: Vec<BaBenchCase>,
    /// Gauss–Newton iterations per timed solve (default 2, DROID's count).
    pub iterations: usize,
    /// Timed solves per case; the median is reported (default 5).
    pub repeats: usize,
    /// Also time the wgpu backend when an adapter is available (default true).
    pub gpu: bool,
}

impl Default for BaBenchOptions {
    fn default() -> Self {
        let mut cases = Vec::new();
        for (width, height) in [(40, 30), (64, 48)] {
            for frames in [8, 16, 32] {
                cases.push(BaBenchCase {
                    frames,
                    width,
                    height,
                });
            }
        }
        Self {
            cases,
            iterations: crate::ba::problem::DROID_ITERATIONS,
            repeats: 5,
            gpu: true,
        }
    }
}

/// Per-iteration stage times, milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct StageSplit {
    /// Linearisation.
    pub linearize_ms: f64,
    /// Block sums and Schur complement.
    pub reduce_ms: f64,
    /// f64 Cholesky of the reduced system.
    pub solve_ms: f64,
    /// Back-substitution and retraction.
    pub backsub_ms: f64,
    /// Part of `reduce_ms` spent mapping edge blocks to pose-pair blocks on the host (f64).
    pub host_assemble_ms: f64,
}

/// Timings of one case, milliseconds per Gauss–Newton iteration.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BaBenchCaseReport {
    /// The window.
    pub case: BaBenchCase,
    /// Edges in the window.
    pub edges: usize,
    /// Wall time per iteration on the CPU backend (the whole solve, including input
    /// validation and the final cost evaluation, divided by the iterations).
    pub cpu_ms_per_iter: f64,
    /// Sum of the CPU stage times per iteration (one Gauss–Newton iteration proper).
    pub cpu_stage_ms_per_iter: f64,
    /// Wall time per iteration on the wgpu backend (`None`: no adapter or not requested).
    pub gpu_ms_per_iter: Option<f64>,
    /// The wgpu backend's split per iteration.
    pub gpu_split: Option<StageSplit>,
    /// The workgroup reduction `gpu_ms_per_iter` used (`subgroup` where the adapter has
    /// `SUBGROUP`, else `tree`).
    pub gpu_reduction: Option<String>,
    /// Wall time per iteration with the portable tree reduction, when `gpu_ms_per_iter` used
    /// the subgroup one (measured in the same run, for the ratio).
    pub gpu_tree_ms_per_iter: Option<f64>,
    /// Linearisation per iteration (CPU).
    pub linearize_ms: f64,
    /// Block sums and Schur complement per iteration (CPU).
    pub reduce_ms: f64,
    /// f64 Cholesky of the reduced system per iteration.
    pub solve_ms: f64,
    /// Back-substitution and retraction per iteration (CPU).
    pub backsub_ms: f64,
}

/// The benchmark report (`densa bench ba --json` prints it).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BaBenchReport {
    /// The GPU adapter used, or why none was.
    pub adapter: String,
    /// Rayon threads of the CPU backend.
    pub cpu_threads: usize,
    /// Headline ([`HEADLINE`]) CPU wall time per iteration, when that case ran.
    pub cpu_ms_per_iter: Option<f64>,
    /// Headline GPU time per iteration (`None`: no adapter or not requested).
    pub gpu_ms_per_iter: Option<f64>,
    /// Headline GPU split.
    pub gpu_split: Option<StageSplit>,
    /// Headline split: linearise.
    pub linearize_ms: Option<f64>,
    /// Headline split: reduce (block sums and Schur complement).
    pub reduce_ms: Option<f64>,
    /// Headline split: reduced solve.
    pub solve_ms: Option<f64>,
    /// Headline split: back-substitution and retraction.
    pub backsub_ms: Option<f64>,
    /// Every case.
    pub cases: Vec<BaBenchCaseReport>,
}

impl BaBenchReport {
    /// A plain-text table of the cases.
    pub fn table(&self) -> String {
        let mut s = format!(
            "adapter: {}\ncpu threads: {}\n{:>6} {:>7} {:>6} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10}\n",
            self.adapter,
            self.cpu_threads,
            "frames",
            "grid",
            "edges",
            "gpu ms/it",
            "gpu tree",
            "cpu ms/it",
            "cpu stages",
            "linearize",
            "reduce",
            "solve",
            "backsub"
        );
        for c in &self.cases {
            s.push_str(&format!(
                "{:>6} {:>7} {:>6} {:>10} {:>10} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>10.3}\n",
                c.case.frames,
                format!("{}x{}", c.case.width, c.case.height),
                c.edges,
                c.gpu_ms_per_iter
                    .map_or_else(|| "-".to_string(), |g| format!("{g:.3}")),
                c.gpu_tree_ms_per_iter
                    .map_or_else(|| "-".to_string(), |g| format!("{g:.3}")),
                c.cpu_ms_per_iter,
                c.cpu_stage_ms_per_iter,
                c.linearize_ms,
                c.reduce_ms,
                c.solve_ms,
                c.backsub_ms
            ));
        }
        s
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Median wall time per iteration and median stage split of `repeats` solves.
fn time_solves(
    problem: &DbaProblem,
    repeats: usize,
    mut run: impl FnMut(&mut DbaProblem) -> Result<(usize, BaTimings), BaError>,
) -> Result<(f64, StageSplit), BaError> {
    // One untimed warm-up solve (allocator, thread pool, pipeline cache).
    run(&mut problem.clone())?;
    let (mut wall, mut lin, mut red, mut sol, mut back, mut host) = (
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
    );
    for _ in 0..repeats {
        let mut p = problem.clone();
        let t = Instant::now();
        let (iterations, timings) = run(&mut p)?;
        let it = iterations.max(1) as f64;
        wall.push(t.elapsed().as_secs_f64() * MS_PER_SEC / it);
        lin.push(timings.linearize_ms / it);
        red.push(timings.reduce_ms / it);
        sol.push(timings.solve_ms / it);
        back.push(timings.backsub_ms / it);
        host.push(timings.host_assemble_ms / it);
    }
    Ok((
        median(&mut wall),
        StageSplit {
            linearize_ms: median(&mut lin),
            reduce_ms: median(&mut red),
            solve_ms: median(&mut sol),
            backsub_ms: median(&mut back),
            host_assemble_ms: median(&mut host),
        },
    ))
}

/// Runs the benchmark.
pub fn run(options: &BaBenchOptions) -> Result<BaBenchReport, BaError> {
    if options.iterations == 0 || options.repeats == 0 {
        return Err(BaError::InvalidValue {
            context: "config",
            field: "iterations / repeats",
            index: 0,
            expected: "at least 1 each",
            value: format!("{} / {}", options.iterations, options.repeats),
        });
    }
    let config = BaConfig {
        iterations: options.iterations,
        pose_step_tolerance: 0.0,
        disp_step_tolerance: 0.0,
        ..BaConfig::default()
    };
    let (ctx, adapter) = if options.gpu {
        match GpuContext::new(&GpuOptions::default()) {
            Ok(ctx) => {
                let name = ctx.report().short();
                (Some(ctx), name)
            }
            Err(e) => (None, format!("none ({e})")),
        }
    } else {
        (None, "none (GPU not requested)".to_string())
    };
    let mut cases = Vec::new();
    for case in &options.cases {
        let mut s = ba_problem::build(&SyntheticOptions {
            frames: case.frames,
            frame_stride: BENCH_FRAME_STRIDE,
            width: case.width,
            height: case.height,
            edge_count: Some(EDGES_PER_KEYFRAME * case.frames),
            ..SyntheticOptions::default()
        })
        .map_err(|e| BaError::Unsupported(format!("benchmark window: {e}")))?;
        ba_problem::perturb(
            &mut s.problem,
            PERTURB_M,
            PERTURB_DEG.to_radians(),
            PERTURB_DISP,
            PERTURB_SEED,
        );
        let (cpu_ms, cpu) = time_solves(&s.problem, options.repeats, |p| {
            solve(p, &config).map(|r| (r.iterations, r.timings))
        })?;
        let time_gpu = |ctx: &GpuContext, reduction: Reduction| {
            time_solves(&s.problem, options.repeats, |p| {
                crate::ba::gpu::solve_with(ctx, p, &config, reduction)
                    .map(|r| (r.iterations, r.timings))
            })
        };
        let (gpu, gpu_reduction, gpu_tree) = match &ctx {
            Some(ctx) => {
                let reduction = Reduction::Auto.resolve(ctx)?;
                let gpu = time_gpu(ctx, reduction)?;
                let tree = match reduction {
                    Reduction::Subgroup => Some(time_gpu(ctx, Reduction::Tree)?.0),
                    _ => None,
                };
                (Some(gpu), Some(reduction.as_str().to_string()), tree)
            }
            None => (None, None, None),
        };
        cases.push(BaBenchCaseReport {
            case: *case,
            edges: s.problem.edges.len(),
            cpu_ms_per_iter: cpu_ms,
            cpu_stage_ms_per_iter: cpu.linearize_ms + cpu.reduce_ms + cpu.solve_ms + cpu.backsub_ms,
            gpu_ms_per_iter: gpu.map(|g| g.0),
            gpu_split: gpu.map(|g| g.1),
            gpu_reduction,
            gpu_tree_ms_per_iter: gpu_tree,
            linearize_ms: cpu.linearize_ms,
            reduce_ms: cpu.reduce_ms,
            solve_ms: cpu.solve_ms,
            backsub_ms: cpu.backsub_ms,
        });
    }
    let head = cases
        .iter()
        .find(|c| (c.case.frames, c.case.width, c.case.height) == HEADLINE);
    Ok(BaBenchReport {
        adapter,
        cpu_threads: rayon::current_num_threads(),
        cpu_ms_per_iter: head.map(|c| c.cpu_ms_per_iter),
        gpu_ms_per_iter: head.and_then(|c| c.gpu_ms_per_iter),
        gpu_split: head.and_then(|c| c.gpu_split),
        linearize_ms: head.map(|c| c.linearize_ms),
        reduce_ms: head.map(|c| c.reduce_ms),
        solve_ms: head.map(|c| c.solve_ms),
        backsub_ms: head.map(|c| c.backsub_ms),
        cases,
    })
}
