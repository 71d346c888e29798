//! The wgpu backend of dense bundle adjustment: the stages of [`super::solver`] as f32 kernels
//! for the per-pixel work ([`WgpuKernels`]), the reduced pose system in f64 on the host.
//!
//! Per iteration (buffers keep the `[E, H, W, …]` layouts of [`super::problem`]; [`BaBuffers`]):
//! 1. host (f64 → f32): per-edge `[R | t]` of `G_ij = C G_j G_i⁻¹`;
//! 2. `ba_linearize.wgsl`: residuals, `K`, `J_z`, per-pixel `e_K, c, w`, and per-workgroup
//!    partial sums of `H_K`, `v_K`, cost (workgroup sums, see [`Reduction`]);
//! 3. `ba_accum.wgsl`: per-edge blocks = Σ of the partials (a fixed-order gather, no atomics);
//! 4. `ba_depth.wgsl`: `C`, `w` per source pixel, gathered over the frame's edges via CSR;
//! 5. `ba_schur.wgsl`: `M_ab`, `r_a` per pair of edges out of the same frame;
//! 6. host (f64): `A_aᵀ H_K A_b` and `A_sᵀ M_ab A_t` summed per pose pair
//!    ([`super::schur::assemble_pose_blocks`], [`super::schur::apply_schur_sums`]) and
//!    damping; the driver solves the system (Cholesky with faer);
//! 7. `ba_backsub.wgsl`: `Δd = C⁻¹ (w − Eᵀ Δξ)`, read back for the driver's checks;
//! 8. `ba_retract.wgsl`: `d ← max(d + Δd, min_disp)`; the poses are retracted on the host in
//!    f64 (`G ← Exp(Δξ) G`).
//!
//! The costs in [`super::BaReport`] are evaluated in f64 on the host
//! ([`super::linearize::cost`]). No reduction uses float atomics: the workgroup sums of steps 2
//! and 5 are a tree in workgroup memory, or `subgroupAdd` where the adapter has
//! `wgpu::Features::SUBGROUP` ([`Reduction`]; the WGSL is `shaders/common/reduce_*.wgsl`).
//! Differentiation ([`super::grad`]) is CPU only.
//! Each kernel is tested against its CPU twin in `tests/ba_kernels.rs`, whole solves against
//! the CPU backend in `tests/ba_gpu.rs` (f32 tolerances).

use super::BaBackend;
use super::linearize::EdgeGeometry;
use super::problem::{BaConfig, BaError, BaReport, DbaProblem};
use super::schur::{
    PoseIndex, Step, a_v, apply_schur_sums, assemble_pose_blocks, depth_is_variable, schur_pairs,
};
use super::solver::{self, BaKernels, PoseSystem};
use crate::geometry::{Mat6, Vec6};
use crate::gpu::gpu_data::BaParams;
use crate::gpu::{
    BindingKind, ComputeKernel, GpuBuffer, GpuContext, KernelSpec, ShaderId, UniformBuffer,
};
use std::sync::Arc;

/// Workgroup size of every ba kernel. Keep in sync with `BA_WG_SIZE` in `shaders/ba_*.wgsl`.
pub const BA_WG_SIZE: u32 = 64;
/// Floats per edge block: upper `H_K` (21), `v_K` (6), cost (1). Keep in sync with WGSL.
pub const BLOCK_LEN: usize = 28;
/// Floats per edge and pixel: `e_K` (6), `c`, `w`. Keep in sync with WGSL.
pub const PIXEL_LEN: usize = 8;
/// Floats per Schur pair: `M_ab` (36), `r_a` (6). Keep in sync with WGSL.
pub const PAIR_LEN: usize = 42;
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
    bindings: &[U, R, R, R, R, RW],
};
/// `ba_retract.wgsl:ba_retract_depths`.
pub const BA_RETRACT: KernelSpec = KernelSpec {
    shader: ShaderId::BaRetract,
    entry: "ba_retract_depths",
    bindings: &[U, R, R, RW],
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
pub fn unpack_block(b: &[f32]) -> (Mat6, Vec6) {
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

/// Device buffers of one solve, in the layouts of the kernels' bindings (each named after its
/// WGSL binding). Public so that a test can write a kernel's inputs and read its outputs.
#[derive(Debug)]
pub struct BaBuffers {
    /// [`BaParams`].
    pub params: UniformBuffer<BaParams>,
    /// `[E, 3]` rows of `[R | t]` of `G_ij`.
    pub edge_geo: GpuBuffer<[f32; 4]>,
    /// `[E]` source frame of each edge.
    pub edge_src: GpuBuffer<u32>,
    /// `[N, H, W]` inverse depths (the estimate during a solve).
    pub disps: GpuBuffer<f32>,
    /// `[E, H, W, 2]` target pixel coordinates.
    pub targets: GpuBuffer<f32>,
    /// `[E, H, W, 2]` weights, 0 for masked source pixels.
    pub weights: GpuBuffer<f32>,
    /// `[E, H, W, 8]` `e_K` (6), `c`, `w`.
    pub pixel_out: GpuBuffer<f32>,
    /// `[E, G, 28]` per-workgroup partial sums: upper `H_K` (21), `v_K` (6), cost.
    pub partials: GpuBuffer<f32>,
    /// `[E, 28]` per-edge blocks, the same layout.
    pub blocks: GpuBuffer<f32>,
    /// `[N + 1]` edge pointers per source frame, then `[E]` edge indices.
    pub csr: GpuBuffer<u32>,
    /// `[N, H, W]` depth damping `η`.
    pub eta: GpuBuffer<f32>,
    /// `[N, H, W]` sensor inverse depth (`<= 0`: invalid).
    pub sensor: GpuBuffer<f32>,
    /// `[N, H, W]` 1 where the depth is a variable.
    pub depth_var: GpuBuffer<u32>,
    /// `[N, H, W, 2]` `(C, w)`.
    pub cw: GpuBuffer<f32>,
    /// `[max(P, 1), 2]` Schur edge pairs `(a, b)`.
    pub pairs: GpuBuffer<u32>,
    /// `[max(P, 1), 42]` `M_ab` (row-major), `r_a`.
    pub pair_out: GpuBuffer<f32>,
    /// `[E, 6]` `y_e = A_i Δξ_i + A_j Δξ_j`.
    pub edge_y: GpuBuffer<f32>,
    /// `[N, H, W]` `Δd`.
    pub delta: GpuBuffer<f32>,
}

/// The compiled kernels of one solve.
#[derive(Debug)]
struct Pipelines {
    linearize: Arc<ComputeKernel>,
    accum: Arc<ComputeKernel>,
    depth: Arc<ComputeKernel>,
    schur: Arc<ComputeKernel>,
    backsub: Arc<ComputeKernel>,
    retract: Arc<ComputeKernel>,
}

/// The wgpu stages of one solve ([`BaKernels`]): the problem's static inputs uploaded once,
/// each kernel a method (`run_*`, dispatch only) over [`BaBuffers`], and the host's f64 parts.
/// The depths live on the device during the solve; [`BaKernels::finish`] copies them back.
#[derive(Debug)]
pub struct WgpuKernels<'a> {
    ctx: &'a GpuContext,
    params: BaParams,
    /// The device buffers.
    pub buffers: BaBuffers,
    pipelines: Pipelines,
    index: PoseIndex,
    pairs: Vec<(usize, usize)>,
    depth_var: Vec<u32>,
    fix_depths: bool,
    geometry: Vec<EdgeGeometry>,
    block_data: Vec<f32>,
    pair_data: Vec<f32>,
    s: Vec<f64>,
    rhs: Vec<f64>,
    retracted: bool,
}

impl<'a> WgpuKernels<'a> {
    /// Uploads the static inputs of the validated `problem` and builds (or fetches from the
    /// context's cache) the kernels with the workgroup `reduction`.
    pub fn new(
        ctx: &'a GpuContext,
        problem: &DbaProblem,
        config: &BaConfig,
        reduction: Reduction,
    ) -> Result<Self, BaError> {
        let subgroup = reduction.resolve(ctx)? == Reduction::Subgroup;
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
        let buffers = BaBuffers {
            params: UniformBuffer::new(ctx, "ba params", &params)?,
            edge_geo: GpuBuffer::zeroed(ctx, "ba edge_geo", ne * 3)?,
            edge_src: GpuBuffer::from_slice(ctx, "ba edge_src", &edge_src, none)?,
            disps: GpuBuffer::from_slice(
                ctx,
                "ba disps",
                &f32s(problem.disps.iter().copied()),
                none,
            )?,
            targets: GpuBuffer::from_slice(
                ctx,
                "ba targets",
                &f32s(problem.targets.iter().copied()),
                none,
            )?,
            weights: GpuBuffer::from_slice(ctx, "ba weights", &weights, none)?,
            pixel_out: GpuBuffer::zeroed(ctx, "ba pixel_out", ne * hw * PIXEL_LEN)?,
            partials: GpuBuffer::zeroed(ctx, "ba partials", ne * groups * BLOCK_LEN)?,
            blocks: GpuBuffer::zeroed(ctx, "ba blocks", ne * BLOCK_LEN)?,
            csr: GpuBuffer::from_slice(ctx, "ba csr", &csr, none)?,
            eta: GpuBuffer::from_slice(ctx, "ba eta", &f32s(problem.eta.iter().copied()), none)?,
            sensor: GpuBuffer::from_slice(ctx, "ba sensor", &sensor, none)?,
            depth_var: GpuBuffer::from_slice(ctx, "ba depth_var", &depth_var, none)?,
            cw: GpuBuffer::zeroed(ctx, "ba cw", n * hw * 2)?,
            // Zero-length buffers are not bindable: keep at least one element.
            pairs: if pair_idx.is_empty() {
                GpuBuffer::zeroed(ctx, "ba pairs", 2)?
            } else {
                GpuBuffer::from_slice(ctx, "ba pairs", &pair_idx, none)?
            },
            pair_out: GpuBuffer::zeroed(ctx, "ba pair_out", pairs.len().max(1) * PAIR_LEN)?,
            edge_y: GpuBuffer::zeroed(ctx, "ba edge_y", ne * 6)?,
            delta: GpuBuffer::zeroed(ctx, "ba delta", n * hw)?,
        };
        let (lin_spec, schur_spec) = if subgroup {
            (&BA_LINEARIZE_SUBGROUP, &BA_SCHUR_SUBGROUP)
        } else {
            (&BA_LINEARIZE, &BA_SCHUR)
        };
        let pipelines = Pipelines {
            linearize: ctx.kernels.kernel(ctx, lin_spec)?,
            accum: ctx.kernels.kernel(ctx, &BA_ACCUM)?,
            depth: ctx.kernels.kernel(ctx, &BA_DEPTH)?,
            schur: ctx.kernels.kernel(ctx, schur_spec)?,
            backsub: ctx.kernels.kernel(ctx, &BA_BACKSUB)?,
            retract: ctx.kernels.kernel(ctx, &BA_RETRACT)?,
        };
        Ok(Self {
            ctx,
            params,
            buffers,
            pipelines,
            index,
            pairs,
            depth_var,
            fix_depths: problem.fix_depths,
            geometry: Vec::new(),
            block_data: Vec::new(),
            pair_data: Vec::new(),
            s: Vec::new(),
            rhs: Vec::new(),
            retracted: false,
        })
    }

    /// The kernels' uniform parameters.
    pub fn params(&self) -> &BaParams {
        &self.params
    }

    /// The Schur edge pairs `(a, b)` in the order of [`BaBuffers::pairs`] (empty when the depths
    /// are fixed or every pose is).
    pub fn pairs(&self) -> &[(usize, usize)] {
        &self.pairs
    }

    /// The per-edge constants of the last [`Self::upload_geometry`].
    pub fn geometry(&self) -> &[EdgeGeometry] {
        &self.geometry
    }

    /// Computes the per-edge `G_ij` at `problem`'s poses (f64) and uploads their `[R | t]`
    /// rows (f32) to [`BaBuffers::edge_geo`].
    pub fn upload_geometry(&mut self, problem: &DbaProblem) -> Result<(), BaError> {
        self.geometry = problem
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
        let mut rows = Vec::with_capacity(self.geometry.len() * 3);
        for g in &self.geometry {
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
        self.buffers.edge_geo.write(self.ctx, &rows)?;
        Ok(())
    }

    /// `ba_linearize.wgsl`: `edge_geo, edge_src, disps, targets, weights → pixel_out, partials`.
    pub fn run_linearize(&self) -> Result<(), BaError> {
        let b = &self.buffers;
        self.pipelines.linearize.dispatch(
            self.ctx,
            &[
                b.params.buffer(),
                b.edge_geo.buffer(),
                b.edge_src.buffer(),
                b.disps.buffer(),
                b.targets.buffer(),
                b.weights.buffer(),
                b.pixel_out.buffer(),
                b.partials.buffer(),
            ],
            [self.params.groups, self.params.edges, 1],
            None,
        )?;
        Ok(())
    }

    /// `ba_accum.wgsl`: `partials → blocks`.
    pub fn run_accum(&self) -> Result<(), BaError> {
        let b = &self.buffers;
        self.pipelines.accum.dispatch_linear(
            self.ctx,
            &[b.params.buffer(), b.partials.buffer(), b.blocks.buffer()],
            u64::from(self.params.edges) * BLOCK_LEN as u64,
            None,
        )?;
        Ok(())
    }

    /// `ba_depth.wgsl`: `csr, pixel_out, eta, sensor, disps, depth_var → cw`.
    pub fn run_depth(&self) -> Result<(), BaError> {
        let b = &self.buffers;
        self.pipelines.depth.dispatch_linear(
            self.ctx,
            &[
                b.params.buffer(),
                b.csr.buffer(),
                b.pixel_out.buffer(),
                b.eta.buffer(),
                b.sensor.buffer(),
                b.disps.buffer(),
                b.depth_var.buffer(),
                b.cw.buffer(),
            ],
            self.frame_pixels(),
            None,
        )?;
        Ok(())
    }

    /// `ba_schur.wgsl`: `pairs, edge_src, pixel_out, cw → pair_out` (nothing without pairs).
    pub fn run_schur(&self) -> Result<(), BaError> {
        if self.pairs.is_empty() {
            return Ok(());
        }
        let b = &self.buffers;
        self.pipelines.schur.dispatch(
            self.ctx,
            &[
                b.params.buffer(),
                b.pairs.buffer(),
                b.edge_src.buffer(),
                b.pixel_out.buffer(),
                b.cw.buffer(),
                b.pair_out.buffer(),
            ],
            [self.params.pairs, 1, 1],
            None,
        )?;
        Ok(())
    }

    /// `ba_backsub.wgsl`: `csr, edge_y, pixel_out, cw → delta`.
    pub fn run_backsub(&self) -> Result<(), BaError> {
        let b = &self.buffers;
        self.pipelines.backsub.dispatch_linear(
            self.ctx,
            &[
                b.params.buffer(),
                b.csr.buffer(),
                b.edge_y.buffer(),
                b.pixel_out.buffer(),
                b.cw.buffer(),
                b.delta.buffer(),
            ],
            self.frame_pixels(),
            None,
        )?;
        Ok(())
    }

    /// `ba_retract.wgsl`: `cw, delta, disps → disps`.
    pub fn run_retract_depths(&self) -> Result<(), BaError> {
        let b = &self.buffers;
        self.pipelines.retract.dispatch_linear(
            self.ctx,
            &[
                b.params.buffer(),
                b.cw.buffer(),
                b.delta.buffer(),
                b.disps.buffer(),
            ],
            self.frame_pixels(),
            None,
        )?;
        Ok(())
    }

    fn frame_pixels(&self) -> u64 {
        u64::from(self.params.frames) * u64::from(self.params.pixels)
    }
}

impl BaKernels for WgpuKernels<'_> {
    fn linearize(&mut self, problem: &DbaProblem, _: &BaConfig) -> Result<(), BaError> {
        self.upload_geometry(problem)?;
        self.run_linearize()?;
        self.ctx.wait_idle("ba_linearize")?;
        Ok(())
    }

    fn linearized_cost(&self, _: &DbaProblem) -> Option<f64> {
        None
    }

    fn reduce(&mut self, _: &DbaProblem, _: &BaConfig) -> Result<(), BaError> {
        self.run_accum()?;
        self.run_depth()?;
        self.run_schur()?;
        self.block_data = self.buffers.blocks.read(self.ctx)?;
        self.pair_data = if self.pairs.is_empty() {
            Vec::new()
        } else {
            self.buffers.pair_out.read(self.ctx)?
        };
        Ok(())
    }

    fn assemble(
        &mut self,
        problem: &DbaProblem,
        config: &BaConfig,
    ) -> Result<PoseSystem<'_>, BaError> {
        let edge_blocks: Vec<(Mat6, Vec6)> = self
            .block_data
            .chunks_exact(BLOCK_LEN)
            .map(unpack_block)
            .collect();
        let (mut s, mut rhs) =
            assemble_pose_blocks(problem, config, &self.index, &self.geometry, &edge_blocks);
        if !self.pairs.is_empty() {
            let mut sums = Vec::with_capacity(self.pairs.len());
            let mut edge_rhs = Vec::new();
            for (&(a, b), d) in self.pairs.iter().zip(self.pair_data.chunks_exact(PAIR_LEN)) {
                let m: Mat6 =
                    std::array::from_fn(|r| std::array::from_fn(|c| f64::from(d[r * 6 + c])));
                sums.push((a, b, m));
                if a == b {
                    edge_rhs.push((a, std::array::from_fn(|r| f64::from(d[36 + r]))));
                }
            }
            apply_schur_sums(
                problem,
                &self.index,
                &self.geometry,
                &sums,
                &edge_rhs,
                &mut s,
                &mut rhs,
            );
        }
        self.s = s;
        self.rhs = rhs;
        Ok(PoseSystem {
            index: &self.index,
            s: &self.s,
            rhs: &self.rhs,
        })
    }

    fn back_substitute(
        &mut self,
        problem: &DbaProblem,
        poses: &[Vec6],
    ) -> Result<Vec<f64>, BaError> {
        if self.fix_depths {
            return Ok(vec![0.0; problem.disps.len()]);
        }
        let mut y = Vec::with_capacity(problem.edges.len() * 6);
        for (edge, g) in problem.edges.iter().zip(&self.geometry) {
            let yi = a_v(&g.a_source, &poses[edge.source]);
            let yj = a_v(&g.a_target, &poses[edge.target]);
            y.extend((0..6).map(|k| (yi[k] + yj[k]) as f32));
        }
        self.buffers.edge_y.write(self.ctx, &y)?;
        self.run_backsub()?;
        Ok(self
            .buffers
            .delta
            .read(self.ctx)?
            .into_iter()
            .map(f64::from)
            .collect())
    }

    fn retract(
        &mut self,
        problem: &mut DbaProblem,
        step: &Step,
        _: &BaConfig,
    ) -> Result<(), BaError> {
        // Δd is already on the device (`delta`): the step's depths are its f64 copy.
        if !self.fix_depths {
            self.run_retract_depths()?;
            self.retracted = true;
        }
        for (kf, xi) in step.poses.iter().enumerate() {
            if !problem.fixed_poses[kf] {
                problem.cam_from_world[kf] = problem.cam_from_world[kf].retract(xi);
            }
        }
        Ok(())
    }

    fn finish(&mut self, problem: &mut DbaProblem) -> Result<(), BaError> {
        if self.retracted {
            let d = self.buffers.disps.read(self.ctx)?;
            for (k, v) in d.iter().enumerate() {
                if self.depth_var[k] != 0 {
                    problem.disps[k] = f64::from(*v);
                }
            }
        }
        Ok(())
    }
}

/// The wgpu backend: owns its device context and workgroup reduction.
#[derive(Debug, Clone)]
pub struct WgpuBackend {
    ctx: Arc<GpuContext>,
    reduction: Reduction,
}

impl WgpuBackend {
    /// The backend on `ctx` (pipelines are built on first use and cached in the context),
    /// with [`Reduction::Auto`].
    pub fn new(ctx: Arc<GpuContext>) -> Self {
        Self::with_reduction(ctx, Reduction::Auto)
    }

    /// The same with an explicit workgroup reduction.
    pub fn with_reduction(ctx: Arc<GpuContext>, reduction: Reduction) -> Self {
        Self { ctx, reduction }
    }

    /// The device context.
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }
}

impl BaBackend for WgpuBackend {
    fn name(&self) -> &str {
        "wgpu"
    }

    fn solve(&self, problem: &mut DbaProblem, config: &BaConfig) -> Result<BaReport, BaError> {
        solve_with(&self.ctx, problem, config, self.reduction)
    }
}

/// Runs up to `config.iterations` iterations on the GPU ([`solver::solve`] over
/// [`WgpuKernels`]) with [`Reduction::Auto`].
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
    reduction.resolve(ctx)?;
    solver::solve(problem, config, |problem| {
        WgpuKernels::new(ctx, problem, config, reduction)
    })
}
