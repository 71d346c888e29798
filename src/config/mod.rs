//! Configuration of the SLAM system: [`SlamConfig`], its DROID-SLAM defaults, per-dataset
//! presets and TOML overlays.
//!
//! # Where the defaults come from
//! DROID-SLAM sets its tuning values as argparse defaults of its scripts, and they differ per
//! script; each field below says which script sets which value:
//! - `demo.py` — the generic demo; [`SlamConfig::default`] ([`Preset::Droid`]) uses its values.
//! - `evaluation_scripts/test_tum.py` — [`SlamConfig::tum`].
//! - `evaluation_scripts/test_euroc.py` — [`SlamConfig::euroc`].
//! - DROID-SLAM ships no KITTI script: [`SlamConfig::kitti`] is densa's own preset, built from
//!   the `demo.py` values (noted on the preset).
//!
//! Values written inside DROID's classes rather than as script arguments (for example the
//! frontend's `max_age = 25` or the update's `lm = 1e-4, ep = 0.1`) are named after the file
//! that holds them (`droid_frontend.py`, `factor_graph.py`, `droid_backend.py`, `droid.py`,
//! `droid_kernels.cu`). Where the exact provenance is not certain the doc says "DROID default".
//!
//! # Units
//! Flow and distance thresholds (`*_thresh_px`) are mean optical-flow magnitudes in pixels of
//! the 1/8 feature grid, as DROID measures them (DROID-SLAM §3.3, frame graph: "distance =
//! average optical flow magnitude").
//!
//! # TOML overlays
//! [`SlamConfig::from_toml_str`] / [`SlamConfig::from_toml_file`] start from a [`Preset`] and
//! replace only the keys the TOML gives (tables merge key by key). Unknown keys are an error
//! that names the dotted key and the file; values are then checked with
//! [`SlamConfig::validate`]. Example:
//!
//! ```toml
//! [frontend]
//! thresh_px = 14.0
//! [input]
//! stride = 2
//! ```

mod system;

pub use system::*;

use crate::features::{FeatureConfig, FeatureError};
use crate::io::{CropRect, LoadOptions, Resize};
use std::path::Path;

/// `demo.py`'s target image area: images are resized to about 384 x 512 pixels, keeping the
/// aspect ratio (`h1 = h0 · sqrt(384·512 / (h0·w0))`).
pub const DROID_DEMO_AREA_PX: u32 = 384 * 512;
/// DROID-SLAM trims images to a multiple of the feature stride (8).
pub const DROID_CROP_MULTIPLE: u32 = 8;
/// densa's default weight of the RGB-D depth prior (see [`BaSettings::alpha_depth`]).
pub const DENSA_RGBD_ALPHA: f64 = 10.0;
/// Keyframe buffer capacity (`--buffer 512` in `demo.py`, `test_tum.py`, `test_euroc.py`).
pub const DROID_BUFFER: usize = 512;
/// Smallest accepted warm-up: the keyframe test compares keyframes `t1 − 3` and `t1 − 2`.
pub const MIN_WARMUP: usize = 3;
/// Largest accepted keyframe buffer.
pub const MAX_BUFFER: usize = 1 << 16;
/// Largest accepted number of correlation pyramid levels.
pub const MAX_CORR_LEVELS: usize = 6;
/// Largest accepted correlation lookup radius (cells).
pub const MAX_CORR_RADIUS: usize = 8;
/// Label used for TOML text that does not come from a file.
pub const STRING_SOURCE: &str = "<string>";

/// Errors of configuration loading and validation.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The TOML file could not be read.
    #[error("cannot read config file {file}: {source}")]
    Read {
        /// The file.
        file: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The TOML is malformed or a value has the wrong type (the message has line and column).
    #[error("invalid config file {file}: {message}")]
    Parse {
        /// The file (or [`STRING_SOURCE`]).
        file: String,
        /// The parser's message.
        message: String,
    },
    /// A key that no config field has.
    #[error("unknown config key `{key}` in {file}")]
    UnknownKey {
        /// The file (or [`STRING_SOURCE`]).
        file: String,
        /// The dotted key, e.g. `frontend.threshold`.
        key: String,
    },
    /// A field is out of range.
    #[error("invalid config value {field}: expected {expected}, got {got}")]
    Invalid {
        /// The dotted field name, e.g. `frontend.window`.
        field: String,
        /// The expected range.
        expected: String,
        /// The value given.
        got: String,
    },
    /// An unknown preset name.
    #[error("unknown preset `{name}`: expected one of droid, tum, euroc, kitti")]
    UnknownPreset {
        /// The name given.
        name: String,
    },
}

/// The named starting points of a configuration.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// `demo.py` values ([`SlamConfig::default`]).
    #[default]
    Droid,
    /// TUM RGB-D ([`SlamConfig::tum`]).
    Tum,
    /// EuRoC MAV ([`SlamConfig::euroc`]).
    Euroc,
    /// KITTI odometry ([`SlamConfig::kitti`]).
    Kitti,
}

impl Preset {
    /// Parses `droid`, `tum`, `euroc` or `kitti`.
    pub fn from_name(name: &str) -> Result<Self, ConfigError> {
        match name {
            "droid" => Ok(Self::Droid),
            "tum" => Ok(Self::Tum),
            "euroc" => Ok(Self::Euroc),
            "kitti" => Ok(Self::Kitti),
            _ => Err(ConfigError::UnknownPreset {
                name: name.to_string(),
            }),
        }
    }

    /// The preset's configuration.
    pub fn config(self) -> SlamConfig {
        match self {
            Self::Droid => SlamConfig::default(),
            Self::Tum => SlamConfig::tum(),
            Self::Euroc => SlamConfig::euroc(),
            Self::Kitti => SlamConfig::kitti(),
        }
    }
}

/// How input images are resized before everything else.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase", deny_unknown_fields)]
pub enum InputResize {
    /// Keep the source size.
    None,
    /// To exactly `width x height` pixels.
    Exact {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// To about this many pixels, keeping the aspect ratio (`demo.py`'s rule:
    /// `h = floor(h0 · sqrt(A / (h0 w0)))`, same for `w`).
    Area {
        /// Target area `A`, pixels.
        pixels: u32,
    },
}

impl InputResize {
    /// The resized size of a `width x height` source, `None` when not resized.
    pub fn target(&self, width: u32, height: u32) -> Option<(u32, u32)> {
        match *self {
            Self::None => None,
            Self::Exact { width, height } => Some((width, height)),
            Self::Area { pixels } => {
                let s = (f64::from(pixels) / (f64::from(width) * f64::from(height))).sqrt();
                Some((
                    ((f64::from(width) * s) as u32).max(1),
                    ((f64::from(height) * s) as u32).max(1),
                ))
            }
        }
    }
}

/// A crop rectangle, pixels of the resized image.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputCrop {
    /// First column kept.
    pub x0: u32,
    /// First row kept.
    pub y0: u32,
    /// Width kept.
    pub width: u32,
    /// Height kept.
    pub height: u32,
}

/// Frame selection and preprocessing (maps onto [`crate::io::LoadOptions`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InputConfig {
    /// Resize rule. Default: `demo.py`'s area rule with [`DROID_DEMO_AREA_PX`].
    pub resize: InputResize,
    /// Optional crop after the resize. Default none. (A TOML overlay can set it but not unset
    /// it.)
    pub crop: Option<InputCrop>,
    /// Trim right/bottom edges to a multiple of this; must be a multiple of
    /// `features.stride`. Default [`DROID_CROP_MULTIPLE`] (`demo.py`).
    pub crop_to_multiple_of: u32,
    /// First source frame. Default 0.
    pub start: usize,
    /// Take every `stride`-th source frame. Default 1 (`demo.py` has a `--stride` argument).
    pub stride: usize,
    /// At most this many frames; default all.
    pub max_frames: Option<usize>,
    /// Undistort the images with the dataset's distortion model before anything else
    /// (default false; the TUM preset sets it; EuRoC is always rectified).
    pub undistort: bool,
    /// Rolling-shutter readout time of the camera (first to last row), seconds; 0 (default) is
    /// a global shutter. With a readout the system rectifies each frame to a global-shutter
    /// image at its timestamp, rotation only ([`crate::slam::rolling_shutter`]). The TUM
    /// preset sets [`TUM_READOUT_S`].
    pub readout_s: f64,
}

impl Default for InputConfig {
    fn default() -> Self {
        Self {
            resize: InputResize::Area {
                pixels: DROID_DEMO_AREA_PX,
            },
            crop: None,
            crop_to_multiple_of: DROID_CROP_MULTIPLE,
            start: 0,
            stride: 1,
            max_frames: None,
            undistort: false,
            readout_s: 0.0,
        }
    }
}

impl InputConfig {
    /// Dataset load options for a source of `width x height` pixels (the area rule needs the
    /// source size). Fields the config does not cover keep [`LoadOptions::default`].
    pub fn load_options(&self, width: u32, height: u32) -> LoadOptions {
        LoadOptions {
            resize: self
                .resize
                .target(width, height)
                .map(|(width, height)| Resize::To { width, height }),
            crop: self.crop.map(|c| CropRect {
                x0: c.x0,
                y0: c.y0,
                width: c.width,
                height: c.height,
            }),
            crop_to_multiple_of: Some(self.crop_to_multiple_of),
            start: self.start,
            stride: self.stride,
            max_frames: self.max_frames,
            undistort: self.undistort,
            readout_s: self.readout_s,
            ..LoadOptions::default()
        }
    }
}

/// The motion filter: a new frame becomes a keyframe candidate when its mean flow to the last
/// keyframe exceeds [`MotionFilterConfig::thresh_px`] (DROID-SLAM §3.4, "Frontend").
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionFilterConfig {
    /// Mean flow threshold, 1/8-grid pixels (`--filter_thresh`): 2.4 in `demo.py` and
    /// `test_euroc.py`, 1.75 in `test_tum.py`.
    pub thresh_px: f64,
}

impl Default for MotionFilterConfig {
    fn default() -> Self {
        Self { thresh_px: 2.4 }
    }
}

/// The frontend: local bundle adjustment over the newest keyframes.
///
/// Two edge sets ([`FrontendEdges`]): the default fixed window (`window`, `radius`, capped by
/// [`SystemTuning::frontend_window`]), or DROID's factor graph kept from call to
/// call (`edges = "graph"`: `window`, `radius`, `thresh_px`, `nms`, `max_age`, `max_factors`,
/// `new_edge_lookback`, `inactive_margin`). DROID's redundant-keyframe test
/// (`keyframe_thresh_px`) and warm-up pass (`warmup`, `init_iters`, `init_radius`) run with
/// either. `iters1` and `iters2` are not read: the frontend runs
/// [`SystemTuning::frontend_iters`] rounds per keyframe, then the test.
///
/// The three DROID mechanisms are **off by default**: with the weight-free operator each was
/// measured to cost accuracy on TUM fr1/rpy (120 frames, `--stride 1`; means over seven
/// rolling-shutter readouts for rgbd, 28-32 ms, and three for mono, 29-31 ms; the defaults
/// give 13.7 mm and 28.1 mm there):
/// - removal at `keyframe_thresh_px` 1.0: nothing removed (same bits); 1.3: 7-11 of 53
///   keyframes removed, rgbd 16.6 mm, mono 30.3 mm; 1.6: 16-19 removed, 15.3 and 33.9 mm.
///   densa admits a keyframe on its tracked mean flow (the motion filter's `thresh_px`), so
///   consecutive keyframes lie about that far apart (TUM: mean frame distance 1.62 px), and
///   DROID's values (2.25 in `test_tum.py`, 4.0 in `demo.py`) would remove most keyframes;
/// - warm-up with `init_iters` 8: rgbd 16.0 mm, mono 32.8 mm (4: 14.4 / 29.7 mm; 2: 14.6 /
///   30.3 mm; 8 without the proximity phase: 15.9 / 29.0 mm);
/// - the graph with DROID's budget (TUM preset: `window` 25, `max_factors` 48): rgbd
///   16.5 mm, mono 31.9 mm, and the frontend took 3.6x as long (4.71 s against 1.32 s over
///   60 frames at stride 2); with the window's size (`window` 8, `max_factors` 26): rgbd
///   18.1 mm, mono 29.3 mm. Retired edges keep the targets they had (DROID's inactive
///   edges), where the window re-evaluates every edge in every round; leaving them out (an
///   experiment) gave 19.8 / 39.4 mm at DROID's budget and 15.5 / 32.4 mm at the window's.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FrontendConfig {
    /// Which edges the frontend's rounds run over ([`FrontendEdges`]).
    pub edges: FrontendEdges,
    /// Keyframes collected before the warm-up pass (`--warmup`): 8 in `demo.py`, 12 in
    /// `test_tum.py`, 15 in `test_euroc.py`.
    pub warmup: usize,
    /// After the frontend, the second-newest keyframe is removed when its frame distance to
    /// the one before it is below this (`--keyframe_thresh`), 1/8-grid pixels; 0 (the default)
    /// disables the test. DROID's values (4.0 in `demo.py`, 2.25 in `test_tum.py`, 3.5 in
    /// `test_euroc.py`) are for its motion filter; see the type's docs for densa's.
    pub keyframe_thresh_px: f64,
    /// Proximity edges are added below this frame distance (`--frontend_thresh`), 1/8-grid
    /// pixels: 16.0 in `demo.py`, 12.0 in `test_tum.py`, 17.5 in `test_euroc.py`.
    pub thresh_px: f64,
    /// Sliding window length, keyframes (`--frontend_window`): 25 in `demo.py` and
    /// `test_tum.py`, 20 in `test_euroc.py`.
    pub window: usize,
    /// Temporal neighbourhood radius of the edges (`--frontend_radius`): 2 in all scripts.
    pub radius: usize,
    /// Non-maximum suppression radius of proximity edges (`--frontend_nms`): 1 in all scripts.
    pub nms: usize,
    /// Edges older than this many updates retire to the inactive store
    /// (`droid_frontend.py`: `max_age = 25`).
    pub max_age: u32,
    /// Largest number of active edges (`droid_frontend.py`: `FactorGraph(max_factors=48)`).
    pub max_factors: usize,
    /// Update iterations before the keyframe test (`droid_frontend.py`: `iters1 = 4`). Not
    /// read (see the type's docs).
    pub iters1: usize,
    /// Update iterations after it (`droid_frontend.py`: `iters2 = 2`). Not read.
    pub iters2: usize,
    /// Update rounds in each of the warm-up pass's two phases, once `warmup` keyframes exist
    /// (`droid_frontend.py`: 8); 0 (the default) skips the pass.
    pub init_iters: usize,
    /// Neighbourhood radius of the initial graph (`droid_frontend.py`:
    /// `add_neighborhood_factors(t0, t1, r=3)`).
    pub init_radius: usize,
    /// Proximity edges start this many keyframes before the newest (`droid_frontend.py`:
    /// `add_proximity_factors(t1 − 5, …)`).
    pub new_edge_lookback: usize,
    /// Inactive edges take part in the window's BA when both ends are at least
    /// `t0 − inactive_margin` (`factor_graph.py`, `use_inactive`: 3).
    pub inactive_margin: usize,
}

/// The frontend's edges.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FrontendEdges {
    /// A fixed window: every pair at most `radius` apart among the newest `window` keyframes
    /// (at most [`SystemTuning::frontend_window`]), rebuilt on every call, the
    /// oldest held fixed.
    #[default]
    Window,
    /// DROID's factor graph, kept from call to call: proximity edges from the newest
    /// keyframes, ageing and retiring edges within a budget, retired edges kept in the BA at
    /// their last targets (`max_age`, `max_factors`, `thresh_px`, `nms`,
    /// `new_edge_lookback`, `inactive_margin`; [`crate::graph`]).
    Graph,
}

impl Default for FrontendConfig {
    fn default() -> Self {
        Self {
            edges: FrontendEdges::default(),
            warmup: 8,
            keyframe_thresh_px: 0.0,
            thresh_px: 16.0,
            window: 25,
            radius: 2,
            nms: 1,
            max_age: 25,
            max_factors: 48,
            iters1: 4,
            iters2: 2,
            init_iters: 0,
            init_radius: 3,
            new_edge_lookback: 5,
            inactive_margin: 3,
        }
    }
}

/// The backend: global bundle adjustment over all keyframes.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BackendConfig {
    /// Proximity edges are added below this frame distance (`--backend_thresh`), 1/8-grid
    /// pixels: 22.0 in `demo.py`, 15.0 in `test_tum.py`, 24.0 in `test_euroc.py`.
    pub thresh_px: f64,
    /// Temporal neighbourhood radius (`--backend_radius`): 2 in all scripts.
    pub radius: usize,
    /// Non-maximum suppression radius (`--backend_nms`): 3 in `demo.py` and `test_tum.py`, 2
    /// in `test_euroc.py`.
    pub nms: usize,
    /// Update steps of the first global pass at termination (`droid.py`: `backend(7)`). Not
    /// read: densa's passes run [`SystemTuning::backend_iters`] rounds.
    pub steps_first: usize,
    /// Update steps of the second pass (`droid.py`: `backend(12)`). Not read (one pass).
    pub steps_second: usize,
    /// Edge budget per keyframe (`droid_backend.py`: `max_factors = 16 · t`).
    pub max_factors_per_keyframe: usize,
    /// Add DROID's proximity edges (non-neighbour pairs by frame distance) to the global pass.
    /// Off by default: with the weight-free operator they were measured to help little or hurt
    /// (TUM fr1/rpy rgbd 41.6 → 39.4 mm, mono 31.7 → 33.7 mm, KITTI stereo 1.15 → 1.83 m);
    /// the learned operator is where DROID uses them.
    pub proximity: bool,
    /// Keyframes between the periodic global passes during a run (each over the keyframes
    /// still in the buffer, like the final one). Unset (the default): half of `video.buffer`,
    /// so that every keyframe takes part in a global pass before it leaves the buffer and is
    /// frozen, and the passes cost at most about twice the final pass's work per keyframe. `0`
    /// runs the backend at the end only, as DROID-SLAM's `demo.py` does.
    pub every: Option<usize>,
}

impl Default for BackendConfig {
    fn default() -> Self {
        Self {
            thresh_px: 22.0,
            radius: 2,
            nms: 3,
            steps_first: 7,
            steps_second: 12,
            max_factors_per_keyframe: 16,
            proximity: false,
            every: None,
        }
    }
}

impl BackendConfig {
    /// Keyframes between periodic global passes for a keyframe buffer of `buffer`
    /// ([`Self::every`]); 0 means none.
    pub fn period(&self, buffer: usize) -> usize {
        self.every.unwrap_or((buffer / 2).max(1))
    }
}

/// The frame graph and its frame distance.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GraphConfig {
    /// Weight of the translation-only flow in the frame distance, `[0, 1]` (`--beta`): 0.3 in
    /// `demo.py` and `test_euroc.py`, 0.6 in `test_tum.py`.
    pub beta: f64,
    /// Pairs farther than this are never proximity candidates (`factor_graph.py`:
    /// `d[d > 100] = inf`), 1/8-grid pixels.
    pub max_distance_px: f64,
    /// Upsample the disparity to full resolution (`--upsample` flag of `demo.py`, off by
    /// default).
    pub upsample: bool,
}

impl Default for GraphConfig {
    fn default() -> Self {
        Self {
            beta: 0.3,
            max_distance_px: 100.0,
            upsample: false,
        }
    }
}

/// Which correlation implementation a stage uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CorrImpl {
    /// Precomputed all-pairs volume with an average-pooled pyramid.
    Volume,
    /// On-the-fly ("alt") correlation, memory-light.
    Alt,
}

/// Correlation lookup (DROID-SLAM §3.1, "correlation pyramid").
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CorrConfig {
    /// Pyramid levels (DROID default: `CorrBlock(num_levels=4)`).
    pub levels: usize,
    /// Lookup radius, cells (DROID default: `CorrBlock(radius=3)`).
    pub radius: usize,
    /// Frontend implementation (`droid_frontend.py` uses the volume).
    pub frontend: CorrImpl,
    /// Backend implementation (`droid_backend.py`: `corr_impl="alt"`).
    pub backend: CorrImpl,
}

impl Default for CorrConfig {
    fn default() -> Self {
        Self {
            levels: 4,
            radius: 3,
            frontend: CorrImpl::Volume,
            backend: CorrImpl::Alt,
        }
    }
}

/// Dense bundle adjustment settings (DROID-SLAM §3.2, DBA layer).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BaSettings {
    /// Gauss-Newton iterations per update (`factor_graph.py`: `update(itrs=2)`).
    pub iterations: usize,
    /// Levenberg-Marquardt damping of the pose block (`factor_graph.py`: `lm=1e-4`).
    pub lm: f64,
    /// Damping added to the pose block diagonal (`factor_graph.py`: `ep=0.1`).
    pub ep: f64,
    /// Scale of the network's depth damping `η` (`factor_graph.py`: `0.2 · damping`).
    pub eta_scale: f64,
    /// Floor added to `η` (`factor_graph.py`: `EP = 1e-7`).
    pub eta_floor: f64,
    /// Weight α of the sensor-depth (RGB-D) prior `α (d − d_sensor)²` on `disp`. DROID-SLAM
    /// uses `alpha = 0.05` (`droid_kernels.cu`) with its learned weights; with the weight-free
    /// operator densa measured [`DENSA_RGBD_ALPHA`] to be far better (sim 320x240, 100
    /// frames: ATE 32.7 mm at 0.05, 7.0 mm at 1, 3.0 mm at 10, 2.0 mm at 100; TUM fr1/rpy
    /// 120 frames, stride 1, with every BA-estimated cell tracked: 45.6 mm at 1, 25.9 mm at 3,
    /// 23.8 mm at 10).
    pub alpha_depth: f64,
    /// Points closer than this are invalid (`droid_kernels.cu`: `MIN_DEPTH 0.25`), in the
    /// map's units.
    pub min_depth: f64,
    /// Inverse depths are clamped below at this value (DROID default 0.001).
    pub min_disp: f64,
}

impl Default for BaSettings {
    fn default() -> Self {
        Self {
            iterations: 2,
            lm: 1e-4,
            ep: 0.1,
            eta_scale: 0.2,
            eta_floor: 1e-7,
            alpha_depth: DENSA_RGBD_ALPHA,
            min_depth: 0.25,
            min_disp: 0.001,
        }
    }
}

/// The keyframe buffer ([`crate::video::KeyframeBuffer`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VideoConfig {
    /// Capacity in keyframes (`--buffer`, [`DROID_BUFFER`]).
    pub buffer: usize,
}

impl Default for VideoConfig {
    fn default() -> Self {
        Self {
            buffer: DROID_BUFFER,
        }
    }
}

/// Everything the SLAM system is configured by. `Default` is DROID-SLAM's `demo.py`.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlamConfig {
    /// Frame selection and preprocessing.
    pub input: InputConfig,
    /// The weight-free descriptor.
    pub features: FeatureConfig,
    /// The motion filter.
    pub filter: MotionFilterConfig,
    /// The frontend.
    pub frontend: FrontendConfig,
    /// The backend.
    pub backend: BackendConfig,
    /// The frame graph.
    pub graph: GraphConfig,
    /// Correlation lookup.
    pub corr: CorrConfig,
    /// Bundle adjustment.
    pub ba: BaSettings,
    /// The keyframe buffer.
    pub video: VideoConfig,
    /// densa's engine settings that DROID-SLAM has no counterpart for (the weight-free
    /// operator, tracking rounds, loss detection).
    pub system: SystemTuning,
    /// Depth priors (`--mode prior`): scale recovery method, reference period, crop, EWMA.
    pub prior: crate::prior::PriorConfig,
    /// The update operator: `classical` (weight-free, default) or `learned` (DROID-SLAM's
    /// networks from ONNX, with `weights`, `provider`, `threads`).
    pub update: crate::update::UpdateSettings,
}

/// `test_tum.py` resizes 640 x 480 to 352 x 256 …
const TUM_RESIZE_PX: (u32, u32) = (320 + 32, 240 + 16);
/// … and crops 16 columns and 8 rows off each side, giving 320 x 240.
const TUM_CROP: InputCrop = InputCrop {
    x0: 16,
    y0: 8,
    width: 320,
    height: 240,
};
/// `test_tum.py` keeps every second frame of the 30 Hz stream (DROID default).
const TUM_STRIDE: usize = 2;
/// Rolling-shutter readout of the TUM Kinect colour camera, seconds, chosen on fr1/rpy (120
/// frames, rgbd): 0 gives 22.0 mm and 2.11°, 28 / 30 / 32 ms give 14.8 / 14.6 / 13.9 mm and
/// 0.91-0.94°. Longer readouts let the tracking error feed back into the rectification (in
/// an earlier variant that re-rectified keyframes only: 20.5 mm at 35 ms, 23.5 mm at 40 ms,
/// and divergence at 40 ms with a one-frame velocity).
pub const TUM_READOUT_S: f64 = 0.03;
/// `test_euroc.py`'s image size `[320, 512]` (height, width).
const EUROC_RESIZE_PX: (u32, u32) = (512, 320);

impl SlamConfig {
    /// TUM RGB-D: `test_tum.py` values (input 320 x 240 via resize 352 x 256 and a centred
    /// crop; every second frame).
    pub fn tum() -> Self {
        Self {
            input: InputConfig {
                resize: InputResize::Exact {
                    width: TUM_RESIZE_PX.0,
                    height: TUM_RESIZE_PX.1,
                },
                crop: Some(TUM_CROP),
                stride: TUM_STRIDE,
                // Unlike `test_tum.py`: the fr1/fr2 cameras are distorted (fr1 k1 = 0.26), and
                // undistorting measured better on fr1/rpy (120 frames, rgbd: 23.7 → 21.8 mm,
                // rotation 2.17° → 2.03°; 60 frames: 1.58° → 1.23°). fr3 images are already
                // undistorted (zero coefficients: a no-op).
                undistort: true,
                readout_s: TUM_READOUT_S,
                ..InputConfig::default()
            },
            filter: MotionFilterConfig { thresh_px: 1.75 },
            frontend: FrontendConfig {
                warmup: 12,
                thresh_px: 12.0,
                window: 25,
                radius: 2,
                nms: 1,
                ..FrontendConfig::default()
            },
            backend: BackendConfig {
                thresh_px: 15.0,
                radius: 2,
                nms: 3,
                ..BackendConfig::default()
            },
            graph: GraphConfig {
                beta: 0.6,
                ..GraphConfig::default()
            },
            ..Self::default()
        }
    }

    /// EuRoC MAV: `test_euroc.py` values (512 x 320 input; every frame).
    pub fn euroc() -> Self {
        Self {
            input: InputConfig {
                resize: InputResize::Exact {
                    width: EUROC_RESIZE_PX.0,
                    height: EUROC_RESIZE_PX.1,
                },
                ..InputConfig::default()
            },
            filter: MotionFilterConfig { thresh_px: 2.4 },
            frontend: FrontendConfig {
                warmup: 15,
                thresh_px: 17.5,
                window: 20,
                radius: 2,
                nms: 1,
                ..FrontendConfig::default()
            },
            backend: BackendConfig {
                thresh_px: 24.0,
                radius: 2,
                nms: 2,
                ..BackendConfig::default()
            },
            graph: GraphConfig {
                beta: 0.3,
                ..GraphConfig::default()
            },
            ..Self::default()
        }
    }

    /// KITTI odometry: densa's preset (DROID-SLAM has no KITTI script). `demo.py` thresholds;
    /// the 1241 x 376 images go through `demo.py`'s area rule ([`DROID_DEMO_AREA_PX`], about
    /// 805 x 243, trimmed to 800 x 240); every frame (10 Hz with fast forward motion); the
    /// default keyframe buffer of [`DROID_BUFFER`]. (Until the eleventh session it was 2048,
    /// because most KITTI frames become keyframes; but a KITTI keyframe holds 6.2 MB (the
    /// snippet: 287 MB for 46), so 2048 of them would hold 12.7 GB, and a global pass over
    /// them assembles a 1.2 GB reduced matrix.)
    pub fn kitti() -> Self {
        Self::default()
    }

    /// The default configuration overlaid with TOML text (see the module docs).
    pub fn from_toml_str(text: &str, preset: Preset) -> Result<Self, ConfigError> {
        overlay(preset.config(), text, STRING_SOURCE)
    }

    /// A preset overlaid with a TOML file (see the module docs).
    pub fn from_toml_file(path: &Path, preset: Preset) -> Result<Self, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            file: file.clone(),
            source,
        })?;
        overlay(preset.config(), &text, &file)
    }

    /// This configuration as TOML.
    pub fn to_toml_string(&self) -> Result<String, ConfigError> {
        toml::to_string(self).map_err(|e| ConfigError::Parse {
            file: STRING_SOURCE.to_string(),
            message: e.to_string(),
        })
    }

    /// Checks every field; the error names the dotted field and the expected range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.features.validate().map_err(|e| match e {
            FeatureError::InvalidConfig {
                field,
                expected,
                got,
            } => invalid(&format!("features.{field}"), expected, got),
            other => invalid("features", "a valid feature config", other.to_string()),
        })?;
        let i = &self.input;
        if let InputResize::Exact { width, height } = i.resize
            && (width == 0 || height == 0)
        {
            return Err(invalid(
                "input.resize",
                "a positive width and height",
                format!("{width}x{height}"),
            ));
        }
        if let InputResize::Area { pixels } = i.resize
            && pixels == 0
        {
            return Err(invalid("input.resize", "a positive area", "0".into()));
        }
        if let Some(c) = i.crop
            && (c.width == 0 || c.height == 0)
        {
            return Err(invalid(
                "input.crop",
                "a non-empty rectangle",
                format!("{}x{}", c.width, c.height),
            ));
        }
        let s = self.features.stride;
        if i.crop_to_multiple_of == 0 || !i.crop_to_multiple_of.is_multiple_of(s) {
            return Err(invalid(
                "input.crop_to_multiple_of",
                "a positive multiple of features.stride",
                i.crop_to_multiple_of.to_string(),
            ));
        }
        check_min("input.stride", i.stride, 1)?;
        if let Some(m) = i.max_frames {
            check_min("input.max_frames", m, 1)?;
        }
        if !crate::io::RowTiming::is_valid_readout_s(i.readout_s) {
            return Err(invalid(
                "input.readout_s",
                "a readout time in [0, 1) seconds",
                i.readout_s.to_string(),
            ));
        }
        check_positive("filter.thresh_px", self.filter.thresh_px)?;
        let f = &self.frontend;
        check_min("frontend.warmup", f.warmup, MIN_WARMUP)?;
        check_non_negative("frontend.keyframe_thresh_px", f.keyframe_thresh_px)?;
        check_positive("frontend.thresh_px", f.thresh_px)?;
        check_min("frontend.window", f.window, f.radius + 1)?;
        check_min("frontend.max_age", f.max_age as usize, 1)?;
        check_min("frontend.max_factors", f.max_factors, 1)?;
        check_min("frontend.iters1", f.iters1, 1)?;
        let b = &self.backend;
        check_positive("backend.thresh_px", b.thresh_px)?;
        check_min("backend.steps_first", b.steps_first, 1)?;
        check_min(
            "backend.max_factors_per_keyframe",
            b.max_factors_per_keyframe,
            1,
        )?;
        let g = &self.graph;
        if !(g.beta.is_finite() && (0.0..=1.0).contains(&g.beta)) {
            return Err(invalid(
                "graph.beta",
                "a value in [0, 1]",
                g.beta.to_string(),
            ));
        }
        check_positive("graph.max_distance_px", g.max_distance_px)?;
        let c = &self.corr;
        if !(1..=MAX_CORR_LEVELS).contains(&c.levels) {
            return Err(invalid("corr.levels", "1..=6", c.levels.to_string()));
        }
        if !(1..=MAX_CORR_RADIUS).contains(&c.radius) {
            return Err(invalid("corr.radius", "1..=8", c.radius.to_string()));
        }
        let a = &self.ba;
        check_min("ba.iterations", a.iterations, 1)?;
        check_non_negative("ba.lm", a.lm)?;
        check_non_negative("ba.ep", a.ep)?;
        check_non_negative("ba.eta_scale", a.eta_scale)?;
        check_non_negative("ba.eta_floor", a.eta_floor)?;
        check_non_negative("ba.alpha_depth", a.alpha_depth)?;
        check_positive("ba.min_depth", a.min_depth)?;
        check_positive("ba.min_disp", a.min_disp)?;
        if let Err((field, expected, got)) = self.prior.check() {
            return Err(invalid(&format!("prior.{field}"), expected, got));
        }
        let v = &self.video;
        if !(f.warmup..=MAX_BUFFER).contains(&v.buffer) {
            return Err(invalid(
                "video.buffer",
                "frontend.warmup..=65536 keyframes",
                v.buffer.to_string(),
            ));
        }
        Ok(())
    }
}

fn invalid(field: &str, expected: &str, got: String) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_string(),
        expected: expected.to_string(),
        got,
    }
}

fn check_min(field: &str, v: usize, min: usize) -> Result<(), ConfigError> {
    if v < min {
        return Err(invalid(field, &format!("at least {min}"), v.to_string()));
    }
    Ok(())
}

fn check_positive(field: &str, v: f64) -> Result<(), ConfigError> {
    if !(v.is_finite() && v > 0.0) {
        return Err(invalid(field, "a finite value > 0", v.to_string()));
    }
    Ok(())
}

fn check_non_negative(field: &str, v: f64) -> Result<(), ConfigError> {
    if !(v.is_finite() && v >= 0.0) {
        return Err(invalid(field, "a finite value >= 0", v.to_string()));
    }
    Ok(())
}

/// A reference config whose optional fields are all present, so every valid key appears in
/// its TOML form.
fn key_reference() -> Result<toml::Table, ConfigError> {
    let mut r = SlamConfig::default();
    r.input.crop = Some(TUM_CROP);
    r.input.max_frames = Some(1);
    r.system.frontend_iters = Some(DEFAULT_FRONTEND_ITERS);
    r.system.reuse_tol_cells = Some(DEFAULT_REUSE_TOL_CELLS);
    r.backend.every = Some(1);
    r.update.weights = Some(std::path::PathBuf::from("weights"));
    r.update.threads = Some(1);
    to_table(&r)
}

fn to_table(c: &SlamConfig) -> Result<toml::Table, ConfigError> {
    toml::Table::try_from(c).map_err(|e| ConfigError::Parse {
        file: STRING_SOURCE.to_string(),
        message: e.to_string(),
    })
}

/// Dotted path of the first key of `overlay` that `reference` lacks. Enum values (such as
/// `input.resize`) are checked by serde instead, since their keys depend on the variant.
fn find_unknown_key(
    overlay: &toml::Table,
    reference: &toml::Table,
    prefix: &str,
) -> Option<String> {
    for (k, v) in overlay {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (reference.get(k), v) {
            (None, _) => return Some(path),
            (Some(toml::Value::Table(r)), toml::Value::Table(o)) if !is_enum_key(&path) => {
                if let Some(p) = find_unknown_key(o, r, &path) {
                    return Some(p);
                }
            }
            _ => {}
        }
    }
    None
}

/// Keys holding an enum value (tables whose keys are variant names).
fn is_enum_key(path: &str) -> bool {
    path == "input.resize"
}

/// Merges `overlay` into `base`: tables key by key, other values replaced (enum values are
/// replaced whole).
fn merge(base: &mut toml::Table, overlay: toml::Table, prefix: &str) {
    for (k, v) in overlay {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) if !is_enum_key(&path) => {
                merge(b, o, &path)
            }
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn overlay(base: SlamConfig, text: &str, file: &str) -> Result<SlamConfig, ConfigError> {
    let parse_err = |message: String| ConfigError::Parse {
        file: file.to_string(),
        message,
    };
    let table: toml::Table = toml::from_str(text).map_err(|e| parse_err(e.to_string()))?;
    // Types (with line and column) and unknown keys are checked on the text itself (every
    // section denies unknown fields). Only when it is rejected is the text compared with the
    // reference table, to name an unknown key by its dotted path: an optional key that
    // `key_reference` forgets to set then cannot be refused as unknown.
    if let Err(e) = toml::from_str::<SlamConfig>(text) {
        if let Some(key) = find_unknown_key(&table, &key_reference()?, "") {
            return Err(ConfigError::UnknownKey {
                file: file.to_string(),
                key,
            });
        }
        return Err(parse_err(e.to_string()));
    }
    let mut merged = to_table(&base)?;
    merge(&mut merged, table, "");
    let config: SlamConfig = merged
        .try_into()
        .map_err(|e: toml::de::Error| parse_err(e.to_string()))?;
    config.validate()?;
    Ok(config)
}
