//! Each dense-BA WGSL kernel against its CPU twin, one kernel at a time: the kernel's inputs
//! are written from the f64 CPU stages (rounded to f32), the kernel runs alone, and its outputs
//! are compared with the CPU twin's. Skips without an adapter unless `DENSA_REQUIRE_GPU=1`; on
//! lavapipe:
//! `VK_DRIVER_FILES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json DENSA_REQUIRE_GPU=1 cargo test --test ba_kernels`.
//!
//! Tolerances are relative to the largest magnitude of the compared quantity over the case
//! (`|gpu − cpu| ≤ tol · max |cpu|`): the kernels compute in f32 (unit roundoff 6e-8) from
//! inputs rounded to f32, and the residual `p* − proj(q)` loses digits to cancellation, so the
//! per-pixel terms carry about 1e-5 relative error and sums over a frame's pixels a little
//! more.

use densa::ba::cpu::CpuKernels;
use densa::ba::gpu::{BLOCK_LEN, PAIR_LEN, PIXEL_LEN, Reduction, WgpuKernels, unpack_block};
use densa::ba::linearize::{Linearization, linearize};
use densa::ba::retract::retract;
use densa::ba::schur::{
    ReducedSystem, Step, back_substitute, cholesky_solve, frame_schur, pose_step, reduce,
    source_ranges,
};
use densa::ba::solver::BaKernels;
use densa::ba::{BaConfig, DbaProblem};
use densa::gpu::GpuContext;
use densa::gpu::test_support::context_or_skip;
use densa::sim::ba_problem::{self, SyntheticOptions};

/// `ba_linearize.wgsl`: per-pixel `e_K`, `c`, `w` (one pixel's f32 arithmetic).
const PIXEL_TOL: f64 = 1e-4;
/// `ba_linearize.wgsl`: the workgroup partial sums of `H_K`, `v_K` and the cost, summed over
/// the workgroups (sums of up to 64 pixels in f32).
const EDGE_SUM_TOL: f64 = 1e-5;
/// `ba_accum.wgsl`: sums of the partials in f32 against the f64 sum of the same f32 values.
const ACCUM_TOL: f64 = 1e-6;
/// `ba_depth.wgsl`: `C`, `w` summed over a frame's edges in f32.
const DEPTH_TOL: f64 = 1e-5;
/// `ba_schur.wgsl`: `M_ab`, `r_a` summed over a frame's pixels in f32.
const SCHUR_TOL: f64 = 1e-5;
/// `ba_backsub.wgsl`: `Δd` (a short f32 sum, then a division).
const BACKSUB_TOL: f64 = 5e-5;
/// `ba_retract.wgsl`: `max(d + Δd, min_disp)` in f32.
const RETRACT_TOL: f64 = 1e-6;

/// A named problem and configuration.
struct Case {
    label: &'static str,
    problem: DbaProblem,
    config: BaConfig,
}

/// Stereo, RGB-D with Huber weighting, and a 7x5 grid (a pixel count that is not a multiple of
/// the workgroup size) with masked pixels; all perturbed away from the truth.
fn cases() -> Vec<Case> {
    let build = |options: SyntheticOptions, seed| {
        let mut s = ba_problem::build(&options).unwrap();
        ba_problem::perturb(&mut s.problem, 0.05, 3f64.to_radians(), 0.2, seed);
        s.problem
    };
    let stereo = build(
        SyntheticOptions {
            stereo: true,
            ..SyntheticOptions::default()
        },
        3,
    );
    let rgbd = build(
        SyntheticOptions {
            rgbd_alpha: Some(0.05),
            ..SyntheticOptions::default()
        },
        4,
    );
    let mut small = build(
        SyntheticOptions {
            width: 7,
            height: 5,
            ..SyntheticOptions::default()
        },
        5,
    );
    small.pixel_mask = Some((0..small.disps.len()).map(|k| k % 5 != 2).collect());
    vec![
        Case {
            label: "stereo",
            problem: stereo,
            config: BaConfig::default(),
        },
        Case {
            label: "rgbd huber",
            problem: rgbd,
            config: BaConfig {
                huber_px: Some(0.5),
                ..BaConfig::default()
            },
        },
        Case {
            label: "mono 7x5 masked",
            problem: small,
            config: BaConfig::default(),
        },
    ]
}

/// The workgroup reductions the adapter supports.
fn reductions(ctx: &GpuContext) -> Vec<Reduction> {
    let mut out = vec![Reduction::Tree];
    if ctx.has_features(wgpu::Features::SUBGROUP) {
        out.push(Reduction::Subgroup);
    } else {
        println!("adapter has no SUBGROUP: the subgroup kernels are not exercised");
    }
    out
}

/// Asserts `|gpu − cpu| ≤ tol · max |cpu|` over the whole slice (and that the reference is not
/// trivially zero).
fn assert_close(label: &str, what: &str, gpu: &[f64], cpu: &[f64], tol: f64) {
    assert_eq!(gpu.len(), cpu.len(), "{label}: {what} lengths");
    let scale = cpu.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    assert!(scale > 0.0, "{label}: {what} is all zero");
    let (worst, at) = gpu
        .iter()
        .zip(cpu)
        .map(|(g, c)| (g - c).abs())
        .enumerate()
        .fold(
            (0.0_f64, 0),
            |(m, i), (k, d)| if d > m { (d, k) } else { (m, i) },
        );
    println!("{label}: {what} max rel diff {:.2e}", worst / scale);
    assert!(
        worst <= tol * scale,
        "{label}: {what} differs at {at}: gpu {} cpu {} (|diff| {worst:.3e} > {tol:e} · {scale:.3e})",
        gpu[at],
        cpu[at]
    );
}

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

/// `[E, H, W, 8]` `e_K, c, w` of a CPU linearisation, in the kernels' layout.
fn pixel_terms(lin: &Linearization) -> Vec<f32> {
    let mut out = Vec::with_capacity(lin.c.len() * PIXEL_LEN);
    for ((ek, c), w) in lin.e_k.iter().zip(&lin.c).zip(&lin.w) {
        out.extend(ek.iter().map(|&v| v as f32));
        out.push(*c as f32);
        out.push(*w as f32);
    }
    out
}

/// `[N, H, W, 2]` `(C, w)` of a CPU reduction, in the kernels' layout.
fn depth_terms(sys: &ReducedSystem) -> Vec<f32> {
    sys.c
        .iter()
        .zip(&sys.w)
        .flat_map(|(&c, &w)| [c as f32, w as f32])
        .collect()
}

/// The CPU stages at the problem's estimate: linearisation and reduced system.
fn cpu_reduced(case: &Case) -> (Linearization, ReducedSystem) {
    let lin = linearize(&case.problem, &case.config);
    let sys = reduce(&case.problem, &case.config, &lin);
    (lin, sys)
}

#[test]
fn linearize_kernel_matches_cpu_linearization() {
    let Some(ctx) = context_or_skip("linearize_kernel_matches_cpu_linearization") else {
        return;
    };
    for reduction in reductions(&ctx) {
        for case in cases() {
            let label = format!("{} ({})", case.label, reduction.as_str());
            let (p, config) = (&case.problem, &case.config);
            let lin = linearize(p, config);
            let mut k = WgpuKernels::new(&ctx, p, config, reduction).unwrap();
            k.upload_geometry(p).unwrap();
            k.run_linearize().unwrap();
            let pixel_out = k.buffers.pixel_out.read(&ctx).unwrap();
            let partials = k.buffers.partials.read(&ctx).unwrap();

            let gpu = |c: usize| -> Vec<f64> {
                pixel_out
                    .chunks_exact(PIXEL_LEN)
                    .map(|px| f64::from(px[c]))
                    .collect()
            };
            for c in 0..6 {
                let cpu: Vec<f64> = lin.e_k.iter().map(|ek| ek[c]).collect();
                assert_close(&label, &format!("e_K[{c}]"), &gpu(c), &cpu, PIXEL_TOL);
            }
            assert_close(&label, "c", &gpu(6), &lin.c, PIXEL_TOL);
            assert_close(&label, "w", &gpu(7), &lin.w, PIXEL_TOL);

            // Per-edge sums of the workgroup partials against the CPU's per-edge blocks.
            let groups = k.params().groups as usize;
            let mut h = Vec::new();
            let mut v = Vec::new();
            let mut cost = Vec::new();
            let (mut h_cpu, mut v_cpu, mut cost_cpu) = (Vec::new(), Vec::new(), Vec::new());
            for (e, block) in lin.blocks.iter().enumerate() {
                let mut sum = [0.0_f64; BLOCK_LEN];
                for g in 0..groups {
                    let base = (e * groups + g) * BLOCK_LEN;
                    for (s, x) in sum.iter_mut().zip(&partials[base..base + BLOCK_LEN]) {
                        *s += f64::from(*x);
                    }
                }
                h.extend_from_slice(&sum[..21]);
                v.extend_from_slice(&sum[21..27]);
                cost.push(sum[27]);
                for a in 0..6 {
                    for b in a..6 {
                        h_cpu.push(block.h[a][b]);
                    }
                }
                v_cpu.extend_from_slice(&block.v);
                cost_cpu.push(block.cost);
            }
            assert_close(&label, "H_K", &h, &h_cpu, EDGE_SUM_TOL);
            assert_close(&label, "v_K", &v, &v_cpu, EDGE_SUM_TOL);
            assert_close(&label, "cost", &cost, &cost_cpu, EDGE_SUM_TOL);
        }
    }
}

#[test]
fn accum_kernel_sums_the_partials() {
    let Some(ctx) = context_or_skip("accum_kernel_sums_the_partials") else {
        return;
    };
    for case in cases() {
        let (p, config) = (&case.problem, &case.config);
        let k = WgpuKernels::new(&ctx, p, config, Reduction::Tree).unwrap();
        let (edges, groups) = (p.edges.len(), k.params().groups as usize);
        // Given partials of both signs and varied magnitudes.
        let partials: Vec<f32> = (0..edges * groups * BLOCK_LEN)
            .map(|i| (((i * 37) % 101) as f32 - 50.0) * 0.0137 * (1.0 + (i % 7) as f32))
            .collect();
        k.buffers.partials.write(&ctx, &partials).unwrap();
        k.run_accum().unwrap();
        let blocks = f64s(&k.buffers.blocks.read(&ctx).unwrap());
        // The twin: the same per-edge sum over the workgroups, in f64.
        let mut cpu = vec![0.0_f64; edges * BLOCK_LEN];
        for e in 0..edges {
            for g in 0..groups {
                for c in 0..BLOCK_LEN {
                    cpu[e * BLOCK_LEN + c] += f64::from(partials[(e * groups + g) * BLOCK_LEN + c]);
                }
            }
        }
        assert_close(case.label, "blocks", &blocks, &cpu, ACCUM_TOL);
        // The host's unpacking gives the symmetric K-space block.
        let (h, _) = unpack_block(&k.buffers.blocks.read(&ctx).unwrap()[..BLOCK_LEN]);
        for (a, row) in h.iter().enumerate() {
            for (b, v) in row.iter().enumerate() {
                assert_eq!(*v, h[b][a]);
            }
        }
    }
}

#[test]
fn depth_kernel_matches_cpu_depth_terms() {
    let Some(ctx) = context_or_skip("depth_kernel_matches_cpu_depth_terms") else {
        return;
    };
    for case in cases() {
        let (p, config) = (&case.problem, &case.config);
        let (lin, sys) = cpu_reduced(&case);
        let k = WgpuKernels::new(&ctx, p, config, Reduction::Tree).unwrap();
        k.buffers.pixel_out.write(&ctx, &pixel_terms(&lin)).unwrap();
        k.run_depth().unwrap();
        let cw = f64s(&k.buffers.cw.read(&ctx).unwrap());
        let c: Vec<f64> = cw.iter().step_by(2).copied().collect();
        let w: Vec<f64> = cw.iter().skip(1).step_by(2).copied().collect();
        assert_close(case.label, "C", &c, &sys.c, DEPTH_TOL);
        assert_close(case.label, "w", &w, &sys.w, DEPTH_TOL);
        for (k, (g, cpu)) in c.iter().zip(&sys.c).enumerate() {
            assert_eq!(
                *g == 0.0,
                *cpu == 0.0,
                "{}: C at {k} is a variable on one side only",
                case.label
            );
        }
    }
}

#[test]
fn schur_kernel_matches_cpu_frame_sums() {
    let Some(ctx) = context_or_skip("schur_kernel_matches_cpu_frame_sums") else {
        return;
    };
    for reduction in reductions(&ctx) {
        for case in cases() {
            let label = format!("{} ({})", case.label, reduction.as_str());
            let (p, config) = (&case.problem, &case.config);
            let (lin, sys) = cpu_reduced(&case);
            let k = WgpuKernels::new(&ctx, p, config, reduction).unwrap();
            assert!(!k.pairs().is_empty(), "{label}: no Schur pairs");
            k.buffers.pixel_out.write(&ctx, &pixel_terms(&lin)).unwrap();
            k.buffers.cw.write(&ctx, &depth_terms(&sys)).unwrap();
            k.run_schur().unwrap();
            let out = f64s(&k.buffers.pair_out.read(&ctx).unwrap());

            let hw = p.pixels();
            let mut m_cpu = Vec::new();
            let mut r_cpu = Vec::new();
            let mut pairs = Vec::new();
            for (frame, &range) in source_ranges(p).iter().enumerate() {
                let fs = frame_schur(&lin, hw, frame, range, &sys.c, &sys.w);
                for (a, b, m) in &fs.pairs {
                    pairs.push((*a, *b));
                    m_cpu.extend(m.iter().flatten());
                    let r = fs.rhs.iter().find(|(e, _)| e == a).unwrap().1;
                    r_cpu.extend_from_slice(&r);
                }
            }
            assert_eq!(pairs, k.pairs(), "{label}: pair order");
            let m_gpu: Vec<f64> = out
                .chunks_exact(PAIR_LEN)
                .flat_map(|d| d[..36].to_vec())
                .collect();
            let r_gpu: Vec<f64> = out
                .chunks_exact(PAIR_LEN)
                .flat_map(|d| d[36..].to_vec())
                .collect();
            assert_close(&label, "M_ab", &m_gpu, &m_cpu, SCHUR_TOL);
            assert_close(&label, "r_a", &r_gpu, &r_cpu, SCHUR_TOL);
        }
    }
}

/// The CPU pose step of the case (the reduced system solved in f64).
fn cpu_pose_step(sys: &ReducedSystem) -> Vec<[f64; 6]> {
    let x = cholesky_solve(&sys.s, &sys.rhs).unwrap();
    pose_step(&sys.index, &x)
}

#[test]
fn backsub_kernel_matches_cpu_back_substitution() {
    let Some(ctx) = context_or_skip("backsub_kernel_matches_cpu_back_substitution") else {
        return;
    };
    for case in cases() {
        let (p, config) = (&case.problem, &case.config);
        let (lin, sys) = cpu_reduced(&case);
        let poses = cpu_pose_step(&sys);
        let cpu = back_substitute(p, &lin, &sys, &poses);
        let mut k = WgpuKernels::new(&ctx, p, config, Reduction::Tree).unwrap();
        k.upload_geometry(p).unwrap();
        k.buffers.pixel_out.write(&ctx, &pixel_terms(&lin)).unwrap();
        k.buffers.cw.write(&ctx, &depth_terms(&sys)).unwrap();
        // The stage: y_e on the host, then the kernel alone.
        let gpu = k.back_substitute(p, &poses).unwrap();
        assert_close(case.label, "Δd", &gpu, &cpu, BACKSUB_TOL);
        // Nothing is applied by back-substitution.
        let disps = f64s(&k.buffers.disps.read(&ctx).unwrap());
        let uploaded: Vec<f64> = p.disps.iter().map(|&d| f64::from(d as f32)).collect();
        assert_eq!(disps, uploaded, "{}: disps changed", case.label);
    }
}

#[test]
fn retract_kernel_matches_cpu_retraction() {
    let Some(ctx) = context_or_skip("retract_kernel_matches_cpu_retraction") else {
        return;
    };
    for case in cases() {
        let (p, config) = (&case.problem, &case.config);
        let (lin, sys) = cpu_reduced(&case);
        let poses = cpu_pose_step(&sys);
        let mut dd = back_substitute(p, &lin, &sys, &poses);
        // Some steps far below `min_disp`, so that the clamp is exercised.
        for (k, d) in dd.iter_mut().enumerate() {
            if k % 11 == 0 && sys.c[k] > 0.0 {
                *d = -10.0;
            }
        }
        let mut cpu = p.clone();
        retract(
            &mut cpu,
            &Step {
                poses: vec![[0.0; 6]; p.num_frames()],
                disps: dd.clone(),
            },
            config.min_disp,
        );
        let k = WgpuKernels::new(&ctx, p, config, Reduction::Tree).unwrap();
        k.buffers.cw.write(&ctx, &depth_terms(&sys)).unwrap();
        let delta: Vec<f32> = dd.iter().map(|&v| v as f32).collect();
        k.buffers.delta.write(&ctx, &delta).unwrap();
        k.run_retract_depths().unwrap();
        let gpu = f64s(&k.buffers.disps.read(&ctx).unwrap());
        assert_close(case.label, "d", &gpu, &cpu.disps, RETRACT_TOL);
        let clamped = gpu
            .iter()
            .filter(|&&d| d == f64::from(config.min_disp as f32))
            .count();
        assert!(clamped > 0, "{}: no depth was clamped", case.label);
        // Depths that are not variables keep their value.
        for (k, (g, d)) in gpu.iter().zip(&p.disps).enumerate() {
            if sys.c[k] <= 0.0 {
                assert_eq!(
                    *g,
                    f64::from(*d as f32),
                    "{}: fixed depth {k} moved",
                    case.label
                );
            }
        }
    }
}

#[test]
fn cpu_kernels_return_the_twins_values() {
    // The CPU backend's stages give exactly the values of the twins the kernels are compared
    // with above.
    for case in cases() {
        let (p, config) = (&case.problem, &case.config);
        let (lin, sys) = cpu_reduced(&case);
        let mut ws = Linearization::default();
        let mut k = CpuKernels::new(&mut ws);
        k.linearize(p, config).unwrap();
        k.reduce(p, config).unwrap();
        let poses = cpu_pose_step(&sys);
        assert_eq!(k.assemble(p, config).unwrap().s, sys.s.as_slice());
        assert_eq!(
            k.back_substitute(p, &poses).unwrap(),
            back_substitute(p, &lin, &sys, &poses)
        );
    }
}
