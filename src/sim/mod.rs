//! Deterministic synthetic scenes: a textured room or a street loop, exact camera poses, RGB,
//! metric depth and a rectified stereo pair, for `densa demo`, tests and benchmarks.
//!
//! # Scenes
//! The path preset picks the world ([`scene::World`]): the handheld, orbit and static paths
//! are in the room, the vehicle path ([`SimPath::Vehicle`]) is on the street.
//!
//! **Room.** A 4 m x 3 m x 6 m room (x right, **y down**, z forward; floor at `y = +1.5`) with
//! band-limited procedural textures on the walls, floor and objects (crates, a pedestal with a
//! sphere, a floating sphere, a shelf). Two areas are deliberately low-texture: the ceiling and
//! a uniform panel on the back wall ([`scene::PANEL_MIN_M`]..[`scene::PANEL_MAX_M`]). See
//! [`scene`] and [`texture`]. The seed ([`SimConfig::seed`]) drives all colours and textures;
//! the layout and the camera path are fixed by the preset, so the documented bounds hold for
//! every seed.
//!
//! **Street** ([`street`], [`vehicle`]). A closed road loop (≈ 55 m x 37 m, a 167 m lap)
//! around a block of buildings, with facades outside it, landmarks and poles; the camera rides
//! 1.5 m above the road on a car driven at 7 m/s along an Ackermann path (clothoid corners)
//! that returns to its start every [`vehicle::vehicle_lap_secs`] (23.8 s). Rays that hit nothing
//! see a gradient sky with depth 0 (no surface). Stereo baselines up to
//! [`MAX_STREET_BASELINE_M`] are accepted there.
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
pub mod street;
pub mod texture;
pub mod vehicle;

pub use dataset::SimDataset;
pub use render::DepthMap;

use crate::geometry::{Intrinsics, Se3};
use crate::trajectory::Trajectory;
use glam::{DVec2, DVec3};
use image::RgbImage;
use scene::{Room, World};

/// Focal length over image width (a ~64° horizontal field of view, close to a Kinect's).
pub const FOCAL_PER_WIDTH: f64 = 0.8;
/// Largest accepted image side (pixels).
pub const MAX_SIDE_PX: u32 = 8192;
/// Largest accepted stereo baseline in the room (metres): keeps the right camera clear of every
/// surface (the room's paths keep [`path::MIN_CLEARANCE_M`] from everything).
pub const MAX_BASELINE_M: f64 = 0.3;
/// Largest accepted stereo baseline on the street (metres): the camera keeps
/// [`street::STREET_MIN_CLEARANCE_M`] from every building and landmark with it.
pub const MAX_STREET_BASELINE_M: f64 = 1.0;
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
    /// A car-height camera on a vehicle driving the street loop ([`vehicle`]), in the street
    /// scene ([`street`]).
    Vehicle,
}

impl SimPath {
    /// Largest accepted stereo baseline on this path's world (metres).
    pub fn max_baseline_m(self) -> f64 {
        match self {
            SimPath::Vehicle => MAX_STREET_BASELINE_M,
            _ => MAX_BASELINE_M,
        }
    }

    /// Default number of frames: [`DEFAULT_FRAMES`], or one lap plus
    /// [`vehicle::VEHICLE_EXTRA_SECS`] at `fps` on the vehicle path.
    pub fn default_frames(self, fps: f64) -> usize {
        match self {
            SimPath::Vehicle => vehicle::vehicle_default_frames(fps),
            _ => DEFAULT_FRAMES,
        }
    }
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
    /// Stereo baseline, metres, in `(0, `[`SimPath::max_baseline_m`]`]` (0.3 m in the room,
    /// 1 m on the street; default [`DEFAULT_BASELINE_M`]).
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
            && self.baseline_m <= self.path.max_baseline_m())
        {
            let expected = if self.path == SimPath::Vehicle {
                "a value in (0, 1] metres (street)"
            } else {
                "a value in (0, 0.3] metres (room)"
            };
            return bad("baseline_m", expected, self.baseline_m.to_string());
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

/// A synthetic sequence: the world (room or street), the camera path and the renderer.
#[derive(Clone, Debug)]
pub struct SimScene {
    config: SimConfig,
    intrinsics: Intrinsics,
    world: World,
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
            world: match config.path {
                SimPath::Vehicle => World::Street(Box::new(street::Street::new(config.seed))),
                _ => World::Room(Room::new(config.seed)),
            },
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

    /// The room geometry and materials (`None` on the street).
    pub fn room(&self) -> Option<&Room> {
        match &self.world {
            World::Room(room) => Some(room),
            World::Street(_) => None,
        }
    }

    /// The street geometry and materials (`None` in the room).
    pub fn street(&self) -> Option<&street::Street> {
        match &self.world {
            World::Street(street) => Some(street),
            World::Room(_) => None,
        }
    }

    /// The rendered world.
    pub fn world(&self) -> &World {
        &self.world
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
            SimPath::Vehicle => vehicle::world_from_cam(t_secs),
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

    /// Signed distance from a world point to the nearest surface: wall or object in the room;
    /// road, building, landmark or pole on the street (positive in free space), metres.
    pub fn clearance_m(&self, p_world: DVec3) -> f64 {
        self.world.clearance_m(p_world)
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
            &self.world,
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

    /// A small street scene on the vehicle path.
    fn street_scene(width: u32, height: u32) -> SimScene {
        SimScene::new(&SimConfig {
            width,
            height,
            frames: vehicle::vehicle_default_frames(DEFAULT_FPS),
            path: SimPath::Vehicle,
            ..Default::default()
        })
        .unwrap()
    }

    /// Frames spread over the lap (straights and corners).
    const STREET_FRAMES: [usize; 5] = [0, 140, 300, 455, 610];

    #[test]
    fn street_depth_is_exact_and_sky_has_none() {
        let scene = street_scene(64, 48);
        assert!(scene.street().is_some() && scene.room().is_none());
        let k = scene.intrinsics();
        for i in STREET_FRAMES {
            let f = scene.render(i).unwrap();
            let (mut sky, mut hits) = (0, 0);
            for y in 0..f.depth.height {
                for x in 0..f.depth.width {
                    let z = f64::from(f.depth.data[(y * f.depth.width + x) as usize]);
                    let uv = DVec2::new(f64::from(x), f64::from(y));
                    let d = f.world_from_cam.rotation.act(DVec3::new(
                        (uv.x - k.cx) / k.fx,
                        (uv.y - k.cy) / k.fy,
                        1.0,
                    ));
                    let o = f.world_from_cam.translation;
                    let hit = scene.world().intersect(o, d);
                    if z == 0.0 {
                        assert!(hit.is_none(), "frame {i} ({x}, {y}): depth 0 on a surface");
                        assert!(d.y < 0.0, "frame {i} ({x}, {y}): sky below the horizon");
                        sky += 1;
                        continue;
                    }
                    hits += 1;
                    let t = hit.expect("a hit where depth is set").t;
                    assert!((t - z).abs() <= 1e-6 * t, "frame {i}: depth {z} vs {t}");
                    let p = f.world_from_cam.act(k.backproject(uv, 1.0 / z, None, None));
                    let c = scene.clearance_m(p);
                    assert!(c.abs() < 1e-5 * z.max(1.0), "frame {i}: {p} is {c} m off");
                }
            }
            assert!(hits > sky, "frame {i}: {hits} surface and {sky} sky pixels");
        }
    }

    #[test]
    fn street_is_textured_on_road_and_facades() {
        /// Gradient (grey levels per pixel) above which a pixel counts as textured.
        const TEXTURED_GRAD: f64 = 1.0;
        /// Minimum textured fraction of the road (within 12 m) and of the facades.
        const MIN_FRACTION: f64 = 0.5;
        /// Road pixels closer than this are tested (metres of depth).
        const NEAR_ROAD_M: f64 = 12.0;
        let scene = street_scene(160, 120);
        let (w, h) = (160usize, 120usize);
        for i in STREET_FRAMES {
            let f = scene.render(i).unwrap();
            let g: Vec<f64> = f
                .rgb
                .pixels()
                .map(|p| {
                    0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2])
                })
                .collect();
            let k = scene.intrinsics();
            let (mut road, mut road_tex, mut facade, mut facade_tex) = (0, 0, 0, 0);
            for y in 1..h - 1 {
                for x in 1..w - 1 {
                    let z = f64::from(f.depth.data[y * w + x]);
                    if z == 0.0 {
                        continue;
                    }
                    let gx = 0.5 * (g[y * w + x + 1] - g[y * w + x - 1]);
                    let gy = 0.5 * (g[(y + 1) * w + x] - g[(y - 1) * w + x]);
                    let textured = (gx * gx + gy * gy).sqrt() > TEXTURED_GRAD;
                    let uv = DVec2::new(x as f64, y as f64);
                    let p = f.world_from_cam.act(k.backproject(uv, 1.0 / z, None, None));
                    if p.y.abs() < 1e-4 {
                        if z < NEAR_ROAD_M {
                            road += 1;
                            road_tex += usize::from(textured);
                        }
                    } else {
                        facade += 1;
                        facade_tex += usize::from(textured);
                    }
                }
            }
            let frac = |a: usize, n: usize| a as f64 / n.max(1) as f64;
            assert!(
                road > w * h / 10 && facade > w * h / 10,
                "frame {i}: {road} {facade}"
            );
            assert!(
                frac(road_tex, road) > MIN_FRACTION,
                "frame {i}: road {:.3} textured",
                frac(road_tex, road)
            );
            assert!(
                frac(facade_tex, facade) > MIN_FRACTION,
                "frame {i}: facades {:.3} textured",
                frac(facade_tex, facade)
            );
        }
    }

    #[test]
    fn street_stereo_pair_matches_the_baseline() {
        let scene = street_scene(96, 72);
        let k = scene.intrinsics();
        let b = scene.config().baseline_m;
        let f = scene
            .render_with(300, RenderOptions { right: true })
            .unwrap();
        let rd = f.right_depth.as_ref().unwrap();
        let (w, h) = (f.depth.width as usize, f.depth.height as usize);
        let (mut n, mut close) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let z = f64::from(f.depth.data[y * w + x]);
                if z == 0.0 {
                    continue;
                }
                let ur = x as f64 - k.fx * b / z;
                let xr = ur.round();
                if xr < 0.0 || (ur - xr).abs() > 0.05 {
                    continue;
                }
                n += 1;
                let zr = f64::from(rd.data[y * w + xr as usize]);
                close += usize::from((zr - z).abs() < 1e-3 * z);
            }
        }
        assert!(n > 50 && close as f64 > 0.9 * n as f64, "{close} of {n}");
        let too_wide = SimConfig {
            baseline_m: 1.5,
            path: SimPath::Vehicle,
            ..Default::default()
        };
        assert!(too_wide.validate().is_err());
        let wide = SimConfig {
            baseline_m: MAX_STREET_BASELINE_M,
            path: SimPath::Vehicle,
            ..Default::default()
        };
        wide.validate().unwrap();
        let room_wide = SimConfig {
            baseline_m: 0.5,
            ..Default::default()
        };
        assert!(room_wide.validate().is_err());
    }
}
