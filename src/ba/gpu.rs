//! The wgpu backend of dense bundle adjustment: f32 kernels for the per-pixel work, the
//! reduced pose system in f64 on the host.
//!
//! Per iteration (buffers keep the `[E, H, W, …]` layouts of [`super::problem`]):
//! 1. host (f64 → f32): per-edge `[R | t]` of `G_ij = C G_j G_i⁻¹`;
//! 2. `ba_linearize.wgsl`: residuals, `K`, `J_z`, per-pixel `e_K, c, w`, and per-workgroup
//!    partial sums of `H_K`, `v_K`, cost (workgroup sums, see [`Reduction`]);
//! 3. `ba_accum.wgsl`: per-edge blocks = Σ of the partials (a fixed-order gather, no atomics);
//! 4. `ba_depth.wgsl`: `C`, `w` per source pixel, gathered over the frame's edges via CSR;
//! 5. `ba_schur.wgsl`: `M_ab`, `r_a` per pair of edges out of the same frame;
//! 6. host (f64): `A_aᵀ H_K A_b` and `A_sᵀ M_ab A_t` summed per pose pair
//!    ([`super::schur::assemble_pose_blocks`], [`super::schur::apply_schur_sums`]), damping,
//!    Cholesky with faer; a failed factorisation ends the solve with
//!    [`super::BaStatus::CholeskyFailed`];
//! 7. `ba_backsub.wgsl`: `Δd = C⁻¹ (w − Eᵀ Δξ)` and `d ← max(d + Δd, min_disp)`;
//!    the poses are retracted on the host in f64 (`G ← Exp(Δξ) G`).
//!
//! The costs in [`super::BaReport`] are evaluated in f64 on the host
//! ([`super::linearize::cost`]). No reduction uses float atomics: the workgroup sums of steps 2
//! and 5 are a tree in workgroup memory, or `subgroupAdd` where the adapter has
//! `wgpu::Features::SUBGROUP` ([`Reduction`]; the WGSL is `shaders/common/reduce_*.wgsl`).
//! Differentiation ([`super::grad`]) is CPU only.
//! Agreement with the CPU backend is tested in `tests/ba_gpu.rs` (f32 tolerances).

use super::BaBackend;
use super::linearize::{EdgeGeometry, cost};
use super::problem::{BaConfig, BaError, BaReport, BaStatus, BaTimings, DbaProblem};
use super::schur::{
    PoseIndex, a_v, apply_schur_sums, assemble_pose_blocks, cholesky_solve, depth_is_variable,
    pose_step, schur_pairs,
};
use crate::geometry::{Mat6, Vec6};
use crate::gpu::gpu_data::BaParams;
use crate::gpu::{BindingKind, GpuBuffer, GpuContext, KernelSpec, ShaderId, UniformBuffer};
use std::time::Instant;

/// Workgroup size of every ba kernel. Keep in sync with `BA_WG_SIZE` in `shaders/ba_*.wgsl`.
pub const BA_WG_SIZE: u32 = 64;
/// Floats per edge block: upper `H_K` (21), `v_K` (6), cost (1). Keep in sync with WGSL.
pub const BLOCK_LEN: usize = 28;
/// Floats per edge and pixel: `e_K` (6), `c`, `w`. Keep in sync with WGSL.
pub const PIXEL_LEN: usize = 8;
/// Floats per Schur pair: `M_ab` (36), `r_a` (6). Keep in sync with WGSL.
pub const PAIR_LEN: usize = 42;
/// Milliseconds per second.
const MS_PER_SEC: f64 = 1e3;

use BindingKind::{StorageRead as R, StorageReadWrite as RW, Uniform as U};

/// `ba_linearize.wgsl:ba_linearize`.
pub const BA_LINEARIZE: KernelSpec = KernelSpec {
    shader: ShaderId::BaLinearize,
    entry: "ba_linearize",
    bindings: &[U, R, R, R, R, R, RW, RW],
};
/// `ba_linearize.wgsl:ba_linearize` with the subgroup reduction.
pub const BA_LINEARIZE_SUBGROUP: KernelSpec = KernelSpec {
    shader: ShaderId::BaLinearizeSubgroup,
    ..BA_LINEARIZE
};
/// `ba_accum.wgsl:ba_accum_edges`.
pub const BA_ACCUM: KernelSpec = KernelSpec {
    shader: ShaderId::BaAccum,
    entry: "ba_accum_edges",
    bindings: &[U, R, RW],
};
/// `ba_depth.wgsl:ba_depth_terms`.
pub const BA_DEPTH: KernelSpec = KernelSpec {
    shader: ShaderId::BaDepth,
    entry: "ba_depth_terms",
    bindings: &[U, R, R, R, R, R, R, RW],
};
/// `ba_schur.wgsl:ba_schur_pairs`.
pub const BA_SCHUR: KernelSpec = KernelSpec {
    shader: ShaderId::BaSchur,
    entry: "ba_schur_pairs",
    bindings: &[U, R, R, R, R, RW],
};
/// `ba_schur.wgsl:ba_schur_pairs` with the subgroup reduction.
pub const BA_SCHUR_SUBGROUP: KernelSpec = KernelSpec {
    shader: ShaderId::BaSchurSubgroup,
    ..BA_SCHUR
};
/// `ba_backsub.wgsl:ba_backsub`.
pub const BA_BACKSUB: KernelSpec = KernelSpec {
    shader: ShaderId::BaBacksub,
    entry: "ba_backsub",
    bindings: &[U, R, R, R, R, RW, RW],
};

/// How the kernels sum over a workgroup.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Reduction {
    /// `subgroupAdd` where the adapter has `SUBGROUP`, else the tree.
    #[default]
    Auto,
    /// A tree in workgroup memory (portable; 7 barriers).
    Tree,
    /// `subgroupAdd` per subgroup, then one fixed-order pass (2 barriers); an error on an
    /// adapter without `SUBGROUP`.
    Subgroup,
}

impl Reduction {
    /// The concrete choice on `ctx` (never `Auto`).
    pub fn resolve(self, ctx: &GpuContext) -> Result<Reduction, BaError> {
        let has = ctx.has_features(wgpu::Features::SUBGROUP);
        match self {
            Self::Auto if has => Ok(Self::Subgroup),
            Self::Auto => Ok(Self::Tree),
            Self::Subgroup if !has => Err(BaError::Gpu(crate::gpu::GpuError::MissingFeatures {
                adapter: ctx.info.name.clone(),
                missing: "SUBGROUP".into(),
            })),
            other => Ok(other),
        }
    }

    /// `tree` or `subgroup` (`auto` before [`Self::resolve`]).
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Tree => "tree",
            Self::Subgroup => "subgroup",
        }
    }
}

/// The wgpu backend on a device context.
#[derive(Debug)]
pub struct WgpuBackend<'a> {
    ctx: &'a GpuContext,
    reduction: Reduction,
}

impl<'a> WgpuBackend<'a> {
    /// The backend on `ctx` (pipelines are built on first use and cached in the context),
    /// with [`Reduction::Auto`].
    pub fn new(ctx: &'a GpuContext) -> Self {
        Self {
            ctx,
            reduction: Reduction::Auto,
        }
    }

    /// The same with an explicit workgroup reduction.
    pub fn with_reduction(ctx: &'a GpuContext, reduction: Reduction) -> Self {
        Self { ctx, reduction }
    }
}

impl BaBackend for WgpuBackend<'_> {
    fn name(&self) -> &str {
        "wgpu"
    }

    fn solve(&self, problem: &mut DbaProblem, config: &BaConfig) -> Result<BaReport, BaError> {
        solve_with(self.ctx, problem, config, self.reduction)
    }
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * MS_PER_SEC
}

fn to_u32(label: &'static str, v: usize) -> Result<u32, BaError> {
    u32::try_from(v).map_err(|_| BaError::InvalidValue {
        context: "problem",
        field: label,
        index: 0,
        expected: "a size that fits in u32 for the GPU",
        value: v.to_string(),
    })
}

fn f32s(v: impl IntoIterator<Item = f64>) -> Vec<f32> {
    v.into_iter().map(|x| x as f32).collect()
}

/// Unpacks `[upper H_K (21), v_K (6), cost]` into f64 blocks.
fn unpack_block(b: &[f32]) -> (Mat6, Vec6) {
    let mut h = [[0.0; 6]; 6];
    let mut t = 0;
    for a in 0..6 {
        for c in a..6 {
            h[a][c] = f64::from(b[t]);
            h[c][a] = f64::from(b[t]);
            t += 1;
        }
    }
    let v = std::array::from_fn(|k| f64::from(b[21 + k]));
    (h, v)
}

/// Runs up to `config.iterations` iterations on the GPU; see the module docs.
pub fn solve(
    ctx: &GpuContext,
    problem: &mut DbaProblem,
    config: &BaConfig,
) -> Result<BaReport, BaError> {
    solve_with(ctx, problem, config, Reduction::Auto)
}

/// [`solve`] with an explicit workgroup [`Reduction`].
pub fn solve_with(
    ctx: &GpuContext,
    problem: &mut DbaProblem,
    config: &BaConfig,
    reduction: Reduction,
) -> Result<BaReport, BaError> {
    let subgroup = reduction.resolve(ctx)? == Reduction::Subgroup;
    problem.validate()?;
    config.validate()?;
    let n = problem.num_frames();
    let hw = problem.pixels();
    let ne = problem.edges.len();
    let index = PoseIndex::new(problem);
    let pairs = if !problem.fix_depths && index.free > 0 {
        schur_pairs(problem)
    } else {
        Vec::new()
    };
    let groups = hw.div_ceil(BA_WG_SIZE as usize);
    let k = problem.intrinsics;
    let params = BaParams {
        edges: to_u32("edges", ne)?,
        pixels: to_u32("pixels", hw)?,
        width: to_u32("width", problem.width)?,
        frames: to_u32("frames", n)?,
        groups: to_u32("groups", groups)?,
        pairs: to_u32("pairs", pairs.len())?,
        huber: config.huber_px.unwrap_or(0.0) as f32,
        min_depth_ratio: config.min_depth_ratio as f32,
        intrinsics: [k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32],
        min_disp: config.min_disp as f32,
        alpha: problem.sensor.as_ref().map_or(0.0, |s| s.alpha as f32),
        ..BaParams::default()
    };
    // Static inputs.
    let mut weights = f32s(problem.weights.iter().copied());
    for (ei, edge) in problem.edges.iter().enumerate() {
        for p in 0..hw {
            if !problem.pixel_valid(edge.source * hw + p) {
                weights[(ei * hw + p) * 2] = 0.0;
                weights[(ei * hw + p) * 2 + 1] = 0.0;
            }
        }
    }
    let mut csr = vec![0u32; n + 1];
    for edge in &problem.edges {
        csr[edge.source + 1] += 1;
    }
    for f in 0..n {
        csr[f + 1] += csr[f];
    }
    csr.extend((0..ne).map(|e| e as u32));
    let edge_src: Vec<u32> = problem.edges.iter().map(|e| e.source as u32).collect();
    let depth_var: Vec<u32> = (0..n * hw)
        .map(|k| u32::from(depth_is_variable(problem, k)))
        .collect();
    let sensor: Vec<f32> = match &problem.sensor {
        Some(s) => (0..n * hw)
            .map(|k| {
                if s.is_valid(k) {
                    s.disps[k] as f32
                } else {
                    0.0
                }
            })
            .collect(),
        None => vec![0.0; n * hw],
    };
    let pair_idx: Vec<u32> = pairs
        .iter()
        .flat_map(|&(a, b)| [a as u32, b as u32])
        .collect();
    let none = wgpu::BufferUsages::empty();
    let params_buf = UniformBuffer::new(ctx, "ba params", &params)?;
    let edge_geo = GpuBuffer::<[f32; 4]>::zeroed(ctx, "ba edge_geo", ne * 3)?;
    let edge_src_buf = GpuBuffer::from_slice(ctx, "ba edge_src", &edge_src, none)?;
    let disps = GpuBuffer::from_slice(ctx, "ba disps", &f32s(problem.disps.iter().copied()), none)?;
    let targets = GpuBuffer::from_slice(
        ctx,
        "ba targets",
        &f32s(problem.targets.iter().copied()),
        none,
    )?;
    let weights_buf = GpuBuffer::from_slice(ctx, "ba weights", &weights, none)?;
    let pixel_out = GpuBuffer::<f32>::zeroed(ctx, "ba pixel_out", ne * hw * PIXEL_LEN)?;
    let partials = GpuBuffer::<f32>::zeroed(ctx, "ba partials", ne * groups * BLOCK_LEN)?;
    let blocks = GpuBuffer::<f32>::zeroed(ctx, "ba blocks", ne * BLOCK_LEN)?;
    let csr_buf = GpuBuffer::from_slice(ctx, "ba csr", &csr, none)?;
    let eta = GpuBuffer::from_slice(ctx, "ba eta", &f32s(problem.eta.iter().copied()), none)?;
    let sensor_buf = GpuBuffer::from_slice(ctx, "ba sensor", &sensor, none)?;
    let depth_var_buf = GpuBuffer::from_slice(ctx, "ba depth_var", &depth_var, none)?;
    let cw = GpuBuffer::<f32>::zeroed(ctx, "ba cw", n * hw * 2)?;
    // Zero-length buffers are not bindable: keep at least one element.
    let pairs_buf = if pair_idx.is_empty() {
        GpuBuffer::<u32>::zeroed(ctx, "ba pairs", 2)?
    } else {
        GpuBuffer::from_slice(ctx, "ba pairs", &pair_idx, none)?
    };
    let pair_out = GpuBuffer::<f32>::zeroed(ctx, "ba pair_out", pairs.len().max(1) * PAIR_LEN)?;
    let edge_y = GpuBuffer::<f32>::zeroed(ctx, "ba edge_y", ne * 6)?;
    let delta = GpuBuffer::<f32>::zeroed(ctx, "ba delta", n * hw)?;

    let (lin_spec, schur_spec) = if subgroup {
        (&BA_LINEARIZE_SUBGROUP, &BA_SCHUR_SUBGROUP)
    } else {
        (&BA_LINEARIZE, &BA_SCHUR)
    };
    let lin_k = ctx.kernels.kernel(ctx, lin_spec)?;
    let accum_k = ctx.kernels.kernel(ctx, &BA_ACCUM)?;
    let depth_k = ctx.kernels.kernel(ctx, &BA_DEPTH)?;
    let schur_k = ctx.kernels.kernel(ctx, schur_spec)?;
    let backsub_k = ctx.kernels.kernel(ctx, &BA_BACKSUB)?;

    let initial_cost = cost(problem, config);
    let mut timings = BaTimings::default();
    let mut status = BaStatus::MaxIterations;
    let mut iterations = 0;
    for it in 0..config.iterations {
        let t = Instant::now();
        let geometry: Vec<EdgeGeometry> = problem
            .edges
            .iter()
            .enumerate()
            .map(|(index, e)| {
                EdgeGeometry::new(problem, e).ok_or_else(|| BaError::InvalidEdge {
                    index,
                    edge: *e,
                    message: "a right-camera edge needs `right_from_left`".into(),
                })
            })
            .collect::<Result<_, _>>()?;
        let mut rows = Vec::with_capacity(ne * 3);
        for g in &geometry {
            let m = g.target_from_source.rotation.matrix();
            let tr = g.target_from_source.translation;
            for r in 0..3 {
                rows.push([
                    m.col(0)[r] as f32,
                    m.col(1)[r] as f32,
                    m.col(2)[r] as f32,
                    tr[r] as f32,
                ]);
            }
        }
        edge_geo.write(ctx, &rows)?;
        lin_k.dispatch(
            ctx,
            &[
                params_buf.buffer(),
                edge_geo.buffer(),
                edge_src_buf.buffer(),
                disps.buffer(),
                targets.buffer(),
                weights_buf.buffer(),
                pixel_out.buffer(),
                partials.buffer(),
            ],
            [params.groups, params.edges, 1],
            None,
        )?;
        ctx.wait_idle("ba_linearize")?;
        timings.linearize_ms += ms_since(t);

        let t = Instant::now();
        accum_k.dispatch_linear(
            ctx,
            &[params_buf.buffer(), partials.buffer(), blocks.buffer()],
            (ne * BLOCK_LEN) as u64,
            None,
        )?;
        depth_k.dispatch_linear(
            ctx,
            &[
                params_buf.buffer(),
                csr_buf.buffer(),
                pixel_out.buffer(),
                eta.buffer(),
                sensor_buf.buffer(),
                disps.buffer(),
                depth_var_buf.buffer(),
                cw.buffer(),
            ],
            (n * hw) as u64,
            None,
        )?;
        if !pairs.is_empty() {
            schur_k.dispatch(
                ctx,
                &[
                    params_buf.buffer(),
                    pairs_buf.buffer(),
                    edge_src_buf.buffer(),
                    pixel_out.buffer(),
                    cw.buffer(),
                    pair_out.buffer(),
                ],
                [params.pairs, 1, 1],
                None,
            )?;
        }
        let block_data = blocks.read(ctx)?;
        let pair_data = if pairs.is_empty() {
            Vec::new()
        } else {
            pair_out.read(ctx)?
        };
        let t_host = Instant::now();
        let edge_blocks: Vec<(Mat6, Vec6)> = block_data
            .chunks_exact(BLOCK_LEN)
            .map(unpack_block)
            .collect();
        let (mut s, mut rhs) =
            assemble_pose_blocks(problem, config, &index, &geometry, &edge_blocks);
        if !pairs.is_empty() {
            let mut sums = Vec::with_capacity(pairs.len());
            let mut edge_rhs = Vec::new();
            for (&(a, b), d) in pairs.iter().zip(pair_data.chunks_exact(PAIR_LEN)) {
                let m: Mat6 =
                    std::array::from_fn(|r| std::array::from_fn(|c| f64::from(d[r * 6 + c])));
                sums.push((a, b, m));
                if a == b {
                    edge_rhs.push((a, std::array::from_fn(|r| f64::from(d[36 + r]))));
                }
            }
            apply_schur_sums(
                problem, &index, &geometry, &sums, &edge_rhs, &mut s, &mut rhs,
            );
        }
        timings.host_assemble_ms += ms_since(t_host);
        timings.reduce_ms += ms_since(t);

        let t = Instant::now();
        let solved = cholesky_solve(&s, &rhs);
        timings.solve_ms += ms_since(t);
        let x = match solved {
            Ok(x) => x,
            Err(failure) => {
                status = failure.status(it);
                break;
            }
        };

        let t = Instant::now();
        let poses = pose_step(&index, &x);
        let mut max_disp = 0.0_f64;
        if !problem.fix_depths {
            let mut y = Vec::with_capacity(ne * 6);
            for (edge, g) in problem.edges.iter().zip(&geometry) {
                let yi = a_v(&g.a_source, &poses[edge.source]);
                let yj = a_v(&g.a_target, &poses[edge.target]);
                y.extend((0..6).map(|k| (yi[k] + yj[k]) as f32));
            }
            edge_y.write(ctx, &y)?;
            backsub_k.dispatch_linear(
                ctx,
                &[
                    params_buf.buffer(),
                    csr_buf.buffer(),
                    edge_y.buffer(),
                    pixel_out.buffer(),
                    cw.buffer(),
                    disps.buffer(),
                    delta.buffer(),
                ],
                (n * hw) as u64,
                None,
            )?;
            let dd = delta.read(ctx)?;
            if !dd.iter().all(|v| v.is_finite()) {
                status = BaStatus::NonFinite { iteration: it };
                timings.backsub_ms += ms_since(t);
                break;
            }
            max_disp = dd.iter().fold(0.0, |m, v| m.max(f64::from(v.abs())));
        }
        for (kf, xi) in poses.iter().enumerate() {
            if !problem.fixed_poses[kf] {
                problem.cam_from_world[kf] = problem.cam_from_world[kf].retract(xi);
            }
        }
        timings.backsub_ms += ms_since(t);
        iterations += 1;
        let max_pose = poses.iter().flatten().fold(0.0_f64, |m, v| m.max(v.abs()));
        if max_pose < config.pose_step_tolerance && max_disp < config.disp_step_tolerance {
            status = BaStatus::Converged;
            break;
        }
    }
    if iterations > 0 && !problem.fix_depths {
        let d = disps.read(ctx)?;
        for (k, v) in d.iter().enumerate() {
            if depth_var[k] != 0 {
                problem.disps[k] = f64::from(*v);
            }
        }
    }
    let final_cost = cost(problem, config);
    Ok(BaReport {
        status,
        iterations,
        initial_cost,
        final_cost,
        timings,
    })
}
