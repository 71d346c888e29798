//! Deterministic synthetic scenes: a textured room, exact camera poses, RGB, metric depth and a
//! rectified stereo pair, for `densa demo`, tests and benchmarks.
//!
//! # Scene
//! A 4 m x 3 m x 6 m room (x right, **y down**, z forward; floor at `y = +1.5`) with
//! band-limited procedural textures on the walls, floor and objects (crates, a pedestal with a
//! sphere, a floating sphere, a shelf). Two areas are deliberately low-texture: the ceiling and
//! a uniform panel on the back wall ([`scene::PANEL_MIN_M`]..[`scene::PANEL_MAX_M`]). See
//! [`scene`] and [`texture`]. The seed ([`SimConfig::seed`]) drives all colours and textures;
//! the layout and the camera path are fixed by the preset, so the documented bounds hold for
//! every seed.
//!
//! # Cameras
//! - Pinhole, `fx = fy = `[`FOCAL_PER_WIDTH`]` · width`, `cx = (width − 1)/2`,
//!   `cy = (height − 1)/2` (pixel centre of the top-left pixel at (0, 0)); camera frame x right,
//!   y down, z forward.
//! - [`SimScene::pose`] is `world_from_cam` of frame `i` at `t = i / fps` ([`path`]).
//! - Stereo: the right camera sits at `+baseline` along the left camera's x axis with the same
//!   orientation and intrinsics: `right_from_left = translation(−baseline, 0, 0)`, so a point at
//!   depth `z` has disparity `u_left − u_right = fx · baseline / z`.
//!
//! # Images
//! - RGB u8 ([`image::RgbImage`]); colour is `albedo · (ambient + diffuse · max(0, n·l))` for a
//!   fixed directional light: view independent, so brightness constancy holds across views.
//! - Depth ([`DepthMap`]): z-depth along the optical axis, metres, of the pixel-centre ray.
//! - Optional 2x2 supersampling ([`SimConfig::supersample`], default on) for anti-aliasing.
//! - Determinism: same config → bit-identical images (f64 per pixel, no shared state).

pub mod ba_problem;
pub mod dataset;
pub mod noise;
pub mod path;
pub mod render;
pub mod scene;
pub mod texture;

pub use dataset::SimDataset;
pub use render::DepthMap;

use crate::geometry::{Intrinsics, Se3};
use crate::trajectory::Trajectory;
use glam::{DVec2, DVec3};
use image::RgbImage;
use scene::Room;

/// Focal length over image width (a ~64° horizontal field of view, close to a Kinect's).
pub const FOCAL_PER_WIDTH: f64 = 0.8;
/// Largest accepted image side (pixels).
pub const MAX_SIDE_PX: u32 = 8192;
/// Largest accepted stereo baseline (metres): keeps the right camera clear of every surface
/// (the paths keep [`path::MIN_CLEARANCE_M`] from everything).
pub const MAX_BASELINE_M: f64 = 0.3;
/// Default image width (pixels).
pub const DEFAULT_WIDTH_PX: u32 = 320;
/// Default image height (pixels).
pub const DEFAULT_HEIGHT_PX: u32 = 240;
/// Default number of frames.
pub const DEFAULT_FRAMES: usize = 100;
/// Default frame rate (frames per second).
pub const DEFAULT_FPS: f64 = 30.0;
/// Default stereo baseline (metres).
pub const DEFAULT_BASELINE_M: f64 = 0.1;

/// Errors of the synthetic scene generator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A [`SimConfig`] field is out of range.
    #[error("invalid SimConfig.{field}: expected {expected}, got {got}")]
    InvalidConfig {
        /// The field name.
        field: &'static str,
        /// What was expected.
        expected: &'static str,
        /// The value given.
        got: String,
    },
    /// A frame index past the configured number of frames.
    #[error("frame index {index} out of range: the scene has {frames} frames")]
    FrameOutOfRange {
        /// The index asked for.
        index: usize,
        /// The number of frames.
        frames: usize,
    },
    /// A bad argument to a helper.
    #[error("invalid argument {name}: expected {expected}, got {got}")]
    InvalidArgument {
        /// The argument name.
        name: &'static str,
        /// What was expected.
        expected: &'static str,
        /// The value given.
        got: String,
    },
}

/// Camera path presets ([`path`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SimPath {
    /// Hand-held wander in the front half of the room, looking at the textured back half:
    /// translation and rotation all vary smoothly (sums of sinusoids plus a moving look-at).
    #[default]
    Handheld,
    /// An arc around the pedestal sphere, always looking at it.
    Orbit,
    /// The first pose of [`SimPath::Handheld`], held still.
    Static,
}

/// Configuration of a synthetic sequence.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct SimConfig {
    /// Image width, pixels (default [`DEFAULT_WIDTH_PX`]).
    pub width: u32,
    /// Image height, pixels (default [`DEFAULT_HEIGHT_PX`]).
    pub height: u32,
    /// Number of frames (default [`DEFAULT_FRAMES`]).
    pub frames: usize,
    /// Frame rate, frames per second (default [`DEFAULT_FPS`]); frame `i` is at `i / fps`.
    pub fps: f64,
    /// Seed of the textures and colours (default 0).
    pub seed: u64,
    /// Stereo baseline, metres, in `(0, `[`MAX_BASELINE_M`]`]` (default [`DEFAULT_BASELINE_M`]).
    pub baseline_m: f64,
    /// Camera path preset (default [`SimPath::Handheld`]).
    pub path: SimPath,
    /// 2x2 supersampling of the colour images (default on).
    pub supersample: bool,
    /// Rolling-shutter readout time, seconds (default 0: a global shutter). Row `v` of frame
    /// `i` is rendered from the pose at `i/fps + (v + ½ − height/2) · readout_s/height`, so the
    /// middle of the readout is at the frame's timestamp (translation included).
    pub readout_s: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            width: DEFAULT_WIDTH_PX,
            height: DEFAULT_HEIGHT_PX,
            frames: DEFAULT_FRAMES,
            fps: DEFAULT_FPS,
            seed: 0,
            baseline_m: DEFAULT_BASELINE_M,
            path: SimPath::default(),
            supersample: true,
            readout_s: 0.0,
        }
    }
}

impl SimConfig {
    /// Checks every field; the error names the field, what was expected and what was given.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |field, expected, got: String| {
            Err(SimError::InvalidConfig {
                field,
                expected,
                got,
            })
        };
        if self.width == 0 || self.width > MAX_SIDE_PX {
            return bad("width", "1..=8192 pixels", self.width.to_string());
        }
        if self.height == 0 || self.height > MAX_SIDE_PX {
            return bad("height", "1..=8192 pixels", self.height.to_string());
        }
        if self.frames == 0 {
            return bad("frames", "at least 1", self.frames.to_string());
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return bad("fps", "a finite value > 0", self.fps.to_string());
        }
        if !(self.baseline_m.is_finite()
            && self.baseline_m > 0.0
            && self.baseline_m <= MAX_BASELINE_M)
        {
            return bad(
                "baseline_m",
                "a value in (0, 0.3] metres",
                self.baseline_m.to_string(),
            );
        }
        if !crate::io::RowTiming::is_valid_readout_s(self.readout_s) {
            return bad(
                "readout_s",
                "a readout time in [0, 1) seconds",
                self.readout_s.to_string(),
            );
        }
        Ok(())
    }
}

/// What to render besides the left RGB and depth.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RenderOptions {
    /// Also render the right image (and its depth) of the stereo rig.
    pub right: bool,
}

/// One rendered frame.
#[derive(Clone, Debug, PartialEq)]
pub struct SimFrame {
    /// Frame index.
    pub index: usize,
    /// Timestamp, seconds (`index / fps`).
    pub tstamp_secs: f64,
    /// Exact pose of the (left) camera.
    pub world_from_cam: Se3,
    /// Left colour image.
    pub rgb: RgbImage,
    /// Left z-depth, metres.
    pub depth: DepthMap,
    /// Right colour image of the stereo rig, when asked for.
    pub right_rgb: Option<RgbImage>,
    /// Right z-depth, metres, when the right image was asked for.
    pub right_depth: Option<DepthMap>,
}

/// A synthetic sequence: the room, the camera path and the renderer.
#[derive(Clone, Debug)]
pub struct SimScene {
    config: SimConfig,
    intrinsics: Intrinsics,
    room: Room,
    light: DVec3,
}

impl SimScene {
    /// Builds the scene for a validated config.
    pub fn new(config: &SimConfig) -> Result<Self, SimError> {
        config.validate()?;
        let fx = FOCAL_PER_WIDTH * f64::from(config.width);
        let intrinsics = Intrinsics::new(
            fx,
            fx,
            0.5 * (f64::from(config.width) - 1.0),
            0.5 * (f64::from(config.height) - 1.0),
        );
        Ok(Self {
            config: config.clone(),
            intrinsics,
            room: Room::new(config.seed),
            light: texture::light_dir(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.config.frames
    }

    /// Always false: a valid config has at least one frame.
    pub fn is_empty(&self) -> bool {
        self.config.frames == 0
    }

    /// Pinhole intrinsics shared by the left and right cameras.
    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    /// The room geometry and materials.
    pub fn room(&self) -> &Room {
        &self.room
    }

    /// Timestamp of frame `i`, seconds (`i / fps`).
    pub fn timestamp_secs(&self, i: usize) -> f64 {
        i as f64 / self.config.fps
    }

    /// `world_from_cam` at time `t_secs` on the configured path (defined for any time).
    pub fn pose_at_secs(&self, t_secs: f64) -> Se3 {
        match self.config.path {
            SimPath::Handheld => path::handheld(t_secs),
            SimPath::Orbit => path::orbit(t_secs),
            SimPath::Static => path::handheld(0.0),
        }
    }

    /// `world_from_cam` of frame `i` (defined past the last frame too: the path continues).
    pub fn pose(&self, i: usize) -> Se3 {
        self.pose_at_secs(self.timestamp_secs(i))
    }

    /// `right_from_left = translation(−baseline, 0, 0)`.
    pub fn right_from_left(&self) -> Se3 {
        Se3::from_translation(DVec3::new(-self.config.baseline_m, 0.0, 0.0))
    }

    /// Signed distance from a world point to the nearest wall or object (positive in free
    /// space), metres.
    pub fn clearance_m(&self, p_world: DVec3) -> f64 {
        self.room.clearance_m(p_world)
    }

    /// Exact poses of all frames as a trajectory (`world_from_cam`, stamps `i / fps`).
    pub fn ground_truth(&self) -> Trajectory {
        let mut traj = Trajectory::new();
        for i in 0..self.config.frames {
            traj.push(self.timestamp_secs(i), self.pose(i));
        }
        traj
    }

    /// Exact poses of all frames as `(stamp_secs, world_from_cam)` pairs.
    pub fn poses(&self) -> Vec<(f64, Se3)> {
        (0..self.config.frames)
            .map(|i| (self.timestamp_secs(i), self.pose(i)))
            .collect()
    }

    /// Renders RGB and depth of a camera at an arbitrary pose.
    pub fn render_pose(&self, world_from_cam: &Se3) -> (RgbImage, DepthMap) {
        self.render_rows(std::slice::from_ref(world_from_cam))
    }

    /// Row timing of the rendered frames (`None` for a global shutter): row `v` is exposed
    /// `(v − (height − 1)/2) · readout_s/height` after the frame's timestamp.
    pub fn row_timing(&self) -> Option<crate::io::RowTiming> {
        (self.config.readout_s > 0.0).then(|| crate::io::RowTiming {
            secs_per_row: self.config.readout_s / f64::from(self.config.height),
            mid_row: 0.5 * (f64::from(self.config.height) - 1.0),
        })
    }

    /// The per-row `world_from_cam` of frame `i` (one pose for a global shutter).
    fn row_poses(&self, i: usize) -> Vec<Se3> {
        let t = self.timestamp_secs(i);
        match self.row_timing() {
            Some(timing) => (0..self.config.height)
                .map(|v| self.pose_at_secs(t + timing.offset_secs(f64::from(v))))
                .collect(),
            None => vec![self.pose(i)],
        }
    }

    /// Renders with one pose per row (or a single pose for every row).
    fn render_rows(&self, world_from_cam_rows: &[Se3]) -> (RgbImage, DepthMap) {
        render::render_view(
            &self.room,
            self.light,
            self.intrinsics,
            world_from_cam_rows,
            self.config.width,
            self.config.height,
            self.config.supersample,
        )
    }

    /// Renders frame `i` (left RGB and depth).
    pub fn render(&self, i: usize) -> Result<SimFrame, SimError> {
        self.render_with(i, RenderOptions::default())
    }

    /// Renders frame `i` with options (e.g. the right stereo image).
    pub fn render_with(&self, i: usize, options: RenderOptions) -> Result<SimFrame, SimError> {
        if i >= self.config.frames {
            return Err(SimError::FrameOutOfRange {
                index: i,
                frames: self.config.frames,
            });
        }
        let world_from_cam = self.pose(i);
        let rows = self.row_poses(i);
        let (rgb, depth) = self.render_rows(&rows);
        let (right_rgb, right_depth) = if options.right {
            let left_from_right = self.right_from_left().inverse();
            let right_rows: Vec<Se3> = rows.iter().map(|p| *p * left_from_right).collect();
            let (r, d) = self.render_rows(&right_rows);
            (Some(r), Some(d))
        } else {
            (None, None)
        };
        Ok(SimFrame {
            index: i,
            tstamp_secs: self.timestamp_secs(i),
            world_from_cam,
            rgb,
            depth,
            right_rgb,
            right_depth,
        })
    }

    /// World points and colours of every `stride`-th pixel (in x and y) with valid depth, for
    /// point-cloud export: `P_w = world_from_cam · (z · ((u − cx)/fx, (v − cy)/fy, 1))`.
    pub fn points_from_depth(
        &self,
        frame: &SimFrame,
        stride: usize,
    ) -> Result<(Vec<DVec3>, Vec<[u8; 3]>), SimError> {
        if stride == 0 {
            return Err(SimError::InvalidArgument {
                name: "stride",
                expected: "at least 1",
                got: stride.to_string(),
            });
        }
        let depth = &frame.depth;
        if depth.width != frame.rgb.width() || depth.height != frame.rgb.height() {
            return Err(SimError::InvalidArgument {
                name: "frame",
                expected: "rgb and depth of the same size",
                got: format!(
                    "rgb {}x{}, depth {}x{}",
                    frame.rgb.width(),
                    frame.rgb.height(),
                    depth.width,
                    depth.height
                ),
            });
        }
        let mut points = Vec::new();
        let mut colours = Vec::new();
        for y in (0..depth.height).step_by(stride) {
            for x in (0..depth.width).step_by(stride) {
                let z = depth.data[y as usize * depth.width as usize + x as usize];
                if !(z.is_finite() && z > 0.0) {
                    continue;
                }
                let p_cam = self.intrinsics.backproject(
                    DVec2::new(f64::from(x), f64::from(y)),
                    1.0 / f64::from(z),
                    None,
                    None,
                );
                points.push(frame.world_from_cam.act(p_cam));
                colours.push(frame.rgb.get_pixel(x, y).0);
            }
        }
        Ok((points, colours))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_is_valid_and_bad_fields_are_named() {
        SimConfig::default().validate().unwrap();
        let cases: [(SimConfig, &str); 6] = [
            (
                SimConfig {
                    width: 0,
                    ..Default::default()
                },
                "width",
            ),
            (
                SimConfig {
                    height: 0,
                    ..Default::default()
                },
                "height",
            ),
            (
                SimConfig {
                    frames: 0,
                    ..Default::default()
                },
                "frames",
            ),
            (
                SimConfig {
                    fps: 0.0,
                    ..Default::default()
                },
                "fps",
            ),
            (
                SimConfig {
                    fps: f64::NAN,
                    ..Default::default()
                },
                "fps",
            ),
            (
                SimConfig {
                    baseline_m: -0.1,
                    ..Default::default()
                },
                "baseline_m",
            ),
        ];
        for (cfg, field) in cases {
            let err = cfg.validate().unwrap_err();
            assert!(err.to_string().contains(field), "{err}");
            assert!(SimScene::new(&cfg).is_err());
        }
    }

    #[test]
    fn out_of_range_frame_is_an_error() {
        let cfg = SimConfig {
            width: 8,
            height: 6,
            frames: 2,
            ..Default::default()
        };
        let scene = SimScene::new(&cfg).unwrap();
        assert!(scene.render(1).is_ok());
        assert!(matches!(
            scene.render(2),
            Err(SimError::FrameOutOfRange {
                index: 2,
                frames: 2
            })
        ));
        assert_eq!(scene.ground_truth().len(), 2);
    }

    #[test]
    fn points_from_depth_lie_on_the_centre_ray() {
        let cfg = SimConfig {
            width: 33,
            height: 25,
            frames: 1,
            path: SimPath::Static,
            ..Default::default()
        };
        let scene = SimScene::new(&cfg).unwrap();
        let frame = scene.render(0).unwrap();
        let (pts, cols) = scene.points_from_depth(&frame, 4).unwrap();
        assert_eq!(pts.len(), 9 * 7);
        assert_eq!(pts.len(), cols.len());
        // Each point is on a surface: its clearance is ~0.
        for p in &pts {
            assert!(
                scene.clearance_m(*p).abs() < 1e-4,
                "clearance {}",
                scene.clearance_m(*p)
            );
        }
        assert!(scene.points_from_depth(&frame, 0).is_err());
    }
}
