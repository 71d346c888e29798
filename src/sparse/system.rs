//! The sparse SLAM system: ORB-SLAM2's tracking and local mapping (Mur-Artal & Tardós,
//! T-RO 2017; ORB-SLAM, T-RO 2015 §V–VI) over densa's input, with the feature count of the
//! review paper in the seeds (§3.2, eq. 5) and, in prior mode, its synthetic depth (§3.1).
//!
//! # Per frame
//! 1. **Features.** ORB on the grey image, as many as [`AdaptiveFeatureCount`] says; each
//!    keypoint's depth comes from the sensor (rgbd), the depth prior (prior), the stereo
//!    match (stereo, [`super::stereo`]) or nowhere (mono).
//! 2. **Initialisation.** With depth, the first frame with more than
//!    [`SparseConfig::min_init_points`] keypoints (ORB-SLAM2's rule), of which at least
//!    [`SparseConfig::init_min_points`] have a depth, becomes the first keyframe, at the
//!    origin, with a point per keypoint with depth. In mono, two frames with enough matches
//!    and parallax are initialised by [`super::two_view`], refined by a BA over both, and
//!    scaled to a median scene depth of 1.
//! 3. **Tracking** (§V-B, §V-D). The constant-velocity prediction matches the last frame's
//!    points by projection ([`super::search::match_last_frame`]); when that fails, the
//!    reference keyframe's points are matched by descriptor. The pose is refined by
//!    motion-only BA ([`super::ba::optimize_pose`]), then the local map (the keyframes that
//!    see the matched points, and their best covisible ones) is projected and matched
//!    ([`super::search::match_local_points`]) and the pose refined again.
//! 4. **Loss and relocalisation.** A frame with fewer than
//!    [`SparseConfig::min_tracked_inliers`] inliers is lost. A lost frame is matched by
//!    descriptor against keyframes: the place database's candidates first
//!    ([`super::loop_closing::LoopCloser::relocalisation_candidates`], with loop closing on),
//!    then the newest ones; with depth, a RANSAC of rigid fits to
//!    the 3-D–3-D matches gives the pose guess (without, the keyframe's pose does), motion-only
//!    BA refines it, and the local map must then give 50 inliers.
//! 5. **Keyframes** (ORB-SLAM2 §V-A, "keyframe insertion"). A tracked frame becomes a
//!    keyframe when it tracks fewer than [`SparseConfig::keyframe_ratio`] of its reference
//!    keyframe's points (or, with depth, fewer than 100 close points while 70 close keypoints
//!    are unmatched), and more than 15, except in the [`SparseConfig::relocalisation_frames`]
//!    frames after a relocalisation. With depth, the new keyframe makes a point of every close keypoint without
//!    one and of the nearest others up to 100 in all. Local mapping ([`LocalMapper`]) then
//!    runs on it before the next frame, then loop closing ([`super::loop_closing`],
//!    [`SparseConfig::loop_closing`]): when a loop closes, a global BA over every keyframe
//!    follows and the frame takes its keyframe's corrected pose.
//!
//! # Trajectory
//! Each frame's pose is stored relative to its reference keyframe and composed with that
//! keyframe's final pose at the end, so the local BA's corrections reach every frame. A culled
//! keyframe keeps its pose relative to the keyframe it shared most points with. In mono, the
//! frames before and between the two initialisation frames (the last
//! [`MAX_MONO_BETWEEN`]) are registered against the first map once
//! it exists (from the pose interpolated between the two, then the same matching and
//! motion-only BA as tracking). Frames before the initialisation that this does not reach,
//! and lost frames, take the last known pose and are listed as lost.

use super::adaptive::AdaptiveFeatureCount;
use super::ba::{BaCamera, PointObservation, PoseOptConfig};
use super::config::SparseConfig;
use super::frame::{SparseFrame, depth_at_keypoints};
use super::map::{KeyFrameId, PointId, SparseMap};
use super::mapping::{LocalMapper, MappingReport, median_depth};
use super::search::{
    SearchCamera, TrackedFrame, match_keyframe_by_descriptor, match_last_frame, match_local_points,
};
use super::{OrbExtractor, SparseError};
use crate::Trajectory;
use crate::config::SlamMode;
use crate::geometry::camera::Intrinsics;
use crate::geometry::se3::Se3;
use crate::io::Frame;
use crate::io::ply::PointCloud;
use glam::{DVec2, DVec3};
use std::time::Instant;

/// Matches the motion-model search needs before and after widening its window (ORB-SLAM2).
const MIN_MOTION_MATCHES: usize = 20;
/// Inliers a motion-model or reference-keyframe pose needs (ORB-SLAM2).
const MIN_POSE_INLIERS: usize = 10;
/// Inliers the local map must give just after a relocalisation (ORB-SLAM2).
const MIN_RELOCALISED_INLIERS: usize = 50;
/// Keyframes a lost frame is tried against, newest first.
const RELOCALISATION_CANDIDATES: usize = 30;
/// Frames between the two monocular initialisation frames kept for registration once the
/// map starts (the oldest leave first).
const MAX_MONO_BETWEEN: usize = 60;
/// Search radius of that registration's first pass from the interpolated pose, pixels (as
/// the local-map search radius: times the view-angle factor and the octave scale).
const BETWEEN_SEARCH_PX: f32 = 4.0;
/// Keypoints a monocular initialisation frame needs (ORB-SLAM2).
const MIN_MONO_INIT_KEYPOINTS: usize = 100;
/// Matches a monocular initialisation needs (ORB-SLAM2).
const MIN_MONO_INIT_MATCHES: usize = 100;
/// Feature count of the frames before a monocular initialisation, times the current count
/// (ORB-SLAM2).
const MONO_INIT_FEATURE_FACTOR: usize = 2;
/// Search radius of the monocular initialisation's matching, pixels (ORB-SLAM2).
const MONO_INIT_WINDOW_PX: f32 = 100.0;
/// Keyframes, at most, the local map of the tracking draws its points from (ORB-SLAM2's 80).
const MAX_LOCAL_KEYFRAMES: usize = 80;
/// Inlier threshold of the rigid RANSAC of relocalisation, metres per metre of depth.
const RELOCALISATION_RANSAC_TOL: f64 = 0.03;
/// Rigid-fit hypotheses of the relocalisation RANSAC.
const RELOCALISATION_RANSAC_ITERATIONS: usize = 100;

/// Errors of the sparse system.
#[derive(Debug, thiserror::Error)]
pub enum SparseSlamError {
    /// The input does not fit the mode or the configuration.
    #[error("{0}")]
    Input(String),
    /// The feature layer or the BA refused its input.
    #[error(transparent)]
    Sparse(#[from] SparseError),
    /// The depth prior failed.
    #[error(transparent)]
    Prior(#[from] crate::prior::PriorError),
}

/// The tracking state (ORB-SLAM2's `eTrackingState`, without its reset).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackingState {
    /// No map yet.
    NotInitialized,
    /// The last frame was tracked.
    Ok,
    /// The last frame was lost; the next is relocalised.
    Lost,
}

/// Per-frame statistics.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct FrameCounts {
    /// Features asked for.
    pub requested: Vec<usize>,
    /// Features extracted.
    pub features: Vec<usize>,
    /// Map-point matches the pose optimisation kept (0 for lost frames).
    pub matches: Vec<usize>,
}

/// Seconds per stage.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct SparseStageSecs {
    /// Extraction, depth association and stereo matching.
    pub features: f64,
    /// Tracking and relocalisation.
    pub tracking: f64,
    /// Local mapping.
    pub mapping: f64,
    /// Loop detection and correction, the global BA after a loop included.
    pub loop_closing: f64,
}

/// What [`SparseSlam::finish`] returns.
#[derive(Clone, Debug)]
pub struct SparseResult {
    /// `world_from_cam` of every frame.
    pub trajectory: Trajectory,
    /// The keyframes left at the end.
    pub keyframes: Trajectory,
    /// The map points, coloured.
    pub points: PointCloud,
    /// Frames processed.
    pub frames: usize,
    /// Input indices of the frames not tracked (before initialisation or lost).
    pub lost_frames: Vec<usize>,
    /// Frames registered by relocalisation.
    pub relocalised_frames: Vec<usize>,
    /// Per-frame counts.
    pub counts: FrameCounts,
    /// Keyframes made in all (culled ones included).
    pub keyframes_made: usize,
    /// Keyframes culled.
    pub keyframes_culled: usize,
    /// Map points at the end.
    pub map_points: usize,
    /// Seconds per stage.
    pub stages: SparseStageSecs,
    /// Whether the feature count adapted to the motion.
    pub adaptive_features: bool,
    /// Prior mode: the depth prior's summary.
    pub prior: Option<crate::prior::PriorSummary>,
    /// The loops closed, in order.
    pub loops: Vec<super::loop_closing::LoopClosure>,
}

/// A frame's pose as stored until the end (module docs, "Trajectory").
#[derive(Clone, Copy, Debug)]
struct FrameRecord {
    tstamp_secs: f64,
    /// `ref_cam_from_cam` against `reference`, or a world pose.
    pose: RecordPose,
}

#[derive(Clone, Copy, Debug)]
enum RecordPose {
    Relative {
        reference: KeyFrameId,
        ref_from_cam: Se3,
    },
    World(Se3),
}

/// The sparse system: frames in ([`SparseSlam::track`]), trajectory, keyframes and points out
/// ([`SparseSlam::finish`]).
pub struct SparseSlam {
    config: SparseConfig,
    mode: SlamMode,
    camera: SearchCamera,
    extractor: OrbExtractor,
    count: AdaptiveFeatureCount,
    prior: Option<crate::prior::DepthPrior>,
    map: SparseMap,
    mapper: LocalMapper,
    loop_closer: Option<super::loop_closing::LoopCloser>,
    state: TrackingState,
    /// The last frame, tracked, and its pose.
    last: Option<(TrackedFrame, Se3)>,
    /// `cam_from_world` of the frame before the last one was tracked, for the velocity and the
    /// feature count.
    velocity: Option<Se3>,
    reference: Option<KeyFrameId>,
    /// Input index of the frame the last keyframe was made from.
    last_keyframe_frame: usize,
    last_relocalised_frame: Option<usize>,
    /// Mono: the first frame of an initialisation attempt, and its keypoints' last matched
    /// positions.
    mono_reference: Option<(SparseFrame, Vec<DVec2>)>,
    /// Mono: the frames that did not start the map (earlier first frames, later frames that
    /// did not initialise with one), registered against the map once it starts.
    mono_between: Vec<SparseFrame>,
    records: Vec<FrameRecord>,
    lost: Vec<usize>,
    relocalised: Vec<usize>,
    counts: FrameCounts,
    stages: SparseStageSecs,
    mapping: MappingReport,
    last_world_from_cam: Se3,
}

impl std::fmt::Debug for SparseSlam {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SparseSlam")
            .field("mode", &self.mode)
            .field("state", &self.state)
            .field("keyframes", &self.map.n_keyframes())
            .field("points", &self.map.n_points())
            .finish()
    }
}

impl SparseSlam {
    /// A system for `mode` with images of `size` and `intrinsics` (as delivered, undistorted);
    /// `baseline_m` is the stereo rig's (stereo mode), `prior` the depth prior (prior mode).
    pub fn new(
        config: SparseConfig,
        mode: SlamMode,
        intrinsics: Intrinsics,
        size: (u32, u32),
        baseline_m: Option<f64>,
        prior: Option<crate::prior::DepthPrior>,
    ) -> Result<Self, SparseSlamError> {
        config.validate()?;
        if !intrinsics.is_valid() {
            return Err(SparseSlamError::Input(format!(
                "intrinsics {:?} are not usable (expected positive, finite focal lengths)",
                intrinsics.to_array()
            )));
        }
        let baseline = match mode {
            SlamMode::Stereo => baseline_m
                .filter(|b| b.is_finite() && *b > 0.0)
                .ok_or_else(|| {
                    SparseSlamError::Input("stereo mode needs a positive stereo baseline".into())
                })?,
            SlamMode::Rgbd | SlamMode::Prior => config.rgbd_baseline_m,
            SlamMode::Mono => 0.0,
        };
        if mode == SlamMode::Prior && prior.is_none() {
            return Err(SparseSlamError::Input(
                "prior mode needs a depth model (--depth-model FILE or simulated[:seed])".into(),
            ));
        }
        let camera = SearchCamera {
            intrinsics,
            bf: baseline * intrinsics.fx,
            size,
        };
        let mono = mode == SlamMode::Mono;
        let loop_closer = if config.loop_closing {
            let vocab = if config.vocabulary.is_empty() {
                crate::place::Vocabulary::builtin()
            } else {
                std::sync::Arc::new(
                    crate::place::Vocabulary::load_any(std::path::Path::new(&config.vocabulary))
                        .map_err(|e| SparseSlamError::Input(format!("sparse.vocabulary: {e}")))?,
                )
            };
            Some(super::loop_closing::LoopCloser::new(
                vocab,
                camera,
                mono,
                config.seed,
            ))
        } else {
            None
        };
        Ok(Self {
            loop_closer,
            extractor: OrbExtractor::new(config.orb())?,
            count: AdaptiveFeatureCount::new(config.adaptive_count())?,
            map: SparseMap::new(config.scale_factor, config.n_levels),
            mapper: LocalMapper::new(&config, camera, mono),
            config,
            mode,
            camera,
            prior,
            state: TrackingState::NotInitialized,
            last: None,
            velocity: None,
            reference: None,
            last_keyframe_frame: 0,
            last_relocalised_frame: None,
            mono_reference: None,
            mono_between: Vec::new(),
            records: Vec::new(),
            lost: Vec::new(),
            relocalised: Vec::new(),
            counts: FrameCounts::default(),
            stages: SparseStageSecs::default(),
            mapping: MappingReport::default(),
            last_world_from_cam: Se3::IDENTITY,
        })
    }

    /// The tracking state after the last frame.
    pub fn state(&self) -> TrackingState {
        self.state
    }

    /// The map.
    pub fn map(&self) -> &SparseMap {
        &self.map
    }

    fn mono(&self) -> bool {
        self.mode == SlamMode::Mono
    }

    /// The features of `frame` with their depths.
    fn features(&mut self, frame: &Frame) -> Result<SparseFrame, SparseSlamError> {
        let grey = image::imageops::grayscale(&frame.image);
        // The monocular initialisation matches level-0 keypoints only: it extracts twice as
        // many features (ORB-SLAM2's initialisation extractor).
        let requested = if self.mono() && self.state == TrackingState::NotInitialized {
            MONO_INIT_FEATURE_FACTOR * self.count.count()
        } else {
            self.count.count()
        };
        let features = self.extractor.extract_with_count(&grey, requested)?;
        let depth = keypoint_depths(
            frame,
            &grey,
            &features,
            DepthSource {
                mode: self.mode,
                prior: self.prior.as_mut(),
                extractor: &self.extractor,
                requested,
                fx: self.camera.intrinsics.fx,
                bf: self.camera.bf,
            },
        )?;
        self.counts.requested.push(requested);
        self.counts.features.push(features.len());
        Ok(SparseFrame::new(
            frame.index,
            frame.tstamp_secs,
            features,
            depth,
            self.camera.bf,
            &frame.image,
        ))
    }

    /// Processes the next frame.
    pub fn track(&mut self, frame: &Frame) -> Result<(), SparseSlamError> {
        if frame.size() != self.camera.size {
            return Err(SparseSlamError::Input(format!(
                "frame {}: image is {}x{}, expected {}x{}",
                frame.index,
                frame.size().0,
                frame.size().1,
                self.camera.size.0,
                self.camera.size.1
            )));
        }
        let t0 = Instant::now();
        let sf = self.features(frame)?;
        let t1 = Instant::now();
        self.stages.features += (t1 - t0).as_secs_f64();
        let tracked = match self.state {
            TrackingState::NotInitialized => {
                if self.mono() {
                    self.initialise_mono(sf)?
                } else {
                    self.initialise_with_depth(sf)
                }
            }
            TrackingState::Ok => self.track_frame(sf)?,
            TrackingState::Lost => self.relocalise(sf)?,
        };
        let t2 = Instant::now();
        self.stages.tracking += (t2 - t1).as_secs_f64();
        match tracked {
            Some((cur, cam_from_world, make_keyframe)) => {
                let inliers = cur.n_inliers();
                self.counts.matches.push(inliers);
                let world_from_cam = cam_from_world.inverse();
                if self.state == TrackingState::Ok {
                    self.count
                        .update_from_poses(&self.last_world_from_cam, &world_from_cam);
                }
                self.velocity = self
                    .last
                    .as_ref()
                    .filter(|_| self.state == TrackingState::Ok)
                    .map(|(_, last_pose)| cam_from_world * last_pose.inverse());
                self.state = TrackingState::Ok;
                self.last_world_from_cam = world_from_cam;
                let mut cam_from_world = cam_from_world;
                let mut world_from_cam = world_from_cam;
                if make_keyframe && let Some(moved) = self.insert_keyframe(&cur, cam_from_world)? {
                    // A loop closed at this keyframe: the frame takes its corrected pose.
                    cam_from_world = moved;
                    world_from_cam = moved.inverse();
                    self.last_world_from_cam = world_from_cam;
                }
                let t3 = Instant::now();
                self.stages.mapping += (t3 - t2).as_secs_f64();
                let reference = self.reference.unwrap_or(0);
                self.records.push(FrameRecord {
                    tstamp_secs: frame.tstamp_secs,
                    pose: RecordPose::Relative {
                        reference,
                        ref_from_cam: self.map.keyframes[reference].cam_from_world * world_from_cam,
                    },
                });
                self.last = Some((cur, cam_from_world));
            }
            None => {
                self.counts.matches.push(0);
                self.lost.push(frame.index);
                if self.state == TrackingState::Ok {
                    self.state = TrackingState::Lost;
                }
                self.velocity = None;
                self.records.push(FrameRecord {
                    tstamp_secs: frame.tstamp_secs,
                    pose: RecordPose::World(self.last_world_from_cam),
                });
            }
        }
        Ok(())
    }

    /// Starts the map from a frame with depth (module docs, step 2).
    fn initialise_with_depth(&mut self, sf: SparseFrame) -> Option<(TrackedFrame, Se3, bool)> {
        if sf.len() <= self.config.min_init_points
            || sf.n_with_depth() < self.config.init_min_points
        {
            return None;
        }
        let kf = self.map.add_keyframe(sf.clone(), Se3::IDENTITY);
        let mut cur = TrackedFrame::new(sf);
        for i in 0..cur.frame.len() {
            if let Some(pc) = cur.frame.unproject(i, &self.camera.intrinsics) {
                let p = self.map.add_point(pc, kf, i);
                cur.points[i] = Some(p);
            }
        }
        self.reference = Some(kf);
        self.last_keyframe_frame = cur.frame.index;
        Some((cur, Se3::IDENTITY, false))
    }

    /// Two-view initialisation in mono (module docs, step 2).
    fn initialise_mono(
        &mut self,
        sf: SparseFrame,
    ) -> Result<Option<(TrackedFrame, Se3, bool)>, SparseSlamError> {
        let Some((reference, prev)) = self.mono_reference.take() else {
            if sf.len() >= MIN_MONO_INIT_KEYPOINTS {
                let prev = sf
                    .keypoints
                    .iter()
                    .map(|k| DVec2::new(f64::from(k.x_px), f64::from(k.y_px)))
                    .collect();
                self.mono_reference = Some((sf, prev));
            }
            return Ok(None);
        };
        if sf.len() < MIN_MONO_INIT_KEYPOINTS {
            return Ok(None);
        }
        let matches = init_matches(&reference, &sf, &prev);
        tracing::debug!(
            frame = sf.index,
            reference = reference.index,
            matches = matches.len(),
            "monocular initialisation: matches"
        );
        if matches.len() < MIN_MONO_INIT_MATCHES {
            let prev = sf
                .keypoints
                .iter()
                .map(|k| DVec2::new(f64::from(k.x_px), f64::from(k.y_px)))
                .collect();
            self.mono_reference = Some((sf, prev));
            self.keep_between(reference);
            return Ok(None);
        }
        let px0: Vec<DVec2> = matches
            .iter()
            .map(|&(i, _)| kp_px(&reference.keypoints[i]))
            .collect();
        let px1: Vec<DVec2> = matches
            .iter()
            .map(|&(_, j)| kp_px(&sf.keypoints[j]))
            .collect();
        let init = match super::two_view::initialize(
            &self.camera.intrinsics,
            &px0,
            &px1,
            &self.config.two_view(),
        ) {
            Ok(init) => init,
            Err(why) => {
                tracing::debug!(frame = sf.index, %why, "monocular initialisation failed");
                let mut prev = prev;
                for &(i, j) in &matches {
                    prev[i] = kp_px(&sf.keypoints[j]);
                }
                self.mono_reference = Some((reference, prev));
                self.keep_between(sf);
                return Ok(None);
            }
        };
        // Both keyframes and the triangulated points.
        let kf0 = self.map.add_keyframe(reference.clone(), Se3::IDENTITY);
        let kf1 = self.map.add_keyframe(sf.clone(), init.cam1_from_cam0);
        let mut cur = TrackedFrame::new(sf);
        for (m, &(i, j)) in matches.iter().enumerate() {
            if let Some(x) = init.points_cam0[m] {
                let p = self.map.add_point(x, kf0, i);
                self.map.add_observation(p, kf1, j);
                self.map.update_descriptor(p);
                self.map.update_normal_and_depth(p);
                cur.points[j] = Some(p);
            }
        }
        self.global_ba(&[kf0, kf1])?;
        let median = median_depth(&self.map, kf0).filter(|m| *m > 0.0);
        let tracked = self.map.keyframes[kf1].tracked_points(&self.map, 1);
        let Some(median) = median.filter(|_| tracked >= MIN_MONO_INIT_MATCHES) else {
            // A bad start: forget it and begin again from this frame.
            self.map = SparseMap::new(self.config.scale_factor, self.config.n_levels);
            self.mapper = LocalMapper::new(&self.config, self.camera, true);
            let prev = cur
                .frame
                .keypoints
                .iter()
                .map(|k| DVec2::new(f64::from(k.x_px), f64::from(k.y_px)))
                .collect();
            self.mono_reference = Some((cur.frame, prev));
            self.keep_between(reference);
            return Ok(None);
        };
        let s = 1.0 / median;
        let mut t1 = self.map.keyframes[kf1].cam_from_world;
        t1.translation *= s;
        self.map.keyframes[kf1].cam_from_world = t1;
        for p in 0..self.map.points.len() {
            if !self.map.points[p].bad {
                self.map.points[p].position *= s;
                self.map.update_normal_and_depth(p);
            }
        }
        for i in 0..cur.points.len() {
            if cur.points[i].is_some_and(|p| self.map.points[p].bad) {
                cur.points[i] = None;
            }
        }
        let first: Vec<PointId> = self.map.keyframes[kf0]
            .points
            .iter()
            .flatten()
            .copied()
            .collect();
        self.mapper.watch(first);
        // The frames between the two keyframes were not tracked; the first keyframe's frame
        // gets its pose back.
        if let Some(rec) = self
            .records
            .iter_mut()
            .rev()
            .find(|r| (r.tstamp_secs - reference.tstamp_secs).abs() < 1e-9)
        {
            rec.pose = RecordPose::Relative {
                reference: kf0,
                ref_from_cam: Se3::IDENTITY,
            };
            self.lost.retain(|&i| i != reference.index);
        }
        self.register_between(kf0, kf1, reference.tstamp_secs, cur.frame.tstamp_secs);
        self.reference = Some(kf1);
        self.last_keyframe_frame = cur.frame.index;
        self.last_world_from_cam = t1.inverse();
        Ok(Some((cur, t1, false)))
    }

    /// Keeps a frame that did not start the monocular map for [`Self::register_between`].
    fn keep_between(&mut self, frame: SparseFrame) {
        if self.mono_between.len() == MAX_MONO_BETWEEN {
            self.mono_between.remove(0);
        }
        self.mono_between.push(frame);
    }

    /// Registers the frames before and between the two initialisation keyframes `kf0` (at the
    /// origin, time `t0`) and `kf1` (time `t1`) against their points: each starts from the
    /// pose interpolated along the geodesic between the two by time (`kf0`'s for earlier
    /// frames), matches the points by
    /// projection and is refined by motion-only BA; one with
    /// [`SparseConfig::min_tracked_inliers`] inliers gets that pose and counts as tracked.
    fn register_between(&mut self, kf0: KeyFrameId, kf1: KeyFrameId, t0: f64, t1: f64) {
        let frames = std::mem::take(&mut self.mono_between);
        if frames.is_empty() || t1 <= t0 {
            return;
        }
        let mut points: Vec<PointId> = [kf0, kf1]
            .iter()
            .flat_map(|&k| self.map.keyframes[k].points.iter().flatten().copied())
            .filter(|&p| !self.map.points[p].bad)
            .collect();
        points.sort_unstable();
        points.dedup();
        let xi = self.map.keyframes[kf1].cam_from_world.log();
        let world_from_kf0 = self.map.keyframes[kf0].cam_from_world;
        let needed = self.config.min_tracked_inliers;
        for sf in frames {
            let f = ((sf.tstamp_secs - t0) / (t1 - t0)).clamp(0.0, 1.0);
            let mut pose = Se3::exp(&xi.map(|v| v * f));
            let (index, tstamp) = (sf.index, sf.tstamp_secs);
            let mut cur = TrackedFrame::new(sf);
            let mut inliers = 0;
            let visible: Vec<u32> = points.iter().map(|&p| self.map.points[p].visible).collect();
            for radius in [BETWEEN_SEARCH_PX, self.config.local_search_px] {
                match_local_points(
                    &mut self.map,
                    &mut cur,
                    &points,
                    &pose,
                    &self.camera,
                    radius,
                );
                let Some((refined, _)) = self.optimise_pose(&mut cur, pose) else {
                    inliers = 0;
                    break;
                };
                pose = refined;
                inliers = self.drop_outliers(&mut cur);
            }
            if inliers < needed {
                // A frame left unregistered leaves no trace in the points' statistics.
                for (&p, &v) in points.iter().zip(&visible) {
                    self.map.points[p].visible = v;
                }
                continue;
            }
            // As tracking counts them: the points were looked for (`visible`, in the search)
            // and found.
            for p in cur.points.iter().flatten() {
                self.map.points[*p].found += 1;
            }
            let Some(k) = self
                .records
                .iter()
                .rposition(|r| (r.tstamp_secs - tstamp).abs() < 1e-9)
            else {
                continue;
            };
            self.records[k].pose = RecordPose::Relative {
                reference: kf0,
                ref_from_cam: world_from_kf0 * pose.inverse(),
            };
            self.counts.matches[k] = inliers;
            self.lost.retain(|&i| i != index);
        }
    }

    /// A BA over `keyframes` (the first fixed) and all their points.
    fn global_ba(&mut self, keyframes: &[KeyFrameId]) -> Result<(), SparseSlamError> {
        use super::ba::{Edge, LocalBaConfig};
        let mut points: Vec<PointId> = keyframes
            .iter()
            .flat_map(|&k| self.map.keyframes[k].points.iter().flatten().copied())
            .filter(|&p| !self.map.points[p].bad)
            .collect();
        points.sort_unstable();
        points.dedup();
        let mut edges = Vec::new();
        let mut keys = Vec::new();
        for (pi, &p) in points.iter().enumerate() {
            for &(k, i) in &self.map.points[p].observations {
                let Some(s) = keyframes.iter().position(|&x| x == k) else {
                    continue;
                };
                let kp = &self.map.keyframes[k].frame.keypoints[i];
                edges.push(Edge {
                    pose: s,
                    point: pi,
                    obs: PointObservation {
                        uv_px: [f64::from(kp.x_px), f64::from(kp.y_px)],
                        u_right_px: if self.mono() {
                            None
                        } else {
                            self.map.keyframes[k].frame.u_right_px[i].map(f64::from)
                        },
                        inv_sigma2: 1.0 / self.map.level_sigma2(kp.level),
                    },
                });
                keys.push((p, k));
            }
        }
        let fixed: Vec<bool> = (0..keyframes.len()).map(|i| i == 0).collect();
        let camera = BaCamera {
            intrinsics: self.camera.intrinsics,
            bf: self.camera.bf,
        };
        super::mapping::adjust_map(
            &mut self.map,
            camera,
            (keyframes, &fixed),
            &points,
            (&edges, &keys),
            &LocalBaConfig {
                first_iterations: 20,
                second_iterations: 0,
                ..LocalBaConfig::default()
            },
        )
        .map_err(|e| SparseSlamError::Input(format!("initial BA: {e}")))?;
        Ok(())
    }

    /// The observations of `cur`'s matched points for the pose optimisation.
    fn pose_problem(&self, cur: &TrackedFrame) -> (Vec<usize>, Vec<DVec3>, Vec<PointObservation>) {
        let mut idx = Vec::new();
        let mut pts = Vec::new();
        let mut obs = Vec::new();
        for (i, p) in cur.points.iter().enumerate() {
            let Some(p) = *p else { continue };
            if self.map.points[p].bad {
                continue;
            }
            let kp = &cur.frame.keypoints[i];
            idx.push(i);
            pts.push(self.map.points[p].position);
            obs.push(PointObservation {
                uv_px: [f64::from(kp.x_px), f64::from(kp.y_px)],
                u_right_px: if self.mono() {
                    None
                } else {
                    cur.frame.u_right_px[i].map(f64::from)
                },
                inv_sigma2: 1.0 / self.map.level_sigma2(kp.level),
            });
        }
        (idx, pts, obs)
    }

    /// Motion-only BA of `cur` from `guess`; flags outliers and returns the pose and the
    /// inliers, `None` when the optimisation had too little to work with.
    fn optimise_pose(&self, cur: &mut TrackedFrame, guess: Se3) -> Option<(Se3, usize)> {
        let (idx, pts, obs) = self.pose_problem(cur);
        if idx.len() < 3 {
            return None;
        }
        let result = super::ba::optimize_pose(
            &BaCamera {
                intrinsics: self.camera.intrinsics,
                bf: self.camera.bf,
            },
            guess,
            &pts,
            &obs,
            &PoseOptConfig::default(),
        );
        for (k, &i) in idx.iter().enumerate() {
            cur.outlier[i] = !result.inliers[k];
        }
        let t = result.cam_from_world;
        let finite =
            t.translation.is_finite() && t.rotation.to_xyzw().iter().all(|v| v.is_finite());
        finite.then_some((t, result.n_inliers))
    }

    /// Drops the matches flagged outlier; returns the inliers left.
    fn drop_outliers(&self, cur: &mut TrackedFrame) -> usize {
        let mut n = 0;
        for i in 0..cur.points.len() {
            if cur.points[i].is_none() {
                continue;
            }
            if cur.outlier[i] {
                cur.points[i] = None;
                cur.outlier[i] = false;
            } else {
                n += 1;
            }
        }
        n
    }

    fn search_radius(&self) -> f32 {
        if self.mode == SlamMode::Stereo {
            self.config.stereo_motion_search_px
        } else {
            self.config.motion_search_px
        }
    }

    /// Tracking with the constant-velocity model (module docs, step 3).
    fn track_motion_model(&self, cur: &mut TrackedFrame) -> Option<Se3> {
        let (last, last_pose) = self.last.as_ref()?;
        let velocity = self.velocity?;
        let guess = velocity * *last_pose;
        let radius = self.search_radius();
        let mut n = match_last_frame(
            &self.map,
            cur,
            last,
            last_pose,
            &guess,
            &self.camera,
            radius,
        );
        if n < MIN_MOTION_MATCHES {
            cur.points.iter_mut().for_each(|p| *p = None);
            n = match_last_frame(
                &self.map,
                cur,
                last,
                last_pose,
                &guess,
                &self.camera,
                2.0 * radius,
            );
        }
        if n < MIN_MOTION_MATCHES {
            return None;
        }
        let (pose, _) = self.optimise_pose(cur, guess)?;
        (self.drop_outliers(cur) >= MIN_POSE_INLIERS).then_some(pose)
    }

    /// Tracking against the reference keyframe by descriptor (module docs, step 3).
    fn track_reference_keyframe(&self, cur: &mut TrackedFrame) -> Option<Se3> {
        let reference = self.reference?;
        let guess = self
            .last
            .as_ref()
            .map_or(self.map.keyframes[reference].cam_from_world, |l| l.1);
        let matches = match_keyframe_by_descriptor(&self.map, reference, &cur.frame, 0.7);
        if matches.len() < 15 {
            return None;
        }
        cur.points.iter_mut().for_each(|p| *p = None);
        for (j, p) in matches {
            cur.points[j] = Some(p);
        }
        let (pose, _) = self.optimise_pose(cur, guess)?;
        (self.drop_outliers(cur) >= MIN_POSE_INLIERS).then_some(pose)
    }

    /// The local map of `cur`: the keyframes that see its matched points (the reference, the
    /// one that sees most), their best covisible ones, and the points of all of them.
    fn local_map(&mut self, cur: &TrackedFrame) -> (Vec<PointId>, Option<KeyFrameId>) {
        let mut counts: std::collections::BTreeMap<KeyFrameId, usize> = Default::default();
        for p in cur.points.iter().flatten() {
            for &(k, _) in &self.map.points[*p].observations {
                if !self.map.keyframes[k].bad {
                    *counts.entry(k).or_default() += 1;
                }
            }
        }
        let mut order: Vec<(KeyFrameId, usize)> = counts.into_iter().collect();
        order.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        let reference = order.first().map(|&(k, _)| k);
        let mut local: Vec<KeyFrameId> = order
            .iter()
            .map(|&(k, _)| k)
            .take(MAX_LOCAL_KEYFRAMES)
            .collect();
        let first = local.clone();
        for k in first {
            if local.len() >= MAX_LOCAL_KEYFRAMES {
                break;
            }
            for (n, _) in self.map.covisible(k, 1).into_iter().take(10) {
                if !local.contains(&n) {
                    local.push(n);
                    break;
                }
            }
        }
        let mut points: Vec<PointId> = local
            .iter()
            .flat_map(|&k| self.map.keyframes[k].points.iter().flatten().copied())
            .filter(|&p| !self.map.points[p].bad)
            .collect();
        points.sort_unstable();
        points.dedup();
        (points, reference)
    }

    /// Tracking of the local map from `pose` (module docs, step 3); returns the refined pose
    /// and its inliers.
    fn track_local_map(
        &mut self,
        cur: &mut TrackedFrame,
        pose: Se3,
        radius_px: f32,
    ) -> Option<(Se3, usize)> {
        for p in cur.points.iter().flatten() {
            self.map.points[*p].visible += 1;
        }
        let (points, reference) = self.local_map(cur);
        if let Some(r) = reference {
            self.reference = Some(r);
        }
        match_local_points(&mut self.map, cur, &points, &pose, &self.camera, radius_px);
        let (pose, _) = self.optimise_pose(cur, pose)?;
        let mut inliers = 0;
        for i in 0..cur.points.len() {
            let Some(p) = cur.points[i] else { continue };
            if cur.outlier[i] {
                continue;
            }
            self.map.points[p].found += 1;
            if !self.map.points[p].observations.is_empty() {
                inliers += 1;
            }
        }
        Some((pose, inliers))
    }

    /// Tracks a frame while the state is OK; `Some((frame, pose, keyframe?))` when tracked.
    fn track_frame(
        &mut self,
        sf: SparseFrame,
    ) -> Result<Option<(TrackedFrame, Se3, bool)>, SparseSlamError> {
        let mut cur = TrackedFrame::new(sf);
        let just_relocalised = self
            .last_relocalised_frame
            .is_some_and(|r| cur.frame.index < r + 2);
        let mut pose = if just_relocalised {
            None
        } else {
            self.track_motion_model(&mut cur)
        };
        if pose.is_none() {
            cur = TrackedFrame::new(cur.frame);
            pose = self.track_reference_keyframe(&mut cur);
        }
        let Some(pose) = pose else { return Ok(None) };
        let radius = if just_relocalised {
            3.0
        } else {
            self.config.local_search_px
        };
        let Some((pose, inliers)) = self.track_local_map(&mut cur, pose, radius) else {
            return Ok(None);
        };
        let recently_relocalised = self
            .last_relocalised_frame
            .is_some_and(|r| cur.frame.index < r + self.config.relocalisation_frames);
        let needed = if recently_relocalised {
            MIN_RELOCALISED_INLIERS
        } else {
            self.config.min_tracked_inliers
        };
        if inliers < needed {
            return Ok(None);
        }
        let keyframe = self.need_keyframe(&cur, inliers);
        Ok(Some((cur, pose, keyframe)))
    }

    /// ORB-SLAM2's keyframe decision (module docs, step 5).
    fn need_keyframe(&self, cur: &TrackedFrame, inliers: usize) -> bool {
        let n_keyframes = self.map.n_keyframes();
        if self
            .last_relocalised_frame
            .is_some_and(|r| cur.frame.index < r + self.config.relocalisation_frames)
            && n_keyframes > self.config.relocalisation_frames
        {
            return false;
        }
        let Some(reference) = self.reference else {
            return true;
        };
        let min_obs = if n_keyframes <= 2 { 2 } else { 3 };
        let ref_matches = self.map.keyframes[reference].tracked_points(&self.map, min_obs);
        let mut need_close = false;
        if !self.mono() {
            let close = self.mapper.close_depth_m();
            let (mut tracked, mut untracked) = (0, 0);
            for i in 0..cur.frame.len() {
                let z = f64::from(cur.frame.depth_m[i]);
                if z > 0.0 && z < close {
                    if cur.points[i].is_some() && !cur.outlier[i] {
                        tracked += 1;
                    } else {
                        untracked += 1;
                    }
                }
            }
            need_close = tracked < 100 && untracked > 70;
        }
        let ratio = if self.mono() {
            self.config.mono_keyframe_ratio
        } else if n_keyframes < 2 {
            0.4
        } else {
            self.config.keyframe_ratio
        };
        // ORB-SLAM2 also waits for an idle local mapper unless the tracking is weak; the gap
        // stands in for the busy mapper.
        let gap = cur.frame.index.saturating_sub(self.last_keyframe_frame);
        let weak = !self.mono() && ((inliers as f64) < 0.25 * ref_matches as f64 || need_close);
        let c1 = gap >= self.config.keyframe_min_gap || weak;
        c1 && ((inliers as f64) < ratio * ref_matches as f64 || need_close) && inliers > 15
    }

    /// Makes `cur` a keyframe and runs local mapping and loop closing on it; returns the
    /// keyframe's corrected pose when a loop closed.
    fn insert_keyframe(
        &mut self,
        cur: &TrackedFrame,
        cam_from_world: Se3,
    ) -> Result<Option<Se3>, SparseSlamError> {
        let kf = self.map.add_keyframe(cur.frame.clone(), cam_from_world);
        for i in 0..cur.points.len() {
            if let Some(p) = cur.points[i]
                && !cur.outlier[i]
                && !self.map.points[p].bad
            {
                self.map.keyframes[kf].points[i] = Some(p);
            }
        }
        if !self.mono() {
            // Points from depth: every close keypoint without one, and the nearest others up
            // to 100 made in all.
            let mut by_depth: Vec<(f32, usize)> = (0..cur.frame.len())
                .filter(|&i| cur.frame.depth_m[i] > 0.0)
                .map(|i| (cur.frame.depth_m[i], i))
                .collect();
            by_depth.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            let world_from_cam = cam_from_world.inverse();
            let close = self.mapper.close_depth_m();
            let mut made = Vec::new();
            for (n, &(z, i)) in by_depth.iter().enumerate() {
                if self.map.keyframes[kf].points[i].is_none()
                    && let Some(pc) = cur.frame.unproject(i, &self.camera.intrinsics)
                {
                    let p = self.map.add_point(world_from_cam.act(pc), kf, i);
                    made.push(p);
                }
                if f64::from(z) > close && n > 100 {
                    break;
                }
            }
            self.mapper.watch(made);
        }
        self.reference = Some(kf);
        self.last_keyframe_frame = cur.frame.index;
        let report = self.mapper.process(&mut self.map, kf)?;
        self.mapping.triangulated += report.triangulated;
        self.mapping.culled_points += report.culled_points;
        self.mapping.fused += report.fused;
        self.mapping.ba_outliers += report.ba_outliers;
        self.mapping.culled_keyframes += report.culled_keyframes;
        if self.map.keyframes.get(kf).is_some_and(|k| k.bad) {
            self.reference = self.map.covisible(kf, 1).first().map(|&(k, _)| k);
            return Ok(None);
        }
        let t = Instant::now();
        let mut moved = None;
        if let Some(closer) = self.loop_closer.as_mut()
            && closer.process(&mut self.map, kf).is_some()
        {
            let good: Vec<KeyFrameId> = (0..self.map.keyframes.len())
                .filter(|&k| !self.map.keyframes[k].bad)
                .collect();
            self.global_ba(&good)?;
            moved = Some(self.map.keyframes[kf].cam_from_world);
        }
        self.stages.loop_closing += t.elapsed().as_secs_f64();
        Ok(moved)
    }

    /// Relocalisation of a lost frame (module docs, step 4).
    fn relocalise(
        &mut self,
        sf: SparseFrame,
    ) -> Result<Option<(TrackedFrame, Se3, bool)>, SparseSlamError> {
        // The place database's candidates first, then the newest keyframes.
        let mut candidates: Vec<KeyFrameId> = self
            .loop_closer
            .as_ref()
            .map(|c| c.relocalisation_candidates(&self.map, &sf.descriptors))
            .unwrap_or_default();
        candidates.truncate(RELOCALISATION_CANDIDATES);
        let recent: Vec<KeyFrameId> = (0..self.map.keyframes.len())
            .rev()
            .filter(|&k| !self.map.keyframes[k].bad && !candidates.contains(&k))
            .take(RELOCALISATION_CANDIDATES)
            .collect();
        candidates.extend(recent);
        for kf in candidates {
            let matches = match_keyframe_by_descriptor(&self.map, kf, &sf, 0.75);
            if matches.len() < 15 {
                continue;
            }
            let mut cur = TrackedFrame::new(sf.clone());
            for &(j, p) in &matches {
                cur.points[j] = Some(p);
            }
            let guess = if self.mono() {
                Some(self.map.keyframes[kf].cam_from_world)
            } else {
                self.rigid_guess(&cur)
            };
            let Some(guess) = guess else { continue };
            let Some((pose, _)) = self.optimise_pose(&mut cur, guess) else {
                continue;
            };
            if self.drop_outliers(&mut cur) < MIN_POSE_INLIERS {
                continue;
            }
            let Some((pose, inliers)) = self.track_local_map(&mut cur, pose, 3.0) else {
                continue;
            };
            if inliers < MIN_RELOCALISED_INLIERS {
                continue;
            }
            self.last_relocalised_frame = Some(cur.frame.index);
            self.relocalised.push(cur.frame.index);
            self.velocity = None;
            self.reference = Some(kf);
            return Ok(Some((cur, pose, false)));
        }
        Ok(None)
    }

    /// A pose guess from the matches of `cur` whose keypoints have depth: RANSAC over rigid
    /// fits of three 3-D–3-D pairs, refit to the inliers.
    fn rigid_guess(&self, cur: &TrackedFrame) -> Option<Se3> {
        let pairs: Vec<(DVec3, DVec3)> = cur
            .points
            .iter()
            .enumerate()
            .filter_map(|(i, p)| {
                let p = (*p)?;
                let pc = cur.frame.unproject(i, &self.camera.intrinsics)?;
                Some((self.map.points[p].position, pc))
            })
            .collect();
        if pairs.len() < 6 {
            return None;
        }
        use rand::{Rng, SeedableRng};
        let mut rng =
            rand_chacha::ChaCha8Rng::seed_from_u64(self.config.seed ^ cur.frame.index as u64);
        let fit = |sel: &[(DVec3, DVec3)]| -> Option<Se3> {
            let src: Vec<DVec3> = sel.iter().map(|s| s.0).collect();
            let dst: Vec<DVec3> = sel.iter().map(|s| s.1).collect();
            let s = crate::eval::align::umeyama(&src, &dst, false).ok()?;
            Some(Se3::new(s.rotation, s.translation))
        };
        let inliers_of = |t: &Se3| -> Vec<usize> {
            (0..pairs.len())
                .filter(|&k| {
                    let (w, c) = pairs[k];
                    (t.act(w) - c).length() < RELOCALISATION_RANSAC_TOL * c.z.max(1.0)
                })
                .collect()
        };
        let mut best: Option<(usize, Se3)> = None;
        for _ in 0..RELOCALISATION_RANSAC_ITERATIONS {
            let a = rng.random_range(0..pairs.len());
            let b = rng.random_range(0..pairs.len());
            let c = rng.random_range(0..pairs.len());
            if a == b || b == c || a == c {
                continue;
            }
            let Some(t) = fit(&[pairs[a], pairs[b], pairs[c]]) else {
                continue;
            };
            let n = inliers_of(&t).len();
            if best.as_ref().is_none_or(|(bn, _)| n > *bn) {
                best = Some((n, t));
            }
        }
        let (n, t) = best?;
        if n < 6 {
            return None;
        }
        let sel: Vec<(DVec3, DVec3)> = inliers_of(&t).into_iter().map(|k| pairs[k]).collect();
        fit(&sel).or(Some(t))
    }

    /// Ends the run: the trajectory of every frame (module docs), the keyframes and points.
    pub fn finish(self) -> SparseResult {
        let kf_pose = |k: KeyFrameId| self.map.keyframe_pose(k);
        let mut trajectory = Trajectory::new();
        for r in &self.records {
            let world_from_cam = match r.pose {
                RecordPose::Relative {
                    reference,
                    ref_from_cam,
                } => kf_pose(reference).inverse() * ref_from_cam,
                RecordPose::World(t) => t,
            };
            trajectory.push(r.tstamp_secs, world_from_cam);
        }
        let mut keyframes = Trajectory::new();
        for (k, kf) in self.map.keyframes.iter().enumerate() {
            if !kf.bad {
                keyframes.push(kf.frame.tstamp_secs, kf_pose(k).inverse());
            }
        }
        let mut points = PointCloud::default();
        for p in &self.map.points {
            if !p.bad && p.position.is_finite() {
                points.points.push(p.position.as_vec3().to_array());
                points.colors.push(p.colour);
            }
        }
        SparseResult {
            trajectory,
            keyframes,
            points,
            frames: self.records.len(),
            lost_frames: self.lost,
            relocalised_frames: self.relocalised,
            counts: self.counts,
            keyframes_made: self.map.keyframes.len(),
            keyframes_culled: self.mapping.culled_keyframes,
            map_points: self.map.n_points(),
            stages: self.stages,
            adaptive_features: self.config.adaptive,
            prior: self.prior.as_ref().map(|p| p.summary()),
            loops: self
                .loop_closer
                .as_ref()
                .map(|c| c.loops.clone())
                .unwrap_or_default(),
        }
    }
}

fn kp_px(kp: &super::KeyPoint) -> DVec2 {
    DVec2::new(f64::from(kp.x_px), f64::from(kp.y_px))
}

/// Matches for the monocular initialisation: each level-0 keypoint of `reference` against the
/// level-0 keypoints of `current` within [`MONO_INIT_WINDOW_PX`] of its last matched position
/// `prev`, distance at most [`super::search::TH_LOW`], ratio 0.9, one match per keypoint of
/// `current`, orientation filter (ORB-SLAM2's initialisation search).
fn init_matches(
    reference: &SparseFrame,
    current: &SparseFrame,
    prev: &[DVec2],
) -> Vec<(usize, usize)> {
    let mut taken: Vec<Option<(usize, u32)>> = vec![None; current.len()];
    for (i, kp) in reference.keypoints.iter().enumerate() {
        if kp.level > 0 {
            continue;
        }
        let at = prev[i];
        let candidates = current.in_area(at.x as f32, at.y as f32, MONO_INIT_WINDOW_PX, 0, 0);
        let mut best = (u32::MAX, usize::MAX);
        let mut second = u32::MAX;
        for j in candidates {
            let d = super::hamming_distance(&reference.descriptors[i], &current.descriptors[j]);
            if d < best.0 {
                second = best.0;
                best = (d, j);
            } else if d < second {
                second = d;
            }
        }
        if best.0 > super::search::TH_LOW || best.0 as f64 >= 0.9 * second as f64 {
            continue;
        }
        let j = best.1;
        if taken[j].is_none_or(|(_, d)| best.0 < d) {
            taken[j] = Some((i, best.0));
        }
    }
    let mut pairs: Vec<(usize, usize)> = taken
        .iter()
        .enumerate()
        .filter_map(|(j, t)| t.map(|(i, _)| (i, j)))
        .collect();
    pairs.sort_unstable();
    super::search::RotationHistogram::consistent(pairs, |&(i, j)| {
        (
            reference.keypoints[i].angle_rad,
            current.keypoints[j].angle_rad,
        )
    })
}

/// Where [`keypoint_depths`] finds a frame's depths.
pub struct DepthSource<'a> {
    /// The sensor mode: mono has none, rgbd reads the depth image, prior runs the depth
    /// prior, stereo matches the right image.
    pub mode: SlamMode,
    /// The depth prior (prior mode).
    pub prior: Option<&'a mut crate::prior::DepthPrior>,
    /// The extractor of the right image's features (stereo mode).
    pub extractor: &'a OrbExtractor,
    /// Features asked of the right image (stereo mode).
    pub requested: usize,
    /// Focal length, pixels.
    pub fx: f64,
    /// Baseline times focal length of the stereo rig, metre-pixels.
    pub bf: f64,
}

/// The depth of each of `features` (of `frame`, grey image `grey`) in `source`'s mode,
/// metres; 0 where unknown (always in mono).
pub fn keypoint_depths(
    frame: &Frame,
    grey: &image::GrayImage,
    features: &super::OrbFeatures,
    source: DepthSource<'_>,
) -> Result<Vec<f32>, SparseSlamError> {
    Ok(match source.mode {
        SlamMode::Mono => vec![0.0; features.len()],
        SlamMode::Rgbd => {
            let depth = frame.depth_m.as_ref().ok_or_else(|| {
                SparseSlamError::Input(format!(
                    "frame {}: rgbd mode needs a depth image (depth.txt)",
                    frame.index
                ))
            })?;
            depth_at_keypoints(&features.keypoints, depth)
        }
        SlamMode::Prior => {
            let prior = source
                .prior
                .ok_or_else(|| SparseSlamError::Input("prior mode needs a depth model".into()))?;
            let estimate = prior.estimate(frame, None)?;
            depth_at_keypoints(&features.keypoints, &estimate.depth)
        }
        SlamMode::Stereo => {
            let right = frame.right.as_ref().ok_or_else(|| {
                SparseSlamError::Input(format!(
                    "frame {}: stereo mode needs the right image",
                    frame.index
                ))
            })?;
            let right_grey = image::imageops::grayscale(right);
            let right_features = source
                .extractor
                .extract_with_count(&right_grey, source.requested)?;
            super::stereo::stereo_depths(
                (grey, features),
                (&right_grey, &right_features),
                source.fx,
                source.bf,
            )
        }
    })
}
