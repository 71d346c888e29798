//! The filter pipeline's frame loop (seed 001's pipeline: camera → ORB features → depth →
//! EKF prediction → data association in covariance-guided windows → EKF update → pose and
//! map), [`EkfSlam`].
//!
//! Per frame:
//! 1. **Features**: ORB keypoints and descriptors ([`crate::sparse::orb`]), each keypoint's
//!    depth from the mode's source ([`crate::sparse::system::keypoint_depths`]: the depth
//!    image, the depth network, stereo matching; none in mono).
//! 2. **Prediction** over the frame interval with the motion model ([`super::motion`]).
//! 3. **Search**: each landmark in the state is projected with its innovation covariance
//!    `S = H P Hᵀ + R`; only keypoints inside the ellipse `(z − ẑ)ᵀ S⁻¹ (z − ẑ) ≤ χ²₂(p)` are
//!    compared with its descriptor (the one it was first seen with); the best match within
//!    `max_hamming` bits that beats the second best in the ellipse by `match_ratio` is kept,
//!    and each keypoint goes to at most one landmark (the closer descriptor).
//! 4. **Update**: 1-point RANSAC over the matches ([`super::ransac`]): a partial update with
//!    the low-innovation inliers, then the rescued high-innovation ones.
//! 5. **Map management**: inverse-depth landmarks that have become linear turn Euclidean;
//!    landmarks matched in fewer than `min_match_ratio` of their searches leave the state, and
//!    so do the least recently matched beyond `max_landmarks`; while fewer than
//!    `target_visible` landmarks are predicted in view, the strongest unmatched keypoints away
//!    from them become new landmarks, with the mode's depth (inverse depth `1/z`, standard
//!    deviation from the source's noise) or, without one, Civera's undelayed monocular
//!    initialisation (`mono_inverse_depth ± mono_inverse_depth_std`).
//! 6. **History and loops**: a keyframe is kept beside the state whenever the camera has
//!    moved `keyframe_translation_m` or turned `keyframe_rotation_deg` since the last one
//!    ([`super::loops`]).
//!
//! Poses are reported relative to the first camera (`world_from_cam` of frame 0 is the
//! identity), whatever frame the filter estimates in: for `cvtr` the filter's world is the
//! vehicle's start pose on the ground plane, and the camera starts at `vehicle_from_cam`.

use super::config::{EkfConfig, MotionKind};
use super::filter::{Filter, InitialState, LandmarkId, Observation};
use super::loops::{LoopCloser, LoopClosure};
use super::motion::{Cv6Noise, CvtrNoise, MotionModel};
use super::ransac::{OnePointRansac, one_point_ransac_update};
use crate::Trajectory;
use crate::config::SlamMode;
use crate::geometry::camera::Intrinsics;
use crate::geometry::se3::Se3;
use crate::io::Frame;
use crate::io::ply::PointCloud;
use crate::sparse::frame::FeatureGrid;
use crate::sparse::system::{DepthSource, SparseSlamError, keypoint_depths};
use crate::sparse::{Descriptor, KeyPoint, OrbExtractor, hamming_distance};
use glam::{DVec2, DVec3};
use std::collections::BTreeMap;
use std::time::Instant;

/// Errors of the filter pipeline.
#[derive(Debug, thiserror::Error)]
pub enum EkfSlamError {
    /// Bad input or configuration.
    #[error("{0}")]
    Input(String),
    /// Feature extraction or a depth source failed.
    #[error(transparent)]
    Features(#[from] SparseSlamError),
    /// The feature extractor could not be set up.
    #[error(transparent)]
    Sparse(#[from] crate::sparse::SparseError),
    /// The filter failed (a covariance that is not positive-definite).
    #[error(transparent)]
    Filter(#[from] super::EkfError),
}

/// Initial standard deviation of the first camera pose (metres, radians): the gauge.
const INITIAL_POSE_STD: f64 = 1e-6;
/// Keypoints this close to the border (pixels) do not start landmarks.
const BORDER_PX: f32 = 20.0;
/// A landmark predicted out of view this many frames in a row leaves the state.
const MAX_FRAMES_UNSEEN: usize = 60;
/// Frames whose interval is not positive (or missing) are predicted over this many seconds.
const FALLBACK_DT_SECS: f64 = 1.0 / 30.0;
/// A track is "retained" when it is matched in more than this many frames (the seed's 20).
pub const RETENTION_FRAMES: usize = 20;

/// What the pipeline keeps of each landmark beside the filter.
#[derive(Clone, Debug)]
struct Track {
    descriptor: Descriptor,
    colour: [u8; 3],
    /// Frames it was searched in, and matched in.
    searches: usize,
    matches: usize,
    /// The frame it was last matched in (its first frame at first).
    last_matched: usize,
    /// Frames in a row it was predicted out of view.
    unseen: usize,
}

/// Per-frame counts, one entry per processed frame.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct EkfFrameCounts {
    /// Features extracted.
    pub features: Vec<usize>,
    /// Landmarks in the state after the frame.
    pub landmarks: Vec<usize>,
    /// Landmarks predicted in view and searched.
    pub searched: Vec<usize>,
    /// Candidate matches found inside the ellipses.
    pub candidates: Vec<usize>,
    /// Matches used by the update (low-innovation inliers plus rescued ones).
    pub matched: Vec<usize>,
    /// Matches the 1-point RANSAC rejected.
    pub rejected: Vec<usize>,
    /// Landmarks added.
    pub added: Vec<usize>,
    /// Mean half-axis (the larger) of the search ellipses, pixels.
    pub mean_search_px: Vec<f64>,
}

/// Seconds per stage.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct EkfStageSecs {
    /// ORB extraction and depths.
    pub features: f64,
    /// Prediction.
    pub predict: f64,
    /// Search in the ellipses.
    pub search: f64,
    /// 1-point RANSAC and the updates.
    pub update: f64,
    /// Landmark conversion, removal and addition.
    pub map: f64,
    /// Keyframe history and loop closure.
    pub loop_closing: f64,
}

/// How long features stay tracked.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct Retention {
    /// Landmarks made.
    pub landmarks: usize,
    /// Fraction of them matched in more than [`RETENTION_FRAMES`] frames.
    pub over_20_frames: f64,
    /// Median number of frames a landmark was matched in.
    pub median_matched_frames: f64,
    /// Mean number of frames a landmark was matched in.
    pub mean_matched_frames: f64,
}

/// What [`EkfSlam::finish`] returns.
#[derive(Clone, Debug)]
pub struct EkfResult {
    /// `world_from_cam` of every frame.
    pub trajectory: Trajectory,
    /// The keyframe history.
    pub keyframes: Trajectory,
    /// Landmarks (in the state at the end, and those that left it), coloured.
    pub points: PointCloud,
    /// Frames processed.
    pub frames: usize,
    /// Frames with fewer than `min_matches` matches.
    pub lost_frames: Vec<usize>,
    /// Per-frame counts.
    pub counts: EkfFrameCounts,
    /// Seconds per stage.
    pub stages: EkfStageSecs,
    /// Track lengths.
    pub retention: Retention,
    /// Loops closed.
    pub loops: Vec<LoopClosure>,
    /// Frames at which the filter restarted after lost frames.
    pub restarts: Vec<usize>,
    /// The motion model.
    pub motion_model: MotionKind,
}

/// The filter pipeline (module docs).
pub struct EkfSlam {
    config: EkfConfig,
    mode: SlamMode,
    intrinsics: Intrinsics,
    size: (u32, u32),
    bf: f64,
    extractor: OrbExtractor,
    prior: Option<crate::prior::DepthPrior>,
    ransac: OnePointRansac,
    filter: Option<Filter>,
    /// `cam0_from_world` of the filter's world: poses are reported relative to the first
    /// camera.
    out_from_world: Se3,
    tracks: BTreeMap<LandmarkId, Track>,
    /// Matched-frame counts of the landmarks that left the state.
    retired_lengths: Vec<usize>,
    /// World points (filter frame) of the landmarks that left the state.
    retired_points: Vec<(DVec3, [u8; 3])>,
    last_tstamp: Option<f64>,
    /// Per frame: timestamp and `world_from_cam` (filter frame), and the index of the
    /// history keyframe before it (for the loop corrections).
    poses: Vec<(f64, Se3)>,
    frame_keyframe: Vec<Option<usize>>,
    loops: LoopCloser,
    lost: Vec<usize>,
    counts: EkfFrameCounts,
    stages: EkfStageSecs,
    frames: usize,
    lost_in_row: usize,
    restarts: Vec<usize>,
}

impl EkfSlam {
    /// A system for `mode` with images of `size` and `intrinsics` (undistorted);
    /// `baseline_m` is the stereo rig's (stereo mode), `prior` the depth prior (prior mode).
    pub fn new(
        config: EkfConfig,
        mode: SlamMode,
        intrinsics: Intrinsics,
        size: (u32, u32),
        baseline_m: Option<f64>,
        prior: Option<crate::prior::DepthPrior>,
    ) -> Result<Self, EkfSlamError> {
        config
            .check()
            .map_err(|(f, e, g)| EkfSlamError::Input(format!("ekf.{f}: expected {e}, got {g}")))?;
        if mode == SlamMode::Prior && prior.is_none() {
            return Err(EkfSlamError::Input(
                "prior mode needs a depth model (--depth-model FILE or simulated[:seed])".into(),
            ));
        }
        let bf = match (mode, baseline_m) {
            (SlamMode::Stereo, Some(b)) if b > 0.0 => b * intrinsics.fx,
            (SlamMode::Stereo, _) => {
                return Err(EkfSlamError::Input(
                    "stereo mode needs the rig's baseline (the dataset's calibration)".into(),
                ));
            }
            _ => 0.0,
        };
        let vocab = if config.vocabulary.is_empty() {
            crate::place::Vocabulary::builtin()
        } else {
            std::sync::Arc::new(
                crate::place::Vocabulary::load_any(std::path::Path::new(&config.vocabulary))
                    .map_err(|e| EkfSlamError::Input(format!("ekf.vocabulary: {e}")))?,
            )
        };
        let ransac = OnePointRansac {
            hypotheses: config.ransac_hypotheses,
            inlier_px: config.ransac_inlier_px,
            seed: config.seed,
            ..OnePointRansac::default()
        };
        let loops = LoopCloser::new(vocab, intrinsics, mode, &config);
        Ok(Self {
            extractor: OrbExtractor::new(config.orb())?,
            config,
            mode,
            intrinsics,
            size,
            bf,
            prior,
            ransac,
            filter: None,
            out_from_world: Se3::IDENTITY,
            tracks: BTreeMap::new(),
            retired_lengths: Vec::new(),
            retired_points: Vec::new(),
            last_tstamp: None,
            poses: Vec::new(),
            frame_keyframe: Vec::new(),
            loops,
            lost: Vec::new(),
            counts: EkfFrameCounts::default(),
            stages: EkfStageSecs::default(),
            frames: 0,
            lost_in_row: 0,
            restarts: Vec::new(),
        })
    }

    /// The filter, once the first frame has started it.
    pub fn filter(&self) -> Option<&Filter> {
        self.filter.as_ref()
    }

    /// A filter with the camera at `world_from_cam` (known to [`INITIAL_POSE_STD`]), its
    /// velocities at zero with the configured prior and no landmarks.
    fn new_filter(&self, world_from_cam: Se3) -> Result<Filter, EkfSlamError> {
        let c = &self.config;
        let initial = InitialState {
            world_from_cam,
            position_std: INITIAL_POSE_STD,
            rotation_std: INITIAL_POSE_STD,
            velocity_std: match c.motion_model {
                MotionKind::Cv6 => c.initial_velocity_std_m_s,
                MotionKind::Cvtr => c.initial_speed_std_m_s,
            },
            angular_velocity_std: c.initial_angular_velocity_std_rad_s,
        };
        Ok(Filter::new(self.motion_model(), &initial)?)
    }

    fn motion_model(&self) -> MotionModel {
        let c = &self.config;
        match c.motion_model {
            MotionKind::Cv6 => MotionModel::Cv6(Cv6Noise {
                accel_std: c.accel_std_m_s2,
                angular_accel_std: c.angular_accel_std_rad_s2,
            }),
            MotionKind::Cvtr => MotionModel::Cvtr {
                noise: CvtrNoise {
                    accel_std: c.forward_accel_std_m_s2,
                    yaw_accel_std: c.yaw_accel_std_rad_s2,
                },
                vehicle_from_cam: c.vehicle_from_cam(),
            },
        }
    }

    /// The inverse depth and its standard deviation of a keypoint with depth `z` (metres,
    /// 0 = unknown) in this mode.
    fn inverse_depth(&self, z: f32) -> (f64, f64) {
        let c = &self.config;
        let z = f64::from(z);
        if !(z.is_finite() && z > 0.0 && z <= c.max_init_depth_m) {
            return (c.mono_inverse_depth, c.mono_inverse_depth_std);
        }
        let rho = 1.0 / z;
        let std = match self.mode {
            SlamMode::Rgbd => c.rgbd_depth_rel_std * rho,
            SlamMode::Prior => c.prior_depth_rel_std * rho,
            // ρ = d / bf: σ_ρ = σ_d / bf.
            SlamMode::Stereo => c.stereo_disparity_std_px / self.bf,
            SlamMode::Mono => return (c.mono_inverse_depth, c.mono_inverse_depth_std),
        };
        (rho, std.max(1e-6))
    }

    /// Processes the next frame.
    pub fn track(&mut self, frame: &Frame) -> Result<(), EkfSlamError> {
        if frame.image.dimensions() != self.size {
            return Err(EkfSlamError::Input(format!(
                "frame {}: image is {}x{}, the sequence's is {}x{}",
                frame.index,
                frame.image.width(),
                frame.image.height(),
                self.size.0,
                self.size.1
            )));
        }
        let t0 = Instant::now();
        let grey = image::imageops::grayscale(&frame.image);
        let features = self
            .extractor
            .extract_with_count(&grey, self.config.n_features)?;
        let depths = keypoint_depths(
            frame,
            &grey,
            &features,
            DepthSource {
                mode: self.mode,
                prior: self.prior.as_mut(),
                extractor: &self.extractor,
                requested: self.config.n_features,
                fx: self.intrinsics.fx,
                bf: self.bf,
            },
        )?;
        let colours: Vec<[u8; 3]> = features
            .keypoints
            .iter()
            .map(|kp| {
                let x = (kp.x_px.round().max(0.0) as u32).min(self.size.0 - 1);
                let y = (kp.y_px.round().max(0.0) as u32).min(self.size.1 - 1);
                frame.image.get_pixel(x, y).0
            })
            .collect();
        let grid = FeatureGrid::new(&features.keypoints, self.size.0, self.size.1);
        self.stages.features += t0.elapsed().as_secs_f64();
        self.counts.features.push(features.len());
        let index = self.frames;
        self.frames += 1;

        if self.filter.is_none() {
            self.start(
                frame,
                &features.keypoints,
                &features.descriptors,
                &depths,
                &colours,
            )?;
            return Ok(());
        }

        let t1 = Instant::now();
        let dt = match self.last_tstamp {
            Some(t) if (frame.tstamp_secs - t).is_finite() && frame.tstamp_secs > t => {
                frame.tstamp_secs - t
            }
            _ => FALLBACK_DT_SECS,
        };
        self.last_tstamp = Some(frame.tstamp_secs);
        let filter = self.filter.as_mut().expect("started above");
        filter.predict(dt);
        self.stages.predict += t1.elapsed().as_secs_f64();

        let t2 = Instant::now();
        let search = self.search(&features.keypoints, &features.descriptors, &grid);
        self.stages.search += t2.elapsed().as_secs_f64();

        let t3 = Instant::now();
        let filter = self.filter.as_mut().expect("started above");
        let (matched, rejected) = if search.matches.is_empty() {
            (Vec::new(), 0)
        } else {
            let candidates: Vec<Observation> = search
                .matches
                .iter()
                .map(|&(id, k)| Observation {
                    id,
                    uv: keypoint_uv(&features.keypoints[k]),
                })
                .collect();
            let report = one_point_ransac_update(
                filter,
                &candidates,
                &self.intrinsics,
                self.config.pixel_std_px,
                &self.ransac,
            )?;
            let mut used = report.low_innovation.clone();
            used.extend(report.rescued.iter().copied());
            (used, report.rejected.len())
        };
        self.stages.update += t3.elapsed().as_secs_f64();

        let t4 = Instant::now();
        for id in &search.searched {
            if let Some(t) = self.tracks.get_mut(id) {
                t.searches += 1;
                t.unseen = 0;
            }
        }
        for &(id, k) in &search.matches {
            if !matched.contains(&id) {
                continue;
            }
            if let Some(t) = self.tracks.get_mut(&id) {
                t.matches += 1;
                t.last_matched = index;
                if self.config.refresh_descriptors {
                    t.descriptor = features.descriptors[k];
                }
            }
        }
        for id in &search.out_of_view {
            if let Some(t) = self.tracks.get_mut(id) {
                t.unseen += 1;
            }
        }
        let used_keypoints: Vec<usize> = search
            .matches
            .iter()
            .filter(|(id, _)| matched.contains(id))
            .map(|&(_, k)| k)
            .collect();
        let filter = self.filter.as_mut().expect("started above");
        filter.convert_linear_landmarks(self.config.linearity_threshold);
        self.remove_bad_landmarks();
        let added = if search.searched.len() < self.config.target_visible {
            self.add_landmarks(
                index,
                &features.keypoints,
                &features.descriptors,
                &depths,
                &colours,
                &search.predicted_uv,
                &used_keypoints,
            )?
        } else {
            0
        };
        self.stages.map += t4.elapsed().as_secs_f64();

        if matched.len() < self.config.min_matches {
            self.lost.push(frame.index);
            self.lost_in_row += 1;
        } else {
            self.lost_in_row = 0;
        }
        if self.config.restart_after_lost > 0 && self.lost_in_row >= self.config.restart_after_lost
        {
            self.restart(
                index,
                &features.keypoints,
                &features.descriptors,
                &depths,
                &colours,
            )?;
        }
        let filter = self.filter.as_ref().expect("started above");
        let world_from_cam = filter.world_from_cam();
        self.counts.landmarks.push(filter.num_landmarks());
        self.counts.searched.push(search.searched.len());
        self.counts.candidates.push(search.matches.len());
        self.counts.matched.push(matched.len());
        self.counts.rejected.push(rejected);
        self.counts.added.push(added);
        self.counts.mean_search_px.push(search.mean_half_axis_px);
        self.poses.push((frame.tstamp_secs, world_from_cam));

        let t5 = Instant::now();
        self.history(frame, &features.keypoints, &features.descriptors, &depths)?;
        self.stages.loop_closing += t5.elapsed().as_secs_f64();
        Ok(())
    }

    /// The first frame: the filter starts at the first camera with the frame's landmarks.
    fn start(
        &mut self,
        frame: &Frame,
        keypoints: &[KeyPoint],
        descriptors: &[Descriptor],
        depths: &[f32],
        colours: &[[u8; 3]],
    ) -> Result<(), EkfSlamError> {
        let world_from_cam = match self.config.motion_model {
            MotionKind::Cv6 => Se3::IDENTITY,
            MotionKind::Cvtr => self.config.vehicle_from_cam(),
        };
        self.out_from_world = world_from_cam.inverse();
        self.filter = Some(self.new_filter(world_from_cam)?);
        self.last_tstamp = Some(frame.tstamp_secs);
        let added = self.add_landmarks(0, keypoints, descriptors, depths, colours, &[], &[])?;
        let filter = self.filter.as_ref().expect("set above");
        self.counts.landmarks.push(filter.num_landmarks());
        self.counts.searched.push(0);
        self.counts.candidates.push(0);
        self.counts.matched.push(0);
        self.counts.rejected.push(0);
        self.counts.added.push(added);
        self.counts.mean_search_px.push(0.0);
        self.poses.push((frame.tstamp_secs, world_from_cam));
        self.history(frame, keypoints, descriptors, depths)?;
        Ok(())
    }

    /// Starts the filter again at its current pose after `restart_after_lost` lost frames in
    /// a row: the landmarks leave, the velocities return to their prior, and the frame's
    /// keypoints become the new landmarks.
    fn restart(
        &mut self,
        index: usize,
        keypoints: &[KeyPoint],
        descriptors: &[Descriptor],
        depths: &[f32],
        colours: &[[u8; 3]],
    ) -> Result<(), EkfSlamError> {
        let Some(filter) = self.filter.as_ref() else {
            return Ok(());
        };
        let world_from_cam = filter.world_from_cam();
        for id in filter.landmark_ids() {
            self.retire(id);
        }
        self.filter = Some(self.new_filter(world_from_cam)?);
        let added = self.add_landmarks(index, keypoints, descriptors, depths, colours, &[], &[])?;
        if let Some(a) = self.counts.added.last_mut() {
            *a += added;
        }
        self.lost_in_row = 0;
        self.restarts.push(index);
        tracing::debug!(frame = index, "filter restarted after lost frames");
        Ok(())
    }

    /// Step 3 of the module docs.
    fn search(
        &self,
        keypoints: &[KeyPoint],
        descriptors: &[Descriptor],
        grid: &FeatureGrid,
    ) -> SearchResult {
        let filter = self.filter.as_ref().expect("started before the search");
        let chi2 = self.config.gate_chi2();
        let (w, h) = (f64::from(self.size.0), f64::from(self.size.1));
        let mut out = SearchResult::default();
        // Per keypoint: the landmark holding it and the distance.
        let mut owner: BTreeMap<usize, (LandmarkId, u32)> = BTreeMap::new();
        let mut half_axes = 0.0;
        for id in filter.landmark_ids() {
            let Some(track) = self.tracks.get(&id) else {
                continue;
            };
            let Some(pred) =
                filter.predict_observation(id, &self.intrinsics, self.config.pixel_std_px)
            else {
                out.out_of_view.push(id);
                continue;
            };
            let uv = pred.uv;
            if !(uv.x >= 0.0 && uv.y >= 0.0 && uv.x <= w - 1.0 && uv.y <= h - 1.0) {
                out.out_of_view.push(id);
                continue;
            }
            out.predicted_uv.push(uv);
            let s = pred.innovation_cov;
            let det = s[0][0] * s[1][1] - s[0][1] * s[1][0];
            if !(det.is_finite() && det > 0.0) {
                continue;
            }
            // The larger eigenvalue of S: the ellipse's larger half-axis is √(χ² λ).
            let tr = s[0][0] + s[1][1];
            let lambda = 0.5 * (tr + (tr * tr - 4.0 * det).max(0.0).sqrt());
            // Ellipses larger than `max_search_px` are searched in the window of that size
            // (the gate still applies inside it).
            let half_axis = (chi2 * lambda).sqrt().min(self.config.max_search_px);
            out.searched.push(id);
            half_axes += half_axis;
            let inv = [
                [s[1][1] / det, -s[0][1] / det],
                [-s[1][0] / det, s[0][0] / det],
            ];
            let in_box = grid.in_area(
                keypoints,
                uv.x as f32,
                uv.y as f32,
                half_axis as f32,
                0,
                u8::MAX,
            );
            let mut best: Option<(usize, u32)> = None;
            let mut second = u32::MAX;
            for k in in_box {
                let d = keypoint_uv(&keypoints[k]) - uv;
                let m2 = d.x * (inv[0][0] * d.x + inv[0][1] * d.y)
                    + d.y * (inv[1][0] * d.x + inv[1][1] * d.y);
                if m2 > chi2 {
                    continue;
                }
                let dist = hamming_distance(&track.descriptor, &descriptors[k]);
                match best {
                    Some((_, b)) if dist >= b => second = second.min(dist),
                    Some((_, b)) => {
                        second = b;
                        best = Some((k, dist));
                    }
                    None => best = Some((k, dist)),
                }
            }
            let Some((k, dist)) = best else {
                continue;
            };
            if dist > self.config.max_hamming
                || (second != u32::MAX && dist as f32 >= self.config.match_ratio * second as f32)
            {
                continue;
            }
            match owner.get(&k) {
                Some(&(_, d)) if d <= dist => {}
                _ => {
                    owner.insert(k, (id, dist));
                }
            }
        }
        out.matches = owner.into_iter().map(|(k, (id, _))| (id, k)).collect();
        out.matches.sort_unstable_by_key(|&(id, _)| id);
        if !out.searched.is_empty() {
            out.mean_half_axis_px = half_axes / out.searched.len() as f64;
        }
        out
    }

    /// Removes the landmarks that match too rarely or stay out of view.
    fn remove_bad_landmarks(&mut self) {
        let c = &self.config;
        let bad: Vec<LandmarkId> = self
            .tracks
            .iter()
            .filter(|(_, t)| {
                (t.searches >= c.min_searches
                    && (t.matches as f64) < c.min_match_ratio * t.searches as f64)
                    || t.unseen > MAX_FRAMES_UNSEEN
            })
            .map(|(&id, _)| id)
            .collect();
        for id in bad {
            self.retire(id);
        }
    }

    /// Takes landmark `id` out of the state, keeping its point and its track length.
    fn retire(&mut self, id: LandmarkId) {
        let Some(filter) = self.filter.as_mut() else {
            return;
        };
        if let Some(track) = self.tracks.remove(&id) {
            if let Some(p) = well_located(filter, id) {
                self.retired_points.push((p, track.colour));
            }
            self.retired_lengths.push(track.matches);
        }
        filter.remove_landmark(id);
    }

    /// Step 5's addition: the strongest free keypoints become landmarks. Returns how many.
    #[allow(clippy::too_many_arguments)]
    fn add_landmarks(
        &mut self,
        index: usize,
        keypoints: &[KeyPoint],
        descriptors: &[Descriptor],
        depths: &[f32],
        colours: &[[u8; 3]],
        predicted: &[DVec2],
        used: &[usize],
    ) -> Result<usize, EkfSlamError> {
        let c = self.config.clone();
        let (w, h) = (self.size.0 as f32, self.size.1 as f32);
        let spacing2 = f64::from(c.new_landmark_spacing_px * c.new_landmark_spacing_px);
        let mut order: Vec<usize> = (0..keypoints.len())
            .filter(|k| !used.contains(k))
            .filter(|&k| {
                let kp = &keypoints[k];
                kp.x_px >= BORDER_PX
                    && kp.y_px >= BORDER_PX
                    && kp.x_px <= w - 1.0 - BORDER_PX
                    && kp.y_px <= h - 1.0 - BORDER_PX
            })
            .collect();
        // Strongest first; with depth before without in the modes that have depth.
        order.sort_by(|&a, &b| {
            let has = |k: usize| depths[k] > 0.0;
            has(b)
                .cmp(&has(a))
                .then(keypoints[b].response.total_cmp(&keypoints[a].response))
                .then(a.cmp(&b))
        });
        let mut taken: Vec<DVec2> = predicted.to_vec();
        let mut added = 0;
        for k in order {
            if added >= c.max_new_per_frame {
                break;
            }
            let uv = keypoint_uv(&keypoints[k]);
            if taken.iter().any(|p| (*p - uv).length_squared() < spacing2) {
                continue;
            }
            self.make_room();
            let (rho, rho_std) = self.inverse_depth(depths[k]);
            let filter = self
                .filter
                .as_mut()
                .expect("started before adding landmarks");
            let id = filter.add_landmark(uv, &self.intrinsics, rho, rho_std, c.pixel_std_px)?;
            self.tracks.insert(
                id,
                Track {
                    descriptor: descriptors[k],
                    colour: colours[k],
                    searches: 0,
                    matches: 0,
                    last_matched: index,
                    unseen: 0,
                },
            );
            taken.push(uv);
            added += 1;
        }
        Ok(added)
    }

    /// Frees a slot when the state holds `max_landmarks`: the least recently matched
    /// landmark leaves.
    fn make_room(&mut self) {
        while self.tracks.len() >= self.config.max_landmarks {
            let Some(oldest) = self
                .tracks
                .iter()
                .min_by_key(|(id, t)| (t.last_matched, **id))
                .map(|(&id, _)| id)
            else {
                return;
            };
            self.retire(oldest);
        }
    }

    /// Step 6: the keyframe history and loop closure.
    fn history(
        &mut self,
        frame: &Frame,
        keypoints: &[KeyPoint],
        descriptors: &[Descriptor],
        depths: &[f32],
    ) -> Result<(), EkfSlamError> {
        let frame_pos = self.poses.len() - 1;
        let world_from_cam = self.poses[frame_pos].1;
        let keyframe = self.loops.consider(
            frame.index,
            frame.tstamp_secs,
            &world_from_cam,
            keypoints,
            descriptors,
            depths,
        );
        let last = self.loops.last_keyframe();
        self.frame_keyframe.push(last);
        if let Some(correction) = keyframe {
            // Every frame takes the correction of the keyframe before it; the filter's
            // state moves with the current camera.
            for (i, pose) in self.poses.iter_mut().enumerate() {
                if let Some(k) = self.frame_keyframe[i] {
                    pose.1 = correction.corrections[k] * pose.1;
                }
            }
            // The vehicle model's state lives on the ground plane: it takes the correction's
            // yaw and ground-plane translation.
            let current = match self.config.motion_model {
                MotionKind::Cv6 => correction.current,
                MotionKind::Cvtr => planar_part(&correction.current),
            };
            if let Some(filter) = self.filter.as_mut() {
                filter.transform_world(&current)?;
            }
        }
        Ok(())
    }

    /// Ends the run.
    pub fn finish(mut self) -> EkfResult {
        let mut points = PointCloud::default();
        if let Some(filter) = self.filter.as_ref() {
            for (id, track) in &self.tracks {
                if let Some(p) = well_located(filter, *id) {
                    self.retired_points.push((p, track.colour));
                }
                self.retired_lengths.push(track.matches);
            }
        }
        for (p, colour) in &self.retired_points {
            let q = self.out_from_world.act(*p);
            points.points.push(q.as_vec3().to_array());
            points.colors.push(*colour);
        }
        let out = self.out_from_world;
        let mut trajectory = Trajectory::new();
        for (t, pose) in &self.poses {
            trajectory.push(*t, out * *pose);
        }
        let mut keyframes = Trajectory::new();
        for (t, pose) in self.loops.keyframe_poses() {
            keyframes.push(t, out * pose);
        }
        let mut lengths = self.retired_lengths.clone();
        lengths.sort_unstable();
        let n = lengths.len();
        let retention = Retention {
            landmarks: n,
            over_20_frames: if n == 0 {
                0.0
            } else {
                lengths.iter().filter(|&&l| l > RETENTION_FRAMES).count() as f64 / n as f64
            },
            median_matched_frames: if n == 0 {
                0.0
            } else if n % 2 == 1 {
                lengths[n / 2] as f64
            } else {
                0.5 * (lengths[n / 2 - 1] + lengths[n / 2]) as f64
            },
            mean_matched_frames: if n == 0 {
                0.0
            } else {
                lengths.iter().sum::<usize>() as f64 / n as f64
            },
        };
        EkfResult {
            trajectory,
            keyframes,
            points,
            frames: self.frames,
            lost_frames: self.lost,
            counts: self.counts,
            stages: self.stages,
            retention,
            loops: self.loops.closures().to_vec(),
            restarts: self.restarts,
            motion_model: self.config.motion_model,
        }
    }
}

/// The planar part of `t` in a z-up world: its yaw about z and its x, y translation.
fn planar_part(t: &Se3) -> Se3 {
    let r = t.rotation.matrix();
    let yaw = r.x_axis.y.atan2(r.x_axis.x);
    let rotation = crate::geometry::So3::exp(DVec3::new(0.0, 0.0, yaw));
    Se3::new(rotation, DVec3::new(t.translation.x, t.translation.y, 0.0))
}

/// Linearity index below which an inverse-depth landmark's point goes into the cloud.
const CLOUD_MAX_LINEARITY: f64 = 1.0;

/// The world point of landmark `id` when it is located well enough for the cloud: Euclidean,
/// or inverse depth with a linearity index below [`CLOUD_MAX_LINEARITY`].
fn well_located(filter: &Filter, id: LandmarkId) -> Option<DVec3> {
    let euclidean = filter.landmark_is_inverse_depth(id) == Some(false);
    let linear = filter
        .linearity_index(id)
        .is_some_and(|l| l < CLOUD_MAX_LINEARITY);
    (euclidean || linear)
        .then(|| filter.landmark_world(id))
        .flatten()
        .filter(|p| p.is_finite())
}

/// A keypoint's position as the filter's measurement.
fn keypoint_uv(kp: &KeyPoint) -> DVec2 {
    DVec2::new(f64::from(kp.x_px), f64::from(kp.y_px))
}

/// What the search of one frame found.
#[derive(Default)]
struct SearchResult {
    /// `(landmark, keypoint)` matches, by landmark.
    matches: Vec<(LandmarkId, usize)>,
    /// Landmarks predicted in view.
    searched: Vec<LandmarkId>,
    /// Landmarks predicted out of view (or behind the camera).
    out_of_view: Vec<LandmarkId>,
    /// Predicted positions of the landmarks in view.
    predicted_uv: Vec<DVec2>,
    /// Mean larger half-axis of the searched ellipses, pixels.
    mean_half_axis_px: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_planar_part_keeps_yaw_and_ground_translation() {
        let t = Se3::new(
            crate::geometry::So3::exp(DVec3::new(0.01, -0.02, 0.7)),
            DVec3::new(1.0, -2.0, 0.3),
        );
        let p = planar_part(&t);
        assert!(crate::ekf::motion::planar_pose(&p).is_ok());
        let (x, y, yaw) = crate::ekf::motion::planar_pose(&p).unwrap();
        assert_eq!((x, y), (1.0, -2.0));
        // The yaw of the heading of t's x axis.
        let h = t.rotation.act(DVec3::X);
        assert!((yaw - h.y.atan2(h.x)).abs() < 1e-12);
    }
}
