//! The SLAM system (DROID-SLAM §3): tracking, keyframes, a windowed frontend, a global
//! backend and a pose for every input frame, on the correlation ([`crate::corr`]) and dense BA
//! ([`crate::ba`]) modules, driven by an [`crate::update::UpdateOperator`]. [`Slam`] is a thin
//! facade (`new`, `track`, `finish`) over DROID's stages, one file each:
//!
//! | stage | file | what it does |
//! |---|---|---|
//! | frame preparation | `prep.rs` | luma, features (weight-free or fnet/cnet), right image, sensor depth per grid cell; the next frame prepared ahead |
//! | rolling shutter | [`rolling_shutter`] | rectification to a global shutter with the predicted angular velocity, and again once tracked |
//! | tracker | `tracker.rs` | motion-only tracking of every frame against the newest keyframe, loss detection |
//! | motion filter | `motion_filter.rs` | a frame becomes a keyframe when its mean flow exceeds `filter.thresh_px` |
//! | depth initialisation | `depth_init.rs` | a new keyframe's inverse depths: sensor, prior, carried over, stereo ([`stereo_init`]) |
//! | keyframe buffer | `video.rs` | the keyframes, freezing beyond `video.buffer`, DROID's frame distance |
//! | frontend | `frontend.rs` | windowed BA (or DROID's factor graph) after each keyframe; redundant-keyframe test, warm-up |
//! | backend | `backend.rs` | global passes over the buffer, periodic and at the end, with optional proximity and retrieval edges |
//! | places | `places.rs` | each keyframe's bag-of-words vector, the place database indexed like the buffer, retrieval pairs |
//! | update rounds | `rounds.rs` | lookup → operator → BA per round, on the backends chosen from `--backend` (`lookup.rs`, [`crate::ba`]); reuse of operator outputs ([`target_cache`]) |
//! | trajectory filler | `traj_filler.rs` | every frame's pose relative to its keyframe, re-tracked once the map around it is refined |
//! | point cloud | `points.rs` | multi-view consistent keyframe points |
//!
//! What every stage reads and none changes is the `setup.rs`.
//!
//! ## Data flow per input frame
//! 1. **Prepare**: rectify for the rolling shutter (TUM's Kinect, `input.readout_s`), then
//!    luma, features and grid depths (`prep.rs`).
//! 2. **Track** against the newest keyframe `r` from a constant-velocity prediction
//!    (`tracker.rs`).
//! 3. **Motion filter** (`motion_filter.rs`): a keyframe, or a frame waiting for the refill.
//!    A tracked rolling-shutter frame is rectified again with the angular velocity up to its
//!    own pose first.
//! 4. For a keyframe: **depth initialisation** (`depth_init.rs`), the **frontend**
//!    (`frontend.rs`), a **global pass** when one is due (`backend.rs`) and the **refill** of the
//!    frames tracked since the previous keyframe (`traj_filler.rs`).
//! 5. [`Slam::finish`]: the last global pass and refill, every frame's pose, the keyframes and
//!    the point cloud.
//!
//! [`Slam::track_ahead`] (what `densa run` calls) hands over the next frame too: once the
//! current frame is tracked, the next one is rectified with its predicted angular velocity
//! and prepared as a rayon task beside the current frame's rekey, frontend and refill. The
//! inputs it reads (the tracked poses, the velocity) are final by then, and its turn checks
//! that the velocity is the one it was rectified with, so the trajectory is the same to the
//! bit as calling [`Slam::track`] frame by frame (`tests/slam_e2e.rs`).
//!
//! ## Backends
//! On the CPU backend every BA is [`crate::ba::solve`] (f64) and every correlation lookup
//! [`crate::corr::CpuCorr`]'s; with a GPU context ([`Slam::set_gpu`], chosen from `--backend`
//! by the application layer) the same problems go to [`crate::ba::gpu`] (f32 kernels, pose
//! system in f64 on the host) and to [`crate::corr::GpuCorr`]'s on-the-fly lookup. Features,
//! the update operator and the graph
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

mod backend;
mod depth_init;
mod frontend;
mod lookup;
mod motion_filter;
mod places;
mod points;
mod prep;
pub mod rolling_shutter;
mod rounds;
mod setup;
pub mod stereo_init;
pub mod target_cache;
mod tracker;
mod traj_filler;
mod video;

pub use crate::config::SlamMode;
pub use points::POINT_CONSISTENCY;
pub use prep::warp_depth;
pub use rounds::{BACKEND_CPU, BACKEND_WGPU, CORR_SCRATCH_KEEP_BYTES};

use crate::Trajectory;
use crate::config::{SlamConfig, SystemTuning, reuse_tol_cells};
use crate::features::FeatureExtractor;
use crate::geometry::{Intrinsics, Se3};
use crate::gpu::GpuContext;
use crate::io::Frame;
use crate::update::{ClassicalOperator, UpdateOperator};
use backend::Backend;
use frontend::Frontend;
use glam::DVec3;
use image::RgbImage;
use places::PlaceEncoder;
use prep::{Ahead, Encoders, Prep, Preparer};
use rolling_shutter::RollingShutter;
use rounds::Rounds;
use setup::Setup;
use std::sync::Arc;
use std::time::Instant;
use tracker::{Tracked, Tracker};
use traj_filler::{FrameRecord, TrajFiller};
use video::{FrameData, Keyframe, KeyframeBuffer};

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

/// What a finished (or stopped) run returns.
#[derive(Clone, Debug)]
pub struct SlamResult {
    /// `world_from_cam` of every processed input frame.
    pub trajectory: Trajectory,
    /// `world_from_cam` of the keyframes.
    pub keyframes: Trajectory,
    /// Input frame indices of the frames marked lost.
    pub lost_frames: Vec<usize>,
    /// Input frame indices of the frames tracking lost and relocalisation registered against
    /// an earlier keyframe (the tracking stage's module docs).
    pub relocalised_frames: Vec<usize>,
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
    /// Retrieval edges of the last global backend pass (`backend.retrieval`).
    pub backend_retrieval_edges: usize,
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

/// The SLAM engine: feed frames with [`Slam::track`], then call [`Slam::finish`]. It holds the
/// stages (see the module docs); each keeps its own state.
pub struct Slam {
    setup: Setup,
    prep: Preparer,
    shutter: RollingShutter,
    tracker: Tracker,
    video: KeyframeBuffer,
    frontend: Frontend,
    backend: Backend,
    /// Bag-of-words vectors of new keyframes (`backend.retrieval` on for the mode).
    places: Option<PlaceEncoder>,
    rounds: Rounds,
    filler: TrajFiller,
    prior: Option<crate::prior::DepthPrior>,
    stages: StageSecs,
    stopped: Option<String>,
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
        let buffer = config.video.buffer;
        let places = if config.backend.retrieval_for(mode) {
            Some(PlaceEncoder::new(
                crate::place::Vocabulary::builtin(),
                config.backend.retrieval_features,
            )?)
        } else {
            None
        };
        let n_words = places.as_ref().map_or(0, PlaceEncoder::n_words);
        let setup = Setup {
            config,
            tuning,
            mode,
            stride,
            grid_k,
            gw,
            gh,
            rig: if mode == SlamMode::Stereo { rig } else { None },
        };
        let prep = Preparer {
            extractor: Arc::new(extractor),
            encoders,
            ahead: None,
        };
        let rounds = Rounds::new(&setup, operator, corr_config, prep.feature_dim())?;
        Ok(Self {
            setup,
            prep,
            shutter: RollingShutter::default(),
            tracker: Tracker::default(),
            video: KeyframeBuffer::new(buffer, n_words),
            frontend: Frontend::default(),
            backend: Backend::default(),
            places,
            rounds,
            filler: TrajFiller::default(),
            prior: None,
            stages: StageSecs::default(),
            stopped: None,
        })
    }

    /// The update operator and, for the learned one, fnet and cnet (`config.update`).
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

    /// Runs every bundle adjustment ([`crate::ba::gpu`], f32 kernels) and every on-the-fly
    /// correlation lookup ([`crate::corr::GpuCorr`]) on `gpu` from now on; `None` returns to
    /// the CPU backend. The update operator and the features stay on the CPU.
    pub fn set_gpu(&mut self, gpu: Option<Arc<GpuContext>>) {
        self.rounds.set_gpu(gpu);
    }

    /// The GPU context in use, if any.
    pub fn gpu(&self) -> Option<&GpuContext> {
        self.rounds.gpu()
    }

    /// The compute backend in use: [`BACKEND_WGPU`] or [`BACKEND_CPU`].
    pub fn backend_name(&self) -> &'static str {
        self.rounds.backend_name()
    }

    /// Why the run stopped early, if it did.
    pub fn stopped(&self) -> Option<&str> {
        self.stopped.as_deref()
    }

    /// Number of keyframes so far.
    pub fn num_keyframes(&self) -> usize {
        self.video.len()
    }

    /// Bytes the keyframes hold (images, features, depths), plus the frames waiting for the
    /// refill (at most `system.refill_max_pending`), the operator outputs kept for reuse (the
    /// edges among the unfrozen keyframes), the correlation buffer and the BA's linearisation
    /// buffers kept between calls, and the factor graph's targets. Only the newest
    /// `video.buffer` keyframes keep images and features, so this grows by a few KiB per
    /// keyframe beyond the buffer (pose, depths and a thumbnail for the point cloud).
    pub fn memory_bytes(&self) -> usize {
        self.rounds.memory_bytes()
            + self.video.memory_bytes()
            + self.filler.memory_bytes()
            + self.frontend.memory_bytes()
    }

    /// What frame preparation reads, as the system is now.
    fn prep_snapshot(&self) -> Prep {
        Prep {
            extractor: Arc::clone(&self.prep.extractor),
            mode: self.setup.mode,
            stride: self.setup.stride,
            gw: self.setup.gw,
            gh: self.setup.gh,
            depth_sync: self
                .tracker
                .velocity_dt_secs
                .filter(|_| self.setup.tuning.depth_time_sync)
                .map(|dt| (self.tracker.velocity, dt)),
        }
    }

    /// [`Prep::rectify_and_prepare`] for `frame` (timed as feature work).
    fn rectify_and_prepare(
        &mut self,
        frame: &Frame,
        omega: Option<DVec3>,
    ) -> Result<(Option<Frame>, FrameData), SlamError> {
        let t = Instant::now();
        let prepared =
            self.prep_snapshot()
                .rectify_and_prepare(frame, omega, self.prep.encoders.as_mut());
        self.stages.features += secs_since(t);
        prepared
    }

    /// `frame`'s image at grid resolution, the colours of a keyframe's points (timed as
    /// feature work).
    fn keyframe_color(&mut self, frame: &Frame) -> RgbImage {
        let t = Instant::now();
        let color =
            image::imageops::thumbnail(&frame.image, self.setup.gw as u32, self.setup.gh as u32);
        self.stages.features += secs_since(t);
        color
    }

    /// `frame`'s bag-of-words vector for retrieval ([`places`]: ORB on its luma at input
    /// resolution), when retrieval is on (timed as feature work).
    fn keyframe_bow(
        &mut self,
        frame: &Frame,
    ) -> Result<Option<crate::place::BowVector>, SlamError> {
        let Some(encoder) = &self.places else {
            return Ok(None);
        };
        let t = Instant::now();
        let bow = encoder.encode(&image::imageops::grayscale(&frame.image))?;
        self.stages.features += secs_since(t);
        Ok(Some(bow))
    }

    /// The prior's metric depth for `frame` as grid inverse depths ([`depth_init::prior_disp`],
    /// timed as prior work).
    fn prior_disp(
        &mut self,
        frame: &Frame,
        ba: Option<(&[f64], &[bool])>,
    ) -> Result<Vec<f64>, SlamError> {
        let t = Instant::now();
        let prior = self.prior.as_mut().ok_or_else(|| {
            SlamError::Input("prior mode without a depth prior (use Slam::with_prior)".into())
        })?;
        let disp = depth_init::prior_disp(&self.setup, prior, frame, ba)?;
        self.stages.prior += secs_since(t);
        Ok(disp)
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
        let first_omega = self.shutter.predicted_omega(&self.setup.tuning);
        let rolling = RollingShutter::timing(&self.setup.tuning, frame);
        if let Some(timing) = rolling {
            self.shutter.rectified_readout_s =
                Some(timing.secs_per_row * f64::from(frame.size().1));
        }
        let (rectified, data) = match self.prep.take_ahead(frame, first_omega) {
            Some(a) => a.prepared?,
            None => self.rectify_and_prepare(frame, rolling.map(|_| first_omega))?,
        };
        let frame = rectified.as_ref().unwrap_or(frame);
        if self.video.is_empty() {
            return self.first_keyframe(frame, data);
        }
        let t = Instant::now();
        let r = self.video.len() - 1;
        // Only the first keyframe's record so far: no motion is known and the prediction is
        // the identity.
        let cold = self.filler.len() <= 1;
        let last_stamp = self.filler.last().map(|rec| rec.tstamp_secs);
        let (tracked, stop) = self.tracker.track(
            &self.setup,
            &mut self.rounds,
            &self.video,
            &data,
            frame.index,
            last_stamp,
            cold,
        )?;
        self.stages.tracking += secs_since(t);
        if stop.is_some() {
            self.stopped = stop;
        }
        let tuning = self.setup.tuning;
        self.shutter
            .record(frame.tstamp_secs, tracked.pose, tuning.rolling_shutter_span);
        // From here on nothing the next frame's preparation reads changes.
        let job = next.filter(|_| self.prep.encoders.is_none()).map(|n| {
            (
                n,
                self.prep_snapshot(),
                self.shutter.predicted_omega(&tuning),
                RollingShutter::timing(&tuning, n),
            )
        });
        let (done, ahead) = rayon::join(
            || self.finish_frame(source_frame, frame, data, first_omega, tracked, r),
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
        self.prep.ahead = ahead;
        done
    }

    /// The first frame: the first keyframe, at the origin.
    fn first_keyframe(&mut self, frame: &Frame, data: FrameData) -> Result<(), SlamError> {
        self.push_keyframe(frame, data, Se3::IDENTITY, None, false)?;
        self.tracker.last_cam_from_world = Some(Se3::IDENTITY);
        self.shutter.record(
            frame.tstamp_secs,
            Se3::IDENTITY,
            self.setup.tuning.rolling_shutter_span,
        );
        if self.setup.rig.is_some() {
            // Stereo: the first keyframe's depth comes from its own stereo edge.
            let t = Instant::now();
            let rounds = self.setup.frontend_iters();
            self.rounds
                .window_ba(&self.setup, &mut self.video, 0, 1, 0, &[], 1, rounds)?;
            self.stages.frontend += secs_since(t);
        }
        Ok(())
    }

    /// Makes `frame` (at `pose`, tracked against keyframe `previous` unless it is the first)
    /// a keyframe: its depths ([`depth_init`]: the prior's in prior mode, with the previous
    /// keyframe's BA depths carried over for the robust fit), colour, place in the buffer and
    /// its own frame record.
    fn push_keyframe(
        &mut self,
        frame: &Frame,
        mut data: FrameData,
        pose: Se3,
        previous: Option<usize>,
        lost: bool,
    ) -> Result<(), SlamError> {
        if self.setup.mode == SlamMode::Prior {
            let carried =
                previous.map(|r| depth_init::carried_disp(&self.setup, &self.video, r, pose));
            let ba = carried.as_ref().map(|(d, k)| (&d[..], &k[..]));
            data.sensor_disp = Some(self.prior_disp(frame, ba)?);
        }
        let previous = previous.map(|r| (r, pose));
        let (mut disp, mut known) =
            depth_init::initial_disp(&self.setup, &self.video, &data, previous);
        let first = previous.is_none();
        depth_init::stereo_start(&self.setup, &data, &mut disp, &mut known, first);
        let color = self.keyframe_color(frame);
        let bow = self.keyframe_bow(frame)?;
        let k = self.video.push(
            Keyframe {
                data,
                cam_from_world: pose,
                disp,
                known,
                estimated: vec![false; self.setup.cells()],
                frozen: false,
                color,
            },
            bow,
        );
        self.filler.push(FrameRecord {
            tstamp_secs: frame.tstamp_secs,
            reference: k,
            cam_from_ref: Se3::IDENTITY,
            lost,
        });
        Ok(())
    }

    /// The rest of [`Self::track_ahead`] once `frame` is tracked against keyframe `r`: the
    /// rolling-shutter rekey, then a new keyframe and the frontend, or the frame's record and
    /// its place in the refill queue.
    fn finish_frame(
        &mut self,
        source_frame: &Frame,
        frame: &Frame,
        mut data: FrameData,
        first_omega: DVec3,
        tracked: Tracked,
        r: usize,
    ) -> Result<(), SlamError> {
        let Tracked {
            pose,
            flow_px,
            lost,
        } = tracked;
        let ref_pose = self.video[r].cam_from_world;
        let is_keyframe =
            motion_filter::is_keyframe(self.setup.config.filter.thresh_px, lost, flow_px);
        let tuning = self.setup.tuning;
        let rekey;
        let again = match source_frame.rolling_shutter {
            Some(timing)
                if (is_keyframe || (self.setup.refills() && !lost))
                    && tuning.rolling_shutter
                    && tuning.rolling_shutter_rekey =>
            {
                self.shutter
                    .rekey_omega(self.setup.mode, first_omega, &timing, source_frame)
            }
            _ => None,
        };
        let frame = match again {
            Some(omega) => {
                // The image is rectified again with the angular velocity measured up to its
                // own tracked pose.
                let (rectified, rekeyed) = self.rectify_and_prepare(source_frame, Some(omega))?;
                rekey = rectified;
                data = rekeyed;
                rekey.as_ref().unwrap_or(source_frame)
            }
            None => frame,
        };
        if !is_keyframe {
            self.filler.push(FrameRecord {
                tstamp_secs: frame.tstamp_secs,
                reference: r,
                cam_from_ref: pose * ref_pose.inverse(),
                lost,
            });
            if self.setup.refills() && !lost {
                self.filler.queue_last(&self.setup, data);
            }
            return Ok(());
        }
        self.push_keyframe(frame, data, pose, Some(r), lost)?;
        let t = Instant::now();
        let (setup, rounds, video) = (&self.setup, &mut self.rounds, &mut self.video);
        self.frontend.run(setup, rounds, video)?;
        if let Some(removal) = self.frontend.remove_redundant_keyframe(setup, video) {
            self.backend.keyframe_removed(removal.removed);
            self.filler.keyframe_removed(setup, removal);
        }
        self.frontend.warm_up(setup, rounds, video)?;
        self.stages.frontend += secs_since(t);
        let k = self.video.len() - 1;
        if self.backend.due(&self.setup, self.video.len()) {
            self.global_pass()?;
        }
        // The newest keyframe moved in the frontend (and the pass): continue from there.
        self.tracker.last_cam_from_world = Some(self.video[k].cam_from_world);
        self.refill()
    }

    /// One global pass ([`backend`], timed as backend work).
    fn global_pass(&mut self) -> Result<(), SlamError> {
        let t = Instant::now();
        let result = self
            .backend
            .global_pass(&self.setup, &mut self.rounds, &mut self.video);
        self.stages.backend += secs_since(t);
        result
    }

    /// Re-tracks the frames waiting for the refill ([`traj_filler`], timed as refill work).
    fn refill(&mut self) -> Result<(), SlamError> {
        if !self.filler.has_pending() {
            return Ok(());
        }
        let t = Instant::now();
        self.filler.refill(
            &self.setup,
            &mut self.tracker,
            &mut self.rounds,
            &self.video,
        )?;
        self.stages.refill += secs_since(t);
        Ok(())
    }

    /// Runs the final global pass and returns every frame's pose, the keyframes and the point
    /// cloud.
    pub fn finish(mut self) -> Result<SlamResult, SlamError> {
        self.global_pass()?;
        self.refill()?;
        let (trajectory, lost_frames) = self.filler.trajectory(&self.video);
        let mut keyframes = Trajectory::new();
        for kf in self.video.iter() {
            keyframes.push(kf.data.tstamp_secs, kf.cam_from_world.inverse());
        }
        let points = points::point_cloud(&self.setup, &self.video);
        let memory_bytes = self.memory_bytes();
        Ok(SlamResult {
            prior: self.prior.as_ref().map(crate::prior::DepthPrior::summary),
            memory_bytes,
            backend_proximity_edges: self.backend.proximity_edges,
            backend_retrieval_edges: self.backend.retrieval_edges,
            backend_passes: self.backend.passes,
            removed_keyframes: self.frontend.removed,
            warm_up_keyframes: self.frontend.warm_up_keyframes,
            frames: self.filler.len(),
            trajectory,
            keyframes,
            lost_frames,
            relocalised_frames: self.tracker.relocalised.clone(),
            points,
            stages: self.stages,
            rolling_shutter_readout_s: self.shutter.rectified_readout_s,
            target_reuse: self.rounds.target_reuse,
            track_reuse: self.tracker.reuse,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{
        DEFAULT_REUSE_TOL_CELLS, DEFAULT_REUSE_TOL_CELLS_RGBD, FrontendEdges, REKEY_MIN_SHIFT_PX,
        rekey_min_shift_px,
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
        let rounds = slam.setup.frontend_iters() as u32;
        let hw = slam.setup.cells();
        let mut retired = 0;
        for i in 0..ds.len() {
            slam.track(&ds.frame(i).unwrap()).unwrap();
            let (g, n) = (slam.frontend.graph(), slam.video.len());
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
            slam.video.len() >= 5,
            "{} keyframes, {} removed",
            slam.video.len(),
            slam.frontend.removed
        );
        assert!(retired > 0, "no edge retired");
        assert!(slam.frontend.removed > 0, "no keyframe removed");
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
