//! Settings of the filter pipeline (`[ekf]` in a configuration file, used with
//! `--pipeline ekf`).
//!
//! The defaults follow MonoDepth-vSLAM (seed 001: ORB features, a constant-velocity motion
//! model, covariance-gated search) and the inverse-depth EKF of Civera, Davison & Montiel
//! (T-RO 2008: the initial inverse depth and its uncertainty of an undelayed monocular point,
//! the linearity threshold 0.1) with its 1-point RANSAC (Civera et al., JFR 2010: the
//! low-innovation threshold, the χ² rescue of high-innovation matches).

use crate::geometry::Se3;

/// The motion model of the filter's camera block.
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
pub enum MotionKind {
    /// A 6-DoF constant-velocity model for hand-held and flying cameras (Davison's impulse
    /// model: linear and angular velocity kept, white accelerations as noise).
    #[default]
    Cv6,
    /// The seed's planar constant-velocity-and-turn-rate model of an Ackermann vehicle,
    /// state `[x, y, θ, v, ω]`, with the camera mounted on the vehicle (`vehicle_from_cam`).
    Cvtr,
}

impl MotionKind {
    /// The name the CLI and the configuration use.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Cv6 => "cv6",
            Self::Cvtr => "cvtr",
        }
    }
}

impl std::str::FromStr for MotionKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "cv6" => Ok(Self::Cv6),
            "cvtr" => Ok(Self::Cvtr),
            other => Err(format!("motion model `{other}`: expected cv6 or cvtr")),
        }
    }
}

/// `vehicle_from_cam` of a forward-looking camera 1.65 m above the ground (KITTI's camera
/// height) as `[t, q_xyzw]`: the vehicle frame is x forward, y left, z up; the camera's
/// z axis (forward) is the vehicle's x, its x axis (right) the vehicle's −y and its y axis
/// (down) the vehicle's −z.
pub const DEFAULT_VEHICLE_FROM_CAM: [f64; 7] = [0.0, 0.0, 1.65, -0.5, 0.5, -0.5, 0.5];

/// Settings of the filter pipeline.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(default, deny_unknown_fields)]
pub struct EkfConfig {
    /// Motion model: `cv6` (6-DoF constant velocity, default) or `cvtr` (planar constant
    /// velocity and turn rate of a vehicle, seed 001).
    pub motion_model: MotionKind,
    /// `cv6`: spectral density of the white linear acceleration, m/s² per √Hz (the
    /// velocity's standard deviation grows by this times `√dt` over an interval `dt`).
    /// Default 0.8 (Civera 2008's 4 m/s² impulse at 30 Hz).
    pub accel_std_m_s2: f64,
    /// `cv6`: the same of the angular acceleration, rad/s² per √Hz. Default 1.
    pub angular_accel_std_rad_s2: f64,
    /// `cvtr`: the same of the forward acceleration, m/s² per √Hz. Default 2.
    pub forward_accel_std_m_s2: f64,
    /// `cvtr`: the same of the yaw acceleration, rad/s² per √Hz. Default 0.5.
    pub yaw_accel_std_rad_s2: f64,
    /// `cvtr`: the camera's mounting on the vehicle, `vehicle_from_cam` as `[t, q_xyzw]`
    /// (vehicle frame x forward, y left, z up, on the ground). Default
    /// [`DEFAULT_VEHICLE_FROM_CAM`]: forward-looking, 1.65 m up.
    pub vehicle_from_cam: [f64; 7],
    /// ORB features extracted per frame. Default 800.
    pub n_features: usize,
    /// ORB pyramid levels. Default 4 (the search is local: scale changes between frames are
    /// small).
    pub n_levels: usize,
    /// ORB pyramid scale between levels. Default 1.2.
    pub scale_factor: f32,
    /// Most landmarks in the filter state; the least recently matched leave first, so the
    /// cost per frame stays bounded. Default 100.
    pub max_landmarks: usize,
    /// New landmarks are added while fewer than this many are predicted in view. Default 40.
    pub target_visible: usize,
    /// Most landmarks added per frame. Default 20.
    pub max_new_per_frame: usize,
    /// New landmarks keep this distance from every predicted landmark and from each other,
    /// pixels. Default 20.
    pub new_landmark_spacing_px: f32,
    /// Standard deviation of a feature's image position, pixels at pyramid level 0 (times
    /// the level's scale). Default 1.
    pub pixel_std_px: f64,
    /// Probability of the search ellipse (`χ²` gate with 2 degrees of freedom on the
    /// innovation `S = H P Hᵀ + R`). Default 0.99 (`χ² = 9.21`).
    pub gate_probability: f64,
    /// Largest half-axis of a search window, pixels: a larger ellipse is searched only
    /// within this distance of its centre. Default 60.
    pub max_search_px: f64,
    /// Largest descriptor distance of a match, bits of 256. Default 60.
    pub max_hamming: u32,
    /// A match's best distance must be below this fraction of the second best in its
    /// ellipse. Default 0.9.
    pub match_ratio: f32,
    /// 1-point RANSAC: the most hypotheses. Default 100.
    pub ransac_hypotheses: usize,
    /// 1-point RANSAC: a match is a low-innovation inlier of a hypothesis within this many
    /// pixels. Default 2.
    pub ransac_inlier_px: f64,
    /// Monocular points without a depth: the initial inverse depth, 1/m. Default 0.5.
    pub mono_inverse_depth: f64,
    /// Monocular points without a depth: the standard deviation of the initial inverse
    /// depth, 1/m. Default 0.5 (Civera 2008: the 95 % region reaches infinity).
    pub mono_inverse_depth_std: f64,
    /// Depth from a sensor (rgbd): relative standard deviation of the depth. Default 0.03.
    pub rgbd_depth_rel_std: f64,
    /// Depth from a depth network (prior): relative standard deviation of the depth.
    /// Default 0.15.
    pub prior_depth_rel_std: f64,
    /// Depth from stereo: standard deviation of the disparity, pixels. Default 0.5.
    pub stereo_disparity_std_px: f64,
    /// Points deeper than this are initialised as monocular points (the depth, if any, is
    /// ignored), metres. Default 40.
    pub max_init_depth_m: f64,
    /// Inverse-depth landmarks become Euclidean below this linearity index (Civera 2008
    /// §VI). Default 0.1.
    pub linearity_threshold: f64,
    /// A landmark is removed when it was matched in fewer than this fraction of the frames
    /// it was searched in, once searched `min_searches` times. Default 0.5 (Davison's
    /// MonoSLAM).
    pub min_match_ratio: f64,
    /// See `min_match_ratio`. Default 10.
    pub min_searches: usize,
    /// `cv6`: standard deviation of the first camera's velocity, m/s (the prior of the
    /// velocity state, which starts at zero). Default 0.1.
    pub initial_velocity_std_m_s: f64,
    /// `cvtr`: standard deviation of the vehicle's first forward speed, m/s (it starts at
    /// zero; a vehicle may already be moving). Default 10.
    pub initial_speed_std_m_s: f64,
    /// Standard deviation of the first camera's angular velocity, rad/s. Default 0.2.
    pub initial_angular_velocity_std_rad_s: f64,
    /// Frames tracked with fewer than this many matches count as lost. Default 8.
    pub min_matches: usize,
    /// After this many lost frames in a row the filter starts again at its current pose
    /// with the frame's keypoints as landmarks (0: never). Default 3.
    pub restart_after_lost: usize,
    /// A matched landmark takes the descriptor it was matched with (false: it keeps the
    /// one it was first seen with). Default false.
    pub refresh_descriptors: bool,
    /// A keyframe of the history (the pose graph of loop closure, `keyframes.tum`) is kept
    /// when the camera has moved this far from the last one, metres … Default 0.3.
    pub keyframe_translation_m: f64,
    /// … or turned this far, degrees. Default 15.
    pub keyframe_rotation_deg: f64,
    /// Close loops with the place recognition (bag of words, [`crate::place`]). Default
    /// true.
    pub loop_closing: bool,
    /// Bag-of-words vocabulary file (densa binary or ORB-SLAM text); empty: the built-in
    /// vocabulary. Default empty.
    pub vocabulary: String,
    /// Seed of the 1-point RANSAC.
    pub seed: u64,
}

impl Default for EkfConfig {
    fn default() -> Self {
        Self {
            motion_model: MotionKind::Cv6,
            accel_std_m_s2: 0.8,
            angular_accel_std_rad_s2: 1.0,
            forward_accel_std_m_s2: 2.0,
            yaw_accel_std_rad_s2: 0.5,
            vehicle_from_cam: DEFAULT_VEHICLE_FROM_CAM,
            n_features: 800,
            n_levels: 4,
            scale_factor: 1.2,
            max_landmarks: 100,
            target_visible: 40,
            max_new_per_frame: 20,
            new_landmark_spacing_px: 20.0,
            pixel_std_px: 1.0,
            gate_probability: 0.99,
            max_search_px: 60.0,
            max_hamming: 60,
            match_ratio: 0.9,
            ransac_hypotheses: 100,
            ransac_inlier_px: 2.0,
            mono_inverse_depth: 0.5,
            mono_inverse_depth_std: 0.5,
            rgbd_depth_rel_std: 0.03,
            prior_depth_rel_std: 0.15,
            stereo_disparity_std_px: 0.5,
            max_init_depth_m: 40.0,
            linearity_threshold: 0.1,
            min_match_ratio: 0.5,
            min_searches: 10,
            initial_velocity_std_m_s: 0.1,
            initial_speed_std_m_s: 10.0,
            initial_angular_velocity_std_rad_s: 0.2,
            min_matches: 8,
            restart_after_lost: 3,
            refresh_descriptors: false,
            keyframe_translation_m: 0.3,
            keyframe_rotation_deg: 15.0,
            loop_closing: true,
            vocabulary: String::new(),
            seed: 0,
        }
    }
}

impl EkfConfig {
    /// `vehicle_from_cam` as a pose.
    pub fn vehicle_from_cam(&self) -> Se3 {
        Se3::from_storage(self.vehicle_from_cam)
    }

    /// The ORB extractor's settings.
    pub fn orb(&self) -> crate::sparse::OrbConfig {
        crate::sparse::OrbConfig {
            n_features: self.n_features,
            scale_factor: self.scale_factor,
            n_levels: self.n_levels,
            ..crate::sparse::OrbConfig::default()
        }
    }

    /// Checks every field: `Err((field, expected, got))`.
    pub fn check(&self) -> Result<(), (&'static str, &'static str, String)> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if let Err(e) = self.orb().validate() {
            return Err((
                "n_features, n_levels, scale_factor",
                "a valid extractor configuration",
                e.to_string(),
            ));
        }
        for (field, v) in [
            ("accel_std_m_s2", self.accel_std_m_s2),
            ("angular_accel_std_rad_s2", self.angular_accel_std_rad_s2),
            ("forward_accel_std_m_s2", self.forward_accel_std_m_s2),
            ("yaw_accel_std_rad_s2", self.yaw_accel_std_rad_s2),
            ("pixel_std_px", self.pixel_std_px),
            ("max_search_px", self.max_search_px),
            ("ransac_inlier_px", self.ransac_inlier_px),
            ("mono_inverse_depth", self.mono_inverse_depth),
            ("mono_inverse_depth_std", self.mono_inverse_depth_std),
            ("rgbd_depth_rel_std", self.rgbd_depth_rel_std),
            ("prior_depth_rel_std", self.prior_depth_rel_std),
            ("stereo_disparity_std_px", self.stereo_disparity_std_px),
            ("max_init_depth_m", self.max_init_depth_m),
            ("linearity_threshold", self.linearity_threshold),
            ("initial_velocity_std_m_s", self.initial_velocity_std_m_s),
            ("initial_speed_std_m_s", self.initial_speed_std_m_s),
            (
                "initial_angular_velocity_std_rad_s",
                self.initial_angular_velocity_std_rad_s,
            ),
            ("keyframe_translation_m", self.keyframe_translation_m),
            ("keyframe_rotation_deg", self.keyframe_rotation_deg),
        ] {
            if !positive(v) {
                return Err((field, "a positive number", v.to_string()));
            }
        }
        let q = &self.vehicle_from_cam[3..];
        let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !self.vehicle_from_cam.iter().all(|v| v.is_finite()) || (norm - 1.0).abs() > 1e-6 {
            return Err((
                "vehicle_from_cam",
                "[tx, ty, tz, qx, qy, qz, qw] with a unit quaternion",
                format!("{:?}", self.vehicle_from_cam),
            ));
        }
        if !(self.gate_probability > 0.0 && self.gate_probability < 1.0) {
            return Err((
                "gate_probability",
                "a probability in (0, 1)",
                self.gate_probability.to_string(),
            ));
        }
        if !(self.match_ratio > 0.0 && self.match_ratio <= 1.0) {
            return Err((
                "match_ratio",
                "a number in (0, 1]",
                self.match_ratio.to_string(),
            ));
        }
        if !(0.0..=1.0).contains(&self.min_match_ratio) {
            return Err((
                "min_match_ratio",
                "a number in [0, 1]",
                self.min_match_ratio.to_string(),
            ));
        }
        if self.max_hamming == 0 || self.max_hamming > 256 {
            return Err(("max_hamming", "1..=256 bits", self.max_hamming.to_string()));
        }
        for (field, v, min) in [
            ("max_landmarks", self.max_landmarks, 3),
            ("target_visible", self.target_visible, 3),
            ("max_new_per_frame", self.max_new_per_frame, 1),
            ("ransac_hypotheses", self.ransac_hypotheses, 1),
            ("min_searches", self.min_searches, 1),
        ] {
            if v < min {
                return Err((field, "a larger count (see its doc)", v.to_string()));
            }
        }
        if self.target_visible > self.max_landmarks {
            return Err((
                "target_visible",
                "at most max_landmarks",
                self.target_visible.to_string(),
            ));
        }
        if !(self.new_landmark_spacing_px.is_finite() && self.new_landmark_spacing_px >= 0.0) {
            return Err((
                "new_landmark_spacing_px",
                "a non-negative number",
                self.new_landmark_spacing_px.to_string(),
            ));
        }
        Ok(())
    }

    /// The χ² threshold of the search ellipse (2 degrees of freedom): `−2 ln(1 − p)`.
    pub fn gate_chi2(&self) -> f64 {
        -2.0 * (1.0 - self.gate_probability).ln()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_pass_their_check_and_bad_values_name_the_field() {
        assert_eq!(EkfConfig::default().check(), Ok(()));
        let c = EkfConfig {
            gate_probability: 1.0,
            ..EkfConfig::default()
        };
        assert_eq!(c.check().unwrap_err().0, "gate_probability");
        let c = EkfConfig {
            vehicle_from_cam: [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 2.0],
            ..EkfConfig::default()
        };
        assert_eq!(c.check().unwrap_err().0, "vehicle_from_cam");
        let c = EkfConfig {
            target_visible: 500,
            ..EkfConfig::default()
        };
        assert_eq!(c.check().unwrap_err().0, "target_visible");
    }

    #[test]
    fn the_gate_is_the_two_dof_chi_square_quantile() {
        let c = EkfConfig::default();
        assert!((c.gate_chi2() - 9.2103).abs() < 1e-3);
    }

    #[test]
    fn the_default_mounting_looks_along_the_vehicle_axis() {
        let v_from_c = EkfConfig::default().vehicle_from_cam();
        let forward = v_from_c.rotation.act(glam::DVec3::Z);
        let right = v_from_c.rotation.act(glam::DVec3::X);
        let down = v_from_c.rotation.act(glam::DVec3::Y);
        assert!((forward - glam::DVec3::X).length() < 1e-12);
        assert!((right + glam::DVec3::Y).length() < 1e-12);
        assert!((down + glam::DVec3::Z).length() < 1e-12);
    }
}
