//! Settings of the sparse pipeline (`[sparse]` in a configuration file, used with
//! `--pipeline sparse`).
//!
//! The defaults are ORB-SLAM2's: its TUM, KITTI and EuRoC settings files for the extractor and
//! the depth threshold, and the constants of its tracking and local mapping (T-RO 2017 §III
//! and §V; ORB-SLAM T-RO 2015 §V and §VI). The per-dataset presets
//! ([`SparseConfig::for_preset`]) change only the feature count and the depth threshold, as
//! ORB-SLAM2's settings files do.

use super::SparseError;
use super::adaptive::AdaptiveFeatureConfig;
use super::orb::OrbConfig;
use super::two_view::TwoViewConfig;

/// Settings of the sparse pipeline.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SparseConfig {
    /// Features per frame at the start (and always, with `adaptive = false`). Default 1000
    /// (ORB-SLAM2's TUM setting); KITTI preset 2000, EuRoC preset 1200.
    pub n_features: usize,
    /// Adapt the feature count to the motion (seed 000 §3.2, eq. 5;
    /// [`crate::sparse::adaptive`]). Default true; false keeps `n_features`.
    pub adaptive: bool,
    /// Fewest features per frame the adaptation goes to. Default 500.
    pub min_features: usize,
    /// Most features per frame the adaptation goes to. Default 2000; KITTI preset 3000.
    pub max_features: usize,
    /// Features added or removed per adaptation step. Default 100.
    pub feature_step: usize,
    /// Camera translation per frame above which the motion is fast, metres. Default 0.03.
    pub fast_translation_m: f64,
    /// Translation per frame below which it may be slow, metres. Default 0.01.
    pub slow_translation_m: f64,
    /// `‖R1 − R0‖_F` per frame above which the motion is fast. Default 0.05 (about 2°).
    pub fast_rotation: f64,
    /// `‖R1 − R0‖_F` per frame below which it may be slow. Default 0.015 (about 0.6°).
    pub slow_rotation: f64,
    /// Consecutive frames of one regime before the count changes. Default 3.
    pub hold_frames: usize,
    /// Pyramid scale between levels. Default 1.2 (ORB-SLAM2).
    pub scale_factor: f32,
    /// Pyramid levels. Default 8 (ORB-SLAM2).
    pub n_levels: usize,
    /// FAST threshold tried first per cell, grey levels. Default 20 (ORB-SLAM2).
    pub ini_th_fast: u8,
    /// FAST threshold of cells where the first finds nothing. Default 7 (ORB-SLAM2).
    pub min_th_fast: u8,
    /// Baseline of the virtual stereo pair that an RGB-D (or depth-prior) keypoint with depth
    /// `z` becomes, metres: its right coordinate is `u − fx·b/z` (ORB-SLAM2's `Camera.bf`
    /// over `fx`; its TUM files use about 0.08). Stereo uses the rig's baseline.
    pub rgbd_baseline_m: f64,
    /// Depths below this many baselines are "close" (ORB-SLAM2's `ThDepth`): a new keyframe
    /// makes points of every close keypoint, and of the nearest far ones up to 100; tracking
    /// fewer than 100 close points asks for a keyframe. Default 40 (TUM); KITTI and EuRoC
    /// presets 35.
    pub close_depth_baselines: f64,
    /// A first frame starts the map (rgbd, stereo, prior) when it has more keypoints than
    /// this, of which at least `init_min_points` have a depth. Default 500 (ORB-SLAM2's
    /// stereo and RGB-D initialisation).
    pub min_init_points: usize,
    /// Search radius of the motion-model tracking, pixels at level 0 times the keypoint's
    /// octave scale. Default 15 (ORB-SLAM2 in mono and RGB-D; stereo uses
    /// `stereo_motion_search_px`).
    pub motion_search_px: f32,
    /// The same in stereo. Default 7 (ORB-SLAM2).
    pub stereo_motion_search_px: f32,
    /// Search radius of the local-map tracking, pixels (times a view-angle factor of 2.5 or 4
    /// and the octave scale). Default 1 (ORB-SLAM2); 3 for the frames just after a
    /// relocalisation.
    pub local_search_px: f32,
    /// Inliers the local-map tracking needs for a frame to count as tracked. Default 30
    /// (ORB-SLAM2; 50 just after a relocalisation).
    pub min_tracked_inliers: usize,
    /// For this many frames after a relocalisation, tracking needs 50 inliers, and no
    /// keyframe is made once the map has more keyframes than this. Default 30 (ORB-SLAM2's
    /// `mMaxFrames`: the frame rate).
    pub relocalisation_frames: usize,
    /// A frame tracking fewer points than this fraction of its reference keyframe's asks for
    /// a keyframe. Default 0.75 (ORB-SLAM2 with depth; mono uses `mono_keyframe_ratio`).
    pub keyframe_ratio: f64,
    /// The same in mono. Default 0.9 (ORB-SLAM2).
    pub mono_keyframe_ratio: f64,
    /// Frames after a keyframe during which another is made only when the tracking is weak
    /// (with depth: under a quarter of the reference keyframe's points, or too few close
    /// points). ORB-SLAM2 makes no keyframe while its local mapper is busy; mapping here
    /// finishes before the next frame, and this gap stands in for the busy time, the same on
    /// every machine. Default 0.
    pub keyframe_min_gap: usize,
    /// Covisible keyframes new points are triangulated with (every mode; depth modes add
    /// the keypoints without depth). Default 10; mono `mono_triangulation_neighbours`.
    pub triangulation_neighbours: usize,
    /// The same in mono. Default 20 (ORB-SLAM2).
    pub mono_triangulation_neighbours: usize,
    /// Levenberg–Marquardt iterations of the local BA with the robust kernel, then without it
    /// and without the outliers. Default 5 and 10 (ORB-SLAM2).
    pub local_ba_iterations: [usize; 2],
    /// Remove keyframes whose points are nearly all seen by three other keyframes at the same
    /// or a finer scale (ORB-SLAM2's 90 %). Default true.
    pub cull_keyframes: bool,
    /// Monocular initialisation ([`crate::sparse::two_view`]): RANSAC iterations of the
    /// homography and fundamental models. Default 200 (ORB-SLAM2).
    pub init_ransac_iterations: usize,
    /// Smallest median parallax of a monocular initialisation, degrees. Default 1.
    pub init_min_parallax_deg: f64,
    /// Points a monocular initialisation must triangulate, and keypoints with depth a first
    /// frame with depth must have. Default 50 (ORB-SLAM2's monocular figure).
    pub init_min_points: usize,
    /// Close loops ([`crate::sparse::loop_closing`]): place recognition over the keyframes,
    /// geometric verification, essential-graph optimisation and a global BA. Default true.
    pub loop_closing: bool,
    /// The place-recognition vocabulary: a densa `.bin` (`densa vocab train`) or ORB-SLAM's
    /// `ORBvoc.txt`. Default empty: the vocabulary built into densa (models/README.md).
    pub vocabulary: String,
    /// Seed of the RANSAC sampling (the run is deterministic for a seed).
    pub seed: u64,
}

impl Default for SparseConfig {
    fn default() -> Self {
        let adaptive = AdaptiveFeatureConfig::default();
        let orb = OrbConfig::default();
        Self {
            n_features: orb.n_features,
            adaptive: true,
            min_features: adaptive.min_features,
            max_features: adaptive.max_features,
            feature_step: adaptive.step,
            fast_translation_m: adaptive.fast_translation_m,
            slow_translation_m: adaptive.slow_translation_m,
            fast_rotation: adaptive.fast_rotation,
            slow_rotation: adaptive.slow_rotation,
            hold_frames: adaptive.hold_frames,
            scale_factor: orb.scale_factor,
            n_levels: orb.n_levels,
            ini_th_fast: orb.ini_th_fast,
            min_th_fast: orb.min_th_fast,
            rgbd_baseline_m: 0.08,
            close_depth_baselines: 40.0,
            min_init_points: 500,
            motion_search_px: 15.0,
            stereo_motion_search_px: 7.0,
            local_search_px: 1.0,
            min_tracked_inliers: 30,
            relocalisation_frames: 30,
            keyframe_ratio: 0.75,
            mono_keyframe_ratio: 0.9,
            keyframe_min_gap: 0,
            triangulation_neighbours: 10,
            mono_triangulation_neighbours: 20,
            local_ba_iterations: [5, 10],
            cull_keyframes: true,
            init_ransac_iterations: 200,
            init_min_parallax_deg: 1.0,
            init_min_points: 50,
            loop_closing: true,
            vocabulary: String::new(),
            seed: 0,
        }
    }
}

impl SparseConfig {
    /// The settings for a dataset preset (`droid`, `tum`, `euroc`, `kitti`): ORB-SLAM2's
    /// feature count and depth threshold of its settings file for that dataset.
    pub fn for_preset(preset: crate::config::Preset) -> Self {
        use crate::config::Preset;
        match preset {
            Preset::Kitti => Self {
                n_features: 2000,
                max_features: 3000,
                close_depth_baselines: 35.0,
                ..Self::default()
            },
            Preset::Euroc => Self {
                n_features: 1200,
                close_depth_baselines: 35.0,
                ..Self::default()
            },
            Preset::Tum | Preset::Droid => Self::default(),
        }
    }

    /// The extractor's settings.
    pub fn orb(&self) -> OrbConfig {
        OrbConfig {
            n_features: self.n_features,
            scale_factor: self.scale_factor,
            n_levels: self.n_levels,
            ini_th_fast: self.ini_th_fast,
            min_th_fast: self.min_th_fast,
        }
    }

    /// The feature count's settings.
    pub fn adaptive_count(&self) -> AdaptiveFeatureConfig {
        AdaptiveFeatureConfig {
            fixed: !self.adaptive,
            min_features: self.min_features.min(self.n_features),
            max_features: self.max_features.max(self.n_features),
            start_features: self.n_features,
            step: self.feature_step,
            fast_translation_m: self.fast_translation_m,
            slow_translation_m: self.slow_translation_m,
            fast_rotation: self.fast_rotation,
            slow_rotation: self.slow_rotation,
            hold_frames: self.hold_frames,
        }
    }

    /// The monocular initialisation's settings.
    pub fn two_view(&self) -> TwoViewConfig {
        TwoViewConfig {
            ransac_iterations: self.init_ransac_iterations,
            min_parallax_deg: self.init_min_parallax_deg,
            min_triangulated: self.init_min_points,
            seed: self.seed,
            ..TwoViewConfig::default()
        }
    }

    /// Checks every field: `Err((field, expected, got))`.
    pub fn check(&self) -> Result<(), (&'static str, &'static str, String)> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if let Err(e) = self.orb().validate() {
            return Err((
                "orb settings",
                "a valid extractor configuration",
                e.to_string(),
            ));
        }
        if let Err(e) = self.adaptive_count().validate() {
            return Err((
                "feature count",
                "a valid feature count configuration",
                e.to_string(),
            ));
        }
        if let Err(e) = self.two_view().validate() {
            return Err((
                "init_*",
                "a valid initialisation configuration",
                e.to_string(),
            ));
        }
        if !positive(self.rgbd_baseline_m) {
            return Err((
                "rgbd_baseline_m",
                "a positive number",
                self.rgbd_baseline_m.to_string(),
            ));
        }
        if !positive(self.close_depth_baselines) {
            return Err((
                "close_depth_baselines",
                "a positive number",
                self.close_depth_baselines.to_string(),
            ));
        }
        if !(self.motion_search_px.is_finite() && self.motion_search_px > 0.0) {
            return Err((
                "motion_search_px",
                "a positive number",
                self.motion_search_px.to_string(),
            ));
        }
        if !(self.local_search_px.is_finite() && self.local_search_px > 0.0) {
            return Err((
                "local_search_px",
                "a positive number",
                self.local_search_px.to_string(),
            ));
        }
        if self.min_tracked_inliers < 3 {
            return Err((
                "min_tracked_inliers",
                "at least 3",
                self.min_tracked_inliers.to_string(),
            ));
        }
        if self.min_init_points < 3 {
            return Err((
                "min_init_points",
                "at least 3",
                self.min_init_points.to_string(),
            ));
        }
        if !(self.stereo_motion_search_px.is_finite() && self.stereo_motion_search_px > 0.0) {
            return Err((
                "stereo_motion_search_px",
                "a positive number",
                self.stereo_motion_search_px.to_string(),
            ));
        }
        for (field, v) in [
            ("keyframe_ratio", self.keyframe_ratio),
            ("mono_keyframe_ratio", self.mono_keyframe_ratio),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                return Err((field, "a number in (0, 1]", v.to_string()));
            }
        }
        if self.local_ba_iterations[0] + self.local_ba_iterations[1] == 0 {
            return Err((
                "local_ba_iterations",
                "at least one iteration",
                "[0, 0]".into(),
            ));
        }
        Ok(())
    }

    /// [`SparseConfig::check`] as a [`SparseError`].
    pub fn validate(&self) -> Result<(), SparseError> {
        self.check()
            .map_err(|(f, e, g)| SparseError::InvalidConfig(format!("{f}: expected {e}, got {g}")))
    }
}
