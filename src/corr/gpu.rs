//! wgpu correlation backend: WGSL kernels for the volume, the pooling, the lookup and the
//! on-the-fly path, with batches of edges split to respect the device's binding limits.
//!
//! ## Kernels (`shaders/corr_*.wgsl`)
//! - `corr_volume` / `corr_volume_f16` ([`VolumeKernelKind::Block4x4`]): register-blocked
//!   GEMM, each invocation a 4×4 block of `C` from vec4 loads along D.
//!   `corr_volume_rows` / `corr_volume_rows_f16` ([`VolumeKernelKind::Rows8x4`], the default
//!   on CPU adapters without subgroups): 8 rows × 4 columns per invocation, the rows taken
//!   from the workgroup id (uniform over a workgroup when `WG_Y = 1`), 12 vec4 loads per 128
//!   multiply-adds instead of 8 per 64; neither uses shared memory or barriers (very expensive
//!   on lavapipe).
//!   `corr_volume_tex` / `corr_volume_tex_f16` (`shaders/corr_volume_tex.wgsl`,
//!   [`VolumeKernelKind::TexRows32x8`], the default on CPU adapters with subgroups): 32 rows ×
//!   8 columns per invocation, the features read through an `rgba32float` texture, and each
//!   group of 8 rows fetched once per subgroup (lane `l` fetches row `8g + l`,
//!   `subgroupBroadcast` hands it to every lane): 12 texel fetches per 1024 multiply-adds.
//!   All three sum in the same order (`c + a · B` per vec4 step), so they give the same bits
//!   (asserted on lavapipe by `tests/corr_gpu.rs`).
//!   The workgroup shape `[WG_X, WG_Y]` is a WGSL `override` set from
//!   [`GpuCorrOptions::volume_workgroup`] (default per adapter, see
//!   [`VolumeKernelKind::resolve`]); one dispatch covers every edge of a chunk (`z` = edge).
//! - `corr_pool` / `corr_pool_f16`: level `k` from `k − 1` (2×2 average, floor sizes).
//! - `corr_sample` / `corr_sample_f16`: one level of the lookup, one invocation per pixel.
//! - `corr_pool_fmap`, `corr_alt`: the feature pyramid of the chunk's frames and the
//!   on-the-fly lookup (no volume).
//!
//! ## Why the texture kernel on lavapipe (llvmpipe)
//! llvmpipe runs a workgroup's invocations as SIMD lanes (8 with AVX2). Every storage-buffer
//! load becomes a loop over the lanes with a bounds-check branch per component, whether the
//! address is uniform or not (workgroup memory too, hence slow shared-memory tiling), while a
//! `textureLoad` is a branchless gather and a `subgroupBroadcast` from a constant lane is one
//! shuffle. So the texture kernel reads its features through a texture and fetches each row
//! once per subgroup; it keeps its accumulators in registers (a local array would go to
//! scratch memory), and its block of 32 × 8 outputs is about where the accumulators (one AVX
//! register per output and lane) start to spill. The kernels' throughput on lavapipe, shape by
//! shape, is in `docs/experiments.md` ("Kernels and networks"); `densa bench corr` measures it
//! (`volume_sweep`).
//!
//! ## Storage
//! Every level is an `array<u32>` of rows `[E·P, row_words]`: f32 bits
//! ([`VolumeStorage::F32`], `row_words = cells`) or IEEE binary16 halves packed two per word
//! ([`VolumeStorage::F16`], `row_words = ceil(cells / 2)`, round to nearest even; the packing
//! is plain integer arithmetic in the shader, so it needs no `SHADER_F16` device feature and
//! works on every adapter). f16 halves the memory of the pyramid; the lookup output stays f32.
//!
//! ## Chunks
//! Edges are split, in order, into chunks such that no binding exceeds
//! `min(max_storage_buffer_binding_size, max_buffer_size)` (or
//! [`GpuCorrOptions::max_binding_bytes`]): a chunk's level-0 volume, its lookup output and the
//! features of the frames it uses (uploaded per chunk, with frame indices remapped) each fit
//! one binding. On lavapipe (128 MiB bindings) a 48×64 f32 volume of 36 MiB gives 3 edges per
//! chunk; f16 gives 7. [`VolumeKernelKind::TexRows32x8`] uploads the chunk's features as one
//! `rgba32float` texture instead of a buffer (same bytes, the last texel line padded with
//! zeros), so a chunk also holds at most the frames that fit `max_texture_dimension_2d`²
//! texels (rows wrapped over texel lines, see `shaders/corr_volume_tex.wgsl`).
//!
//! The results match [`super::cpu::CpuCorr`] within f32 rounding (f16 storage: within the
//! binary16 rounding of the volume, see `tests/corr_gpu.rs`).

use super::memory::f16_row_words;
use super::{
    CorrBackend, CorrConfig, CorrError, CorrLevel, CorrPyramid, Edge, FeatureMaps, check_coords,
    level_shape,
};
use crate::gpu::gpu_data::{CorrAltParams, CorrPoolParams, CorrSampleParams, CorrVolumeParams};
use crate::gpu::pipeline::KernelResource;
use crate::gpu::{
    BindingKind, ComputeKernel, GpuBuffer, GpuContext, GpuError, GpuTimer, KernelSpec, ShaderId,
    UniformBuffer, dispatch_size, dispatch_size_2d,
};
use std::sync::Arc;
use std::time::Instant;

/// Outputs per volume invocation along each axis. Keep in sync with `BLOCK` in
/// `shaders/corr_volume.wgsl`.
pub const VOLUME_BLOCK: u32 = 4;
/// Rows per invocation of `corr_volume_rows`. Keep in sync with `ROWS_BLOCK` in
/// `shaders/corr_volume.wgsl`.
pub const ROWS_BLOCK: u32 = 8;
/// Default workgroup `[WG_X, WG_Y]` of [`VolumeKernelKind::Block4x4`] (tile 32×32 outputs),
/// for GPUs; an untuned, conventional 64-invocation shape.
pub const DEFAULT_VOLUME_WORKGROUP: [u32; 2] = [8, 8];
/// Default workgroup of [`VolumeKernelKind::Rows8x4`] (on CPU adapters without subgroups),
/// its fastest shape on lavapipe (`densa bench corr`, `volume_sweep`).
pub const DEFAULT_CPU_VOLUME_WORKGROUP: [u32; 2] = [64, 1];
/// Rows per invocation of `corr_volume_tex` (shared by the subgroup). Keep in sync with
/// `TEX_ROWS` in `shaders/corr_volume_tex.wgsl`.
pub const TEX_ROWS: u32 = 32;
/// Columns per invocation of `corr_volume_tex`. Keep in sync with `TEX_COLS` in
/// `shaders/corr_volume_tex.wgsl`.
pub const TEX_COLS: u32 = 8;
/// Lanes that fetch and broadcast one group of 8 rows in `corr_volume_tex`: the subgroup size
/// it needs at least, and the multiple `WG_X` must be. Keep in sync with `BCAST_LANES` in
/// `shaders/corr_volume_tex.wgsl`.
pub const TEX_BCAST_LANES: u32 = 8;
/// Default workgroup of [`VolumeKernelKind::TexRows32x8`]: on lavapipe `[8, 1]`, `[16, 1]`
/// and `[32, 1]` run equally fast (`densa bench corr`, `volume_sweep`).
pub const DEFAULT_TEX_VOLUME_WORKGROUP: [u32; 2] = [16, 1];
/// Keep in sync with `CORR_POOL_WG_SIZE` in `shaders/corr_pool.wgsl`.
const POOL_WG_SIZE: u32 = 64;
/// Keep in sync with `CORR_SAMPLE_WG_SIZE` in `shaders/corr_sample.wgsl`.
const SAMPLE_WG_SIZE: u32 = 64;
/// Keep in sync with `CORR_ALT_WG_SIZE` in `shaders/corr_alt.wgsl`.
const ALT_WG_SIZE: u32 = 64;
/// Bytes per u32 / f32 word.
const WORD_BYTES: u64 = 4;

/// How the pyramid is stored on the device.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize)]
pub enum VolumeStorage {
    /// f32 values.
    #[default]
    F32,
    /// IEEE binary16 halves, two per u32 word (half the memory).
    F16,
}

/// The volume GEMM kernel (`shaders/corr_volume.wgsl`).
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
pub enum VolumeKernelKind {
    /// The adapter's default ([`Self::resolve`]): on CPU adapters (lavapipe / llvmpipe)
    /// [`Self::TexRows32x8`] where [`tex_kernel_supported`] and [`Self::Rows8x4`] otherwise;
    /// [`Self::Block4x4`] with [`DEFAULT_VOLUME_WORKGROUP`] on other adapters.
    #[default]
    Auto,
    /// `corr_volume`: 4×4 outputs per invocation, workgroup `[WG_X, WG_Y]` any shape.
    Block4x4,
    /// `corr_volume_rows`: 8 rows × 4 columns per invocation, the rows uniform over the
    /// workgroup when `WG_Y = 1`; no shared memory, no barriers.
    Rows8x4,
    /// `corr_volume_tex`: 32 rows × 8 columns per invocation, features read through a
    /// texture, rows fetched once per subgroup and broadcast. Needs `Features::SUBGROUP` with
    /// subgroups of at least [`TEX_BCAST_LANES`] lanes, `WG_Y = 1` and `WG_X` a multiple of
    /// [`TEX_BCAST_LANES`]. The fastest on lavapipe (see the module docs).
    TexRows32x8,
}

impl VolumeKernelKind {
    /// Outputs per invocation `[columns, rows]`.
    pub fn block(self) -> [u32; 2] {
        match self {
            Self::Rows8x4 => [VOLUME_BLOCK, ROWS_BLOCK],
            Self::TexRows32x8 => [TEX_COLS, TEX_ROWS],
            Self::Auto | Self::Block4x4 => [VOLUME_BLOCK, VOLUME_BLOCK],
        }
    }

    /// The concrete kernel and workgroup for an adapter of `device_type` (when `self` or
    /// `workgroup` is left to the adapter). `broadcast_ok`: the device runs
    /// [`Self::TexRows32x8`] (subgroups of at least [`TEX_BCAST_LANES`] lanes, see
    /// [`tex_kernel_supported`]). Auto: `TexRows32x8` on CPU adapters that can, else
    /// `Rows8x4` on CPU adapters, else `Block4x4`.
    pub fn resolve(
        self,
        workgroup: Option<[u32; 2]>,
        device_type: wgpu::DeviceType,
        broadcast_ok: bool,
    ) -> (Self, [u32; 2]) {
        let cpu = device_type == wgpu::DeviceType::Cpu;
        let kind = match self {
            Self::Auto if cpu && broadcast_ok => Self::TexRows32x8,
            Self::Auto if cpu => Self::Rows8x4,
            Self::Auto => Self::Block4x4,
            k => k,
        };
        let wg = workgroup.unwrap_or(match kind {
            Self::Rows8x4 => DEFAULT_CPU_VOLUME_WORKGROUP,
            Self::TexRows32x8 => DEFAULT_TEX_VOLUME_WORKGROUP,
            _ => DEFAULT_VOLUME_WORKGROUP,
        });
        (kind, wg)
    }
}

/// Whether `ctx` can run [`VolumeKernelKind::TexRows32x8`]: `Features::SUBGROUP` enabled and a
/// smallest subgroup of at least [`TEX_BCAST_LANES`] lanes.
pub fn tex_kernel_supported(ctx: &GpuContext) -> bool {
    ctx.has_features(wgpu::Features::SUBGROUP) && ctx.info.subgroup_min_size >= TEX_BCAST_LANES
}

/// Options of the GPU backend.
#[derive(Clone, Debug, Default)]
pub struct GpuCorrOptions {
    /// Pyramid storage (default f32).
    pub storage: VolumeStorage,
    /// Volume kernel (default [`VolumeKernelKind::Auto`]: chosen per adapter).
    pub volume_kernel: VolumeKernelKind,
    /// Volume workgroup `[WG_X, WG_Y]` (None: the kernel's default for the adapter, see
    /// [`VolumeKernelKind::resolve`]).
    pub volume_workgroup: Option<[u32; 2]>,
    /// Cap on the bytes of one binding, below the device's limits (None: the device limits);
    /// smaller caps force more, smaller chunks.
    pub max_binding_bytes: Option<u64>,
}

const VOLUME_BINDINGS: &[BindingKind] = &[
    BindingKind::Uniform,
    BindingKind::StorageRead,
    BindingKind::StorageRead,
    BindingKind::StorageReadWrite,
];
const POOL_BINDINGS: &[BindingKind] = &[
    BindingKind::Uniform,
    BindingKind::StorageRead,
    BindingKind::StorageReadWrite,
];
const SAMPLE_BINDINGS: &[BindingKind] = &[
    BindingKind::Uniform,
    BindingKind::StorageRead,
    BindingKind::StorageRead,
    BindingKind::StorageReadWrite,
];

/// `corr_volume` (f32 words).
pub const CORR_VOLUME: KernelSpec = KernelSpec {
    shader: ShaderId::CorrVolume,
    entry: "corr_volume",
    bindings: VOLUME_BINDINGS,
};
/// `corr_volume_rows` (f32 words).
pub const CORR_VOLUME_ROWS: KernelSpec = KernelSpec {
    shader: ShaderId::CorrVolume,
    entry: "corr_volume_rows",
    bindings: VOLUME_BINDINGS,
};
/// `corr_volume_rows_f16` (packed f16 words).
pub const CORR_VOLUME_ROWS_F16: KernelSpec = KernelSpec {
    shader: ShaderId::CorrVolume,
    entry: "corr_volume_rows_f16",
    bindings: VOLUME_BINDINGS,
};
const VOLUME_TEX_BINDINGS: &[BindingKind] = &[
    BindingKind::Uniform,
    BindingKind::Texture2dFloat,
    BindingKind::StorageRead,
    BindingKind::StorageReadWrite,
];
/// `corr_volume_tex` (f32 words; features in a texture).
pub const CORR_VOLUME_TEX: KernelSpec = KernelSpec {
    shader: ShaderId::CorrVolumeTex,
    entry: "corr_volume_tex",
    bindings: VOLUME_TEX_BINDINGS,
};
/// `corr_volume_tex_f16` (packed f16 words; features in a texture).
pub const CORR_VOLUME_TEX_F16: KernelSpec = KernelSpec {
    shader: ShaderId::CorrVolumeTex,
    entry: "corr_volume_tex_f16",
    bindings: VOLUME_TEX_BINDINGS,
};
/// `corr_volume_f16` (packed f16 words).
pub const CORR_VOLUME_F16: KernelSpec = KernelSpec {
    shader: ShaderId::CorrVolume,
    entry: "corr_volume_f16",
    bindings: VOLUME_BINDINGS,
};
/// `corr_pool` (f32 words).
pub const CORR_POOL: KernelSpec = KernelSpec {
    shader: ShaderId::CorrPool,
    entry: "corr_pool",
    bindings: POOL_BINDINGS,
};
/// `corr_pool_f16` (packed f16 words).
pub const CORR_POOL_F16: KernelSpec = KernelSpec {
    shader: ShaderId::CorrPool,
    entry: "corr_pool_f16",
    bindings: POOL_BINDINGS,
};
/// `corr_sample` (f32 words).
pub const CORR_SAMPLE: KernelSpec = KernelSpec {
    shader: ShaderId::CorrSample,
    entry: "corr_sample",
    bindings: SAMPLE_BINDINGS,
};
/// `corr_sample_f16` (packed f16 words).
pub const CORR_SAMPLE_F16: KernelSpec = KernelSpec {
    shader: ShaderId::CorrSample,
    entry: "corr_sample_f16",
    bindings: SAMPLE_BINDINGS,
};
/// `corr_pool_fmap`: feature pyramid, in place.
pub const CORR_POOL_FMAP: KernelSpec = KernelSpec {
    shader: ShaderId::CorrAlt,
    entry: "corr_pool_fmap",
    bindings: &[BindingKind::Uniform, BindingKind::StorageReadWrite],
};
/// `corr_alt`: on-the-fly lookup of one level.
pub const CORR_ALT: KernelSpec = KernelSpec {
    shader: ShaderId::CorrAlt,
    entry: "corr_alt",
    bindings: &[
        BindingKind::Uniform,
        BindingKind::StorageReadWrite,
        BindingKind::StorageRead,
        BindingKind::StorageRead,
        BindingKind::StorageReadWrite,
    ],
};

/// The volume kernel: built here (not through the shared cache) because its workgroup shape
/// is a pipeline-override constant.
#[derive(Debug)]
struct VolumeKernel {
    kernel: ComputeKernel,
    kind: VolumeKernelKind,
    workgroup: [u32; 2],
}

impl VolumeKernel {
    fn new(
        ctx: &GpuContext,
        kind: VolumeKernelKind,
        storage: VolumeStorage,
        workgroup: Option<[u32; 2]>,
    ) -> Result<Self, CorrError> {
        let broadcast_ok = tex_kernel_supported(ctx);
        let (kind, workgroup) = kind.resolve(workgroup, ctx.info.device_type, broadcast_ok);
        if kind == VolumeKernelKind::TexRows32x8 && !broadcast_ok {
            return Err(CorrError::Config {
                field: "volume_kernel",
                value: format!("{kind:?}"),
                expected: format!(
                    "a kernel this adapter runs: TexRows32x8 needs the SUBGROUP feature with \
                     subgroups of at least {TEX_BCAST_LANES} lanes (adapter `{}`: {}, smallest \
                     subgroup {})",
                    ctx.info.name,
                    if ctx.has_features(wgpu::Features::SUBGROUP) {
                        "SUBGROUP"
                    } else {
                        "no SUBGROUP"
                    },
                    ctx.info.subgroup_min_size
                ),
            });
        }
        let spec = match (kind, storage) {
            (VolumeKernelKind::Rows8x4, VolumeStorage::F32) => &CORR_VOLUME_ROWS,
            (VolumeKernelKind::Rows8x4, VolumeStorage::F16) => &CORR_VOLUME_ROWS_F16,
            (VolumeKernelKind::TexRows32x8, VolumeStorage::F32) => &CORR_VOLUME_TEX,
            (VolumeKernelKind::TexRows32x8, VolumeStorage::F16) => &CORR_VOLUME_TEX_F16,
            (_, VolumeStorage::F32) => &CORR_VOLUME,
            (_, VolumeStorage::F16) => &CORR_VOLUME_F16,
        };
        let limits = ctx.limits();
        let [wx, wy] = workgroup;
        let ok = wx >= 1
            && wy >= 1
            && wx <= limits.max_compute_workgroup_size_x
            && wy <= limits.max_compute_workgroup_size_y
            && wx.saturating_mul(wy) <= limits.max_compute_invocations_per_workgroup;
        if kind == VolumeKernelKind::TexRows32x8
            && (wy != 1 || wx == 0 || !wx.is_multiple_of(TEX_BCAST_LANES))
        {
            return Err(CorrError::Config {
                field: "volume_workgroup",
                value: format!("{workgroup:?}"),
                expected: format!(
                    "[WG_X, 1] with WG_X a multiple of {TEX_BCAST_LANES} for TexRows32x8 (its \
                     rows are shared by each subgroup)"
                ),
            });
        }
        if !ok {
            return Err(CorrError::Config {
                field: "volume_workgroup",
                value: format!("{workgroup:?}"),
                expected: format!(
                    "1 ≤ WG_X ≤ {}, 1 ≤ WG_Y ≤ {}, WG_X·WG_Y ≤ {}",
                    limits.max_compute_workgroup_size_x,
                    limits.max_compute_workgroup_size_y,
                    limits.max_compute_invocations_per_workgroup
                ),
            });
        }
        let shader = ctx.kernels.shader(ctx, spec.shader)?;
        spec.check(&shader.naga, &shader.info)?;
        let name = format!("{}[{wx}x{wy}]", spec.name());
        let constants = [("WG_X", f64::from(wx)), ("WG_Y", f64::from(wy))];
        let kernel = ComputeKernel::with_constants(
            ctx,
            &name,
            &shader.module,
            spec.entry,
            spec.bindings,
            [wx, wy, 1],
            &constants,
        )?;
        Ok(Self {
            kernel,
            kind,
            workgroup,
        })
    }
}

/// The features of one chunk as the volume kernel reads them.
enum FeatureUpload {
    /// `[F_chunk, P, D / 4]` vec4 storage buffer (`corr_volume`, `corr_volume_rows`).
    Buffer(GpuBuffer<f32>),
    /// The texture of `corr_volume_tex` and its view.
    Texture((wgpu::Texture, wgpu::TextureView)),
}

/// One chunk of edges on the device: its pyramid levels.
#[derive(Debug)]
struct GpuChunk {
    first_edge: usize,
    edges: usize,
    levels: Vec<GpuBuffer<u32>>,
}

/// A pyramid on the device, split into chunks of edges.
#[derive(Debug)]
pub struct GpuPyramid {
    edges: usize,
    h: usize,
    w: usize,
    config: CorrConfig,
    storage: VolumeStorage,
    chunks: Vec<GpuChunk>,
}

impl GpuPyramid {
    /// Number of edges.
    pub fn edges(&self) -> usize {
        self.edges
    }

    /// Number of chunks the edges were split into.
    pub fn chunks(&self) -> usize {
        self.chunks.len()
    }

    /// The storage format.
    pub fn storage(&self) -> VolumeStorage {
        self.storage
    }

    /// Device bytes of the pyramid.
    pub fn size_bytes(&self) -> u64 {
        self.chunks
            .iter()
            .flat_map(|c| c.levels.iter())
            .map(|b| b.size_bytes())
            .sum()
    }
}

/// GPU time (timestamp queries) or wall time of the stages of one call.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct GpuStageTimes {
    /// Volume GEMM passes, seconds.
    pub volume_secs: f64,
    /// Pooling passes, seconds.
    pub pool_secs: f64,
    /// Lookup passes (stored or alternate), seconds.
    pub lookup_secs: f64,
    /// True when the times come from timestamp queries; false: wall time around
    /// submit-and-wait.
    pub from_timestamps: bool,
}

/// The wgpu backend.
#[derive(Debug)]
pub struct GpuCorr<'a> {
    ctx: &'a GpuContext,
    config: CorrConfig,
    options: GpuCorrOptions,
    volume: VolumeKernel,
    pool: Arc<ComputeKernel>,
    sample: Arc<ComputeKernel>,
    pool_fmap: Arc<ComputeKernel>,
    alt: Arc<ComputeKernel>,
}

/// A planned chunk: the edge range and the frames it uses (local index = position).
struct ChunkPlan {
    first_edge: usize,
    edges: Vec<Edge>,
    frames: Vec<usize>,
}

impl<'a> GpuCorr<'a> {
    /// Builds (or fetches from the context's cache) every kernel.
    pub fn new(
        ctx: &'a GpuContext,
        config: CorrConfig,
        options: GpuCorrOptions,
    ) -> Result<Self, CorrError> {
        config.validate()?;
        let f16 = options.storage == VolumeStorage::F16;
        let volume = VolumeKernel::new(
            ctx,
            options.volume_kernel,
            options.storage,
            options.volume_workgroup,
        )?;
        let pool = ctx
            .kernels
            .kernel(ctx, if f16 { &CORR_POOL_F16 } else { &CORR_POOL })?;
        let sample = ctx
            .kernels
            .kernel(ctx, if f16 { &CORR_SAMPLE_F16 } else { &CORR_SAMPLE })?;
        let pool_fmap = ctx.kernels.kernel(ctx, &CORR_POOL_FMAP)?;
        let alt = ctx.kernels.kernel(ctx, &CORR_ALT)?;
        Ok(Self {
            ctx,
            config,
            options,
            volume,
            pool,
            sample,
            pool_fmap,
            alt,
        })
    }

    /// The options in use.
    pub fn options(&self) -> &GpuCorrOptions {
        &self.options
    }

    /// The volume kernel and workgroup in use (the options resolved for this adapter).
    pub fn volume_kernel(&self) -> (VolumeKernelKind, [u32; 2]) {
        (self.volume.kind, self.volume.workgroup)
    }

    /// The largest binding allowed, bytes.
    pub fn binding_limit_bytes(&self) -> u64 {
        let limits = self.ctx.limits();
        let device = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        self.options
            .max_binding_bytes
            .map_or(device, |cap| cap.min(device))
    }

    fn row_words(&self, cells: usize) -> usize {
        match self.options.storage {
            VolumeStorage::F32 => cells,
            VolumeStorage::F16 => f16_row_words(cells),
        }
    }

    /// Splits `edges` into chunks: at most `max_edges` edges and `max_frames` distinct frames
    /// (from the binding limit, and at most `frame_cap`, another limit on frames per chunk).
    fn plan(
        &self,
        edges: &[Edge],
        per_edge_bytes: u64,
        per_frame_bytes: u64,
        frame_cap: u64,
        what: &str,
    ) -> Result<Vec<ChunkPlan>, CorrError> {
        let limit = self.binding_limit_bytes();
        let too_large = |size_bytes: u64| {
            CorrError::Gpu(GpuError::BufferTooLarge {
                label: format!("corr {what} of one edge"),
                size_bytes,
                limit_name: "max binding size (corr chunking)",
                limit_bytes: limit,
            })
        };
        let max_edges = limit / per_edge_bytes.max(1);
        // An edge may use two frames.
        let max_frames = (limit / per_frame_bytes.max(1)).min(frame_cap);
        if max_edges == 0 {
            return Err(too_large(per_edge_bytes));
        }
        if max_frames < 2 {
            return Err(too_large(2 * per_frame_bytes));
        }
        let mut plans: Vec<ChunkPlan> = Vec::new();
        let mut cur = ChunkPlan {
            first_edge: 0,
            edges: Vec::new(),
            frames: Vec::new(),
        };
        for (n, e) in edges.iter().enumerate() {
            let new_i = usize::from(!cur.frames.contains(&e.i));
            let new_j = usize::from(e.j != e.i && !cur.frames.contains(&e.j));
            let new_frames = new_i + new_j;
            let fits = (cur.edges.len() as u64) < max_edges
                && (cur.frames.len() + new_frames) as u64 <= max_frames;
            if !fits {
                let next = ChunkPlan {
                    first_edge: n,
                    edges: Vec::new(),
                    frames: Vec::new(),
                };
                plans.push(std::mem::replace(&mut cur, next));
            }
            for f in [e.i, e.j] {
                if !cur.frames.contains(&f) {
                    cur.frames.push(f);
                }
            }
            cur.edges.push(*e);
        }
        if !cur.edges.is_empty() {
            plans.push(cur);
        }
        Ok(plans)
    }

    /// Frames per chunk the feature texture of [`VolumeKernelKind::TexRows32x8`] can hold:
    /// rows of `D / 4` texels, `max_texture_dimension_2d / (D / 4)` rows per texel line, at
    /// most `max_texture_dimension_2d` lines.
    fn texture_frame_cap(&self, p: usize, d: usize) -> Result<u64, CorrError> {
        let max_dim = u64::from(self.ctx.limits().max_texture_dimension_2d);
        let d4 = (d / 4) as u64;
        let rows_per_line = max_dim / d4.max(1);
        let cap = rows_per_line.saturating_mul(max_dim) / (p as u64).max(1);
        if cap < 2 {
            return Err(CorrError::Config {
                field: "volume_kernel",
                value: "TexRows32x8".to_string(),
                expected: format!(
                    "feature maps whose two frames fit one texture ({} rows of D/4 = {d4} \
                     texels at max_texture_dimension_2d {max_dim}; P = {p}), or another kernel",
                    rows_per_line.saturating_mul(max_dim)
                ),
            });
        }
        Ok(cap)
    }

    /// Uploads feature rows (`[rows, D]` f32, row-major) as the `rgba32float` texture of
    /// `corr_volume_tex`: width `rows_per_line · d4` texels, row `n` at texel
    /// `((n mod rows_per_line) · d4, n / rows_per_line)`, the tail of the last line zero.
    fn feature_texture(
        &self,
        feats: &[f32],
        d4: usize,
    ) -> Result<(wgpu::Texture, wgpu::TextureView), CorrError> {
        let ctx = self.ctx;
        let max_dim = ctx.limits().max_texture_dimension_2d as usize;
        let rows = feats.len() / (4 * d4).max(1);
        let rows_per_line = (max_dim / d4.max(1)).min(rows).max(1);
        let width = rows_per_line * d4;
        let height = rows.div_ceil(rows_per_line).max(1);
        if width > max_dim || height > max_dim {
            return Err(CorrError::Gpu(GpuError::Validation {
                label: "corr feature texture".to_string(),
                message: format!(
                    "{width}×{height} texels exceeds max_texture_dimension_2d {max_dim}"
                ),
            }));
        }
        let mut texels = feats.to_vec();
        texels.resize(width * height * 4, 0.0);
        let label = "corr feature texture";
        let texture = ctx.scoped(label, || {
            crate::gpu::pipeline::rgba32f_texture(ctx, label, width as u32, height as u32, &texels)
        })?;
        let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
        Ok((texture, view))
    }

    fn local_edges(plan: &ChunkPlan) -> Vec<[u32; 2]> {
        let local = |f: usize| plan.frames.iter().position(|&g| g == f).unwrap_or(0) as u32;
        plan.edges
            .iter()
            .map(|e| [local(e.i), local(e.j)])
            .collect()
    }

    fn max_wg(&self) -> u32 {
        self.ctx.limits().max_compute_workgroups_per_dimension
    }

    /// Submits an encoder; with `wall`, waits and adds the wall time to `*wall`.
    fn submit(
        &self,
        encoder: wgpu::CommandEncoder,
        label: &str,
        wall: Option<&mut f64>,
    ) -> Result<(), CorrError> {
        let t0 = Instant::now();
        self.ctx.scoped(label, || {
            self.ctx.queue.submit([encoder.finish()]);
        })?;
        if let Some(w) = wall {
            self.ctx.wait_idle(label)?;
            *w += t0.elapsed().as_secs_f64();
        }
        Ok(())
    }

    fn encoder(&self, label: &str) -> wgpu::CommandEncoder {
        self.ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) })
    }

    /// Builds the pyramid and reports the stage times (timestamps when available).
    pub fn build_profiled(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
    ) -> Result<(GpuPyramid, GpuStageTimes), CorrError> {
        self.build_impl(fmaps, edges, true)
    }

    fn build_impl(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        profile: bool,
    ) -> Result<(GpuPyramid, GpuStageTimes), CorrError> {
        fmaps.check_edges(edges)?;
        let ctx = self.ctx;
        let (h, w, d) = (fmaps.h(), fmaps.w(), fmaps.d());
        let p = h * w;
        let levels = self.config.levels;
        let u32_of = |v: usize, what: &'static str| {
            u32::try_from(v).map_err(|_| CorrError::Shape {
                what,
                expected: "a size below 2^32".to_string(),
                got: v.to_string(),
            })
        };
        let row_words0 = self.row_words(p);
        let tex = self.volume.kind == VolumeKernelKind::TexRows32x8;
        let frame_cap = if tex {
            self.texture_frame_cap(p, d)?
        } else {
            u64::MAX
        };
        let plans = self.plan(
            edges,
            (p * row_words0) as u64 * WORD_BYTES,
            (p * d) as u64 * WORD_BYTES,
            frame_cap,
            "volume",
        )?;
        let timer = if profile {
            GpuTimer::new(ctx, "corr build", u32_of(plans.len() * levels, "passes")?)
        } else {
            None
        };
        let mut times = GpuStageTimes {
            from_timestamps: timer.is_some(),
            ..Default::default()
        };
        let wall = profile && timer.is_none();
        let mut chunks = Vec::with_capacity(plans.len());
        for (ci, plan) in plans.iter().enumerate() {
            let ne = plan.edges.len();
            let mut feats = Vec::with_capacity(plan.frames.len() * p * d);
            for &f in &plan.frames {
                feats.extend_from_slice(fmaps.frame(f));
            }
            // The features: a storage buffer, or (TexRows32x8) a texture.
            let features = if tex {
                FeatureUpload::Texture(self.feature_texture(&feats, d / 4)?)
            } else {
                FeatureUpload::Buffer(GpuBuffer::from_slice(
                    ctx,
                    "corr fmaps",
                    &feats,
                    wgpu::BufferUsages::empty(),
                )?)
            };
            let ebuf = GpuBuffer::from_slice(
                ctx,
                "corr edges",
                &Self::local_edges(plan),
                wgpu::BufferUsages::empty(),
            )?;
            let mut level_bufs = Vec::with_capacity(levels);
            for k in 0..levels {
                let (h2, w2) = level_shape(h, w, k);
                let words = ne * p * self.row_words(h2 * w2);
                level_bufs.push(GpuBuffer::<u32>::zeroed(
                    ctx,
                    &format!("corr level {k}"),
                    words,
                )?);
            }
            let vparams = UniformBuffer::new(
                ctx,
                "corr volume params",
                &CorrVolumeParams {
                    edges: u32_of(ne, "edges")?,
                    pixels: u32_of(p, "pixels")?,
                    dim4: u32_of(d / 4, "D")?,
                    row_words: u32_of(row_words0, "row words")?,
                    scale: fmaps.scale(),
                    ..Default::default()
                },
            )?;
            let [bx, by] = self.volume.kind.block();
            let [wx, wy] = self.volume.workgroup;
            let groups = [
                dispatch_size(p.div_ceil(bx as usize) as u64, wx, self.max_wg())?,
                dispatch_size(p.div_ceil(by as usize) as u64, wy, self.max_wg())?,
                dispatch_size(ne as u64, 1, self.max_wg())?,
            ];
            let bg = self.volume.kernel.bind_group_resources(
                ctx,
                &[
                    KernelResource::Buffer(vparams.buffer()),
                    match &features {
                        FeatureUpload::Buffer(b) => KernelResource::Buffer(b.buffer()),
                        FeatureUpload::Texture((_, view)) => KernelResource::Texture(view),
                    },
                    KernelResource::Buffer(ebuf.buffer()),
                    KernelResource::Buffer(level_bufs[0].buffer()),
                ],
            )?;
            let mut enc = self.encoder("corr volume");
            {
                let tw = timer
                    .as_ref()
                    .and_then(|t| t.pass_writes((ci * levels) as u32));
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(self.volume.kernel.name()),
                    timestamp_writes: tw,
                });
                pass.set_pipeline(&self.volume.kernel.pipeline);
                pass.set_bind_group(0, &bg, &[]);
                pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
            }
            self.submit(enc, "corr volume", wall.then_some(&mut times.volume_secs))?;
            let mut enc = self.encoder("corr pool");
            let mut params_keep = Vec::new();
            for k in 1..levels {
                let (hp, wp) = level_shape(h, w, k - 1);
                let (h2, w2) = level_shape(h, w, k);
                let dst_words = self.row_words(h2 * w2);
                let items = match self.options.storage {
                    VolumeStorage::F32 => ne * p * h2 * w2,
                    VolumeStorage::F16 => ne * p * dst_words,
                };
                if items == 0 {
                    continue;
                }
                let params = UniformBuffer::new(
                    ctx,
                    "corr pool params",
                    &CorrPoolParams {
                        items: u32_of(items, "pool items")?,
                        src_w: u32_of(wp, "width")?,
                        src_row_words: u32_of(self.row_words(hp * wp), "row words")?,
                        dst_h: u32_of(h2, "height")?,
                        dst_w: u32_of(w2, "width")?,
                        dst_row_words: u32_of(dst_words, "row words")?,
                        ..Default::default()
                    },
                )?;
                let bg = self.pool.bind_group(
                    ctx,
                    &[
                        params.buffer(),
                        level_bufs[k - 1].buffer(),
                        level_bufs[k].buffer(),
                    ],
                )?;
                let groups = dispatch_size_2d(items as u64, POOL_WG_SIZE, self.max_wg())?;
                let tw = timer
                    .as_ref()
                    .and_then(|t| t.pass_writes((ci * levels + k) as u32));
                self.pool.encode(&mut enc, &bg, groups, tw);
                params_keep.push(params);
            }
            if ci + 1 == plans.len()
                && let Some(t) = &timer
            {
                t.resolve(&mut enc);
            }
            self.submit(enc, "corr pool", wall.then_some(&mut times.pool_secs))?;
            chunks.push(GpuChunk {
                first_edge: plan.first_edge,
                edges: ne,
                levels: level_bufs,
            });
        }
        if let Some(t) = &timer {
            let secs = t.read_secs(ctx)?;
            for (n, s) in secs.iter().enumerate() {
                if n % levels == 0 {
                    times.volume_secs += s;
                } else {
                    times.pool_secs += s;
                }
            }
        }
        Ok((
            GpuPyramid {
                edges: edges.len(),
                h,
                w,
                config: self.config,
                storage: self.options.storage,
                chunks,
            },
            times,
        ))
    }

    /// The stored-path lookup and its time (timestamps when available).
    pub fn lookup_profiled(
        &self,
        pyramid: &GpuPyramid,
        coords: &[f32],
    ) -> Result<(Vec<f32>, GpuStageTimes), CorrError> {
        self.lookup_impl(pyramid, coords, true)
    }

    fn lookup_impl(
        &self,
        pyramid: &GpuPyramid,
        coords: &[f32],
        profile: bool,
    ) -> Result<(Vec<f32>, GpuStageTimes), CorrError> {
        if pyramid.config != self.config || pyramid.storage != self.options.storage {
            return Err(CorrError::Pyramid(format!(
                "pyramid has {:?} / {:?}, backend uses {:?} / {:?}",
                pyramid.config, pyramid.storage, self.config, self.options.storage
            )));
        }
        let ctx = self.ctx;
        let (h, w) = (pyramid.h, pyramid.w);
        let p = h * w;
        check_coords(coords, pyramid.edges, h, w)?;
        let c = self.config.channels();
        let wl = self.config.window_len();
        let levels = self.config.levels;
        let timer = if profile {
            GpuTimer::new(ctx, "corr lookup", (pyramid.chunks.len() * levels) as u32)
        } else {
            None
        };
        let mut times = GpuStageTimes {
            from_timestamps: timer.is_some(),
            ..Default::default()
        };
        let wall = profile && timer.is_none();
        let mut out = vec![0.0f32; pyramid.edges * p * c];
        for (ci, chunk) in pyramid.chunks.iter().enumerate() {
            let items = chunk.edges * p;
            let range = chunk.first_edge * p..chunk.first_edge * p + items;
            let cbuf = GpuBuffer::from_slice(
                ctx,
                "corr coords",
                &coords[2 * range.start..2 * range.end],
                wgpu::BufferUsages::empty(),
            )?;
            let obuf = GpuBuffer::<f32>::zeroed(ctx, "corr lookup out", items * c)?;
            let mut enc = self.encoder("corr lookup");
            let mut keep = Vec::new();
            for k in 0..levels {
                let (h2, w2) = level_shape(h, w, k);
                let params = UniformBuffer::new(
                    ctx,
                    "corr sample params",
                    &CorrSampleParams {
                        items: items as u32,
                        h2: h2 as u32,
                        w2: w2 as u32,
                        row_words: self.row_words(h2 * w2) as u32,
                        radius: self.config.radius as u32,
                        channels: c as u32,
                        chan_offset: (k * wl) as u32,
                        inv_scale: 1.0 / (1u32 << k) as f32,
                    },
                )?;
                let bg = self.sample.bind_group(
                    ctx,
                    &[
                        params.buffer(),
                        chunk.levels[k].buffer(),
                        cbuf.buffer(),
                        obuf.buffer(),
                    ],
                )?;
                let groups = dispatch_size_2d(items as u64, SAMPLE_WG_SIZE, self.max_wg())?;
                let tw = timer
                    .as_ref()
                    .and_then(|t| t.pass_writes((ci * levels + k) as u32));
                self.sample.encode(&mut enc, &bg, groups, tw);
                keep.push(params);
            }
            if ci + 1 == pyramid.chunks.len()
                && let Some(t) = &timer
            {
                t.resolve(&mut enc);
            }
            self.submit(enc, "corr lookup", wall.then_some(&mut times.lookup_secs))?;
            let host = obuf.read(ctx)?;
            out[range.start * c..range.end * c].copy_from_slice(&host);
        }
        if let Some(t) = &timer {
            times.lookup_secs = t.read_secs(ctx)?.iter().sum();
        }
        Ok((out, times))
    }

    /// The on-the-fly lookup and its time (timestamps when available; `pool_secs` is the
    /// feature pooling, `lookup_secs` the correlation windows).
    pub fn lookup_alt_profiled(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        coords: &[f32],
    ) -> Result<(Vec<f32>, GpuStageTimes), CorrError> {
        self.alt_impl(fmaps, edges, coords, true)
    }

    fn alt_impl(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        coords: &[f32],
        profile: bool,
    ) -> Result<(Vec<f32>, GpuStageTimes), CorrError> {
        fmaps.check_edges(edges)?;
        let ctx = self.ctx;
        let (h, w, d) = (fmaps.h(), fmaps.w(), fmaps.d());
        let p = h * w;
        check_coords(coords, edges.len(), h, w)?;
        let c = self.config.channels();
        let wl = self.config.window_len();
        let levels = self.config.levels;
        let d4 = d / 4;
        // Per frame: every level's cells, in vec4 words.
        let mut level_offsets = Vec::with_capacity(levels);
        let mut frame_words = 0usize;
        for k in 0..levels {
            let (h2, w2) = level_shape(h, w, k);
            level_offsets.push(frame_words);
            frame_words += h2 * w2 * d4;
        }
        let plans = self.plan(
            edges,
            (p * c) as u64 * WORD_BYTES,
            (frame_words * 4) as u64 * WORD_BYTES,
            u64::MAX,
            "alt output",
        )?;
        let timer = if profile {
            GpuTimer::new(ctx, "corr alt", (plans.len() * 2 * levels) as u32)
        } else {
            None
        };
        let mut times = GpuStageTimes {
            from_timestamps: timer.is_some(),
            ..Default::default()
        };
        let wall = profile && timer.is_none();
        let mut out = vec![0.0f32; edges.len() * p * c];
        for (ci, plan) in plans.iter().enumerate() {
            let ne = plan.edges.len();
            let items = ne * p;
            let mut fpyr = vec![0.0f32; plan.frames.len() * frame_words * 4];
            for (lf, &f) in plan.frames.iter().enumerate() {
                let dst = &mut fpyr[lf * frame_words * 4..lf * frame_words * 4 + p * d];
                dst.copy_from_slice(fmaps.frame(f));
            }
            let fbuf = GpuBuffer::from_slice(ctx, "corr fpyr", &fpyr, wgpu::BufferUsages::empty())?;
            let ebuf = GpuBuffer::from_slice(
                ctx,
                "corr edges",
                &Self::local_edges(plan),
                wgpu::BufferUsages::empty(),
            )?;
            let range = plan.first_edge * p..plan.first_edge * p + items;
            let cbuf = GpuBuffer::from_slice(
                ctx,
                "corr coords",
                &coords[2 * range.start..2 * range.end],
                wgpu::BufferUsages::empty(),
            )?;
            let obuf = GpuBuffer::<f32>::zeroed(ctx, "corr alt out", items * c)?;
            let base = CorrAltParams {
                pixels: p as u32,
                dim4: d4 as u32,
                frame_stride: frame_words as u32,
                radius: self.config.radius as u32,
                channels: c as u32,
                scale: fmaps.scale(),
                ..Default::default()
            };
            let pass_base = (ci * 2 * levels) as u32;
            let mut enc = self.encoder("corr alt pool");
            let mut keep = Vec::new();
            for k in 1..levels {
                let (_, wp) = level_shape(h, w, k - 1);
                let (h2, w2) = level_shape(h, w, k);
                let n = plan.frames.len() * h2 * w2 * d4;
                if n == 0 {
                    continue;
                }
                let params = UniformBuffer::new(
                    ctx,
                    "corr pool fmap params",
                    &CorrAltParams {
                        items: n as u32,
                        src_offset: level_offsets[k - 1] as u32,
                        src_w: wp as u32,
                        dst_offset: level_offsets[k] as u32,
                        h2: h2 as u32,
                        w2: w2 as u32,
                        ..base
                    },
                )?;
                let bg = self
                    .pool_fmap
                    .bind_group(ctx, &[params.buffer(), fbuf.buffer()])?;
                let groups = dispatch_size_2d(n as u64, ALT_WG_SIZE, self.max_wg())?;
                let tw = timer
                    .as_ref()
                    .and_then(|t| t.pass_writes(pass_base + k as u32));
                self.pool_fmap.encode(&mut enc, &bg, groups, tw);
                keep.push(params);
            }
            self.submit(enc, "corr alt pool", wall.then_some(&mut times.pool_secs))?;
            let mut enc = self.encoder("corr alt");
            for (k, &offset) in level_offsets.iter().enumerate() {
                let (h2, w2) = level_shape(h, w, k);
                let params = UniformBuffer::new(
                    ctx,
                    "corr alt params",
                    &CorrAltParams {
                        items: items as u32,
                        src_offset: offset as u32,
                        src_w: w2 as u32,
                        h2: h2 as u32,
                        w2: w2 as u32,
                        chan_offset: (k * wl) as u32,
                        inv_scale: 1.0 / (1u32 << k) as f32,
                        ..base
                    },
                )?;
                let bg = self.alt.bind_group(
                    ctx,
                    &[
                        params.buffer(),
                        fbuf.buffer(),
                        ebuf.buffer(),
                        cbuf.buffer(),
                        obuf.buffer(),
                    ],
                )?;
                let groups = dispatch_size_2d(items as u64, ALT_WG_SIZE, self.max_wg())?;
                let tw = timer
                    .as_ref()
                    .and_then(|t| t.pass_writes(pass_base + (levels + k) as u32));
                self.alt.encode(&mut enc, &bg, groups, tw);
                keep.push(params);
            }
            if ci + 1 == plans.len()
                && let Some(t) = &timer
            {
                t.resolve(&mut enc);
            }
            self.submit(enc, "corr alt", wall.then_some(&mut times.lookup_secs))?;
            let host = obuf.read(ctx)?;
            out[range.start * c..range.end * c].copy_from_slice(&host);
        }
        if let Some(t) = &timer {
            for (n, s) in t.read_secs(ctx)?.iter().enumerate() {
                if n % (2 * levels) < levels {
                    times.pool_secs += s;
                } else {
                    times.lookup_secs += s;
                }
            }
        }
        Ok((out, times))
    }
}

impl CorrBackend for GpuCorr<'_> {
    type Pyramid = GpuPyramid;

    fn name(&self) -> String {
        format!("gpu:{} ({:?})", self.ctx.info.name, self.options.storage)
    }

    fn config(&self) -> CorrConfig {
        self.config
    }

    fn build(&self, fmaps: &FeatureMaps<'_>, edges: &[Edge]) -> Result<GpuPyramid, CorrError> {
        self.build_impl(fmaps, edges, false).map(|(p, _)| p)
    }

    fn lookup(&self, pyramid: &GpuPyramid, coords: &[f32]) -> Result<Vec<f32>, CorrError> {
        self.lookup_impl(pyramid, coords, false).map(|(o, _)| o)
    }

    fn lookup_alt(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        coords: &[f32],
    ) -> Result<Vec<f32>, CorrError> {
        self.alt_impl(fmaps, edges, coords, false).map(|(o, _)| o)
    }

    fn to_host(&self, pyramid: &GpuPyramid) -> Result<CorrPyramid, CorrError> {
        let (h, w) = (pyramid.h, pyramid.w);
        let p = h * w;
        let mut host = CorrPyramid::zeros(pyramid.edges, h, w, pyramid.config);
        for chunk in &pyramid.chunks {
            for (k, buf) in chunk.levels.iter().enumerate() {
                let CorrLevel { h2, w2, data } = &mut host.levels[k];
                let cells = *h2 * *w2;
                if cells == 0 {
                    continue;
                }
                let words = buf.read(self.ctx)?;
                let rw = self.row_words(cells);
                let dst = &mut data
                    [chunk.first_edge * p * cells..(chunk.first_edge + chunk.edges) * p * cells];
                for (row, out_row) in dst.chunks_exact_mut(cells).enumerate() {
                    let src = &words[row * rw..(row + 1) * rw];
                    for (cell, o) in out_row.iter_mut().enumerate() {
                        *o = match pyramid.storage {
                            VolumeStorage::F32 => f32::from_bits(src[cell]),
                            VolumeStorage::F16 => {
                                let word = src[cell / 2];
                                f16_bits_to_f32(if cell % 2 == 0 {
                                    word & 0xffff
                                } else {
                                    word >> 16
                                })
                            }
                        };
                    }
                }
            }
        }
        Ok(host)
    }
}

/// IEEE binary16 bits to f32 (host twin of `f16_value` in the corr shaders).
pub fn f16_bits_to_f32(h: u32) -> f32 {
    /// 2^-24, the value of the smallest subnormal half.
    const SUBNORMAL_UNIT: f32 = 5.960_464_5e-8;
    let sign = (h & 0x8000) << 16;
    let e = (h >> 10) & 0x1f;
    let m = h & 0x3ff;
    match e {
        0 => {
            let mag = m as f32 * SUBNORMAL_UNIT;
            if sign != 0 { -mag } else { mag }
        }
        31 => f32::from_bits(sign | 0x7f80_0000 | (m << 13)),
        _ => f32::from_bits(sign | ((e + 112) << 23) | (m << 13)),
    }
}
