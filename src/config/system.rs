//! densa's engine settings that DROID-SLAM has no counterpart for ([`SystemTuning`], the
//! `[system]` section), the sensor mode they depend on ([`SlamMode`]) and their defaults.

use crate::update::ClassicalConfig;

/// Which sensors a run uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SlamMode {
    /// One camera; the trajectory is up to scale.
    Mono,
    /// A rectified stereo pair with a known baseline.
    Stereo,
    /// Colour plus registered metric depth (the BA's depth term).
    Rgbd,
    /// Monocular plus a depth-prior network ([`crate::prior`]).
    Prior,
}

impl std::str::FromStr for SlamMode {
    type Err = super::ConfigError;
    fn from_str(s: &str) -> Result<Self, super::ConfigError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "mono" | "monocular" => Ok(Self::Mono),
            "stereo" => Ok(Self::Stereo),
            "rgbd" | "rgb-d" => Ok(Self::Rgbd),
            "prior" => Ok(Self::Prior),
            _ => Err(super::ConfigError::Invalid {
                field: "mode".into(),
                expected: "mono, stereo, rgbd or prior".into(),
                got: s.to_string(),
            }),
        }
    }
}

impl SlamMode {
    /// The lowercase name.
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Mono => "mono",
            Self::Stereo => "stereo",
            Self::Rgbd => "rgbd",
            Self::Prior => "prior",
        }
    }
}

/// Engine settings that DROID-SLAM does not have (they replace its learned operator's
/// internals); documented defaults.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SystemTuning {
    /// Update rounds when tracking a frame (default [`DEFAULT_TRACK_ITERS`]).
    pub track_iters: usize,
    /// Most update rounds when tracking the first frame after the first keyframe, which
    /// starts from the identity because no motion is known yet (default
    /// [`DEFAULT_COLD_TRACK_ITERS`]). Past `track_iters` the rounds stop once one moves the
    /// keyframe's reprojection by at most [`COLD_TRACK_SETTLED_CELLS`] on average. The
    /// constant-velocity prediction brings every later frame to within a round or two of its
    /// pose; from rest the flow of a fast camera is many grid cells, and a few rounds can
    /// stop in a wrong pose that the next frames' prediction and the windows then carry.
    pub cold_track_iters: usize,
    /// Gauss–Newton steps per tracking round (default [`DEFAULT_TRACK_BA_ITERS`]).
    pub track_ba_iters: usize,
    /// Update rounds of the frontend per new keyframe. Unset (the default), the mode's:
    /// [`DEFAULT_FRONTEND_ITERS_RGBD`] in rgbd mode, [`DEFAULT_FRONTEND_ITERS`] in the others;
    /// a value set here applies to every mode.
    pub frontend_iters: Option<usize>,
    /// Most keyframes the frontend optimises per new keyframe; the smaller of this and
    /// `frontend.window` is used (default [`DEFAULT_FRONTEND_WINDOW`]).
    pub frontend_window: usize,
    /// Update rounds of the final global BA (default [`DEFAULT_BACKEND_ITERS`]).
    pub backend_iters: usize,
    /// Fraction of confident pixels below which tracking is lost (default
    /// [`DEFAULT_MIN_TRACKED_FRACTION`]).
    pub min_tracked_fraction: f64,
    /// Weight above which a pixel counts as confident (default [`DEFAULT_CONFIDENT_WEIGHT`]).
    pub confident_weight: f32,
    /// Lost frames in a row that end the run (default [`DEFAULT_MAX_LOST_FRAMES`]).
    pub max_lost_frames: usize,
    /// Huber threshold of every BA, grid pixels (default [`DEFAULT_HUBER_PX`]).
    pub huber_px: f64,
    /// Re-track every non-keyframe against its reference keyframe once the map around it is
    /// refined (DROID-SLAM's trajectory filler re-tracks every frame against the final map),
    /// instead of keeping the pose tracked against the keyframe as it was then (default true).
    /// The frames after keyframe `k − 1` are re-tracked when keyframe `k`'s frontend has run
    /// (the newest at the end, after the backend); their data is kept until then, at most
    /// [`Self::refill_max_pending`] frames (older ones keep their tracked pose).
    pub refill: bool,
    /// Most frames waiting for [`Self::refill`] (default [`DEFAULT_REFILL_MAX_PENDING`]):
    /// about 0.9 MB each at 320 x 240 with D = 128.
    pub refill_max_pending: usize,
    /// RGB-D: move each depth map from its own capture time to its image's
    /// ([`Frame::depth_tstamp_secs`]) with the constant-velocity motion ([`warp_depth`]).
    /// Default false: on TUM fr1/rpy (depth 7.3 ms after the image on average) it changed
    /// the ATE by less than the run-to-run spread of small numerical changes (120 frames:
    /// 23.7 mm without, 22.1 mm with; 60 frames: 21.4 and 22.3 mm).
    pub depth_time_sync: bool,
    /// Rectify rolling-shutter frames ([`Frame::rolling_shutter`], from `input.readout_s`) to
    /// a global shutter before anything else ([`rolling_shutter`]). Default true; false
    /// treats them as global-shutter frames.
    pub rolling_shutter: bool,
    /// Frames the rolling-shutter angular velocity is measured over (default
    /// [`DEFAULT_ROLLING_SHUTTER_SPAN`]).
    pub rolling_shutter_span: usize,
    /// Rectify a tracked frame's image again with the angular velocity up to its own tracked
    /// pose (half a frame of lag instead of the prediction's two) before it enters the map as
    /// a keyframe or waits for the [`Self::refill`]. Default true (TUM fr1/rpy 120 frames,
    /// rgbd, measured while developing it: 19.6 mm and 1.09° with the prediction alone, 15.3
    /// mm and 0.97° re-rectifying keyframes only, 14.6 mm and 0.92° re-rectifying every
    /// tracked frame; it costs one more feature extraction per frame).
    pub rolling_shutter_rekey: bool,
    /// Frontend, backend and tracking rounds reuse the update operator's output at a pixel
    /// whose reprojection moved by at most this many grid cells (both axes) since it was last
    /// evaluated ([`target_cache`]; weight-free operator only). 0 evaluates every pixel in
    /// every round. Unset (the default), the mode's: [`DEFAULT_REUSE_TOL_CELLS_RGBD`] in rgbd
    /// mode, [`DEFAULT_REUSE_TOL_CELLS`] in the others; a value set here applies to every
    /// mode. (TUM fr1/rpy, 120 frames, when it was introduced: rgbd 14.5 mm at 5.4 fps
    /// evaluating every pixel, 14.6 mm reusing in BA rounds, 14.8 mm at 13.4 fps reusing in
    /// tracking rounds too, with the other speed-ups of the same change; mono 29.7 → 26.6 mm.)
    pub reuse_tol_cells: Option<f64>,
    /// Bound on the correlation buffer of a BA round, bytes: with a pixelwise operator (the
    /// weight-free one) the round looks up and evaluates its edges in chunks that fit (at
    /// least one edge each), which gives the same outputs as one chunk. Default
    /// [`DEFAULT_CORR_CHUNK_BYTES`] (the backend's hundreds of edges in one buffer had taken
    /// TUM fr1/rpy's peak RSS to 380 MiB, now 262-331 MiB, and KITTI's to 1040 MiB, now
    /// 620-665 MiB; every page of the buffer that a call touches for the first time is a page
    /// fault, which costs several µs on a virtual machine, so a smaller chunk that the
    /// frontend and the backend share is faster than a window in one chunk).
    pub corr_chunk_bytes: usize,
    /// The weight-free operator's settings.
    pub operator: ClassicalConfig,
}

/// Default Huber threshold, grid pixels: the weight-free targets have a median error near
/// 0.03 grid px and a heavy tail at depth edges.
pub const DEFAULT_HUBER_PX: f64 = 0.1;

/// Default tracking rounds.
pub const DEFAULT_TRACK_ITERS: usize = 4;
/// Most tracking rounds of the first frame, with no motion known yet
/// ([`SystemTuning::cold_track_iters`]); past [`SystemTuning::track_iters`] they stop once a
/// round moves the reprojection by at most [`COLD_TRACK_SETTLED_CELLS`]. TUM fr1/rpy and
/// EuRoC settle within the usual 4 rounds (the last moves the reprojection by 2e-5 and 1e-6
/// cells). KITTI's camera starts at 1 m per frame: after 4 rounds the pose was 0.5 m to the
/// side and the second keyframe 1.8 m off, which the later windows kept (51 frames: Sim3 ATE
/// 0.349 m, RPE 0.264 m); the rounds walk it back and settle after 34 rounds, 0.05 m from
/// the truth (0.143 m, 0.092 m; capping at 12 rounds gave the same figures).
pub const DEFAULT_COLD_TRACK_ITERS: usize = 40;
/// Default GN steps per tracking round.
pub const DEFAULT_TRACK_BA_ITERS: usize = 2;
/// Default frontend rounds per keyframe.
pub const DEFAULT_FRONTEND_ITERS: usize = 4;
/// Default frontend rounds per keyframe in rgbd mode, where the sensor's depth term anchors
/// the window so that it settles in fewer rounds. TUM fr1/rpy, 120 frames, at rolling-shutter
/// readouts of 29 / 30 / 31 ms: 2 rounds gave 13.6 / 14.1 / 15.7 mm and 0.81-0.88° at about
/// 20 fps, 4 rounds 14.2 / 14.8 / 14.9 mm and 0.92-0.95° at 18 fps (mono needs its 4: 2 gave
/// 30.2 mm and 1.48° there).
pub const DEFAULT_FRONTEND_ITERS_RGBD: usize = 2;
/// Default frontend window cap (keyframes): the weight-free operator's cost per edge is
/// CPU-bound, and DROID's 25 makes the frontend dominate the run time.
pub const DEFAULT_FRONTEND_WINDOW: usize = 8;
/// Default backend rounds.
pub const DEFAULT_BACKEND_ITERS: usize = 6;
/// Default confident fraction for tracking.
pub const DEFAULT_MIN_TRACKED_FRACTION: f64 = 0.05;
/// Default confident weight.
pub const DEFAULT_CONFIDENT_WEIGHT: f32 = 0.1;
/// Default cap on the frames waiting for the refill.
pub const DEFAULT_REFILL_MAX_PENDING: usize = 32;
/// Default span of the rolling-shutter angular velocity, frames.
pub const DEFAULT_ROLLING_SHUTTER_SPAN: usize = 2;
/// A tracked rolling-shutter frame is rectified again only when the new angular velocity
/// moves some pixel by at least this much, input pixels (1/32 of a grid cell at stride 8);
/// in rgbd mode [`REKEY_MIN_SHIFT_PX_RGBD`].
pub const REKEY_MIN_SHIFT_PX: f64 = 0.25;
/// [`REKEY_MIN_SHIFT_PX`] in rgbd mode: 0.1 grid cells at stride 8, the distance over which
/// rgbd reuses operator outputs ([`DEFAULT_REUSE_TOL_CELLS_RGBD`]). On TUM fr1/rpy (120
/// frames) the largest shift is below it for 49 of the 119 frames after the first (median
/// 0.87 px), each a feature extraction saved. Seven rolling-shutter readouts (28-32 ms):
/// 11.6 / 15.9 / 15.2 / 12.8 / 12.6 / 14.0 / 13.7 mm (mean 13.7; 0.25 px: mean 14.6, 0.5 px:
/// 14.4, 1.5 px: 15.2, never re-rectifying: 18.6). Mono keeps 0.25 px (0.4 px gave 29.8 /
/// 32.5 / 30.6 mm at 29 / 30 / 31 ms, 0.8 px 36.4 / 30.4 / 22.1, against 29.7 / 26.7 / 27.8).
pub const REKEY_MIN_SHIFT_PX_RGBD: f64 = 0.8;
/// Default [`SystemTuning::reuse_tol_cells`] outside rgbd mode, grid cells.
pub const DEFAULT_REUSE_TOL_CELLS: f64 = 0.05;
/// Default [`SystemTuning::reuse_tol_cells`] in rgbd mode, grid cells: the sensor's depth term
/// holds the window, so outputs can be reused over twice the motion. TUM fr1/rpy, 120 frames,
/// at seven rolling-shutter readouts (28, 29, 29.5, 30, 30.5, 31, 32 ms): 0.05 gave 15.9 /
/// 13.8 / 20.3 / 14.1 / 15.5 / 15.6 / 17.0 mm (mean 16.0), 0.075 mean 15.6, 0.1 gave 14.2 /
/// 15.2 / 14.5 / 13.7 / 16.2 / 15.4 / 13.0 mm (mean 14.6, rotation 0.81-0.90°), 0.125 16.2 to
/// 18.2 mm over three of them; eight interleaved runs at 30 ms: wall 0.896, CPU 0.881 of
/// 0.05's (median ratios). Mono keeps 0.05: 0.1 gave 29.5 / 29.1 / 33.9 mm at 29 / 30 / 31 ms
/// against 29.7 / 26.7 / 27.8.
pub const DEFAULT_REUSE_TOL_CELLS_RGBD: f64 = 0.1;
/// The smallest shift that re-rectifies a tracked frame in `mode`, input pixels
/// ([`REKEY_MIN_SHIFT_PX`], [`REKEY_MIN_SHIFT_PX_RGBD`]).
pub fn rekey_min_shift_px(mode: SlamMode) -> f64 {
    match mode {
        SlamMode::Rgbd => REKEY_MIN_SHIFT_PX_RGBD,
        _ => REKEY_MIN_SHIFT_PX,
    }
}

/// [`SystemTuning::reuse_tol_cells`], or the mode's default when unset.
pub fn reuse_tol_cells(tuning: &SystemTuning, mode: SlamMode) -> f64 {
    tuning.reuse_tol_cells.unwrap_or(match mode {
        SlamMode::Rgbd => DEFAULT_REUSE_TOL_CELLS_RGBD,
        _ => DEFAULT_REUSE_TOL_CELLS,
    })
}

/// Default [`SystemTuning::corr_chunk_bytes`]: 17 edges at 320 x 240 (a TUM frontend window
/// of about 30 edges in two chunks), 6 at KITTI's 800 x 240.
pub const DEFAULT_CORR_CHUNK_BYTES: usize = 16 << 20;
/// Default lost frames in a row before the run stops.
pub const DEFAULT_MAX_LOST_FRAMES: usize = 10;

/// The first frame's tracking ([`SystemTuning::cold_track_iters`]) stops once a round moves
/// the keyframe's reprojection by at most this much on average, grid cells.
pub const COLD_TRACK_SETTLED_CELLS: f64 = 0.01;

impl Default for SystemTuning {
    fn default() -> Self {
        Self {
            track_iters: DEFAULT_TRACK_ITERS,
            cold_track_iters: DEFAULT_COLD_TRACK_ITERS,
            track_ba_iters: DEFAULT_TRACK_BA_ITERS,
            frontend_iters: None,
            frontend_window: DEFAULT_FRONTEND_WINDOW,
            backend_iters: DEFAULT_BACKEND_ITERS,
            min_tracked_fraction: DEFAULT_MIN_TRACKED_FRACTION,
            confident_weight: DEFAULT_CONFIDENT_WEIGHT,
            max_lost_frames: DEFAULT_MAX_LOST_FRAMES,
            huber_px: DEFAULT_HUBER_PX,
            depth_time_sync: false,
            rolling_shutter: true,
            rolling_shutter_span: DEFAULT_ROLLING_SHUTTER_SPAN,
            rolling_shutter_rekey: true,
            reuse_tol_cells: None,
            corr_chunk_bytes: DEFAULT_CORR_CHUNK_BYTES,
            refill: true,
            refill_max_pending: DEFAULT_REFILL_MAX_PENDING,
            operator: ClassicalConfig::default(),
        }
    }
}
