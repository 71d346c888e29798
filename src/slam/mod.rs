//! The SLAM system (DROID-SLAM §3): tracking, keyframes, a windowed frontend, a global
//! backend and a pose for every input frame, on the correlation ([`crate::corr`]) and dense BA
//! ([`crate::ba`]) modules, driven by an [`UpdateOperator`].
//!
//! ## Data flow per input frame
//! 1. **Features** at 1/`s` resolution ([`crate::features`]), luma at input resolution.
//! 2. **Tracking** against the newest keyframe `r` (motion-only BA, depths fixed): for
//!    [`SystemTuning::track_iters`] rounds ([`SystemTuning::cold_track_iters`] for the first
//!    frame, which has no motion to predict from), reproject `r`'s pixels with the current pose
//!    estimate, sample the on-the-fly correlation there, ask the operator for targets and
//!    weights, and take [`SystemTuning::track_ba_iters`] Gauss–Newton steps. The pose starts
//!    from a constant-velocity prediction. Stereo adds the edge into the right image.
//! 3. **Motion filter**: when the mean induced flow of `r`'s pixels exceeds
//!    `filter.thresh_px` (grid pixels), the frame becomes a keyframe. Its inverse depth starts
//!    from the sensor (RGB-D), else from `r`'s depths carried over.
//! 4. **Frontend**: windowed BA over the last `frontend.window` keyframes, edges between
//!    keyframes at most `frontend.radius` apart (both directions; plus each keyframe's stereo
//!    edge), [`SystemTuning::frontend_iters`] update rounds of `ba.iterations` GN steps each.
//!    The oldest keyframe of the window is fixed (the gauge). With `frontend.edges = "graph"`
//!    the rounds run over DROID's factor graph instead, kept from call to call: proximity
//!    edges from the newest keyframes, edges ageing and retiring within a budget, retired
//!    edges kept at their last targets (`Slam::graph_frontend`). Two more DROID steps are
//!    available, off by default: the redundant-keyframe test after the rounds
//!    (`frontend.keyframe_thresh_px`, `Slam::remove_redundant_keyframe`) and a warm-up pass
//!    over the first `frontend.warmup` keyframes (`frontend.init_iters`). All three were
//!    measured to cost accuracy with the weight-free operator ([`crate::config::FrontendConfig`]).
//! 5. **Backend** at the end, and every `backend.every` keyframes during the run (default half
//!    the keyframe buffer): the same over all keyframes still in the buffer (on-the-fly
//!    correlation only), the first of them fixed.
//! 6. **Every frame's pose**: a non-keyframe's pose is relative to its reference keyframe,
//!    `cam_from_world = cam_from_ref · ref_from_world`, so it follows the keyframe's refined
//!    pose. With [`SystemTuning::refill`] (default) `cam_from_ref` is tracked once more when
//!    the map around the reference is refined: when the next keyframe's frontend has run (the
//!    newest frames after the backend), as DROID-SLAM's trajectory filler re-tracks every
//!    frame against the final map. Tracking-time depths are poor early on and in mono (sim
//!    mono, 100 frames: 36.3 → 8.9 mm); the frames wait with their data, at most
//!    [`SystemTuning::refill_max_pending`].
//!
//! ## Reusing the operator's outputs
//! With a pixel-wise operator (the weight-free one) a frontend, backend or tracking round
//! evaluates only the pixels whose reprojection moved by more than
//! [`SystemTuning::reuse_tol_cells`] since they were last evaluated; the others keep their
//! target, confidence and damping ([`target_cache`]). The frontend and backend share one
//! cache keyed by the edges' frame ids; tracking a frame keeps one for its own rounds.
//!
//! ## Depth time offset
//! TUM's Kinect depth is captured up to 20 ms away from its image; with
//! [`SystemTuning::depth_time_sync`] the depth map is moved to the image time
//! ([`warp_depth`]) with the constant-velocity motion (off by default: no measured gain).
//!
//! ## Rolling shutter
//! A frame with [`Frame::rolling_shutter`] timing (TUM's Kinect: `input.readout_s`) is first
//! rectified to a global-shutter image at its timestamp ([`rolling_shutter`], rotation only)
//! with the angular velocity predicted over the last [`SystemTuning::rolling_shutter_span`]
//! tracked frames, `ω = log(R_new R_old⁻¹)/Δt` (lagging by about two frames). Once the frame
//! is tracked it is rectified again with the velocity up to its own pose
//! ([`SystemTuning::rolling_shutter_rekey`]) before it becomes a keyframe or waits for the
//! refill. Measuring `ω` over one frame only, or skipping the second rectification, lets the
//! tracking error feed back into the next rectification (TUM fr1/rpy diverged with a 40 ms
//! readout). Without the rectification the readout biases every tilt the same way (TUM
//! fr1/rpy, rgbd: the pitch error grew by 4° over the 120 frames). The model neglects the
//! translation during the readout: on the sim's orbit, where translation and rotation cancel
//! for the fixated object, rectifying makes the ATE worse (4.0 → 18.7 mm), so only the TUM
//! preset sets a readout.
//!
//! ## Preparing the next frame ahead
//! [`Slam::track_ahead`] (what `densa run` calls) hands over the next frame too: once the
//! current frame is tracked, the next one is rectified with its predicted angular velocity
//! and prepared (luma, features, grid depths) as a rayon task beside the current frame's
//! rekey, frontend and refill, which fills the workers' idle gaps between those parallel
//! loops. The inputs it reads (the tracked poses, the velocity) are final by then, and its
//! turn checks that the velocity is the one it was rectified with, so the trajectory is the
//! same to the bit as calling [`Slam::track`] frame by frame (`tests/slam_e2e.rs`).
//!
//! ## Backends
//! On the CPU backend every BA is [`crate::ba::solve`] (f64) and every correlation lookup
//! [`CpuCorr::lookup_alt_into`]. With a GPU context ([`Slam::set_gpu`], chosen from
//! `--backend` by [`output::resolve_run_backend`]) the same problems go to
//! [`crate::ba::gpu::solve_with`] (f32 kernels, pose system in f64 on the host) and to
//! [`crate::corr::GpuCorr`]'s on-the-fly lookup; features, the update operator and the graph
//! logic stay on the CPU. Both backends are deterministic; they agree to f32 rounding
//! (`tests/slam_gpu.rs`).
//!
//! ## Prior mode
//! `--mode prior` is monocular input plus a [`crate::prior::DepthPrior`]: at every new
//! keyframe the prior predicts metric depth for the frame (never reading the dataset's own
//! depth: only a simulated model does), which enters BA through the same RGB-D term as a
//! depth sensor (`sensor_disp`, grid medians of the map). The robust scale fit sees the
//! previous keyframe's BA-refined inverse depths carried into the new keyframe
//! ([`crate::prior::BaDepths`]), so between metric references the prior follows the map's
//! scale.
//!
//! ## Tracking loss
//! A frame whose tracking has too few confident pixels ([`SystemTuning::min_tracked_fraction`])
//! or whose BA failed is marked lost: it keeps the predicted pose, is listed in the summary,
//! and after [`SystemTuning::max_lost_frames`] lost frames in a row the run stops with the
//! trajectory so far marked partial.

pub mod output;
pub mod rolling_shutter;
pub mod stereo_init;
pub mod target_cache;

use crate::Trajectory;
use crate::ba::{self, BaConfig, Camera, DbaProblem, Edge as BaEdge, SensorDepth};
pub use crate::config::SlamMode;
use crate::config::{
    COLD_TRACK_SETTLED_CELLS, DEFAULT_FRONTEND_ITERS, DEFAULT_FRONTEND_ITERS_RGBD, FrontendEdges,
    SlamConfig, SystemTuning, rekey_min_shift_px, reuse_tol_cells,
};
use crate::corr::{CorrConfig, CpuCorr, Edge as CorrEdge, FeatureMaps};
use crate::features::{FeatureExtractor, FeatureMap};
use crate::geometry::{Intrinsics, Se3};
use crate::gpu::GpuContext;
use crate::io::{Frame, RowTiming};
use crate::update::{
    ClassicalOperator, EdgeFrames, EdgeImages, Luma, UpdateInput, UpdateOperator, UpdateOutput,
};
use glam::{DVec2, DVec3};
use image::RgbImage;
use rayon::prelude::*;
use std::sync::Arc;
use std::time::Instant;
use target_cache::EdgeKey;

/// Errors of the SLAM system.
#[derive(Debug, thiserror::Error)]
pub enum SlamError {
    /// The input does not fit the mode or the configuration (names what is missing).
    #[error("slam input: {0}")]
    Input(String),
    /// A feature extraction error.
    #[error(transparent)]
    Features(#[from] crate::features::FeatureError),
    /// A correlation error.
    #[error(transparent)]
    Corr(#[from] crate::corr::CorrError),
    /// A bundle adjustment input error.
    #[error(transparent)]
    Ba(#[from] crate::ba::BaError),
    /// An update operator error.
    #[error(transparent)]
    Update(#[from] crate::update::UpdateError),
    /// A network error (learned operator).
    #[error(transparent)]
    Net(#[from] crate::net::NetError),
    /// A depth prior error (prior mode).
    #[error(transparent)]
    Prior(#[from] crate::prior::PriorError),
    /// The GPU backend could not start (`--backend gpu` without a working adapter).
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
}

/// Largest correlation buffer kept from one tracking or BA call for the next, bytes: the
/// frontend's (about 28 MB at 320 x 240 with 30 edges) is kept, the final backend's is not.
pub const CORR_SCRATCH_KEEP_BYTES: usize = 64 << 20;
/// [`Slam::backend_name`] on the GPU (the name `summary.json` reports).
pub const BACKEND_WGPU: &str = "wgpu";
/// [`Slam::backend_name`] on the CPU.
pub const BACKEND_CPU: &str = "cpu";
/// Depth–image time offsets below this are not corrected, seconds.
const DEPTH_SYNC_MIN_SECS: f64 = 1e-6;

/// `depth` (captured by a camera with intrinsics `k`) seen from a camera at
/// `image_from_depth`: each valid pixel is back-projected, moved, and splatted to its
/// nearest pixel, the nearest surface winning; pixels nothing lands on are invalid (0).
pub fn warp_depth(
    depth: &crate::io::DepthMap,
    k: &crate::geometry::Intrinsics,
    image_from_depth: &Se3,
) -> crate::io::DepthMap {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let mut out = crate::io::DepthMap::zeros(depth.width, depth.height);
    for y in 0..h {
        for x in 0..w {
            let z = depth.data[y * w + x];
            if !(z.is_finite() && z > 0.0) {
                continue;
            }
            let p = k.backproject(DVec2::new(x as f64, y as f64), 1.0 / z as f64, None, None);
            let q = image_from_depth.act(p);
            if q.z <= 0.0 {
                continue;
            }
            let uv = k.proj(q, None);
            let (u, v) = (uv.x.round(), uv.y.round());
            if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
                continue;
            }
            let c = v as usize * w + u as usize;
            let zq = q.z as f32;
            if out.data[c] == 0.0 || zq < out.data[c] {
                out.data[c] = zq;
            }
        }
    }
    out
}

/// Reprojects the grid pixels of `kf` (grid width `gw`, intrinsics `grid_k`) into a camera at
/// `target_cam_from_world`: `coords` `[H, W, 2]`, and `valid` where the point lands in front
/// of it at a finite pixel (invalid pixels keep their own position).
fn reproject_keyframe(
    grid_k: &Intrinsics,
    gw: usize,
    kf: &Keyframe,
    target_cam_from_world: &Se3,
    coords: &mut [f32],
    valid: &mut [bool],
) {
    let j_from_i = *target_cam_from_world * kf.cam_from_world.inverse();
    for (k, (c, v)) in coords.chunks_exact_mut(2).zip(valid.iter_mut()).enumerate() {
        let (x, y) = ((k % gw) as f64, (k / gw) as f64);
        let p = grid_k.iproj(DVec2::new(x, y), kf.disp[k]);
        let q = j_from_i.act_homogeneous(p);
        let ok = q.z > ba::problem::DROID_MIN_DEPTH_RATIO;
        let uv = if ok {
            grid_k.proj(q.truncate(), None)
        } else {
            DVec2::new(x, y)
        };
        c[0] = uv.x as f32;
        c[1] = uv.y as f32;
        *v = ok && uv.is_finite();
    }
}

/// Mean distance between two reprojections of the same pixels, over the pixels valid in
/// both (0 when none is).
fn mean_shift(a: &[f32], a_valid: &[bool], b: &[f32], b_valid: &[bool]) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (k, (va, vb)) in a_valid.iter().zip(b_valid).enumerate() {
        if *va && *vb {
            let dx = f64::from(a[2 * k] - b[2 * k]);
            let dy = f64::from(a[2 * k + 1] - b[2 * k + 1]);
            sum += (dx * dx + dy * dy).sqrt();
            n += 1;
        }
    }
    if n == 0 { 0.0 } else { sum / n as f64 }
}

/// Inverse depth given to pixels without any depth information (1/m).
const DEFAULT_DISP: f64 = 0.5;

/// Seconds spent per stage.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StageSecs {
    /// Feature extraction and rolling-shutter rectification. The next frame's first
    /// extraction runs alongside the current frame's frontend and refill
    /// ([`Slam::track_ahead`]), so the stages can add up to more than the wall time.
    pub features: f64,
    /// Tracking (correlation, operator and motion-only BA of every frame).
    pub tracking: f64,
    /// Frontend windowed BA.
    pub frontend: f64,
    /// Final global BA.
    pub backend: f64,
    /// Depth prior (network or simulated model and scale recovery; prior mode).
    pub prior: f64,
    /// Re-tracking non-keyframes against the refined map ([`SystemTuning::refill`]).
    pub refill: f64,
}

/// What the correlation lookups of one tracking or BA call share over its rounds.
struct RoundLookup<'a, 'g> {
    /// Where the lookups run.
    backend: LookupBackend<'a, 'g>,
    /// The call's feature maps.
    fmaps: &'a FeatureMaps<'a>,
    /// The call's edges.
    edges: &'a [CorrEdge],
}

/// The backend of a [`RoundLookup`].
enum LookupBackend<'a, 'g> {
    /// The GPU's on-the-fly lookup, when BA runs there.
    Gpu(&'a crate::corr::GpuCorr<'g>),
    /// The CPU's, with the target maps pooled once for the call
    /// ([`crate::corr::CpuCorr::pool_targets`]).
    Cpu(crate::corr::PooledTargets),
}

/// One processed frame.
#[derive(Clone, Debug, PartialEq)]
struct FrameRecord {
    tstamp_secs: f64,
    reference: usize,
    cam_from_ref: Se3,
    lost: bool,
}

/// Per-frame data the system keeps for a keyframe.
struct FrameData {
    tstamp_secs: f64,
    /// The input frame index: a stable id for the learned operator's per-edge state.
    frame_id: u64,
    /// cnet's hidden-state init and context (learned operator only).
    context: Option<crate::net::ContextMaps>,
    luma: Luma,
    /// Shared, so that a BA call can borrow the maps of its keyframes while it updates their
    /// poses and depths, without copying them.
    features: Arc<FeatureMap>,
    right: Option<(Luma, Arc<FeatureMap>)>,
    sensor_disp: Option<Vec<f64>>,
}

struct Keyframe {
    data: FrameData,
    cam_from_world: Se3,
    disp: Vec<f64>,
    /// Cells whose inverse depth is measured (sensor) or estimated by BA, not filled in.
    known: Vec<bool>,
    /// Images and features released to bound memory (see [`Slam::memory_bytes`]); the pose
    /// and depths stay, but the keyframe no longer takes part in any BA.
    frozen: bool,
    /// The image at grid resolution, for the point cloud's colours (made for keyframes only).
    color: RgbImage,
}

impl FrameData {
    fn memory_bytes(&self) -> usize {
        let luma = |l: &Luma| l.data.len() * std::mem::size_of::<f32>();
        let feats = |f: &FeatureMap| f.data.len() * std::mem::size_of::<f32>();
        luma(&self.luma)
            + feats(&self.features)
            + self.right.as_ref().map_or(0, |(l, f)| luma(l) + feats(f))
            + self.sensor_disp.as_ref().map_or(0, |v| v.len() * 8)
            + self
                .context
                .as_ref()
                .map_or(0, crate::net::ContextMaps::memory_bytes)
    }
}

impl Keyframe {
    fn memory_bytes(&self) -> usize {
        self.data.memory_bytes()
            + self.disp.len() * 8
            + self.known.len()
            + self.color.as_raw().len()
    }

    /// Drops everything a BA needs but the pose and depths.
    fn freeze(&mut self) {
        self.frozen = true;
        self.data.luma.data = Vec::new();
        let f = &self.data.features;
        self.data.features = Arc::new(FeatureMap {
            data: Vec::new(),
            height: f.height,
            width: f.width,
            dim: f.dim,
        });
        self.data.right = None;
        self.data.sensor_disp = None;
        self.data.context = None;
    }
}

/// What a finished (or stopped) run returns.
#[derive(Clone, Debug)]
pub struct SlamResult {
    /// `world_from_cam` of every processed input frame.
    pub trajectory: Trajectory,
    /// `world_from_cam` of the keyframes.
    pub keyframes: Trajectory,
    /// Input frame indices of the frames marked lost.
    pub lost_frames: Vec<usize>,
    /// Coloured world points from the keyframe depths, filtered by multi-view consistency.
    pub points: crate::io::ply::PointCloud,
    /// Seconds per stage.
    pub stages: StageSecs,
    /// Frames processed.
    pub frames: usize,
    /// [`Slam::memory_bytes`] at the end of the run.
    pub memory_bytes: usize,
    /// Proximity (non-neighbour) edges of the last global backend pass.
    pub backend_proximity_edges: usize,
    /// Global backend passes run: the periodic ones during the run and the final one.
    pub backend_passes: usize,
    /// Keyframes the frontend's redundant-keyframe test removed
    /// (`frontend.keyframe_thresh_px`).
    pub removed_keyframes: usize,
    /// The keyframes the warm-up pass ran over (`frontend.init_iters` > 0), `None` when it did
    /// not run.
    pub warm_up_keyframes: Option<usize>,
    /// The depth prior's models and per-keyframe scale fits (prior mode).
    pub prior: Option<crate::prior::PriorSummary>,
    /// The rolling-shutter readout the frames were rectified for (seconds over the delivered
    /// rows), `None` when no frame was rectified.
    pub rolling_shutter_readout_s: Option<f64>,
    /// Operator outputs the frontend and backend rounds reused and evaluated, pixels
    /// ([`SystemTuning::reuse_tol_cells`]).
    pub target_reuse: target_cache::ReuseCount,
    /// The same for tracking and the refill's re-tracking.
    pub track_reuse: target_cache::ReuseCount,
}

/// The SLAM engine: feed frames with [`Slam::track`], then call [`Slam::finish`].
pub struct Slam {
    config: SlamConfig,
    tuning: SystemTuning,
    mode: SlamMode,
    stride: usize,
    grid_k: Intrinsics,
    gw: usize,
    gh: usize,
    extractor: Arc<FeatureExtractor>,
    /// fnet and cnet when the learned operator runs (features then come from fnet).
    encoders: Option<Encoders>,
    operator: Box<dyn UpdateOperator>,
    corr: CpuCorr,
    corr_config: CorrConfig,
    rig: Option<Se3>,
    keyframes: Vec<Keyframe>,
    records: Vec<FrameRecord>,
    last_cam_from_world: Option<Se3>,
    velocity: Se3,
    /// Non-keyframes waiting to be re-tracked: (record index, their data).
    pending: std::collections::VecDeque<(usize, FrameData)>,
    /// The time `velocity` spans (between the last two tracked frames), seconds.
    velocity_dt_secs: Option<f64>,
    /// The readout of the last rolling-shutter frame rectified (for the summary).
    rectified_readout_s: Option<f64>,
    /// `(stamp, cam_from_world)` of the last tracked frames, newest last (at most
    /// [`SystemTuning::rolling_shutter_span`] + 1), for the rolling-shutter angular velocity.
    recent_poses: std::collections::VecDeque<(f64, Se3)>,
    lost_in_row: usize,
    stages: StageSecs,
    stopped: Option<String>,
    prior: Option<crate::prior::DepthPrior>,
    /// Proximity edges the last backend pass added.
    backend_proximity_edges: usize,
    /// Global passes run so far ([`Self::global_pass`]).
    backend_passes: usize,
    /// Keyframes there were at the last global pass.
    keyframes_at_last_pass: usize,
    /// Keyframes the redundant-keyframe test removed ([`Self::remove_redundant_keyframe`]).
    removed_keyframes: usize,
    /// Whether the warm-up pass ([`Self::warm_up_pass`]) is behind (run or skipped).
    warmed_up: bool,
    /// The keyframes the warm-up pass ran over, once it has run.
    warm_up_keyframes: Option<usize>,
    /// The frontend's factor graph (`frontend.edges = "graph"`, [`Self::graph_frontend`]).
    frontend_graph: crate::graph::FactorGraph<EdgeOutputs>,
    /// The GPU backend: every BA and on-the-fly correlation lookup runs there when set
    /// ([`Slam::set_gpu`]); `None` is the CPU backend.
    gpu: Option<Arc<GpuContext>>,
    /// Operator outputs of the last BA call's edges, for reuse ([`target_cache`]).
    target_cache: target_cache::TargetCache,
    /// Pixels the frontend and backend reused and evaluated.
    target_reuse: target_cache::ReuseCount,
    /// Pixels tracking and the refill reused and evaluated.
    track_reuse: target_cache::ReuseCount,
    /// The last call's correlation buffer, kept for the next one when at most
    /// [`CORR_SCRATCH_KEEP_BYTES`] ([`Slam::take_corr_buffer`]).
    corr_scratch: Vec<f32>,
    /// The CPU BA's linearisation buffers, kept from one solve to the next
    /// ([`ba::cpu::solve_with`]); behind a lock because solves run from `&self`.
    ba_workspace: std::sync::Mutex<ba::linearize::Linearization>,
    /// The next frame, rectified and prepared while the last one was finished
    /// ([`Slam::track_ahead`]).
    ahead: Option<Ahead>,
}

/// A frame rectified and prepared ahead of its turn ([`Slam::track_ahead`]).
struct Ahead {
    /// The frame's index ([`Frame::index`]).
    index: usize,
    /// The angular velocity it was rectified with (the prediction its turn would use).
    omega: DVec3,
    /// The rectified frame (`None`: not a rolling-shutter frame, used as it is) and its
    /// data ([`Prep::rectify_and_prepare`]).
    prepared: Result<(Option<Frame>, FrameData), SlamError>,
    /// Seconds it took (feature work, concurrent with the previous frame's).
    secs: f64,
}

/// The last targets and weights an update round gave a set of edges, `[E, H, W, 2]` each.
/// The frontend's factor graph keeps one edge's as its payload (empty before its first
/// round), which the edge keeps using once it has retired ([`Slam::graph_frontend`]).
#[derive(Clone, Debug, Default, PartialEq)]
struct EdgeOutputs {
    target: Vec<f32>,
    weight: Vec<f32>,
}

impl EdgeOutputs {
    fn memory_bytes(&self) -> usize {
        (self.target.len() + self.weight.len()) * std::mem::size_of::<f32>()
    }
}

/// A retired edge in a BA call ([`Slam::ba_rounds`]): slot-indexed, with the target and
/// weight it keeps.
#[derive(Clone, Copy, Debug)]
struct RetiredEdge<'a> {
    edge: BaEdge,
    target: &'a [f32],
    weight: &'a [f32],
}

/// The learned operator's feature and context networks.
type Encoders = (crate::net::FeatureNet, crate::net::ContextNet);

/// What preparing a frame ([`Prep::prepare`]) reads from the system: a snapshot, so that the
/// next frame can be prepared while the current one is still being processed.
#[derive(Clone)]
struct Prep {
    extractor: Arc<FeatureExtractor>,
    mode: SlamMode,
    stride: usize,
    gw: usize,
    gh: usize,
    /// The last frame-to-frame motion and the time it spans, when the depth map is moved to
    /// the image time ([`SystemTuning::depth_time_sync`]).
    depth_sync: Option<(Se3, f64)>,
}

impl Prep {
    /// `frame` rectified for a rolling shutter with `omega` when one is given (else used as
    /// it is: `None` comes back for the frame), and [`Self::prepare`]'s data for it.
    fn rectify_and_prepare(
        &self,
        frame: &Frame,
        omega: Option<DVec3>,
        encoders: Option<&mut Encoders>,
    ) -> Result<(Option<Frame>, FrameData), SlamError> {
        let rectified = omega.map(|w| rolling_shutter::rectify_frame(frame, w));
        let data = self.prepare(rectified.as_ref().unwrap_or(frame), encoders)?;
        Ok((rectified, data))
    }

    /// Features of one image: fnet's with the learned operator, else the weight-free ones.
    fn features_of(
        &self,
        encoders: &mut Option<&mut Encoders>,
        image: &RgbImage,
        luma: &Luma,
    ) -> Result<FeatureMap, SlamError> {
        match encoders {
            Some((fnet, _)) => Ok(fnet.feature_map(image)?),
            None => Ok(self
                .extractor
                .extract_luma(luma.width, luma.height, &luma.data)?),
        }
    }

    /// `frame`'s luma, features (from fnet when `encoders` are given, else the weight-free
    /// extractor), cnet context, right image and sensor depths on the grid.
    fn prepare(
        &self,
        frame: &Frame,
        mut encoders: Option<&mut Encoders>,
    ) -> Result<FrameData, SlamError> {
        let luma = Luma::from_rgb(&frame.image);
        let features = self.features_of(&mut encoders, &frame.image, &luma)?;
        // cnet runs on every frame: whether it becomes a keyframe is known only after
        // tracking (DROID-SLAM runs it on admitted frames only).
        let context = match &mut encoders {
            Some((_, cnet)) => Some(cnet.run(&[&frame.image])?),
            None => None,
        };
        let right = match (self.mode, &frame.right) {
            (SlamMode::Stereo, Some(img)) => {
                let l = Luma::from_rgb(img);
                let f = self.features_of(&mut encoders, img, &l)?;
                Some((l, Arc::new(f)))
            }
            (SlamMode::Stereo, None) => {
                return Err(SlamError::Input(format!(
                    "frame {}: stereo mode needs the right image",
                    frame.index
                )));
            }
            _ => None,
        };
        let sensor_disp = match (self.mode, &frame.depth_m) {
            (SlamMode::Rgbd, Some(d)) => match self.depth_to_image_time(frame) {
                Some(image_from_depth) => {
                    Some(self.grid_disp(&warp_depth(d, &frame.intrinsics, &image_from_depth)))
                }
                None => Some(self.grid_disp(d)),
            },
            (SlamMode::Rgbd, None) => {
                return Err(SlamError::Input(format!(
                    "frame {}: rgbd mode needs a depth image",
                    frame.index
                )));
            }
            _ => None,
        };
        Ok(FrameData {
            tstamp_secs: frame.tstamp_secs,
            frame_id: frame.index as u64,
            context,
            luma,
            features: Arc::new(features),
            right,
            sensor_disp,
        })
    }

    /// The motion from `frame`'s depth capture time to its image time under the
    /// constant-velocity estimate, `exp(−(t_d − t)/Δt · log V)` with `V` the last
    /// frame-to-frame motion over `Δt`; `None` when there is nothing to correct (the same
    /// time, no velocity yet, or [`SystemTuning::depth_time_sync`] off).
    fn depth_to_image_time(&self, frame: &Frame) -> Option<Se3> {
        let td = frame.depth_tstamp_secs?;
        let (velocity, dt) = self.depth_sync?;
        let offset = td - frame.tstamp_secs;
        if offset.abs() < DEPTH_SYNC_MIN_SECS {
            return None;
        }
        let xi = velocity.log().map(|v| -v * offset / dt);
        Some(Se3::exp(&xi))
    }

    /// Inverse depth per grid cell: the median of the cell's valid depths (0 = none; also
    /// where fewer than half are valid or they spread over more than a tenth of the median, a
    /// depth edge). Rows of cells in parallel.
    fn grid_disp(&self, depth: &crate::io::DepthMap) -> Vec<f64> {
        let s = self.stride;
        let gw = self.gw;
        let mut out = vec![0.0; gw * self.gh];
        out.par_chunks_mut(gw.max(1))
            .enumerate()
            .for_each(|(gy, row)| {
                let mut vals = Vec::with_capacity(s * s);
                for (gx, o) in row.iter_mut().enumerate() {
                    vals.clear();
                    for y in gy * s..(gy * s + s).min(depth.height as usize) {
                        for x in gx * s..(gx * s + s).min(depth.width as usize) {
                            let d = depth.data[y * depth.width as usize + x];
                            if d.is_finite() && d > 0.0 {
                                vals.push(d);
                            }
                        }
                    }
                    // Cells that straddle a depth edge or have holes are left to the BA.
                    if vals.len() * 2 > s * s {
                        let (lo, hi) = vals
                            .iter()
                            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                                (lo.min(v), hi.max(v))
                            });
                        let mid = vals.len() / 2;
                        let med = f64::from(*vals.select_nth_unstable_by(mid, f32::total_cmp).1);
                        if f64::from(hi) - f64::from(lo) < 0.1 * med {
                            *o = 1.0 / med;
                        }
                    }
                }
            });
        out
    }
}

fn secs_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64()
}

impl Slam {
    /// A system for frames of `image_size` with `intrinsics` (input resolution). `rig` is the
    /// stereo `right_from_left` (needed by the stereo mode).
    pub fn new(
        config: SlamConfig,
        mode: SlamMode,
        intrinsics: Intrinsics,
        image_size: (u32, u32),
        rig: Option<Se3>,
    ) -> Result<Self, SlamError> {
        if mode == SlamMode::Prior {
            return Err(SlamError::Input(
                "prior mode needs a depth prior: build the system with Slam::with_prior".into(),
            ));
        }
        Self::build(config, mode, intrinsics, image_size, rig)
    }

    /// A prior-mode system: monocular frames plus `prior`'s metric depth in BA's depth term.
    pub fn with_prior(
        config: SlamConfig,
        intrinsics: Intrinsics,
        image_size: (u32, u32),
        prior: crate::prior::DepthPrior,
    ) -> Result<Self, SlamError> {
        let mut slam = Self::build(config, SlamMode::Prior, intrinsics, image_size, None)?;
        slam.prior = Some(prior);
        Ok(slam)
    }

    fn build(
        config: SlamConfig,
        mode: SlamMode,
        intrinsics: Intrinsics,
        image_size: (u32, u32),
        rig: Option<Se3>,
    ) -> Result<Self, SlamError> {
        if mode == SlamMode::Stereo && rig.is_none() {
            return Err(SlamError::Input(
                "stereo mode needs a dataset with a stereo rig (right images and a baseline)"
                    .into(),
            ));
        }
        let tuning = config.system;
        let reuse_tol = reuse_tol_cells(&tuning, mode);
        if !(reuse_tol >= 0.0 && reuse_tol.is_finite()) {
            return Err(SlamError::Input(format!(
                "system.reuse_tol_cells: expected a finite number >= 0 (grid cells), got \
                 {reuse_tol}"
            )));
        }
        let extractor = FeatureExtractor::new(&config.features)?;
        let stride = config.features.stride as usize;
        let (gw, gh) = crate::features::grid_size(image_size.0, image_size.1, stride as u32);
        if gw < 4 || gh < 4 {
            return Err(SlamError::Input(format!(
                "images of {}x{} give a {gw}x{gh} grid at stride {stride}; need at least 4x4",
                image_size.0, image_size.1
            )));
        }
        let s = 1.0 / stride as f64;
        let grid_k = intrinsics.scaled(s, s);
        let corr_config = config.corr;
        let (operator, encoders) = Self::operator_for(&config, tuning, stride)?;
        Ok(Self {
            operator,
            encoders,
            corr: CpuCorr::new(corr_config)?,
            corr_config,
            config,
            tuning,
            mode,
            stride,
            grid_k,
            gw,
            gh,
            extractor: Arc::new(extractor),
            rig: if mode == SlamMode::Stereo { rig } else { None },
            keyframes: Vec::new(),
            records: Vec::new(),
            last_cam_from_world: None,
            velocity: Se3::IDENTITY,
            pending: std::collections::VecDeque::new(),
            velocity_dt_secs: None,
            rectified_readout_s: None,
            recent_poses: std::collections::VecDeque::new(),
            lost_in_row: 0,
            stages: StageSecs::default(),
            stopped: None,
            backend_proximity_edges: 0,
            backend_passes: 0,
            keyframes_at_last_pass: 0,
            removed_keyframes: 0,
            warmed_up: false,
            warm_up_keyframes: None,
            frontend_graph: crate::graph::FactorGraph::new(),
            prior: None,
            gpu: None,
            target_cache: target_cache::TargetCache::new(reuse_tol as f32),
            corr_scratch: Vec::new(),
            ba_workspace: Default::default(),
            ahead: None,
            target_reuse: target_cache::ReuseCount::default(),
            track_reuse: target_cache::ReuseCount::default(),
        })
    }

    /// The update operator and, for the learned one, fnet and cnet (`config.update`).
    #[allow(clippy::type_complexity)]
    fn operator_for(
        config: &SlamConfig,
        tuning: SystemTuning,
        stride: usize,
    ) -> Result<(Box<dyn UpdateOperator>, Option<Encoders>), SlamError> {
        let settings = &config.update;
        match settings.operator {
            crate::update::OperatorKind::Classical => {
                Ok((Box::new(ClassicalOperator::new(tuning.operator)?), None))
            }
            crate::update::OperatorKind::Learned => {
                if stride != crate::net::tensor::NET_STRIDE {
                    return Err(SlamError::Input(format!(
                        "the learned operator needs features.stride = {}, got {stride}",
                        crate::net::tensor::NET_STRIDE
                    )));
                }
                let manifest = settings.manifest()?;
                let dir = manifest.path.clone();
                let crate::net::DroidNetworks { fnet, cnet, update } =
                    crate::net::DroidNetworks::open(&dir, &settings.session_options())?;
                tracing::info!(weights = %dir.display(), provider = settings.provider.as_str(), "learned update operator");
                Ok((
                    Box::new(crate::update::LearnedOperator::new(update)),
                    Some((fnet, cnet)),
                ))
            }
        }
    }

    /// Dimension of the correlated features (fnet's with the learned operator).
    fn feature_dim(&self) -> usize {
        match &self.encoders {
            Some((fnet, _)) => fnet.dim(),
            None => self.extractor.config().dim,
        }
    }

    /// Runs every bundle adjustment ([`crate::ba::gpu`], f32 kernels) and every on-the-fly
    /// correlation lookup ([`crate::corr::GpuCorr`]) on `gpu` from now on; `None` returns to
    /// the CPU backend. The update operator and the features stay on the CPU.
    pub fn set_gpu(&mut self, gpu: Option<Arc<GpuContext>>) {
        self.gpu = gpu;
    }

    /// The GPU context in use, if any.
    pub fn gpu(&self) -> Option<&GpuContext> {
        self.gpu.as_deref()
    }

    /// The compute backend in use: [`BACKEND_WGPU`] or [`BACKEND_CPU`].
    pub fn backend_name(&self) -> &'static str {
        if self.gpu.is_some() {
            BACKEND_WGPU
        } else {
            BACKEND_CPU
        }
    }

    /// The backend's bundle adjustment: [`crate::ba::gpu::solve_with`] on the GPU (workgroup
    /// reduction chosen by the adapter), [`crate::ba::solve`] on the CPU.
    fn solve_ba(
        &self,
        problem: &mut DbaProblem,
        config: &BaConfig,
    ) -> Result<ba::BaReport, SlamError> {
        Ok(match &self.gpu {
            Some(ctx) => ba::gpu::solve_with(ctx, problem, config, ba::gpu::Reduction::Auto)?,
            None => {
                let mut lin = self
                    .ba_workspace
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
                ba::cpu::solve_with(problem, config, &mut lin)?
            }
        })
    }

    /// The GPU correlation on `ctx` (`None` without a GPU). Building one compiles its
    /// volume pipeline (about 15 ms on lavapipe), so callers build it once per frame or
    /// window, not per lookup.
    fn gpu_corr<'g>(
        &self,
        ctx: Option<&'g GpuContext>,
    ) -> Result<Option<crate::corr::GpuCorr<'g>>, SlamError> {
        Ok(ctx
            .map(|c| {
                crate::corr::GpuCorr::new(
                    c,
                    self.corr_config,
                    crate::corr::GpuCorrOptions::default(),
                )
            })
            .transpose()?)
    }

    /// Whether BA and tracking rounds reuse operator outputs ([`target_cache`]).
    fn reuses_outputs(&self) -> bool {
        self.operator.pixelwise() && self.reuse_tol_cells() > 0.0
    }

    /// The reuse tolerance in use ([`SystemTuning::reuse_tol_cells`]), grid cells.
    fn reuse_tol_cells(&self) -> f64 {
        reuse_tol_cells(&self.tuning, self.mode)
    }

    /// The correlation's view of `maps` (one per frame, in order), borrowed, not copied.
    fn feature_maps<'a>(&self, maps: &'a [Arc<FeatureMap>]) -> Result<FeatureMaps<'a>, SlamError> {
        Ok(FeatureMaps::from_frames(
            maps.iter().map(|f| &f.data[..]).collect(),
            self.gh,
            self.gw,
            self.feature_dim(),
        )?)
    }

    /// The frontend's update rounds per keyframe ([`SystemTuning::frontend_iters`]).
    fn frontend_iters(&self) -> usize {
        self.tuning.frontend_iters.unwrap_or(match self.mode {
            SlamMode::Rgbd => DEFAULT_FRONTEND_ITERS_RGBD,
            _ => DEFAULT_FRONTEND_ITERS,
        })
    }

    /// A correlation buffer of at least `len` values for one tracking or BA call (use
    /// `[..len]`), reusing the last call's allocation (give it back with
    /// [`Self::keep_corr_buffer`]): no fresh pages and no zero fill per call, and it only
    /// grows, so tracking's small calls between the frontend's large ones cost nothing. Its
    /// values are whatever the last call left, which is sound because every value the
    /// operator reads is written by the lookup first: the lookup writes every level of every
    /// pixel it does not skip, and the operator reads only the pixels it evaluates, which
    /// are never skipped.
    fn take_corr_buffer(&mut self, len: usize) -> Vec<f32> {
        let mut v = std::mem::take(&mut self.corr_scratch);
        if v.len() < len {
            if v.capacity() < len {
                // Growing would copy the old values: start afresh, with room for the largest
                // buffer that is kept, so that the window's growing rounds fault in each page
                // once instead of a fresh buffer per size (untouched capacity is not resident).
                let keep = CORR_SCRATCH_KEEP_BYTES / std::mem::size_of::<f32>();
                v = Vec::with_capacity(len.max(keep));
            }
            v.resize(len, 0.0);
        }
        v
    }

    /// Edges per lookup-and-operator chunk of a BA round over `edges` edges: as many as fit
    /// [`SystemTuning::corr_chunk_bytes`] (at least one) for a pixelwise operator, whose
    /// outputs do not depend on how the edges are grouped; all of them otherwise.
    fn edges_per_chunk(&self, edges: usize) -> usize {
        if !self.operator.pixelwise() {
            return edges.max(1);
        }
        let per_edge = self.gh * self.gw * self.corr_config.channels() * std::mem::size_of::<f32>();
        (self.tuning.corr_chunk_bytes / per_edge.max(1)).clamp(1, edges.max(1))
    }

    /// Keeps `buffer` for the next call when it is at most [`CORR_SCRATCH_KEEP_BYTES`].
    fn keep_corr_buffer(&mut self, buffer: Vec<f32>) {
        if buffer.capacity() * std::mem::size_of::<f32>() <= CORR_SCRATCH_KEEP_BYTES {
            self.corr_scratch = buffer;
        }
    }

    /// The lookup inputs that stay the same over the rounds of one call: on the CPU the
    /// target maps are pooled here, once.
    fn round_lookup<'a, 'g>(
        &self,
        gpu: Option<&'a crate::corr::GpuCorr<'g>>,
        fmaps: &'a FeatureMaps<'a>,
        edges: &'a [CorrEdge],
    ) -> RoundLookup<'a, 'g> {
        let backend = match gpu {
            Some(gpu) => LookupBackend::Gpu(gpu),
            None => LookupBackend::Cpu(self.corr.pool_targets(fmaps, edges)),
        };
        RoundLookup {
            backend,
            fmaps,
            edges,
        }
    }

    /// One round's correlation lookup at `coords` into `corr`. With a `cache`, the pixels
    /// whose outputs it can reuse skip the lookup (the CPU leaves them untouched, the GPU
    /// reads 0 at their far coordinates) and the returned plan says which pixels the operator
    /// must evaluate; without one every pixel is looked up.
    fn lookup_round(
        &self,
        cache: Option<&target_cache::TargetCache>,
        keys: &[EdgeKey],
        lookup: &RoundLookup<'_, '_>,
        coords: &[f32],
        valid: &[bool],
        corr: &mut [f32],
    ) -> Result<Option<target_cache::Plan>, SlamError> {
        let plan = cache.map(|c| c.plan(keys, coords, valid));
        self.lookup_planned(lookup, plan.as_ref(), coords, 0..lookup.edges.len(), corr)?;
        Ok(plan)
    }

    /// The lookup of the edges in `edge_range` into `corr` (theirs only): at `plan`'s
    /// coordinates, skipping its reused pixels, when there is a plan; at `coords` (all the
    /// round's edges) otherwise.
    fn lookup_planned(
        &self,
        lookup: &RoundLookup<'_, '_>,
        plan: Option<&target_cache::Plan>,
        coords: &[f32],
        edge_range: std::ops::Range<usize>,
        corr: &mut [f32],
    ) -> Result<(), SlamError> {
        let hw = self.gh * self.gw;
        let (px, xy) = (
            edge_range.start * hw..edge_range.end * hw,
            2 * edge_range.start * hw..2 * edge_range.end * hw,
        );
        let (at, skip) = match plan {
            Some(p) => (&p.lookup_coords[xy], Some(&p.reuse[px])),
            None => (&coords[xy], None),
        };
        self.corr_alt_into(lookup, edge_range, at, skip, corr)
    }

    /// The backend's on-the-fly correlation lookup into `out` `[E, H, W, C]`: the GPU's when
    /// `lookup` has one, else the CPU's (the same semantics:
    /// [`crate::corr::CorrBackend::lookup_alt`]). The CPU computes only the levels the
    /// operator reads ([`crate::update::UpdateOperator::alt_levels`]); the GPU computes all of
    /// them, which gives the operator the same values. The CPU leaves the pixels `skip` names
    /// untouched (the GPU computes them; callers give them far coordinates, which read 0
    /// cheaply). Only the edges in `edge_range` are looked up: `coords`, `skip` and `out`
    /// hold theirs.
    fn corr_alt_into(
        &self,
        lookup: &RoundLookup<'_, '_>,
        edge_range: std::ops::Range<usize>,
        coords: &[f32],
        skip: Option<&[bool]>,
        out: &mut [f32],
    ) -> Result<(), SlamError> {
        let (fmaps, edges) = (lookup.fmaps, &lookup.edges[edge_range]);
        let gpu = match &lookup.backend {
            LookupBackend::Gpu(gpu) => gpu,
            LookupBackend::Cpu(pooled) => {
                let levels = self.operator.alt_levels();
                return Ok(self
                    .corr
                    .lookup_alt_pooled_into(fmaps, edges, pooled, coords, levels, skip, out)?);
            }
        };
        use crate::corr::CorrBackend as _;
        let values = gpu.lookup_alt(fmaps, edges, coords)?;
        if values.len() != out.len() {
            return Err(SlamError::Corr(crate::corr::CorrError::Shape {
                what: "gpu alt lookup output",
                expected: out.len().to_string(),
                got: values.len().to_string(),
            }));
        }
        out.copy_from_slice(&values);
        Ok(())
    }

    /// Why the run stopped early, if it did.
    pub fn stopped(&self) -> Option<&str> {
        self.stopped.as_deref()
    }

    /// Number of keyframes so far.
    pub fn num_keyframes(&self) -> usize {
        self.keyframes.len()
    }

    /// Bytes the keyframes hold (images, features, depths), plus the frames waiting for the
    /// refill (at most [`SystemTuning::refill_max_pending`]) and the operator outputs kept for
    /// reuse (the edges among the unfrozen keyframes), the correlation buffer and the BA's
    /// linearisation buffers kept between calls. Only the
    /// newest `video.buffer` keyframes keep images and features, so this grows by a few KiB
    /// per keyframe beyond the buffer (pose, depths and a thumbnail for the point cloud).
    pub fn memory_bytes(&self) -> usize {
        self.target_cache.memory_bytes()
            // The correlation buffer's touched part: it reserves room for the largest buffer
            // kept, but pages beyond its length were never written, so they hold no memory.
            + self.corr_scratch.len() * std::mem::size_of::<f32>()
            + self
                .ba_workspace
                .lock()
                .map_or(0, |lin| lin.capacity_bytes())
            + self
                .keyframes
                .iter()
                .map(Keyframe::memory_bytes)
                .sum::<usize>()
            + self
                .pending
                .iter()
                .map(|(_, d)| d.memory_bytes())
                .sum::<usize>()
            + self.records.len() * std::mem::size_of::<FrameRecord>()
            + self
                .frontend_graph
                .edges()
                .iter()
                .chain(self.frontend_graph.inactive())
                .map(|e| e.payload.memory_bytes())
                .sum::<usize>()
    }

    /// What [`Prep::prepare`] needs, as the system is now.
    fn prep(&self) -> Prep {
        Prep {
            extractor: Arc::clone(&self.extractor),
            mode: self.mode,
            stride: self.stride,
            gw: self.gw,
            gh: self.gh,
            depth_sync: self
                .velocity_dt_secs
                .filter(|_| self.tuning.depth_time_sync)
                .map(|dt| (self.velocity, dt)),
        }
    }

    /// [`Prep::rectify_and_prepare`] for `frame` (timed as feature work).
    fn rectify_and_prepare(
        &mut self,
        frame: &Frame,
        omega: Option<DVec3>,
    ) -> Result<(Option<Frame>, FrameData), SlamError> {
        let t = Instant::now();
        let prepared = self
            .prep()
            .rectify_and_prepare(frame, omega, self.encoders.as_mut());
        self.stages.features += secs_since(t);
        prepared
    }

    /// `frame`'s image at grid resolution, the colours of a keyframe's points (timed as
    /// feature work).
    fn keyframe_color(&mut self, frame: &Frame) -> RgbImage {
        let t = Instant::now();
        let color = image::imageops::thumbnail(&frame.image, self.gw as u32, self.gh as u32);
        self.stages.features += secs_since(t);
        color
    }

    /// The angular velocity (camera frame, rad/s) over the last `span` tracked frames (fewer
    /// when fewer are tracked): `log(R_new R_old⁻¹)/Δt`; `None` before two frames are tracked.
    fn recent_omega(&self, span: usize) -> Option<DVec3> {
        let n = self.recent_poses.len();
        let span = span.max(1).min(n.checked_sub(1)?);
        if span == 0 {
            return None;
        }
        let (t1, new) = self.recent_poses[n - 1];
        let (t0, old) = self.recent_poses[n - 1 - span];
        (t1 > t0).then(|| (new * old.inverse()).rotation.log() / (t1 - t0))
    }

    /// The angular velocity the next frame is predicted to turn at
    /// ([`SystemTuning::rolling_shutter_span`]); zero before two frames are tracked.
    fn predicted_omega(&self) -> DVec3 {
        self.recent_omega(self.tuning.rolling_shutter_span)
            .unwrap_or(DVec3::ZERO)
    }

    /// `frame`'s rolling-shutter timing when it is rectified ([`SystemTuning::rolling_shutter`]).
    fn rolling_timing(&self, frame: &Frame) -> Option<RowTiming> {
        frame
            .rolling_shutter
            .filter(|_| self.tuning.rolling_shutter)
    }

    /// The angular velocity up to the newest tracked pose, when rectifying with it instead of
    /// `first` moves some pixel by [`rekey_min_shift_px`] or more (`|Δω| · max|δ| · f`);
    /// `None` otherwise.
    fn rekey_omega(&self, first: DVec3, timing: &RowTiming, frame: &Frame) -> Option<DVec3> {
        let omega = self.recent_omega(1)?;
        let h = f64::from(frame.size().1);
        let max_offset = timing
            .offset_secs(0.0)
            .abs()
            .max(timing.offset_secs(h - 1.0).abs());
        let f = frame.intrinsics.fx.max(frame.intrinsics.fy);
        ((omega - first).length() * max_offset * f >= rekey_min_shift_px(self.mode))
            .then_some(omega)
    }

    /// Whether BA has a depth term (a sensor, or the prior's metric depth).
    fn has_depth_term(&self) -> bool {
        matches!(self.mode, SlamMode::Rgbd | SlamMode::Prior)
    }

    /// The prior's metric depth for `frame` as grid inverse depths; `ba` are the BA depths
    /// carried into it (`disp`, `known`).
    fn prior_disp(
        &mut self,
        frame: &Frame,
        ba: Option<(&[f64], &[bool])>,
    ) -> Result<Vec<f64>, SlamError> {
        let t = Instant::now();
        let (width, height, stride) = (self.gw, self.gh, self.stride);
        let prior = self.prior.as_mut().ok_or_else(|| {
            SlamError::Input("prior mode without a depth prior (use Slam::with_prior)".into())
        })?;
        let est = prior.estimate(
            frame,
            ba.map(|(disp, known)| crate::prior::BaDepths {
                width,
                height,
                stride,
                disp,
                known,
            }),
        )?;
        tracing::debug!(frame = frame.index, record = ?est.record, "depth prior");
        let disp = self.grid_disp(&est.depth);
        self.stages.prior += secs_since(t);
        Ok(disp)
    }

    /// Inverse depth per grid cell ([`Prep::grid_disp`]).
    fn grid_disp(&self, depth: &crate::io::DepthMap) -> Vec<f64> {
        self.prep().grid_disp(depth)
    }

    /// Processes one input frame.
    pub fn track(&mut self, frame: &Frame) -> Result<(), SlamError> {
        self.track_ahead(frame, None)
    }

    /// Processes one input frame, as [`Self::track`]; `next`, the frame that follows, is
    /// rectified with its predicted angular velocity and prepared (features, grid depths)
    /// while this frame's keyframe, frontend and refill work runs, on the other workers as
    /// they fall idle. Its inputs (the tracked poses and the velocity) are final once this
    /// frame is tracked, so the results are the same as without it; `next`'s own call uses
    /// them (the weight-free operator only: fnet and cnet run in turn).
    pub fn track_ahead(&mut self, frame: &Frame, next: Option<&Frame>) -> Result<(), SlamError> {
        if self.stopped.is_some() {
            return Ok(());
        }
        let source_frame = frame;
        let first_omega = self.predicted_omega();
        let rolling = self.rolling_timing(frame);
        if let Some(timing) = rolling {
            self.rectified_readout_s = Some(timing.secs_per_row * f64::from(frame.size().1));
        }
        let ahead = self
            .ahead
            .take()
            .filter(|a| a.index == frame.index && a.omega == first_omega);
        let (rectified, mut data) = match ahead {
            Some(a) => a.prepared?,
            None => self.rectify_and_prepare(frame, rolling.map(|_| first_omega))?,
        };
        let frame = rectified.as_ref().unwrap_or(frame);
        if self.keyframes.is_empty() {
            if self.mode == SlamMode::Prior {
                data.sensor_disp = Some(self.prior_disp(frame, None)?);
            }
            let (mut disp, mut known) = self.initial_disp(&data, None);
            self.stereo_start(&data, &mut disp, &mut known, true);
            let color = self.keyframe_color(frame);
            self.keyframes.push(Keyframe {
                data,
                cam_from_world: Se3::IDENTITY,
                disp,
                known,
                frozen: false,
                color,
            });
            self.records.push(FrameRecord {
                tstamp_secs: frame.tstamp_secs,
                reference: 0,
                cam_from_ref: Se3::IDENTITY,
                lost: false,
            });
            self.last_cam_from_world = Some(Se3::IDENTITY);
            self.recent_poses
                .push_back((frame.tstamp_secs, Se3::IDENTITY));
            if self.rig.is_some() {
                // Stereo: the first keyframe's depth comes from its own stereo edge.
                let t = Instant::now();
                self.window_ba(0, 1, 0, 1, self.frontend_iters())?;
                self.stages.frontend += secs_since(t);
            }
            return Ok(());
        }
        let t = Instant::now();
        let r = self.keyframes.len() - 1;
        let last = self.last_cam_from_world.unwrap_or(Se3::IDENTITY);
        let predicted = self.velocity * last;
        let (pose, flow, tracked_fraction, ok) = self.track_against(r, &data, predicted)?;
        self.stages.tracking += secs_since(t);
        let lost = !ok || tracked_fraction < self.tuning.min_tracked_fraction;
        let pose = if lost { predicted } else { pose };
        if lost {
            self.lost_in_row += 1;
            tracing::warn!(
                frame = frame.index,
                tracked_fraction,
                "tracking lost for this frame; it keeps the predicted pose"
            );
            if self.lost_in_row >= self.tuning.max_lost_frames {
                self.stopped = Some(format!(
                    "tracking lost for {} frames in a row at frame {}",
                    self.lost_in_row, frame.index
                ));
            }
        } else {
            self.lost_in_row = 0;
        }
        self.velocity = pose * last.inverse();
        self.velocity_dt_secs = self
            .records
            .last()
            .map(|r| frame.tstamp_secs - r.tstamp_secs)
            .filter(|dt| *dt > 0.0);
        self.last_cam_from_world = Some(pose);
        self.recent_poses.push_back((frame.tstamp_secs, pose));
        while self.recent_poses.len() > self.tuning.rolling_shutter_span.max(1) + 1 {
            self.recent_poses.pop_front();
        }
        // From here on nothing the next frame's preparation reads changes.
        let job = next.filter(|_| self.encoders.is_none()).map(|n| {
            (
                n,
                self.prep(),
                self.predicted_omega(),
                self.rolling_timing(n),
            )
        });
        let (done, ahead) = rayon::join(
            || self.finish_frame(source_frame, frame, data, first_omega, pose, lost, flow, r),
            || {
                job.map(|(n, prep, omega, rolling)| {
                    let t = Instant::now();
                    let prepared = prep.rectify_and_prepare(n, rolling.map(|_| omega), None);
                    Ahead {
                        index: n.index,
                        omega,
                        prepared,
                        secs: secs_since(t),
                    }
                })
            },
        );
        if let Some(a) = &ahead {
            self.stages.features += a.secs;
        }
        self.ahead = ahead;
        done
    }

    /// The rest of [`Self::track_ahead`] once `frame` is tracked (`pose`, `lost`, the mean
    /// `flow` against keyframe `r`): the rolling-shutter rekey, then a new keyframe and the
    /// frontend, or the frame's record and its place in the refill queue.
    #[allow(clippy::too_many_arguments)]
    fn finish_frame(
        &mut self,
        source_frame: &Frame,
        frame: &Frame,
        mut data: FrameData,
        first_omega: DVec3,
        pose: Se3,
        lost: bool,
        flow: f64,
        r: usize,
    ) -> Result<(), SlamError> {
        let ref_pose = self.keyframes[r].cam_from_world;
        let is_keyframe = !lost && flow > self.config.filter.thresh_px;
        let rekey;
        let again = match source_frame.rolling_shutter {
            Some(timing)
                if (is_keyframe || (self.refills() && !lost))
                    && self.tuning.rolling_shutter
                    && self.tuning.rolling_shutter_rekey =>
            {
                self.rekey_omega(first_omega, &timing, source_frame)
            }
            _ => None,
        };
        let frame = match again {
            Some(omega) => {
                // The image is rectified again with the angular velocity measured up to its
                // own tracked pose (half a frame of lag instead of the prediction's two).
                let (rectified, rekeyed) = self.rectify_and_prepare(source_frame, Some(omega))?;
                rekey = rectified;
                data = rekeyed;
                rekey.as_ref().unwrap_or(source_frame)
            }
            None => frame,
        };
        if is_keyframe {
            if self.mode == SlamMode::Prior {
                // The previous keyframe's BA depths carried over feed the robust fit.
                let (carried, carried_known) = self.carried_disp(r, pose);
                data.sensor_disp = Some(self.prior_disp(frame, Some((&carried, &carried_known)))?);
            }
            let (mut disp, mut known) = self.initial_disp(&data, Some((r, pose)));
            self.stereo_start(&data, &mut disp, &mut known, false);
            let color = self.keyframe_color(frame);
            self.keyframes.push(Keyframe {
                data,
                cam_from_world: pose,
                disp,
                known,
                frozen: false,
                color,
            });
            let k = self.keyframes.len() - 1;
            // Bounded memory: beyond the buffer's count of active keyframes, the oldest keeps
            // only its pose and depths (the frozen keyframes are the oldest ones).
            let first_active = self.first_active();
            if k + 1 - first_active > self.config.video.buffer {
                self.keyframes[first_active].freeze();
            }
            self.records.push(FrameRecord {
                tstamp_secs: frame.tstamp_secs,
                reference: k,
                cam_from_ref: Se3::IDENTITY,
                lost,
            });
            let t = Instant::now();
            self.frontend()?;
            self.remove_redundant_keyframe();
            if !self.warmed_up && self.keyframes.len() >= self.config.frontend.warmup {
                self.warmed_up = true;
                self.warm_up_pass()?;
            }
            self.stages.frontend += secs_since(t);
            let k = self.keyframes.len() - 1;
            let period = self.config.backend.period(self.config.video.buffer);
            if period > 0 && self.keyframes.len() - self.keyframes_at_last_pass >= period {
                self.global_pass()?;
            }
            // The newest keyframe moved in the frontend (and the pass): continue from there.
            self.last_cam_from_world = Some(self.keyframes[k].cam_from_world);
            self.refill_pending()?;
        } else {
            self.records.push(FrameRecord {
                tstamp_secs: frame.tstamp_secs,
                reference: r,
                cam_from_ref: pose * ref_pose.inverse(),
                lost,
            });
            if self.refills() && !lost {
                if self.pending.len() >= self.tuning.refill_max_pending {
                    self.pending.pop_front();
                }
                self.pending.push_back((self.records.len() - 1, data));
            }
        }
        Ok(())
    }

    /// Re-tracks the waiting non-keyframes against their reference keyframes as they are now
    /// ([`SystemTuning::refill`]); a frame whose re-tracking fails or is not confident keeps its
    /// tracked pose.
    fn refill_pending(&mut self) -> Result<(), SlamError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let t = Instant::now();
        let pending = std::mem::take(&mut self.pending);
        let mut updated = 0usize;
        for (idx, data) in &pending {
            let rec = &self.records[*idx];
            let r = rec.reference;
            if self.keyframes[r].frozen {
                continue;
            }
            let kf_pose = self.keyframes[r].cam_from_world;
            let start = rec.cam_from_ref * kf_pose;
            let (pose, _, tracked, ok) = self.track_against(r, data, start)?;
            if ok && tracked >= self.tuning.min_tracked_fraction {
                self.records[*idx].cam_from_ref = pose * kf_pose.inverse();
                updated += 1;
            }
        }
        tracing::debug!(frames = pending.len(), updated, "refill");
        self.stages.refill += secs_since(t);
        Ok(())
    }

    /// Keyframe `r`'s inverse depths at its known cells (measured or BA-estimated, never the
    /// filled-in guesses; with a depth map, only the cells it covers, as BA refined them)
    /// reprojected into a frame at `pose` (nearest cell, nearest point wins); the mask says
    /// which cells received one.
    fn carried_disp(&self, r: usize, pose: Se3) -> (Vec<f64>, Vec<bool>) {
        let kf = &self.keyframes[r];
        let covered = |k: usize| kf.data.sensor_disp.as_ref().is_none_or(|s| s[k] > 0.0);
        let disp = self.splat_disp(r, pose, |k| kf.known[k] && covered(k) && kf.disp[k] > 0.0);
        let known = disp.iter().map(|d| *d > 0.0).collect();
        (disp, known)
    }

    /// Forward-splats keyframe `r`'s inverse depths at the cells `take(k)` selects into a
    /// camera at `pose`: each lands on its nearest cell, the nearest point wins, and cells
    /// nothing lands on stay 0.
    fn splat_disp(&self, r: usize, pose: Se3, take: impl Fn(usize) -> bool) -> Vec<f64> {
        let mut disp = vec![0.0f64; self.gw * self.gh];
        let kf = &self.keyframes[r];
        let j_from_i = pose * kf.cam_from_world.inverse();
        for y in 0..self.gh {
            for x in 0..self.gw {
                let k = y * self.gw + x;
                if !take(k) {
                    continue;
                }
                let p = self
                    .grid_k
                    .iproj(DVec2::new(x as f64, y as f64), kf.disp[k]);
                let q = j_from_i.act_homogeneous(p);
                if q.z <= 0.0 {
                    continue;
                }
                let uv = self.grid_k.proj(q.truncate(), None);
                let (u, v) = (uv.x.round(), uv.y.round());
                if u < 0.0 || v < 0.0 || u >= self.gw as f64 || v >= self.gh as f64 {
                    continue;
                }
                let c = v as usize * self.gw + u as usize;
                disp[c] = disp[c].max(q.w / q.z);
            }
        }
        disp
    }

    /// Stereo: the keyframe's own rectified pair gives starting depths
    /// ([`stereo_init`]): every matched cell of the first keyframe, the cells not carried over
    /// for later ones.
    fn stereo_start(&self, data: &FrameData, disp: &mut [f64], known: &mut [bool], first: bool) {
        let (Some(rig), Some((_, right))) = (self.rig, data.right.as_ref()) else {
            return;
        };
        let baseline_m = -rig.translation.x;
        let stereo = stereo_init::stereo_disp(
            &data.features,
            right,
            self.grid_k.fx,
            baseline_m,
            &stereo_init::StereoInitConfig::default(),
        );
        let set = stereo_init::apply((&stereo.0, &stereo.1), disp, known, first);
        tracing::debug!(cells = set, first, "stereo initialisation");
    }

    /// Initial inverse depths of a new keyframe: the sensor's where valid, else the previous
    /// keyframe's carried over (its median for the first keyframe without depth); the mask
    /// says which cells are not filled in.
    fn initial_disp(
        &self,
        data: &FrameData,
        previous: Option<(usize, Se3)>,
    ) -> (Vec<f64>, Vec<bool>) {
        let mut disp = match previous {
            Some((r, pose)) => self.splat_disp(r, pose, |_| true),
            None => vec![0.0f64; self.gw * self.gh],
        };
        let mut known: Vec<bool> = disp.iter().map(|d| *d > 0.0).collect();
        let filled: Vec<f64> = disp.iter().copied().filter(|d| *d > 0.0).collect();
        let median = if filled.is_empty() {
            DEFAULT_DISP
        } else {
            let mut f = filled;
            f.sort_by(f64::total_cmp);
            f[f.len() / 2]
        };
        for d in disp.iter_mut() {
            if *d <= 0.0 {
                *d = median;
            }
        }
        if let Some(sensor) = &data.sensor_disp {
            for ((d, s), k) in disp.iter_mut().zip(sensor).zip(known.iter_mut()) {
                // With a sensor, only measured cells count as known.
                *k = *s > 0.0;
                if *s > 0.0 {
                    *d = *s;
                }
            }
        }
        if previous.is_none() && data.sensor_disp.is_none() {
            // The very first keyframe without depth: everything is a guess, but tracking
            // needs pixels, so all of them take part.
            known.iter_mut().for_each(|k| *k = true);
        }
        (disp, known)
    }

    /// Reprojects the pixels of keyframe `i` into a camera at `target_cam_from_world`.
    fn reproject(
        &self,
        i: usize,
        target_cam_from_world: &Se3,
        coords: &mut [f32],
        valid: &mut [bool],
    ) {
        reproject_keyframe(
            &self.grid_k,
            self.gw,
            &self.keyframes[i],
            target_cam_from_world,
            coords,
            valid,
        );
    }

    /// Motion-only tracking of `data` against keyframe `r`; returns the pose, the mean
    /// induced flow (grid px), the confident fraction and whether the BA stayed healthy.
    fn track_against(
        &mut self,
        r: usize,
        data: &FrameData,
        predicted: Se3,
    ) -> Result<(Se3, f64, f64, bool), SlamError> {
        let hw = self.gw * self.gh;
        let kf_pose = self.keyframes[r].cam_from_world;
        let mut pose = predicted;
        let stereo = self.rig.is_some() && data.right.is_some();
        let n_edges = if stereo { 2 } else { 1 };
        // Feature maps [kf, frame, (frame right)].
        let mut maps = vec![
            self.keyframes[r].data.features.clone(),
            data.features.clone(),
        ];
        if let (true, Some((_, rf))) = (stereo, &data.right) {
            maps.push(rf.clone());
        }
        let fmaps = self.feature_maps(&maps)?;
        let corr_edges: Vec<CorrEdge> = (0..n_edges).map(|e| CorrEdge::new(0, 1 + e)).collect();
        let mut coords = vec![0.0f32; n_edges * hw * 2];
        let mut valid = vec![false; n_edges * hw];
        let c = self.corr_config.channels();
        let mut corr_buffer = self.take_corr_buffer(n_edges * hw * c);
        let corr = &mut corr_buffer[..n_edges * hw * c];
        let mut ok = true;
        let mut tracked = 0.0;
        let ba_config = BaConfig {
            iterations: self.tuning.track_ba_iters,
            ..self.ba_config()
        };
        let gpu_ctx = self.gpu.clone();
        let gpu_corr = self.gpu_corr(gpu_ctx.as_deref())?;
        // Outputs are reused between this call's rounds only: carrying the tracking's outputs
        // into the refill's re-tracking was measured to cost accuracy (TUM fr1/rpy rgbd 14.8
        // → 15.3 mm), reusing them within the rounds of one call does not.
        let reuse_outputs = self.reuses_outputs();
        let mut cache = target_cache::TargetCache::new(self.reuse_tol_cells() as f32);
        let keys: Vec<EdgeKey> = (0..n_edges)
            .map(|e| EdgeKey {
                source_id: self.keyframes[r].data.frame_id,
                target_id: data.frame_id,
                right: e == 1,
            })
            .collect();
        let lookup = self.round_lookup(gpu_corr.as_ref(), &fmaps, &corr_edges);
        // Only the first keyframe's record so far: no motion is known and `predicted` is
        // the identity, so the rounds go on past `track_iters` while the pose still moves.
        let cold = self.records.len() <= 1;
        let rounds = if cold {
            self.tuning.cold_track_iters.max(self.tuning.track_iters)
        } else {
            self.tuning.track_iters
        };
        let mut before: Option<(Vec<f32>, Vec<bool>)> = None;
        for round in 0..rounds {
            let (c0, c1) = coords.split_at_mut(hw * 2);
            let (v0, v1) = valid.split_at_mut(hw);
            self.reproject(r, &pose, c0, v0);
            if stereo && let Some(rig) = self.rig {
                self.reproject(r, &(rig * pose), c1, v1);
            }
            if cold {
                if let Some((bc, bv)) = &before {
                    let shift = mean_shift(bc, bv, c0, v0);
                    tracing::trace!(
                        round,
                        shift,
                        "first frame: the last round moved the reprojection"
                    );
                    if round >= self.tuning.track_iters && shift <= COLD_TRACK_SETTLED_CELLS {
                        break;
                    }
                }
                before = Some((c0.to_vec(), v0.to_vec()));
            }
            let plan = self.lookup_round(
                reuse_outputs.then_some(&cache),
                &keys,
                &lookup,
                &coords,
                &valid,
                corr,
            )?;
            let evaluated = plan.as_ref().map_or(&valid[..], |p| &p.evaluate[..]);
            let kf_luma = &self.keyframes[r].data.luma;
            let mut images = vec![EdgeImages {
                source: kf_luma,
                target: &data.luma,
            }];
            if let (true, Some((rl, _))) = (stereo, &data.right) {
                images.push(EdgeImages {
                    source: kf_luma,
                    target: rl,
                });
            }
            let kf_data = &self.keyframes[r].data;
            let frames: Vec<EdgeFrames> = (0..n_edges)
                .map(|e| EdgeFrames {
                    source_id: kf_data.frame_id,
                    target_id: data.frame_id,
                    target_right: e == 1,
                    context: kf_data.context.as_ref(),
                })
                .collect();
            let input = self.update_input(n_edges, corr, &coords, evaluated, &images, &frames);
            let mut out = self.operator.update(&input)?;
            if let Some(plan) = &plan {
                self.track_reuse += cache.complete(&keys, &coords, &valid, plan, &mut out);
            }
            // Cells without a depth estimate do not constrain the pose.
            for e in 0..n_edges {
                for (k, known) in self.keyframes[r].known.iter().enumerate() {
                    if !known {
                        out.weight[2 * (e * hw + k)] = 0.0;
                        out.weight[2 * (e * hw + k) + 1] = 0.0;
                    }
                }
            }
            let confident = out
                .weight
                .iter()
                .step_by(2)
                .take(hw)
                .filter(|w| **w > self.tuning.confident_weight)
                .count();
            tracked = confident as f64 / hw as f64;
            let mut edges = vec![BaEdge::new(0, 1)];
            if stereo {
                edges.push(BaEdge::right(0, 1));
            }
            let mut problem = DbaProblem {
                intrinsics: self.grid_k,
                width: self.gw,
                height: self.gh,
                cam_from_world: vec![kf_pose, pose],
                disps: [self.keyframes[r].disp.clone(), vec![DEFAULT_DISP; hw]].concat(),
                edges,
                targets: coords
                    .iter()
                    .zip(&out.delta)
                    .map(|(c, d)| (*c + *d) as f64)
                    .collect(),
                weights: out.weight.iter().map(|w| *w as f64).collect(),
                eta: vec![0.0; 2 * hw],
                fixed_poses: vec![true, false],
                fix_depths: true,
                pixel_mask: None,
                sensor: None,
                right_from_left: self.rig,
            };
            let report = self.solve_ba(&mut problem, &ba_config)?;
            if !report.status.is_ok() {
                ok = false;
                break;
            }
            pose = problem.cam_from_world[1];
            tracing::trace!(
                initial_cost = report.initial_cost,
                final_cost = report.final_cost,
                tracked,
                "tracking round"
            );
        }
        // Mean induced flow of the keyframe's pixels (the motion filter's measure).
        let (c0, _) = coords.split_at_mut(hw * 2);
        let (v0, _) = valid.split_at_mut(hw);
        self.reproject(r, &pose, c0, v0);
        let mut sum = 0.0;
        let mut n = 0usize;
        for y in 0..self.gh {
            for x in 0..self.gw {
                let k = y * self.gw + x;
                if v0[k] {
                    let dx = c0[2 * k] as f64 - x as f64;
                    let dy = c0[2 * k + 1] as f64 - y as f64;
                    sum += (dx * dx + dy * dy).sqrt();
                    n += 1;
                }
            }
        }
        let flow = if n > 0 { sum / n as f64 } else { 0.0 };
        self.keep_corr_buffer(corr_buffer);
        Ok((pose, flow, tracked, ok))
    }

    /// The operator's input for `edges` edges on this system's grid.
    fn update_input<'a>(
        &self,
        edges: usize,
        corr: &'a [f32],
        coords: &'a [f32],
        valid: &'a [bool],
        images: &'a [EdgeImages<'a>],
        frames: &'a [EdgeFrames<'a>],
    ) -> UpdateInput<'a> {
        UpdateInput {
            edges,
            height: self.gh,
            width: self.gw,
            corr_config: self.corr_config,
            feature_dim: self.feature_dim(),
            corr,
            coords,
            valid,
            stride: self.stride,
            images: Some(images),
            edge_frames: Some(frames),
        }
    }

    fn ba_config(&self) -> BaConfig {
        self.config.ba.clone()
    }

    /// DROID's redundant-keyframe test, after the frontend (`droid_frontend.py`): when the
    /// second-newest keyframe `r` lies within `frontend.keyframe_thresh_px` of the one
    /// before it ([`Self::frame_distance`]), it is removed (0 disables the test). The frames
    /// tracked against it, its own frame among them, are re-referenced to its predecessor
    /// `a` at the poses they have now (`cam_from_a = cam_from_r · r_from_a`), and its own
    /// frame joins those waiting for the refill. Unlike DROID the frontend's rounds all run
    /// before the test (DROID splits them into `iters1` before and `iters2` after it).
    /// Returns whether a keyframe was removed.
    fn remove_redundant_keyframe(&mut self) -> bool {
        let thresh = self.config.frontend.keyframe_thresh_px;
        let n = self.keyframes.len();
        if thresh <= 0.0 || n < 3 {
            return false;
        }
        let (a, r) = (n - 3, n - 2);
        if self.keyframes[a].frozen || self.keyframes[r].frozen {
            return false;
        }
        let distance = self.frame_distance(a, r);
        if distance >= thresh {
            return false;
        }
        let r_from_a =
            self.keyframes[r].cam_from_world * self.keyframes[a].cam_from_world.inverse();
        let own_record = self.records.iter().position(|rec| rec.reference == r);
        for rec in &mut self.records {
            if rec.reference == r {
                rec.reference = a;
                rec.cam_from_ref = rec.cam_from_ref * r_from_a;
            } else if rec.reference > r {
                rec.reference -= 1;
            }
        }
        let removed = self.keyframes.remove(r);
        self.frontend_graph.rm_keyframe(r);
        if r < self.keyframes_at_last_pass {
            self.keyframes_at_last_pass -= 1;
        }
        self.removed_keyframes += 1;
        if let Some(idx) = own_record
            && self.refills()
            && self.pending.len() < self.tuning.refill_max_pending
            && !self.records[idx].lost
        {
            self.pending.push_front((idx, removed.data));
        }
        tracing::debug!(keyframe = r, distance, "redundant keyframe removed");
        true
    }

    /// Whether tracked frames wait for the refill ([`SystemTuning::refill`]).
    fn refills(&self) -> bool {
        self.tuning.refill && self.tuning.refill_max_pending > 0
    }

    /// The oldest keyframe still in the buffer: the frozen ones come first.
    fn first_active(&self) -> usize {
        self.keyframes.iter().take_while(|k| k.frozen).count()
    }

    /// The frontend's rounds for a new keyframe: windowed BA over the last keyframes, or the
    /// factor graph's rounds with `frontend.edges = "graph"` ([`Self::graph_frontend`]).
    fn frontend(&mut self) -> Result<(), SlamError> {
        let n = self.keyframes.len();
        if n < 2 && self.rig.is_none() {
            return Ok(());
        }
        if self.config.frontend.edges == FrontendEdges::Graph {
            return self.graph_frontend();
        }
        let window = self
            .config
            .frontend
            .window
            .min(self.tuning.frontend_window)
            .max(2);
        let first_active = self.first_active();
        let start = n.saturating_sub(window).max(first_active);
        self.window_ba(
            start,
            n,
            self.config.frontend.radius,
            1,
            self.frontend_iters(),
        )
    }

    /// The frontend on DROID's factor graph (`droid_frontend.py`, `__update`;
    /// `frontend.edges = "graph"`):
    /// 1. active edges older than `frontend.max_age` update rounds retire;
    /// 2. proximity edges from the newest `frontend.new_edge_lookback` keyframes to the last
    ///    `frontend.window` ones ([`crate::graph::FactorGraph::add_proximity_factors`]: the
    ///    temporal neighbours within `frontend.radius` + 1 in both directions, then pairs by
    ///    increasing frame distance below `frontend.thresh_px` with suppression
    ///    `frontend.nms`), the oldest active edges retiring to keep at most
    ///    `frontend.max_factors`;
    /// 3. the rounds: a BA over every keyframe the active edges touch, with the retired edges
    ///    whose ends are both at least `t0 − frontend.inactive_margin` added at the targets
    ///    and weights they kept, where `t0` is one past the oldest active edge's source; the
    ///    keyframes before `t0` are held fixed (DROID's `t0 = ii.min() + 1`).
    ///
    /// Each active edge ages by one per round and keeps its last target and weight.
    fn graph_frontend(&mut self) -> Result<(), SlamError> {
        let f = self.config.frontend.clone();
        let n = self.keyframes.len();
        let first_active = self.first_active();
        let mut graph = std::mem::take(&mut self.frontend_graph);
        graph.retire_older_than(f.max_age);
        let t0 = n.saturating_sub(f.new_edge_lookback).max(first_active);
        let t1 = n.saturating_sub(f.window).max(first_active);
        let mut params =
            crate::graph::ProximityParams::new(t0, t1, n, f.radius, f.nms, f.thresh_px);
        params.max_distance_px = self.config.graph.max_distance_px;
        params.max_factors = Some(f.max_factors);
        params.retire_oldest = true;
        let added = graph.add_proximity_factors(&params, &|i, j| self.frame_distance(i, j));
        // Frozen keyframes take no part any more: the ones frozen since the last call, and
        // those the new keyframes' temporal neighbours reach (DROID does not clamp them to
        // the window).
        graph.rm_factors(|e| e.ii < first_active || e.jj < first_active, false);
        graph.rm_inactive(|e| e.ii < first_active || e.jj < first_active);
        let result = added
            .map_err(|e| SlamError::Input(format!("frontend graph: {e}")))
            .and_then(|_| self.graph_rounds(&mut graph, first_active));
        self.frontend_graph = graph;
        result
    }

    /// Step 3 of [`Self::graph_frontend`].
    fn graph_rounds(
        &mut self,
        graph: &mut crate::graph::FactorGraph<EdgeOutputs>,
        first_active: usize,
    ) -> Result<(), SlamError> {
        let margin = self.config.frontend.inactive_margin;
        let Some(oldest) = graph.edges().iter().map(|e| e.ii).min() else {
            return Ok(());
        };
        let t_fixed = (oldest + 1).max(first_active + 1);
        let t_min = t_fixed.saturating_sub(margin).max(first_active);
        // Retired edges can only take part again while both ends are at least `t_min`, which
        // does not decrease: drop the others and their targets.
        graph.rm_inactive(|e| e.ii < t_min || e.jj < t_min);
        // Retired edges that ran at least one round (they have targets to keep).
        let usable: Vec<_> = graph
            .inactive()
            .iter()
            .filter(|e| !e.payload.target.is_empty())
            .collect();
        let mut kfs: Vec<usize> = graph
            .edges()
            .iter()
            .chain(usable.iter().copied())
            .flat_map(|e| [e.ii, e.jj])
            .collect();
        kfs.sort_unstable();
        kfs.dedup();
        let slot = |k: usize| {
            kfs.binary_search(&k)
                .expect("edge end in the call's keyframes")
        };
        let mut edges: Vec<BaEdge> = graph
            .edges()
            .iter()
            .map(|e| BaEdge::new(slot(e.ii), slot(e.jj)))
            .collect();
        if self.rig.is_some() {
            edges.extend((0..kfs.len()).map(|a| BaEdge::right(a, a)));
        }
        let retired: Vec<RetiredEdge<'_>> = usable
            .iter()
            .map(|e| RetiredEdge {
                edge: BaEdge::new(slot(e.ii), slot(e.jj)),
                target: &e.payload.target,
                weight: &e.payload.weight,
            })
            .collect();
        let fixed: Vec<bool> = kfs.iter().map(|&k| k < t_fixed).collect();
        let rounds = self.frontend_iters();
        let active = graph.len();
        let hw = self.gw * self.gh;
        let out = self.ba_rounds(&kfs, edges, &retired, &fixed, rounds)?;
        drop(retired);
        if let Some(out) = out {
            for (e, (_, _, age, state)) in graph.edges_mut().enumerate().take(active) {
                *age += rounds as u32;
                let r = 2 * e * hw..2 * (e + 1) * hw;
                state.target.clear();
                state.target.extend_from_slice(&out.target[r.clone()]);
                state.weight.clear();
                state.weight.extend_from_slice(&out.weight[r]);
            }
        }
        Ok(())
    }

    /// Update rounds over keyframes `start..end` with edges up to `radius` apart; the first
    /// `fixed` keyframes of the range are held fixed.
    fn window_ba(
        &mut self,
        start: usize,
        end: usize,
        radius: usize,
        fixed: usize,
        rounds: usize,
    ) -> Result<(), SlamError> {
        self.window_ba_with(start, end, radius, &[], fixed, rounds)
    }

    /// [`Self::window_ba`] plus the edges `extra` (keyframe index pairs inside
    /// `start..end`; pairs already within `radius` are not doubled).
    fn window_ba_with(
        &mut self,
        start: usize,
        end: usize,
        radius: usize,
        extra: &[(usize, usize)],
        fixed: usize,
        rounds: usize,
    ) -> Result<(), SlamError> {
        let m = end - start;
        let stereo = self.rig.is_some();
        // Local frame slots: keyframe start + a → a.
        let mut edges: Vec<BaEdge> = Vec::new();
        for a in 0..m {
            for b in 0..m {
                if a != b && a.abs_diff(b) <= radius.max(1) {
                    edges.push(BaEdge::new(a, b));
                }
            }
            if stereo {
                edges.push(BaEdge::right(a, a));
            }
        }
        for &(i, j) in extra {
            if (start..end).contains(&i)
                && (start..end).contains(&j)
                && i != j
                && i.abs_diff(j) > radius.max(1)
            {
                edges.push(BaEdge::new(i - start, j - start));
            }
        }
        edges.sort();
        edges.dedup();
        let kfs: Vec<usize> = (start..end).collect();
        let fixed: Vec<bool> = (0..m).map(|a| a < fixed).collect();
        self.ba_rounds(&kfs, edges, &[], &fixed, rounds)?;
        Ok(())
    }

    /// Update rounds of a BA over the keyframes `kfs` (slot `a` is keyframe `kfs[a]`; stereo
    /// right images take slots `m + a`) with the slot-indexed `edges` (distinct); `fixed[a]`
    /// holds slot `a`'s pose. Each round reprojects every edge, runs the operator and one BA
    /// solve. The `retired` edges join every solve with the targets and weights they keep,
    /// without a lookup or an operator call (DROID's inactive edges). Returns the last
    /// round's targets and weights of `edges` (`[E, H, W, 2]` each, in their order), `None`
    /// when there were no edges or no rounds.
    fn ba_rounds(
        &mut self,
        kfs: &[usize],
        edges: Vec<BaEdge>,
        retired: &[RetiredEdge<'_>],
        fixed: &[bool],
        rounds: usize,
    ) -> Result<Option<EdgeOutputs>, SlamError> {
        let m = kfs.len();
        let hw = self.gw * self.gh;
        let stereo = self.rig.is_some();
        if edges.is_empty() {
            return Ok(None);
        }
        let mut last: Option<EdgeOutputs> = None;
        // Feature maps [left 0..m, (right 0..m)], shared with the keyframes, not copied.
        let mut maps: Vec<Arc<FeatureMap>> = kfs
            .iter()
            .map(|&k| self.keyframes[k].data.features.clone())
            .collect();
        if stereo {
            for &k in kfs {
                let Some((_, rf)) = &self.keyframes[k].data.right else {
                    return Err(SlamError::Input(
                        "stereo keyframe without a right image".into(),
                    ));
                };
                maps.push(rf.clone());
            }
        }
        let fmaps = self.feature_maps(&maps)?;
        let corr_edges: Vec<CorrEdge> = edges
            .iter()
            .map(|e| match e.target_camera {
                Camera::Left => CorrEdge::new(e.source, e.target),
                Camera::Right => CorrEdge::new(e.source, m + e.target),
            })
            .collect();
        let ne = edges.len();
        let c = self.corr_config.channels();
        let mut coords = vec![0.0f32; ne * hw * 2];
        let mut valid = vec![false; ne * hw];
        let chunk_edges = self.edges_per_chunk(ne);
        let mut corr_buffer = self.take_corr_buffer(chunk_edges * hw * c);
        let sensor = if self.has_depth_term() {
            Some(SensorDepth {
                disps: kfs
                    .iter()
                    .flat_map(|&k| {
                        self.keyframes[k]
                            .data
                            .sensor_disp
                            .clone()
                            .unwrap_or_else(|| vec![0.0; hw])
                    })
                    .collect(),
                alpha: self.tuning.alpha_depth,
            })
        } else {
            None
        };
        let ba_config = self.ba_config();
        let gpu_ctx = self.gpu.clone();
        let gpu_corr = self.gpu_corr(gpu_ctx.as_deref())?;
        let keys: Vec<EdgeKey> = edges
            .iter()
            .map(|e| EdgeKey {
                source_id: self.keyframes[kfs[e.source]].data.frame_id,
                target_id: self.keyframes[kfs[e.target]].data.frame_id,
                right: e.target_camera == Camera::Right,
            })
            .collect();
        let reuse_outputs = self.reuses_outputs();
        let lookup = self.round_lookup(gpu_corr.as_ref(), &fmaps, &corr_edges);
        for round in 0..rounds {
            let (keyframes, grid_k, gw, rig) = (&self.keyframes, &self.grid_k, self.gw, self.rig);
            coords
                .par_chunks_mut(hw * 2)
                .zip(valid.par_chunks_mut(hw))
                .zip(edges.par_iter())
                .for_each(|((cs, vs), edge)| {
                    let target = keyframes[kfs[edge.target]].cam_from_world;
                    let target_pose = match edge.target_camera {
                        Camera::Left => target,
                        Camera::Right => rig.unwrap_or(Se3::IDENTITY) * target,
                    };
                    reproject_keyframe(
                        grid_k,
                        gw,
                        &keyframes[kfs[edge.source]],
                        &target_pose,
                        cs,
                        vs,
                    );
                });
            let plan = reuse_outputs.then(|| self.target_cache.plan(&keys, &coords, &valid));
            let evaluated = plan.as_ref().map_or(&valid[..], |p| &p.evaluate[..]);
            let images: Vec<EdgeImages> = edges
                .iter()
                .map(|e| EdgeImages {
                    source: &self.keyframes[kfs[e.source]].data.luma,
                    target: match (e.target_camera, &self.keyframes[kfs[e.target]].data.right) {
                        (Camera::Right, Some((rl, _))) => rl,
                        _ => &self.keyframes[kfs[e.target]].data.luma,
                    },
                })
                .collect();
            let frames: Vec<EdgeFrames> = edges
                .iter()
                .map(|e| {
                    let source = &self.keyframes[kfs[e.source]].data;
                    EdgeFrames {
                        source_id: source.frame_id,
                        target_id: self.keyframes[kfs[e.target]].data.frame_id,
                        target_right: e.target_camera == Camera::Right,
                        context: source.context.as_ref(),
                    }
                })
                .collect();
            // The lookup and the operator edge chunk by edge chunk, so that the correlation
            // buffer stays bounded (the backend's hundreds of edges would need hundreds of MiB);
            // a single chunk (the frontend's case) keeps the operator's output as it is.
            let mut out: Option<UpdateOutput> = None;
            for first in (0..ne).step_by(chunk_edges) {
                let r = first..(first + chunk_edges).min(ne);
                let n = r.len();
                let corr = &mut corr_buffer[..n * hw * c];
                self.lookup_planned(&lookup, plan.as_ref(), &coords, r.clone(), corr)?;
                let input = self.update_input(
                    n,
                    corr,
                    &coords[2 * r.start * hw..2 * r.end * hw],
                    &evaluated[r.start * hw..r.end * hw],
                    &images[r.clone()],
                    &frames[r],
                );
                let part = self.operator.update(&input)?;
                match &mut out {
                    None => out = Some(part),
                    Some(o) => o.append(part),
                }
            }
            let mut out = out.unwrap_or_default();
            if let Some(plan) = &plan {
                self.target_reuse += self
                    .target_cache
                    .complete(&keys, &coords, &valid, plan, &mut out);
            }
            // η per frame: the operator's damping averaged over the edges leaving it.
            let mut eta = vec![0.0f64; m * hw];
            let mut count = vec![0usize; m];
            for (e, edge) in edges.iter().enumerate() {
                count[edge.source] += 1;
                for k in 0..hw {
                    eta[edge.source * hw + k] += out.eta[e * hw + k] as f64;
                }
            }
            for a in 0..m {
                if count[a] > 0 {
                    for v in &mut eta[a * hw..(a + 1) * hw] {
                        *v /= count[a] as f64;
                    }
                }
            }
            if !retired.is_empty() {
                // A keyframe that only retired edges leave takes the round's mean damping.
                let mean =
                    out.eta.iter().map(|v| *v as f64).sum::<f64>() / out.eta.len().max(1) as f64;
                for a in (0..m).filter(|&a| count[a] == 0) {
                    eta[a * hw..(a + 1) * hw].fill(mean);
                }
            }
            // The targets, `coords + delta`, in place of the revisions.
            for (d, c) in out.delta.iter_mut().zip(&coords) {
                *d += *c;
            }
            let target = &out.delta;
            // The problem's edges are sorted: the call's and the retired ones, merged.
            let edge_at = |i: usize| match i.checked_sub(ne) {
                None => edges[i],
                Some(r) => retired[r].edge,
            };
            let mut order: Vec<usize> = (0..ne + retired.len()).collect();
            order.sort_by_key(|&i| edge_at(i));
            let mut problem = DbaProblem {
                intrinsics: self.grid_k,
                width: self.gw,
                height: self.gh,
                cam_from_world: kfs
                    .iter()
                    .map(|&k| self.keyframes[k].cam_from_world)
                    .collect(),
                disps: kfs
                    .iter()
                    .flat_map(|&k| self.keyframes[k].disp.iter().copied())
                    .collect(),
                edges: order.iter().map(|&i| edge_at(i)).collect(),
                targets: order
                    .iter()
                    .flat_map(|&i| match i.checked_sub(ne) {
                        None => &target[i * 2 * hw..(i + 1) * 2 * hw],
                        Some(r) => retired[r].target,
                    })
                    .map(|v| *v as f64)
                    .collect(),
                weights: order
                    .iter()
                    .flat_map(|&i| match i.checked_sub(ne) {
                        None => &out.weight[i * 2 * hw..(i + 1) * 2 * hw],
                        Some(r) => retired[r].weight,
                    })
                    .map(|v| *v as f64)
                    .collect(),
                eta,
                fixed_poses: fixed.to_vec(),
                fix_depths: false,
                pixel_mask: None,
                sensor: sensor.clone(),
                right_from_left: self.rig,
            };
            let report = self.solve_ba(&mut problem, &ba_config)?;
            if !report.status.is_ok() {
                tracing::warn!(status = ?report.status, "window BA failed; keeping the last estimate");
            }
            for (a, &k) in kfs.iter().enumerate() {
                let kf = &mut self.keyframes[k];
                kf.cam_from_world = problem.cam_from_world[a];
                kf.disp
                    .copy_from_slice(&problem.disps[a * hw..(a + 1) * hw]);
            }
            // Depths are now estimated by BA wherever an edge saw them with some confidence,
            // so those cells take part in tracking from now on: in RGB-D mode too, where the
            // cells without a sensor value (holes, and the depth edges `grid_disp` leaves out)
            // carry much of the texture (TUM fr1/rpy rgbd: 41.6 mm with them left out). A cell
            // no edge saw keeps its filled-in guess and stays unknown, except in mono, where
            // every cell joins (measured: sim 40 frames 160x120, prior 11.6 → 2.3 mm and rgbd
            // 4.5 → 2.7 mm with the rule; sim demo stereo 5.0 → 3.3 mm; TUM fr1/rpy mono
            // 26.3 → 39.0 mm with it, so mono keeps all cells). Prior mode's robust scale fit
            // still reads only the cells its depth map covered ([`Self::carried_disp`]).
            let all_cells = self.mode == SlamMode::Mono;
            for (e, edge) in edges.iter().enumerate() {
                let kf = &mut self.keyframes[kfs[edge.source]];
                for (k, known) in kf.known.iter_mut().enumerate() {
                    if all_cells || out.weight[2 * (e * hw + k)] > self.tuning.confident_weight {
                        *known = true;
                    }
                }
            }
            if round + 1 == rounds {
                last = Some(EdgeOutputs {
                    target: out.delta,
                    weight: out.weight,
                });
            }
        }
        if reuse_outputs {
            let live: std::collections::HashSet<u64> = self
                .keyframes
                .iter()
                .filter(|k| !k.frozen)
                .map(|k| k.data.frame_id)
                .collect();
            self.target_cache.retain_between(|id| live.contains(&id));
        }
        self.keep_corr_buffer(corr_buffer);
        Ok(last)
    }

    /// Mean induced flow (grid px) of keyframe `i`'s known cells under `j_from_i`; `None`
    /// when fewer than a quarter of the cells land in front of the camera.
    fn mean_flow(&self, i: usize, j_from_i: &Se3) -> Option<f64> {
        let kf = &self.keyframes[i];
        let (mut sum, mut count) = (0.0, 0usize);
        for y in 0..self.gh {
            for x in 0..self.gw {
                let k = y * self.gw + x;
                if !kf.known[k] {
                    continue;
                }
                let p0 = DVec2::new(x as f64, y as f64);
                let q = j_from_i.act_homogeneous(self.grid_k.iproj(p0, kf.disp[k]));
                if q.z > ba::problem::DROID_MIN_DEPTH_RATIO {
                    let uv = self.grid_k.proj(q.truncate(), None);
                    if uv.is_finite() {
                        sum += (uv - p0).length();
                        count += 1;
                    }
                }
            }
        }
        (count * 4 >= self.gw * self.gh).then(|| sum / count as f64)
    }

    /// DROID's frame distance of keyframes `i`, `j`: the mean induced flow in both
    /// directions, mixing full motion and translation only (`graph.beta` on the full flow,
    /// as `factor_graph.py`'s `distance(beta)`); infinite when either direction is
    /// unobservable.
    fn frame_distance(&self, i: usize, j: usize) -> f64 {
        let beta = self.config.graph.beta;
        let one_way = |a: usize, b: usize| -> Option<f64> {
            let b_from_a =
                self.keyframes[b].cam_from_world * self.keyframes[a].cam_from_world.inverse();
            let full = self.mean_flow(a, &b_from_a)?;
            let trans = self.mean_flow(a, &Se3::from_translation(b_from_a.translation))?;
            Some(beta * full + (1.0 - beta) * trans)
        };
        match (one_way(i, j), one_way(j, i)) {
            (Some(a), Some(b)) => 0.5 * (a + b),
            _ => f64::INFINITY,
        }
    }

    /// Proximity edges of the global backend over keyframes `start..end` (DROID's
    /// `add_proximity_factors`, [`crate::graph`]): non-neighbour pairs by increasing frame
    /// distance below `backend.thresh_px`, with non-maximum suppression `backend.nms` and at
    /// most `backend.max_factors_per_keyframe` edges per keyframe in all. Both directions of
    /// each accepted pair are returned; the temporal neighbours are left to the caller.
    fn proximity_pairs(&self, start: usize, end: usize) -> Result<Vec<(usize, usize)>, SlamError> {
        let b = &self.config.backend;
        let budget = b.max_factors_per_keyframe * (end - start);
        self.proximity_pairs_with(start, end, b.radius, b.nms, b.thresh_px, budget)
    }

    /// [`Self::proximity_pairs`] with the rule's parameters given: temporal `radius`,
    /// suppression `nms`, distance threshold `thresh_px` and at most `budget` edges in all.
    fn proximity_pairs_with(
        &self,
        start: usize,
        end: usize,
        radius: usize,
        nms: usize,
        thresh_px: f64,
        budget: usize,
    ) -> Result<Vec<(usize, usize)>, SlamError> {
        let mut graph: crate::graph::FactorGraph<()> = crate::graph::FactorGraph::new();
        graph.add_neighborhood_factors(start, end, radius);
        let mut params =
            crate::graph::ProximityParams::new(start, start, end, radius, nms, thresh_px);
        params.max_distance_px = self.config.graph.max_distance_px;
        params.max_factors = Some(budget);
        let distance = |i: usize, j: usize| self.frame_distance(i, j);
        graph
            .add_proximity_factors(&params, &distance)
            .map_err(|e| SlamError::Input(format!("proximity graph: {e}")))?;
        Ok(graph
            .edges()
            .iter()
            .filter(|e| e.ii != e.jj && e.ii.abs_diff(e.jj) > radius.max(1))
            .map(|e| (e.ii, e.jj))
            .collect())
    }

    /// DROID's initialisation (`droid_frontend.py`, `__initialize`), once the map holds
    /// `frontend.warmup` keyframes: `frontend.init_iters` update rounds over all of them with
    /// neighbourhood edges of `frontend.init_radius`, then as many again with the proximity
    /// edges below `frontend.thresh_px` added (DROID's `add_proximity_factors(0, 0, rad=2,
    /// nms=2, thresh=frontend_thresh)`); the first keyframe is held fixed. densa tracks and
    /// windows every keyframe from the first one on, so this is a joint pass over the start
    /// of the map rather than its only initialisation. `init_iters = 0` skips it.
    fn warm_up_pass(&mut self) -> Result<(), SlamError> {
        let f = self.config.frontend.clone();
        let n = self.keyframes.len();
        let first_active = self.first_active();
        if f.init_iters == 0 || n - first_active < 2 {
            return Ok(());
        }
        self.warm_up_keyframes = Some(n - first_active);
        self.window_ba(first_active, n, f.init_radius, 1, f.init_iters)?;
        let budget = f.max_factors.max(n * (2 * f.init_radius + 1));
        let proximity = self.proximity_pairs_with(first_active, n, 2, 2, f.thresh_px, budget)?;
        tracing::debug!(
            keyframes = n,
            proximity_edges = proximity.len(),
            "warm-up pass"
        );
        self.window_ba_with(first_active, n, f.init_radius, &proximity, 1, f.init_iters)
    }

    /// One global pass: BA over every keyframe still in the buffer (the first of them fixed),
    /// neighbourhood edges of `backend.radius` plus the proximity edges when enabled, with
    /// [`SystemTuning::backend_iters`] update rounds. At the end of the run, and every
    /// [`crate::config::BackendConfig::period`] keyframes during it.
    fn global_pass(&mut self) -> Result<(), SlamError> {
        let t = Instant::now();
        let n = self.keyframes.len();
        let first_active = self.first_active();
        if n - first_active >= 2 && self.tuning.backend_iters > 0 {
            let proximity = if self.config.backend.proximity {
                self.proximity_pairs(first_active, n)?
            } else {
                Vec::new()
            };
            tracing::debug!(
                keyframes = n - first_active,
                proximity_edges = proximity.len(),
                cached_edges = self.target_cache.len(),
                cached_bytes = self.target_cache.memory_bytes(),
                "global pass"
            );
            self.backend_proximity_edges = proximity.len();
            self.window_ba_with(
                first_active,
                n,
                self.config.backend.radius,
                &proximity,
                1,
                self.tuning.backend_iters,
            )?;
            self.backend_passes += 1;
        }
        self.keyframes_at_last_pass = n;
        self.stages.backend += secs_since(t);
        Ok(())
    }

    /// Runs the final global pass and returns every frame's pose, the keyframes and the point
    /// cloud.
    pub fn finish(mut self) -> Result<SlamResult, SlamError> {
        self.global_pass()?;
        self.refill_pending()?;
        let mut trajectory = Trajectory::new();
        let mut lost_frames = Vec::new();
        let mut last_stamp = f64::NEG_INFINITY;
        for (idx, rec) in self.records.iter().enumerate() {
            if rec.tstamp_secs <= last_stamp {
                continue;
            }
            last_stamp = rec.tstamp_secs;
            let cam_from_world = rec.cam_from_ref * self.keyframes[rec.reference].cam_from_world;
            trajectory.push(rec.tstamp_secs, cam_from_world.inverse());
            if rec.lost {
                lost_frames.push(idx);
            }
        }
        let mut keyframes = Trajectory::new();
        for kf in &self.keyframes {
            keyframes.push(kf.data.tstamp_secs, kf.cam_from_world.inverse());
        }
        let points = self.point_cloud();
        let memory_bytes = self.memory_bytes();
        Ok(SlamResult {
            prior: self.prior.as_ref().map(crate::prior::DepthPrior::summary),
            memory_bytes,
            backend_proximity_edges: self.backend_proximity_edges,
            backend_passes: self.backend_passes,
            removed_keyframes: self.removed_keyframes,
            warm_up_keyframes: self.warm_up_keyframes,
            frames: self.records.len(),
            trajectory,
            keyframes,
            lost_frames,
            points,
            stages: self.stages,
            rolling_shutter_readout_s: self.rectified_readout_s,
            target_reuse: self.target_reuse,
            track_reuse: self.track_reuse,
        })
    }

    /// Keyframe points kept where a neighbouring keyframe's depth agrees (within
    /// [`POINT_CONSISTENCY`] relative) at the reprojection.
    fn point_cloud(&self) -> crate::io::ply::PointCloud {
        let mut cloud = crate::io::ply::PointCloud::default();
        let n = self.keyframes.len();
        for (i, kf) in self.keyframes.iter().enumerate() {
            let world_from_i = kf.cam_from_world.inverse();
            let neighbours: Vec<usize> = [i.wrapping_sub(1), i + 1]
                .into_iter()
                .filter(|&j| j < n)
                .collect();
            for y in 0..self.gh {
                for x in 0..self.gw {
                    let k = y * self.gw + x;
                    let d = kf.disp[k];
                    if d <= 0.0 {
                        continue;
                    }
                    let p_i =
                        self.grid_k
                            .backproject(DVec2::new(x as f64, y as f64), d, None, None);
                    let p_w = world_from_i.act(p_i);
                    let consistent = neighbours.is_empty()
                        || neighbours.iter().any(|&j| self.depth_agrees(j, p_w));
                    if consistent {
                        cloud.points.push(p_w.as_vec3().to_array());
                        let c = kf.color.get_pixel(x as u32, y as u32);
                        cloud.colors.push([c[0], c[1], c[2]]);
                    }
                }
            }
        }
        cloud
    }

    fn depth_agrees(&self, j: usize, p_w: DVec3) -> bool {
        let kf = &self.keyframes[j];
        let q = kf.cam_from_world.act(p_w);
        if q.z <= 0.0 {
            return false;
        }
        let uv = self.grid_k.proj(q, None);
        let (u, v) = (uv.x.round(), uv.y.round());
        if u < 0.0 || v < 0.0 || u >= self.gw as f64 || v >= self.gh as f64 {
            return false;
        }
        let d = kf.disp[v as usize * self.gw + u as usize];
        d > 0.0 && ((1.0 / d) - q.z).abs() < POINT_CONSISTENCY * q.z
    }
}

/// Relative depth agreement for a point to enter the point cloud.
pub const POINT_CONSISTENCY: f64 = 0.05;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{
        DEFAULT_REUSE_TOL_CELLS, DEFAULT_REUSE_TOL_CELLS_RGBD, REKEY_MIN_SHIFT_PX,
    };

    #[test]
    fn reuse_tolerance_defaults_by_mode_and_a_set_value_applies_to_every_mode() {
        let mut tuning = SystemTuning::default();
        assert_eq!(
            reuse_tol_cells(&tuning, SlamMode::Rgbd),
            DEFAULT_REUSE_TOL_CELLS_RGBD
        );
        for mode in [SlamMode::Mono, SlamMode::Stereo, SlamMode::Prior] {
            assert_eq!(reuse_tol_cells(&tuning, mode), DEFAULT_REUSE_TOL_CELLS);
        }
        tuning.reuse_tol_cells = Some(0.02);
        for mode in [SlamMode::Rgbd, SlamMode::Mono] {
            assert_eq!(reuse_tol_cells(&tuning, mode), 0.02);
        }
    }

    /// The factor-graph frontend over a sim run: its active edges stay within the budget and
    /// the age limit (retiring at the next call), every edge that has run keeps one target
    /// and weight per pixel, retired edges accumulate, and removing a keyframe leaves no
    /// edge pointing past the map.
    #[test]
    fn graph_frontend_ages_retires_and_bounds_its_edges() {
        use crate::io::Dataset;
        let scene = crate::sim::SimScene::new(&crate::sim::SimConfig {
            width: 160,
            height: 120,
            frames: 40,
            supersample: false,
            ..crate::sim::SimConfig::default()
        })
        .unwrap();
        let ds = crate::sim::SimDataset::new(scene, false);
        let mut config = SlamConfig::default();
        config.input.resize = crate::config::InputResize::None;
        config.filter.thresh_px = 0.5;
        config.frontend.edges = FrontendEdges::Graph;
        config.frontend.max_factors = 12;
        config.frontend.max_age = 4;
        config.frontend.keyframe_thresh_px = 0.7;
        let mut slam = Slam::new(
            config,
            SlamMode::Rgbd,
            ds.intrinsics(),
            ds.image_size(),
            None,
        )
        .unwrap();
        let rounds = slam.frontend_iters() as u32;
        let hw = slam.gw * slam.gh;
        let mut retired = 0;
        for i in 0..ds.len() {
            slam.track(&ds.frame(i).unwrap()).unwrap();
            let (g, n) = (&slam.frontend_graph, slam.keyframes.len());
            assert!(g.len() <= 12, "{} active edges", g.len());
            for e in g.edges().iter().chain(g.inactive()) {
                assert!(
                    e.ii < n && e.jj < n && e.ii != e.jj,
                    "edge {e:?} of {n} keyframes"
                );
                assert!(e.age <= 4 + rounds, "age {}", e.age);
                if e.age > 0 {
                    assert_eq!(e.payload.target.len(), 2 * hw);
                    assert_eq!(e.payload.weight.len(), 2 * hw);
                }
            }
            retired = retired.max(g.inactive().len());
        }
        assert!(
            slam.keyframes.len() >= 5,
            "{} keyframes, {} removed",
            slam.keyframes.len(),
            slam.removed_keyframes
        );
        assert!(retired > 0, "no edge retired");
        assert!(slam.removed_keyframes > 0, "no keyframe removed");
        let result = slam.finish().unwrap();
        assert_eq!(result.trajectory.len(), 40);
    }

    #[test]
    fn rgbd_re_rectifies_only_beyond_its_reuse_distance() {
        let stride = crate::config::SlamConfig::tum().features.stride as f64;
        assert_eq!(
            rekey_min_shift_px(SlamMode::Rgbd),
            DEFAULT_REUSE_TOL_CELLS_RGBD * stride
        );
        for mode in [SlamMode::Mono, SlamMode::Stereo, SlamMode::Prior] {
            assert_eq!(rekey_min_shift_px(mode), REKEY_MIN_SHIFT_PX);
        }
    }
}
