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
//! densa's own values (the weight-free operator has no DROID counterpart) name the benchmark
//! that chose them; its figures, the command that reproduces them and the commit they were
//! measured at are in `docs/defaults.md`.
//!
//! # Units
//! Flow and distance thresholds (`*_thresh_px`) are mean optical-flow magnitudes in pixels of
//! the 1/8 feature grid, as DROID measures them (DROID-SLAM §3.3, frame graph: "distance =
//! average optical flow magnitude"). "Grid cells" and "grid pixels" are the same unit.
//!
//! # TOML overlays
//! [`SlamConfig::from_toml_str`] / [`SlamConfig::from_toml_file`] start from a [`Preset`] and
//! replace only the keys the TOML gives (tables merge key by key). Unknown keys are an error
//! that names the dotted key and the file (a key that is no longer a setting says so, and
//! where its value went); values are then checked with [`SlamConfig::validate`]. Example:
//!
//! ```toml
//! [frontend]
//! thresh_px = 14.0
//! [input]
//! stride = 2
//! ```
//!
//! [`SlamConfig::to_commented_toml`] (`densa config`) writes a whole configuration with each
//! field's doc comment above it; read back as an overlay it gives the same configuration.

mod commented;
mod overlay;
mod system;

pub use overlay::REMOVED_KEYS;
pub use system::*;

use crate::ba::BaConfig;
use crate::corr::CorrConfig;
use crate::features::{FeatureConfig, FeatureError};
use crate::io::{CropRect, LoadOptions, Resize};
use std::path::Path;

/// `demo.py`'s target image area, pixels: images are resized to about 384 x 512 pixels,
/// keeping the aspect ratio (`h1 = h0 · sqrt(384·512 / (h0·w0))`).
pub const DROID_DEMO_AREA_PX: u32 = 384 * 512;
/// DROID-SLAM trims images to a multiple of the feature stride (8 pixels).
pub const DROID_CROP_MULTIPLE: u32 = 8;
/// Default weight α of the RGB-D sensor-depth term ([`SystemTuning::alpha_depth`]),
/// per (1/m)² of inverse depth; DROID-SLAM's is 0.05 (`droid_kernels.cu`). Chosen on the
/// synthetic rgbd scene (`densa demo --mode rgbd`) and on TUM fr1/rpy (`densa run ... --mode
/// rgbd`); figures in `docs/defaults.md`.
pub const DENSA_RGBD_ALPHA: f64 = 10.0;
/// Keyframe buffer capacity, keyframes (`--buffer 512` in `demo.py`, `test_tum.py`,
/// `test_euroc.py`).
pub const DROID_BUFFER: usize = 512;
/// Smallest accepted warm-up, keyframes: the keyframe test compares keyframes `t1 − 3` and
/// `t1 − 2`.
pub const MIN_WARMUP: usize = 3;
/// Largest accepted keyframe buffer, keyframes.
pub const MAX_BUFFER: usize = 1 << 16;
/// Largest accepted number of correlation pyramid levels.
pub const MAX_CORR_LEVELS: usize = 6;
/// Largest accepted correlation lookup radius, grid cells (the correlation backends'
/// [`crate::corr::MAX_RADIUS`]).
pub const MAX_CORR_RADIUS: usize = crate::corr::MAX_RADIUS;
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
    /// A key that is no longer a setting ([`REMOVED_KEYS`]).
    #[error("config key `{key}` in {file} is not a setting any more: {note}")]
    RemovedKey {
        /// The file (or [`STRING_SOURCE`]).
        file: String,
        /// The dotted key, e.g. `frontend.iters1`.
        key: String,
        /// Why, and which key holds its value now, if any.
        note: String,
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
    /// A value of a config file is out of range: [`ConfigError::Invalid`] with the file.
    #[error("config file {file}: {error}")]
    InvalidInFile {
        /// The file.
        file: String,
        /// The [`ConfigError::Invalid`] it gave.
        error: Box<ConfigError>,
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
    /// Every preset.
    pub const ALL: [Self; 4] = [Self::Droid, Self::Tum, Self::Euroc, Self::Kitti];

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

    /// The preset of a dataset layout (`densa run`'s default): TUM, EuRoC and KITTI their
    /// own, an image folder [`Self::Droid`].
    pub fn for_format(format: crate::io::DatasetFormat) -> Self {
        match format {
            crate::io::DatasetFormat::Tum => Self::Tum,
            crate::io::DatasetFormat::Euroc => Self::Euroc,
            crate::io::DatasetFormat::Kitti => Self::Kitti,
            crate::io::DatasetFormat::Folder => Self::Droid,
        }
    }

    /// The lowercase name.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Droid => "droid",
            Self::Tum => "tum",
            Self::Euroc => "euroc",
            Self::Kitti => "kitti",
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
#[derive(
    Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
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
    /// To about `pixels` pixels, keeping the aspect ratio (`demo.py`'s rule:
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
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(deny_unknown_fields)]
pub struct InputCrop {
    /// First column kept, pixels.
    pub x0: u32,
    /// First row kept, pixels.
    pub y0: u32,
    /// Width kept, pixels.
    pub width: u32,
    /// Height kept, pixels.
    pub height: u32,
}

/// Frame selection and preprocessing (maps onto [`crate::io::LoadOptions`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct InputConfig {
    /// Resize rule (`none`, `exact = { width, height }` or `area = { pixels }`). Default
    /// `area` with [`DROID_DEMO_AREA_PX`] pixels: `demo.py`'s rule. TUM preset: exact 352 x
    /// 256 (`test_tum.py`); EuRoC preset: exact 512 x 320 (`test_euroc.py`).
    pub resize: InputResize,
    /// Crop after the resize, pixels of the resized image. Default none; TUM preset: 320 x
    /// 240 at (16, 8) (`test_tum.py`). A TOML overlay can set it but not unset it.
    pub crop: Option<InputCrop>,
    /// Trim the right and bottom edges to a multiple of this many pixels; a multiple of
    /// `features.stride`. Default [`DROID_CROP_MULTIPLE`] (8, `demo.py`).
    pub crop_to_multiple_of: u32,
    /// First source frame, index. Default 0.
    pub start: usize,
    /// Take every `stride`-th source frame. Default 1 (`demo.py`'s `--stride`); TUM preset 2
    /// (`test_tum.py`).
    pub stride: usize,
    /// At most this many frames. Default unset: all.
    pub max_frames: Option<usize>,
    /// Undistort the images with the dataset's distortion model before anything else.
    /// Default false (DROID's scripts do not undistort); TUM preset true, chosen on TUM
    /// fr1/rpy (`densa run ... --format tum --mode rgbd --stride 1`; figures in
    /// `docs/defaults.md`). EuRoC images are always rectified.
    pub undistort: bool,
    /// Rolling-shutter readout time of the camera (first to last row), seconds, in `[0, 1)`;
    /// 0 is a global shutter, and a readout rectifies each frame to a global-shutter image at
    /// its timestamp ([`crate::slam::rolling_shutter`]). Default 0; TUM preset
    /// [`TUM_READOUT_S`].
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
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct MotionFilterConfig {
    /// Mean flow threshold, grid pixels. Default 2.4: `--filter_thresh` of `demo.py` and
    /// `test_euroc.py`; TUM preset 1.75 (`test_tum.py`).
    pub thresh_px: f64,
}

impl Default for MotionFilterConfig {
    fn default() -> Self {
        Self { thresh_px: 2.4 }
    }
}

/// The frontend: local bundle adjustment over the newest keyframes, [`SystemTuning::frontend_iters`]
/// update rounds per new keyframe.
///
/// Two edge sets ([`FrontendEdges`]): the default fixed window (`window`, `radius`, capped by
/// [`SystemTuning::frontend_window`]), or DROID's factor graph kept from call to call
/// (`edges = "graph"`: `window`, `radius`, `thresh_px`, `nms`, `max_age`, `max_factors`,
/// `new_edge_lookback`, `inactive_margin`). DROID's redundant-keyframe test
/// (`keyframe_thresh_px`) and warm-up pass (`warmup`, `init_iters`, `init_radius`) run with
/// either. The graph, the test and the warm-up are off by default: each was measured to cost
/// accuracy with the weight-free operator on TUM fr1/rpy (`tools/tum_ensemble.sh`; figures
/// in `docs/defaults.md`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct FrontendConfig {
    /// Which edges the frontend's rounds run over: `window` or `graph` ([`FrontendEdges`]).
    /// Default `window`, chosen on TUM fr1/rpy (`tools/tum_ensemble.sh`; figures in
    /// `docs/defaults.md`); `graph` is DROID-SLAM's (`droid_frontend.py`).
    pub edges: FrontendEdges,
    /// Keyframes collected before the warm-up pass and the first frontend, keyframes, at
    /// least [`MIN_WARMUP`]. Default 8 (`--warmup` of `demo.py`); TUM preset 12
    /// (`test_tum.py`), EuRoC preset 15 (`test_euroc.py`).
    pub warmup: usize,
    /// Redundant-keyframe test: after the frontend, the second-newest keyframe is removed when
    /// its frame distance to the one before it is below this, grid pixels; 0 disables the
    /// test. Default 0, chosen on TUM fr1/rpy (`tools/tum_ensemble.sh`; figures in
    /// `docs/defaults.md`). DROID's `--keyframe_thresh` (4.0 in `demo.py`, 2.25 in
    /// `test_tum.py`, 3.5 in `test_euroc.py`) is for its own motion filter.
    pub keyframe_thresh_px: f64,
    /// Proximity edges are added below this frame distance, grid pixels (graph edges only).
    /// Default 16.0 (`--frontend_thresh` of `demo.py`); TUM preset 12.0 (`test_tum.py`),
    /// EuRoC preset 17.5 (`test_euroc.py`).
    pub thresh_px: f64,
    /// Sliding window length, keyframes (the window edges also take at most
    /// [`SystemTuning::frontend_window`]). Default 25 (`--frontend_window` of `demo.py` and
    /// `test_tum.py`); EuRoC preset 20 (`test_euroc.py`).
    pub window: usize,
    /// Temporal neighbourhood radius of the edges, keyframes. Default 2
    /// (`--frontend_radius` of every DROID script).
    pub radius: usize,
    /// Non-maximum suppression radius of proximity edges, keyframes. Default 1
    /// (`--frontend_nms` of every DROID script).
    pub nms: usize,
    /// Graph edges older than this many update rounds retire to the inactive store. Default
    /// 25 (`droid_frontend.py`: `max_age = 25`).
    pub max_age: u32,
    /// Largest number of active graph edges. Default 48 (`droid_frontend.py`:
    /// `FactorGraph(max_factors=48)`).
    pub max_factors: usize,
    /// Update rounds in each of the warm-up pass's two phases, run once `warmup` keyframes
    /// exist; 0 skips the pass. Default 0, chosen on TUM fr1/rpy (`tools/tum_ensemble.sh`;
    /// figures in `docs/defaults.md`); DROID-SLAM runs 8 (`droid_frontend.py`).
    pub init_iters: usize,
    /// Neighbourhood radius of the warm-up pass's edges, keyframes. Default 3
    /// (`droid_frontend.py`: `add_neighborhood_factors(t0, t1, r=3)`).
    pub init_radius: usize,
    /// Proximity edges start this many keyframes before the newest (graph edges only).
    /// Default 5 (`droid_frontend.py`: `add_proximity_factors(t1 − 5, …)`).
    pub new_edge_lookback: usize,
    /// Inactive graph edges take part in the window's BA when both ends are at least
    /// `t0 − inactive_margin`, keyframes. Default 3 (`factor_graph.py`, `use_inactive`).
    pub inactive_margin: usize,
}

/// The frontend's edges.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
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
            init_iters: 0,
            init_radius: 3,
            new_edge_lookback: 5,
            inactive_margin: 3,
        }
    }
}

/// The backend: global bundle adjustment over the keyframes in the buffer,
/// [`SystemTuning::backend_iters`] update rounds per pass.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct BackendConfig {
    /// Proximity edges are added below this frame distance, grid pixels. Default 22.0
    /// (`--backend_thresh` of `demo.py`); TUM preset 15.0 (`test_tum.py`), EuRoC preset 24.0
    /// (`test_euroc.py`).
    pub thresh_px: f64,
    /// Temporal neighbourhood radius, keyframes. Default 2 (`--backend_radius` of every DROID
    /// script).
    pub radius: usize,
    /// Non-maximum suppression radius, keyframes. Default 3 (`--backend_nms` of `demo.py` and
    /// `test_tum.py`); EuRoC preset 2 (`test_euroc.py`).
    pub nms: usize,
    /// Edge budget of the global pass per keyframe, edges, the neighbourhood included.
    /// Default 8; DROID's is 16 (`droid_backend.py`: `max_factors = 16 · t`). Chosen on the
    /// dev suite (`docs/defaults.md`): fr1/xyz rgbd's final pass took 13.9 s with 16 (1572
    /// proximity edges, 8.4 mm, 0.62°) and 4.7 s with 8 (326 edges, 8.9 mm, 0.56°); the
    /// other jobs do not reach either budget.
    pub max_factors_per_keyframe: usize,
    /// Add proximity edges (non-neighbour pairs by frame distance, DROID's
    /// `add_proximity_factors`) to the global pass. Default unset: on in rgbd, stereo and
    /// prior mode, off in mono ([`BackendConfig::proximity_for`]). Chosen on the dev suite
    /// (`densa batch suites/dev.toml`, `docs/defaults.md`): with `revisit_factor`, fr1/xyz
    /// rgbd 23.6 -> 8.4 mm and rotation 1.22 -> 0.62°, no other job worse; in mono fr1/xyz
    /// 79.8 -> 20.3 mm, but the rotation error of three other mono jobs grew by 19-146 %.
    pub proximity: Option<bool>,
    /// Proximity edges join keyframes at least this many keyframes apart (and more than
    /// `radius + 1`, DROID's rule, which 0 keeps): nearer pairs of a forward motion are
    /// left to the frontend's window. Default 0.
    pub min_gap: usize,
    /// Keep only the proximity edges of revisits: pairs `(i, j)` whose camera went farther
    /// from `j` in between, by this factor of its motion from `j` to `i` (camera-centre
    /// distance over `j`'s median depth, plus the rotation angle: [`crate::graph`]); unset
    /// keeps DROID's every candidate. Default [`DEFAULT_REVISIT_FACTOR`]: on the dev suite
    /// it keeps fr1/xyz's revisits and adds no edge on KITTI's forward motion, where DROID's
    /// rule made KITTI 00 stereo 0.557 -> 0.708 m (`docs/defaults.md`).
    pub revisit_factor: Option<f64>,
    /// Keyframes between the periodic global passes during a run (each over the keyframes
    /// still in the buffer, like the final one); 0 runs the backend at the end only, as
    /// `demo.py` does. Default unset: half of `video.buffer` ([`BackendConfig::period`]), so
    /// that every keyframe takes part in a global pass before it leaves the buffer.
    pub every: Option<usize>,
    /// Add retrieval edges to the global pass: pairs whose images are alike by their
    /// bag-of-words vectors (ORB descriptors of each keyframe through the built-in vocabulary,
    /// [`crate::place`]), found whatever the current poses are (DPV-SLAM's image-retrieval loop
    /// closure, the `backend.rs` module docs). Default unset: off in every mode
    /// ([`BackendConfig::retrieval_for`]). Chosen on the dev suite (`docs/defaults.md`): in
    /// mono the mean ATE halves (54.9 -> 27.1 mm; fr1/xyz 58.9 -> 14.1 mm) but fr1/rpy's
    /// rotation error grows by 19 %; in rgbd, prior and stereo the mean ATE gets no better.
    pub retrieval: Option<bool>,
    /// Least bag-of-words score of a retrieval edge (the absolute floor under the relative
    /// threshold `retrieval_neighbour_factor`), in `[0, 1]`. Default
    /// [`DEFAULT_RETRIEVAL_MIN_SCORE`].
    pub retrieval_min_score: f64,
    /// A retrieval candidate of keyframe `i` must score at least this factor of the lowest
    /// score of `i`'s temporal neighbours `i ± 1, i ± 2` (ORB-SLAM's normalisation by the
    /// covisible keyframes, T-RO 2015 §VII-A, with factor 1). Default
    /// [`DEFAULT_RETRIEVAL_NEIGHBOUR_FACTOR`]: with 1 and two edges per keyframe fr1/rpy rgbd
    /// got 12.5 -> 16.1 mm, with 1.2 and one 12.8 mm (`docs/defaults.md`).
    pub retrieval_neighbour_factor: f64,
    /// Retrieval pairs kept per keyframe at most, the best-scoring first. Default
    /// [`DEFAULT_RETRIEVAL_PER_KEYFRAME`] (with `retrieval_neighbour_factor`,
    /// `docs/defaults.md`).
    pub retrieval_per_keyframe: usize,
    /// ORB features per keyframe for its bag-of-words vector, at input resolution. Default
    /// [`DEFAULT_RETRIEVAL_FEATURES`].
    pub retrieval_features: usize,
    /// Largest angle between the current orientations of a retrieval pair's keyframes,
    /// degrees: views turned further apart than this share too little of the scene to be
    /// the same place, whatever their images' words say (a drift of orientation stays well
    /// under it). 180 keeps every pair. Default [`DEFAULT_RETRIEVAL_MAX_ANGLE_DEG`].
    pub retrieval_max_angle_deg: f64,
}

/// Default [`BackendConfig::retrieval_max_angle_deg`]: the angle of a true loop in
/// `densa vocab eval`.
pub const DEFAULT_RETRIEVAL_MAX_ANGLE_DEG: f64 = 30.0;

/// Default [`BackendConfig::retrieval_min_score`].
pub const DEFAULT_RETRIEVAL_MIN_SCORE: f64 = 0.05;
/// Default [`BackendConfig::retrieval_neighbour_factor`].
pub const DEFAULT_RETRIEVAL_NEIGHBOUR_FACTOR: f64 = 1.2;
/// Default [`BackendConfig::retrieval_per_keyframe`].
pub const DEFAULT_RETRIEVAL_PER_KEYFRAME: usize = 1;
/// Default [`BackendConfig::retrieval_features`].
pub const DEFAULT_RETRIEVAL_FEATURES: usize = 500;

impl Default for BackendConfig {
    fn default() -> Self {
        Self {
            thresh_px: 22.0,
            radius: 2,
            nms: 3,
            max_factors_per_keyframe: 8,
            proximity: None,
            min_gap: 0,
            revisit_factor: Some(DEFAULT_REVISIT_FACTOR),
            every: None,
            retrieval: None,
            retrieval_min_score: DEFAULT_RETRIEVAL_MIN_SCORE,
            retrieval_neighbour_factor: DEFAULT_RETRIEVAL_NEIGHBOUR_FACTOR,
            retrieval_per_keyframe: DEFAULT_RETRIEVAL_PER_KEYFRAME,
            retrieval_features: DEFAULT_RETRIEVAL_FEATURES,
            retrieval_max_angle_deg: DEFAULT_RETRIEVAL_MAX_ANGLE_DEG,
        }
    }
}

/// Default [`BackendConfig::revisit_factor`].
pub const DEFAULT_REVISIT_FACTOR: f64 = 1.5;

impl BackendConfig {
    /// Whether the global pass adds proximity edges in `mode` ([`Self::proximity`]).
    pub fn proximity_for(&self, mode: SlamMode) -> bool {
        self.proximity.unwrap_or(mode != SlamMode::Mono)
    }

    /// Whether the global pass adds retrieval edges in `mode` ([`Self::retrieval`]).
    pub fn retrieval_for(&self, _mode: SlamMode) -> bool {
        self.retrieval.unwrap_or(false)
    }

    /// Keyframes between periodic global passes for a keyframe buffer of `buffer`
    /// ([`Self::every`]); 0 means none.
    pub fn period(&self, buffer: usize) -> usize {
        self.every.unwrap_or((buffer / 2).max(1))
    }
}

/// The frame graph and its frame distance.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GraphConfig {
    /// Weight of the translation-only flow in the frame distance, in `[0, 1]`. Default 0.3
    /// (`--beta` of `demo.py` and `test_euroc.py`); TUM preset 0.6 (`test_tum.py`).
    pub beta: f64,
    /// Pairs farther than this are never proximity candidates, grid pixels. Default 100.0
    /// (`factor_graph.py`: `d[d > 100] = inf`).
    pub max_distance_px: f64,
}

impl Default for GraphConfig {
    fn default() -> Self {
        Self {
            beta: 0.3,
            max_distance_px: 100.0,
        }
    }
}

/// The keyframe buffer (`video.rs` of [`crate::slam`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct VideoConfig {
    /// Capacity, keyframes, from `frontend.warmup` to [`MAX_BUFFER`]. Default [`DROID_BUFFER`]
    /// (512, `--buffer` of every DROID script).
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
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SlamConfig {
    /// Frame selection and preprocessing.
    pub input: InputConfig,
    /// The weight-free descriptor ([`crate::features`]).
    pub features: FeatureConfig,
    /// The motion filter: which frames become keyframe candidates.
    pub filter: MotionFilterConfig,
    /// The frontend: local bundle adjustment over the newest keyframes.
    pub frontend: FrontendConfig,
    /// The backend: global bundle adjustment.
    pub backend: BackendConfig,
    /// The frame graph's frame distance.
    pub graph: GraphConfig,
    /// Correlation pyramid and lookup ([`crate::corr`]).
    pub corr: CorrConfig,
    /// Every bundle adjustment's solver ([`crate::ba`]); the tracking's runs
    /// `system.track_ba_iters` Gauss–Newton steps instead of `ba.iterations`.
    pub ba: BaConfig,
    /// The keyframe buffer.
    pub video: VideoConfig,
    /// densa's engine settings that DROID-SLAM has no counterpart for (the weight-free
    /// operator, update rounds, loss detection, rolling shutter).
    pub system: SystemTuning,
    /// Depth priors (`--mode prior`): scale recovery method, reference period, crop, EWMA.
    pub prior: crate::prior::PriorConfig,
    /// The update operator: `classical` (weight-free, default) or `learned` (DROID-SLAM's
    /// networks from ONNX, with `weights`, `provider`, `threads`).
    pub update: crate::update::UpdateSettings,
    /// The sparse pipeline (`--pipeline sparse`): ORB features, tracking, local mapping.
    pub sparse: crate::sparse::SparseConfig,
    /// The filter pipeline (`--pipeline ekf`): motion model, landmarks, gating, loops.
    pub ekf: crate::ekf::EkfConfig,
}

impl Default for SlamConfig {
    fn default() -> Self {
        Self {
            input: InputConfig::default(),
            features: FeatureConfig::default(),
            filter: MotionFilterConfig::default(),
            frontend: FrontendConfig::default(),
            backend: BackendConfig::default(),
            graph: GraphConfig::default(),
            corr: CorrConfig::default(),
            ba: BaConfig {
                huber_px: Some(DEFAULT_HUBER_PX),
                ..BaConfig::default()
            },
            video: VideoConfig::default(),
            system: SystemTuning::default(),
            prior: crate::prior::PriorConfig::default(),
            update: crate::update::UpdateSettings::default(),
            sparse: crate::sparse::SparseConfig::default(),
            ekf: crate::ekf::EkfConfig::default(),
        }
    }
}

/// `test_tum.py` resizes 640 x 480 to 352 x 256 pixels …
const TUM_RESIZE_PX: (u32, u32) = (320 + 32, 240 + 16);
/// … and crops 16 columns and 8 rows off each side, giving 320 x 240 pixels.
const TUM_CROP: InputCrop = InputCrop {
    x0: 16,
    y0: 8,
    width: 320,
    height: 240,
};
/// `test_tum.py` keeps every second frame of the 30 Hz stream (DROID default).
const TUM_STRIDE: usize = 2;
/// Rolling-shutter readout of the TUM Kinect colour camera, seconds: 0.03, chosen on TUM
/// fr1/rpy (`READOUTS=... tools/tum_ensemble.sh`) and kept on the dev suite (none: fr1/rpy
/// rgbd 12.5 → 30.0 mm, prior 12.5 → 23.0 mm); figures in `docs/defaults.md`.
pub const TUM_READOUT_S: f64 = 0.03;
/// `test_euroc.py`'s image size `[320, 512]` (height, width), pixels.
const EUROC_RESIZE_PX: (u32, u32) = (512, 320);

impl SlamConfig {
    /// TUM RGB-D: `test_tum.py` values (input 320 x 240 via resize 352 x 256 and a centred
    /// crop; every second frame), plus undistortion and the Kinect's rolling-shutter readout,
    /// which DROID-SLAM does not have ([`InputConfig::undistort`], [`TUM_READOUT_S`]).
    pub fn tum() -> Self {
        Self {
            input: InputConfig {
                resize: InputResize::Exact {
                    width: TUM_RESIZE_PX.0,
                    height: TUM_RESIZE_PX.1,
                },
                crop: Some(TUM_CROP),
                stride: TUM_STRIDE,
                // The fr1/fr2 cameras are distorted (fr1 k1 = 0.26); fr3 images are already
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
            sparse: crate::sparse::SparseConfig::for_preset(Preset::Euroc),
            ..Self::default()
        }
    }

    /// KITTI odometry: densa's preset (DROID-SLAM has no KITTI script), the `demo.py` values:
    /// the 1241 x 376 images go through `demo.py`'s area rule ([`DROID_DEMO_AREA_PX`], about
    /// 805 x 243, trimmed to 800 x 240); every frame; the keyframe buffer of [`DROID_BUFFER`]
    /// (the memory a KITTI keyframe holds is in `docs/defaults.md`).
    pub fn kitti() -> Self {
        Self {
            sparse: crate::sparse::SparseConfig::for_preset(Preset::Kitti),
            ..Self::default()
        }
    }

    /// This configuration as the sparse pipeline reads its input: at the source resolution
    /// (no resize or crop; ORB-SLAM2 runs on the full images), every other input setting kept
    /// (the trim to `input.crop_to_multiple_of` included). A configuration file is overlaid
    /// after this.
    pub fn for_sparse_pipeline(mut self) -> Self {
        self.input.resize = InputResize::None;
        self.input.crop = None;
        self
    }

    /// A preset overlaid with TOML text (see the module docs).
    pub fn from_toml_str(text: &str, preset: Preset) -> Result<Self, ConfigError> {
        Self::overlay_toml_str(preset.config(), text)
    }

    /// A preset overlaid with a TOML file (see the module docs).
    pub fn from_toml_file(path: &Path, preset: Preset) -> Result<Self, ConfigError> {
        Self::overlay_toml_file(preset.config(), path)
    }

    /// `base` overlaid with TOML text.
    pub fn overlay_toml_str(base: Self, text: &str) -> Result<Self, ConfigError> {
        overlay::overlay(base, text, STRING_SOURCE)
    }

    /// `base` overlaid with a TOML file.
    pub fn overlay_toml_file(base: Self, path: &Path) -> Result<Self, ConfigError> {
        let file = path.display().to_string();
        let text =
            crate::fsutil::read_regular_to_string(path).map_err(|source| ConfigError::Read {
                file: file.clone(),
                source,
            })?;
        overlay::overlay(base, &text, &file).map_err(|e| match e {
            ConfigError::Invalid { .. } => ConfigError::InvalidInFile {
                file,
                error: Box::new(e),
            },
            other => other,
        })
    }

    /// This configuration as TOML.
    pub fn to_toml_string(&self) -> Result<String, ConfigError> {
        toml::to_string(self).map_err(|e| ConfigError::Parse {
            file: STRING_SOURCE.to_string(),
            message: e.to_string(),
        })
    }

    /// This configuration as TOML with each section's and each field's doc comment above it
    /// as `#` comments; unset optional fields appear as commented-out lines. Read back with
    /// [`Self::from_toml_str`] it gives this configuration.
    pub fn to_commented_toml(&self) -> Result<String, ConfigError> {
        commented::to_commented_toml(self)
    }

    /// This configuration with the settings that are unset by default and depend on the
    /// sensor mode set to `mode`'s values ([`SystemTuning::frontend_iters`],
    /// [`SystemTuning::backend_iters`],
    /// [`SystemTuning::reuse_tol_cells`]); the engine runs it as it runs `self` in `mode`.
    pub fn resolved_for(&self, mode: SlamMode) -> Self {
        let mut c = self.clone();
        c.system.frontend_iters = Some(frontend_iters(&self.system, mode));
        c.system.backend_iters = Some(backend_iters(&self.system, mode));
        c.system.reuse_tol_cells = Some(reuse_tol_cells(&self.system, mode));
        c.backend.proximity = Some(self.backend.proximity_for(mode));
        c.backend.retrieval = Some(self.backend.retrieval_for(mode));
        c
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
        use crate::io::preprocess::{MAX_RESIZED_PIXELS, MAX_RESIZED_SIDE};
        if let InputResize::Exact { width, height } = i.resize
            && (width == 0
                || height == 0
                || !crate::io::preprocess::resized_size_is_bounded(width, height))
        {
            return Err(invalid(
                "input.resize",
                &format!(
                    "a positive width and height, at most {MAX_RESIZED_SIDE} each and \
                     {MAX_RESIZED_PIXELS} pixels in all"
                ),
                format!("{width}x{height}"),
            ));
        }
        if let InputResize::Area { pixels } = i.resize
            && (pixels == 0 || u64::from(pixels) > MAX_RESIZED_PIXELS)
        {
            return Err(invalid(
                "input.resize",
                &format!("a positive area of at most {MAX_RESIZED_PIXELS} pixels"),
                pixels.to_string(),
            ));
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
        let b = &self.backend;
        check_positive("backend.thresh_px", b.thresh_px)?;
        if let Some(rho) = b.revisit_factor {
            check_positive("backend.revisit_factor", rho)?;
        }
        check_min(
            "backend.max_factors_per_keyframe",
            b.max_factors_per_keyframe,
            1,
        )?;
        if !(0.0..=1.0).contains(&b.retrieval_min_score) {
            return Err(invalid(
                "backend.retrieval_min_score",
                "a score in [0, 1]",
                b.retrieval_min_score.to_string(),
            ));
        }
        check_non_negative(
            "backend.retrieval_neighbour_factor",
            b.retrieval_neighbour_factor,
        )?;
        check_min(
            "backend.retrieval_per_keyframe",
            b.retrieval_per_keyframe,
            1,
        )?;
        check_min("backend.retrieval_features", b.retrieval_features, 1)?;
        if !(0.0..=180.0).contains(&b.retrieval_max_angle_deg) {
            return Err(invalid(
                "backend.retrieval_max_angle_deg",
                "an angle in [0, 180] degrees",
                b.retrieval_max_angle_deg.to_string(),
            ));
        }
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
            return Err(invalid(
                "corr.levels",
                &format!("1..={MAX_CORR_LEVELS}"),
                c.levels.to_string(),
            ));
        }
        if !(1..=MAX_CORR_RADIUS).contains(&c.radius) {
            return Err(invalid(
                "corr.radius",
                &format!("1..={MAX_CORR_RADIUS}"),
                c.radius.to_string(),
            ));
        }
        let a = &self.ba;
        check_min("ba.iterations", a.iterations, 1)?;
        check_positive("ba.min_disp", a.min_disp)?;
        a.validate().map_err(|e| match e {
            crate::ba::BaError::InvalidValue {
                field,
                expected,
                value,
                ..
            } => invalid(&format!("ba.{field}"), expected, value),
            other => invalid("ba", "a valid BA config", other.to_string()),
        })?;
        let t = &self.system;
        check_non_negative("system.alpha_depth", t.alpha_depth)?;
        check_unit("system.min_tracked_fraction", t.min_tracked_fraction)?;
        if !(t.max_track_jump.is_finite() && t.max_track_jump > 0.0) {
            return Err(invalid(
                "system.max_track_jump",
                "a positive finite number",
                t.max_track_jump.to_string(),
            ));
        }
        check_non_negative("system.confident_weight", f64::from(t.confident_weight))?;
        if let Some(tol) = t.reuse_tol_cells {
            check_non_negative("system.reuse_tol_cells", tol)?;
        }
        let o = &t.operator;
        for (field, lo, hi) in [
            ("peak_cos", o.peak_cos_lo, o.peak_cos_hi),
            ("ncc", o.ncc_lo, o.ncc_hi),
        ] {
            let (lo, hi) = (f64::from(lo), f64::from(hi));
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(invalid(
                    &format!("system.operator.{field}_lo, {field}_hi"),
                    "finite values with lo < hi",
                    format!("{lo}, {hi}"),
                ));
            }
        }
        check_non_negative(
            "system.operator.max_refine_cells",
            f64::from(o.max_refine_cells),
        )?;
        check_unit("system.operator.border_weight", f64::from(o.border_weight))?;
        check_unit(
            "system.operator.corr_weight_floor",
            f64::from(o.corr_weight_floor),
        )?;
        check_non_negative("system.operator.eta", f64::from(o.eta))?;
        if let Err((field, expected, got)) = self.prior.check() {
            return Err(invalid(&format!("prior.{field}"), expected, got));
        }
        if let Err((field, expected, got)) = self.sparse.check() {
            return Err(invalid(&format!("sparse.{field}"), expected, got));
        }
        if let Err((field, expected, got)) = self.ekf.check() {
            return Err(invalid(&format!("ekf.{field}"), expected, got));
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

fn check_unit(field: &str, v: f64) -> Result<(), ConfigError> {
    if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
        return Err(invalid(field, "a value in [0, 1]", v.to_string()));
    }
    Ok(())
}

fn check_non_negative(field: &str, v: f64) -> Result<(), ConfigError> {
    if !(v.is_finite() && v >= 0.0) {
        return Err(invalid(field, "a finite value >= 0", v.to_string()));
    }
    Ok(())
}
