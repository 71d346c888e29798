//! Correlation volumes and their lookup (DROID-SLAM §3.1), with a CPU and a wgpu backend.
//!
//! ## Definition
//! For an edge `(i, j)` of the frame graph and feature maps `f_i, f_j` of shape `[H, W, D]`
//! (channel-last f32, `D` a multiple of [`FEATURE_DIM_MULTIPLE`], 1/8 image resolution):
//!
//! ```text
//! C_ij(u1, v1, u2, v2) = s · <f_i(u1, v1), f_j(u2, v2)>
//! ```
//!
//! stored per edge as a `[H·W, H·W]` row-major matrix (row: pixel `v1·W + u1` of frame i,
//! column: pixel `v2·W + u2` of frame j), i.e. the GEMM `s · F_i F_jᵀ`.
//!
//! ## Scale
//! The scale `s` is the feature maps' ([`FeatureMaps::with_scale`], [`CorrScale`]):
//! - `1/√D` ([`CorrScale::InverseSqrtDim`], the default): the weight-free operator's, on its
//!   unit-length descriptors, so that `√D · C` is a cosine;
//! - `1/16` ([`CorrScale::Droid`]) for DROID-SLAM's learned operator, the scale its weights
//!   were trained with: `droid_slam/modules/corr.py`, `CorrBlock.corr`, divides both feature
//!   maps by 4 before the product (`fmap1 = fmap1.reshape(batch*num, dim, ht*wd) / 4.0`, the
//!   same for `fmap2`, then `torch.matmul(fmap1.transpose(1,2), fmap2)`), and the on-the-fly
//!   kernel (`src/altcorr_kernel.cu`, `corr_forward_kernel`) divides each feature by `4.0`
//!   too. Dividing by a power of two is exact in binary floating point, so `(a/4)·(b/4)`
//!   summed equals `(Σ a·b)/16` bit for bit (barring subnormals): densa multiplies the dot
//!   product by `1/16` once. For DROID's `D = 128` this is `1/√128 · √128/16 ≈ 0.707` times
//!   the default scale.
//!
//! ## Pyramid
//! Level 0 is the volume; level `k ≥ 1` average-pools the last two dims of level `k − 1` with
//! kernel 2, stride 2 and floor sizes, so level `k` has `(H >> k) × (W >> k)` cells per row
//! (DROID's `avg_pool2d(corr, 2, stride=2)`, equivalent to a `2^k` block average of level 0).
//!
//! ## Lookup
//! Coordinates are `[E, H, W, 2]` f32 `(x, y)` in level-0 pixels of frame j (centre of the
//! top-left pixel at (0, 0)). At level `k`, `(x_k, y_k) = (x, y) / 2^k`, and for offsets
//! `ox, oy ∈ [−r, r]` the sample at `(x_k + ox, y_k + oy)` is bilinear over the four
//! surrounding cells; a cell outside the `(H >> k) × (W >> k)` map reads 0 (so do all samples
//! of a non-finite coordinate or one farther than [`FAR_COORD_PX`]). The output is
//! `[E, H, W, C]` with `C = levels · (2r + 1)²` and the channel order of DROID-SLAM's
//! `corr_index_forward_kernel` (level-major, then the x offset, then the y offset):
//!
//! ```text
//! channel(k, ox, oy) = k·(2r+1)² + (ox + r)·(2r+1) + (oy + r)
//! ```
//!
//! ## Coordinate gradient
//! With `x0 = floor(x_k)`, `fx = x_k − x0` (same for y) and cells `g(x, y)` (0 outside):
//! `∂out/∂x = 2^-k · [(1 − fy)(g(x0+1, y0) − g(x0, y0)) + fy (g(x0+1, y0+1) − g(x0, y0+1))]`,
//! and symmetrically for y. At an exact integer coordinate `floor` picks the cell to the
//! right / below, so the derivative there is the one-sided derivative from the right / below.
//!
//! ## On-the-fly ("alternate") correlation
//! [`CorrBackend::lookup_alt`] never stores the volume: it average-pools `f_j` by `2^k` (the
//! same floor-size 2×2 cascade) and correlates `f_i(p)` with the pooled map at each window
//! cell. Pooling is linear, so this equals the stored path exactly in real arithmetic (only
//! float rounding differs); it is the low-memory path for global BA over many edges.
//!
//! ## Backends and memory
//! [`cpu::CpuCorr`] (faer GEMM, rayon pooling and lookup; production, not only an oracle) and
//! [`gpu::GpuCorr`] (WGSL kernels; batches of edges split so that no binding exceeds the
//! device's storage-binding limit; optional f16 volume storage) implement [`CorrBackend`];
//! [`reference`](mod@reference) is a naive f64 twin for tests. [`memory`] gives bytes per edge for each
//! variant and picks one under a budget.

pub mod cpu;
pub mod gpu;
pub mod memory;
pub mod reference;

pub use cpu::{CpuCorr, PooledTargets};
pub use gpu::{GpuCorr, GpuCorrOptions, GpuPyramid, VolumeKernelKind, VolumeStorage};
pub use memory::{CorrVariant, bytes_per_edge, choose_variant};

use serde::{Deserialize, Serialize};

/// Pyramid levels (DROID-SLAM `num_levels = 4`, kernels 1, 2, 4, 8).
pub const DEFAULT_LEVELS: usize = 4;
/// Lookup radius r (DROID-SLAM `radius = 3`: a 7×7 window).
pub const DEFAULT_RADIUS: usize = 3;
/// The feature dimension D must be a multiple of this (vec4 loads in the shaders).
pub const FEATURE_DIM_MULTIPLE: usize = 4;
/// Coordinates with `|x|` or `|y|` at or above this (pixels) read 0 everywhere: far outside
/// any map, and keeps the integer cell arithmetic far from overflow.
pub const FAR_COORD_PX: f32 = 1.0e7;
/// Largest supported pyramid depth (`2^k` must stay a sensible pooling size).
pub const MAX_LEVELS: usize = 8;
/// Largest supported lookup radius (the GPU kernels keep a `(2r + 2)²` window in registers).
pub const MAX_RADIUS: usize = 7;

/// Anything that goes wrong building or sampling correlation volumes.
#[derive(Debug, thiserror::Error)]
pub enum CorrError {
    /// A configuration field is out of range.
    #[error("corr config: `{field}` = {value}, expected {expected}")]
    Config {
        /// The field name.
        field: &'static str,
        /// The value given.
        value: String,
        /// What is allowed.
        expected: String,
    },
    /// An input array has the wrong length or shape.
    #[error("corr input `{what}`: expected {expected}, got {got}")]
    Shape {
        /// Which input.
        what: &'static str,
        /// The expected length / shape.
        expected: String,
        /// The given length / shape.
        got: String,
    },
    /// An edge names a frame that does not exist.
    #[error("corr edge {edge} = ({i}, {j}): frame index out of range, expected < {frames}")]
    EdgeOutOfRange {
        /// Position of the edge in the list.
        edge: usize,
        /// Source frame.
        i: usize,
        /// Target frame.
        j: usize,
        /// Number of frames.
        frames: usize,
    },
    /// No variant fits the memory budget.
    #[error(
        "corr memory budget of {budget_bytes} bytes is too small for {edges} edges: the \
         cheapest variant needs {needed_bytes} bytes"
    )]
    Budget {
        /// The budget.
        budget_bytes: u64,
        /// Number of edges.
        edges: usize,
        /// What the cheapest variant needs.
        needed_bytes: u64,
    },
    /// The GPU backend failed.
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    /// A pyramid was sampled with coordinates of another shape or with another backend's data.
    #[error("corr pyramid mismatch: {0}")]
    Pyramid(String),
}

/// Pyramid depth and lookup radius (the `[corr]` section of the configuration).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct CorrConfig {
    /// Pyramid levels, 1 to [`MAX_LEVELS`]. Default [`DEFAULT_LEVELS`] (4): DROID-SLAM's
    /// `CorrBlock(num_levels=4)`.
    pub levels: usize,
    /// Lookup radius `r`, grid cells, 0 to [`MAX_RADIUS`]; the window is `(2r + 1)²` cells.
    /// Default [`DEFAULT_RADIUS`] (3): DROID-SLAM's `CorrBlock(radius=3)`.
    pub radius: usize,
}

impl Default for CorrConfig {
    fn default() -> Self {
        Self {
            levels: DEFAULT_LEVELS,
            radius: DEFAULT_RADIUS,
        }
    }
}

impl CorrConfig {
    /// Window side `2r + 1`.
    pub fn window_side(&self) -> usize {
        2 * self.radius + 1
    }

    /// Samples per level `(2r + 1)²`.
    pub fn window_len(&self) -> usize {
        self.window_side() * self.window_side()
    }

    /// Output channels per pixel `levels · (2r + 1)²` (196 by default).
    pub fn channels(&self) -> usize {
        self.levels * self.window_len()
    }

    /// The output channel of level `k` and offsets `(ox, oy)` (see the module docs).
    pub fn channel(&self, level: usize, ox: i32, oy: i32) -> usize {
        let r = self.radius as i32;
        let s = self.window_side();
        level * self.window_len() + ((ox + r) as usize) * s + (oy + r) as usize
    }

    /// Checks `1 ≤ levels ≤ MAX_LEVELS` and `radius ≤ MAX_RADIUS`.
    pub fn validate(&self) -> Result<(), CorrError> {
        if self.levels == 0 || self.levels > MAX_LEVELS {
            return Err(CorrError::Config {
                field: "levels",
                value: self.levels.to_string(),
                expected: format!("1..={MAX_LEVELS}"),
            });
        }
        if self.radius > MAX_RADIUS {
            return Err(CorrError::Config {
                field: "radius",
                value: self.radius.to_string(),
                expected: format!("0..={MAX_RADIUS}"),
            });
        }
        Ok(())
    }
}

/// An edge `(i, j)` of the frame graph: correlate frame i's features with frame j's.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Edge {
    /// Source frame (volume rows, the pixel whose coordinates are looked up).
    pub i: usize,
    /// Target frame (volume columns; coordinates are in its pixels).
    pub j: usize,
}

impl Edge {
    /// The edge `(i, j)`.
    pub fn new(i: usize, j: usize) -> Self {
        Self { i, j }
    }
}

/// Feature maps of several frames, each `[H, W, D]` f32, channel-last, row-major: one
/// contiguous `[frames, H, W, D]` slice ([`Self::new`]) or a slice per frame
/// ([`Self::from_frames`], which spares the system a copy of its keyframes' maps per call).
#[derive(Clone, Debug)]
pub struct FeatureMaps<'a> {
    maps: Vec<&'a [f32]>,
    h: usize,
    w: usize,
    d: usize,
    scale: CorrScale,
}

/// DROID-SLAM divides each feature map by this before correlating them
/// (`droid_slam/modules/corr.py`, `CorrBlock.corr`; `src/altcorr_kernel.cu`).
pub const DROID_FEATURE_DIVISOR: f32 = 4.0;

/// How the dot products of a correlation volume are scaled (see the module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CorrScale {
    /// `1/√D`: the weight-free operator's (its descriptors have unit length).
    #[default]
    InverseSqrtDim,
    /// `1/16`: DROID-SLAM's, both maps divided by [`DROID_FEATURE_DIVISOR`] (what the learned
    /// operator's weights were trained with).
    Droid,
}

impl CorrScale {
    /// The factor for `d`-dimensional features.
    pub fn factor(self, d: usize) -> f32 {
        match self {
            Self::InverseSqrtDim => 1.0 / (d as f32).sqrt(),
            Self::Droid => 1.0 / (DROID_FEATURE_DIVISOR * DROID_FEATURE_DIVISOR),
        }
    }

    /// The factor in f64 (for the reference).
    pub fn factor_f64(self, d: usize) -> f64 {
        match self {
            Self::InverseSqrtDim => 1.0 / (d as f64).sqrt(),
            Self::Droid => 1.0 / f64::from(DROID_FEATURE_DIVISOR * DROID_FEATURE_DIVISOR),
        }
    }
}

impl<'a> FeatureMaps<'a> {
    /// Wraps `data` (`frames · h · w · d` values); `d` must be a positive multiple of
    /// [`FEATURE_DIM_MULTIPLE`] and `h, w ≥ 1`.
    pub fn new(
        data: &'a [f32],
        frames: usize,
        h: usize,
        w: usize,
        d: usize,
    ) -> Result<Self, CorrError> {
        Self::check_shape(h, w, d)?;
        let expected = frames
            .checked_mul(h * w * d)
            .ok_or_else(|| CorrError::Shape {
                what: "feature maps",
                expected: "a size that fits in memory".to_string(),
                got: format!("[{frames}, {h}, {w}, {d}]"),
            })?;
        if data.len() != expected {
            return Err(CorrError::Shape {
                what: "feature maps",
                expected: format!("[{frames}, {h}, {w}, {d}] = {expected} values"),
                got: format!("{} values", data.len()),
            });
        }
        Ok(Self {
            maps: data.chunks_exact(h * w * d).collect(),
            h,
            w,
            d,
            scale: CorrScale::default(),
        })
    }

    /// The same maps correlated with `scale` (default [`CorrScale::InverseSqrtDim`]).
    pub fn with_scale(mut self, scale: CorrScale) -> Self {
        self.scale = scale;
        self
    }

    /// Wraps one `[H, W, D]` map per frame (`h · w · d` values each); the same shape rules
    /// as [`Self::new`].
    pub fn from_frames(
        maps: Vec<&'a [f32]>,
        h: usize,
        w: usize,
        d: usize,
    ) -> Result<Self, CorrError> {
        Self::check_shape(h, w, d)?;
        let n = h * w * d;
        if let Some((f, m)) = maps.iter().enumerate().find(|(_, m)| m.len() != n) {
            return Err(CorrError::Shape {
                what: "feature map",
                expected: format!("frame {f}: [{h}, {w}, {d}] = {n} values"),
                got: format!("{} values", m.len()),
            });
        }
        Ok(Self {
            maps,
            h,
            w,
            d,
            scale: CorrScale::default(),
        })
    }

    fn check_shape(h: usize, w: usize, d: usize) -> Result<(), CorrError> {
        if d == 0 || !d.is_multiple_of(FEATURE_DIM_MULTIPLE) {
            return Err(CorrError::Config {
                field: "feature dim D",
                value: d.to_string(),
                expected: format!("a positive multiple of {FEATURE_DIM_MULTIPLE}"),
            });
        }
        if h == 0 || w == 0 {
            return Err(CorrError::Shape {
                what: "feature maps",
                expected: "H ≥ 1 and W ≥ 1".to_string(),
                got: format!("H = {h}, W = {w}"),
            });
        }
        Ok(())
    }

    /// Number of frames.
    pub fn frames(&self) -> usize {
        self.maps.len()
    }

    /// Height H (rows).
    pub fn h(&self) -> usize {
        self.h
    }

    /// Width W (columns).
    pub fn w(&self) -> usize {
        self.w
    }

    /// Feature dimension D.
    pub fn d(&self) -> usize {
        self.d
    }

    /// Pixels per frame `H · W`.
    pub fn pixels(&self) -> usize {
        self.h * self.w
    }

    /// The `[H, W, D]` map of frame `f` (callers check `f < frames`).
    pub fn frame(&self, f: usize) -> &'a [f32] {
        self.maps[f]
    }

    /// The correlation scale `s` (`1/√D` unless set with [`Self::with_scale`]).
    pub fn scale(&self) -> f32 {
        self.scale.factor(self.d)
    }

    /// Which correlation scale the maps carry.
    pub fn scale_kind(&self) -> CorrScale {
        self.scale
    }

    /// Checks that every edge names existing frames.
    pub fn check_edges(&self, edges: &[Edge]) -> Result<(), CorrError> {
        for (n, e) in edges.iter().enumerate() {
            if e.i >= self.frames() || e.j >= self.frames() {
                return Err(CorrError::EdgeOutOfRange {
                    edge: n,
                    i: e.i,
                    j: e.j,
                    frames: self.frames(),
                });
            }
        }
        Ok(())
    }
}

/// Which pyramid levels the on-the-fly lookup computes per pixel.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum AltLevels {
    /// Every level (what a learned operator reads).
    #[default]
    All,
    /// Levels from the finest up to and including the first whose window maximum
    /// ([`window_peak`]) lies strictly inside the window ([`peak_is_interior`]); the windows of
    /// the coarser levels are left 0.
    UntilInteriorPeak,
}

/// The index (channel order of the window) and value of the largest entry of one level's
/// window; the first one wins a tie. `(0, −∞)` for an empty window.
pub fn window_peak(window: &[f32]) -> (usize, f32) {
    // The maximum over independent lanes (vectorises), then its first position: the same
    // answer as a running `>` comparison, NaN entries never winning.
    const LANES: usize = 8;
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let chunks = window.chunks_exact(LANES);
    let tail = chunks.remainder();
    for chunk in chunks {
        for (m, v) in lanes.iter_mut().zip(chunk) {
            if *v > *m {
                *m = *v;
            }
        }
    }
    let mut peak = f32::NEG_INFINITY;
    for v in lanes.iter().chain(tail) {
        if *v > peak {
            peak = *v;
        }
    }
    match window.iter().position(|v| *v == peak) {
        Some(k) if peak > f32::NEG_INFINITY => (k, peak),
        _ => (0, f32::NEG_INFINITY),
    }
}

/// Whether window index `best` (of a `(2r+1)²` window in the lookup's channel order) has both
/// offsets strictly inside `(−r, r)`.
pub fn peak_is_interior(best: usize, radius: usize) -> bool {
    let side = 2 * radius + 1;
    let (ox, oy) = (best / side, best % side);
    ox > 0 && ox + 1 < side && oy > 0 && oy + 1 < side
}

/// `(H >> k, W >> k)`: the cell grid of pyramid level `k` (floor sizes).
pub fn level_shape(h: usize, w: usize, level: usize) -> (usize, usize) {
    (h >> level, w >> level)
}

/// One pyramid level on the host: `[E, H·W, h2·w2]` f32.
#[derive(Clone, Debug, PartialEq)]
pub struct CorrLevel {
    /// Cell rows `H >> k`.
    pub h2: usize,
    /// Cell columns `W >> k`.
    pub w2: usize,
    /// Values `[E, H·W, h2·w2]`.
    pub data: Vec<f32>,
}

/// A correlation pyramid on the host (what [`CpuCorr`] builds, and what every backend can
/// read back for tests).
#[derive(Clone, Debug, PartialEq)]
pub struct CorrPyramid {
    /// Number of edges E.
    pub edges: usize,
    /// Source height H.
    pub h: usize,
    /// Source width W.
    pub w: usize,
    /// Levels and radius.
    pub config: CorrConfig,
    /// Level 0 (the volume) to `levels − 1`.
    pub levels: Vec<CorrLevel>,
}

impl CorrPyramid {
    /// A zero pyramid for `edges` edges of `h × w` maps.
    pub fn zeros(edges: usize, h: usize, w: usize, config: CorrConfig) -> Self {
        let hw = h * w;
        let levels = (0..config.levels)
            .map(|k| {
                let (h2, w2) = level_shape(h, w, k);
                CorrLevel {
                    h2,
                    w2,
                    data: vec![0.0; edges * hw * h2 * w2],
                }
            })
            .collect();
        Self {
            edges,
            h,
            w,
            config,
            levels,
        }
    }

    /// Source pixels per edge `H · W`.
    pub fn pixels(&self) -> usize {
        self.h * self.w
    }

    /// Bytes held (f32).
    pub fn size_bytes(&self) -> u64 {
        self.levels
            .iter()
            .map(|l| (l.data.len() * std::mem::size_of::<f32>()) as u64)
            .sum()
    }
}

/// Checks a coordinate array `[E, H, W, 2]`.
pub fn check_coords(coords: &[f32], edges: usize, h: usize, w: usize) -> Result<(), CorrError> {
    let expected = edges * h * w * 2;
    if coords.len() != expected {
        return Err(CorrError::Shape {
            what: "coords",
            expected: format!("[{edges}, {h}, {w}, 2] = {expected} values"),
            got: format!("{} values", coords.len()),
        });
    }
    Ok(())
}

/// One correlation backend: builds pyramids for a batch of edges and samples them.
///
/// Every method takes and returns host arrays, so one test body runs on every backend.
pub trait CorrBackend {
    /// The backend's pyramid (host memory for the CPU, device buffers for the GPU).
    type Pyramid;

    /// A short name for logs and test messages (`cpu`, `gpu:<adapter>`).
    fn name(&self) -> String;

    /// Levels and radius in use.
    fn config(&self) -> CorrConfig;

    /// Builds the pyramid of every edge (`[E, H·W, h_k·w_k]` per level).
    fn build(&self, fmaps: &FeatureMaps<'_>, edges: &[Edge]) -> Result<Self::Pyramid, CorrError>;

    /// Samples the pyramid at `coords` `[E, H, W, 2]`; returns `[E, H, W, C]`.
    fn lookup(&self, pyramid: &Self::Pyramid, coords: &[f32]) -> Result<Vec<f32>, CorrError>;

    /// The on-the-fly lookup: same result as `lookup(build(..), coords)` without storing the
    /// volume.
    fn lookup_alt(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        coords: &[f32],
    ) -> Result<Vec<f32>, CorrError>;

    /// The pyramid as host arrays (f16 storage is widened to f32).
    fn to_host(&self, pyramid: &Self::Pyramid) -> Result<CorrPyramid, CorrError>;
}
