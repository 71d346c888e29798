//! Synthetic DBA problems from a [`crate::sim`] scene with true correspondences, for tests and
//! benchmarks.
//!
//! The sim renders its left (and right) z-depth directly at grid resolution; the true inverse
//! depth is `1 / z`. Keyframes are every `frame_stride`-th sim frame. Edges join keyframes
//! `0 < |i − j| ≤ edge_radius` (and, for stereo, every `|i − j| ≤ edge_radius` into the right
//! camera, `i == j` included). Targets are the exact projections `proj(G_ij X(p, d_true))` at the
//! true poses, with unit weights (zero where the depth-ratio test fails).

use super::SimError;
use super::{SimConfig, SimScene};
use crate::ba::linearize::project_pixel;
use crate::ba::problem::{DROID_MIN_DEPTH_RATIO, DbaProblem, Edge, SensorDepth};
use crate::geometry::{Se3, So3};
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Default per-pixel inverse-depth damping of synthetic problems (small: the targets are
/// exact, so the damping only regularises unobserved directions).
pub const DEFAULT_ETA: f64 = 1e-4;

/// How to build a synthetic problem.
#[derive(Clone, Debug, PartialEq)]
pub struct SyntheticOptions {
    /// Number of keyframes.
    pub frames: usize,
    /// Sim frames between keyframes (the sim runs at 30 fps).
    pub frame_stride: usize,
    /// Grid width, pixels.
    pub width: u32,
    /// Grid height, pixels.
    pub height: u32,
    /// Edges join keyframes with `0 < |i − j| ≤ edge_radius`.
    pub edge_radius: usize,
    /// Exact number of (left-camera) edges instead of `edge_radius`: the pairs `i ≠ j` in
    /// order of `|i − j|` then `i`, then `j`, the first `n` kept (4 per keyframe is DROID's
    /// typical local window density).
    pub edge_count: Option<usize>,
    /// Add right-camera edges and the stereo rig.
    pub stereo: bool,
    /// Add the true inverse depth as sensor depth with this `α` (RGB-D).
    pub rgbd_alpha: Option<f64>,
    /// Seed of the sim textures.
    pub seed: u64,
}

impl Default for SyntheticOptions {
    fn default() -> Self {
        Self {
            frames: 5,
            frame_stride: 4,
            width: 40,
            height: 30,
            edge_radius: 2,
            edge_count: None,
            stereo: false,
            rgbd_alpha: None,
            seed: 0,
        }
    }
}

/// A synthetic problem at its true state.
#[derive(Clone, Debug)]
pub struct SyntheticBa {
    /// The problem, with poses and depths at the truth and the first pose fixed.
    pub problem: DbaProblem,
    /// `[N]` true poses.
    pub true_cam_from_world: Vec<Se3>,
    /// `[N, H, W]` true inverse depths.
    pub true_disps: Vec<f64>,
}

/// Builds the problem described by `options`.
pub fn build(options: &SyntheticOptions) -> Result<SyntheticBa, SimError> {
    if options.frames < 2 || options.frame_stride == 0 || options.edge_radius == 0 {
        return Err(SimError::InvalidArgument {
            name: "SyntheticOptions",
            expected: "frames >= 2, frame_stride >= 1 and edge_radius >= 1",
            got: format!("{options:?}"),
        });
    }
    let cfg = SimConfig {
        width: options.width,
        height: options.height,
        frames: options.frames * options.frame_stride,
        seed: options.seed,
        supersample: false,
        ..SimConfig::default()
    };
    let scene = SimScene::new(&cfg)?;
    let (w, h) = (options.width as usize, options.height as usize);
    let hw = w * h;
    let mut cam_from_world = Vec::with_capacity(options.frames);
    let mut disps = Vec::with_capacity(options.frames * hw);
    for k in 0..options.frames {
        let world_from_cam = scene.pose(k * options.frame_stride);
        let (_, depth) = scene.render_pose(&world_from_cam);
        cam_from_world.push(world_from_cam.inverse());
        disps.extend(depth.data.iter().map(|&z| {
            if z > 0.0 && z.is_finite() {
                1.0 / f64::from(z)
            } else {
                0.0
            }
        }));
    }
    let mut edges = Vec::new();
    if let Some(count) = options.edge_count {
        let nf = options.frames;
        let mut pairs: Vec<(usize, usize, usize)> = (0..nf)
            .flat_map(|i| {
                (0..nf)
                    .filter(move |&j| j != i)
                    .map(move |j| (i.abs_diff(j), i, j))
            })
            .collect();
        pairs.sort_unstable();
        pairs.truncate(count);
        edges = pairs.into_iter().map(|(_, i, j)| Edge::new(i, j)).collect();
        if options.stereo {
            edges.extend((0..nf).map(|i| Edge::right(i, i)));
        }
        edges.sort_unstable();
    }
    for i in (0..options.frames).filter(|_| options.edge_count.is_none()) {
        let lo = i.saturating_sub(options.edge_radius);
        let hi = (i + options.edge_radius).min(options.frames - 1);
        for j in lo..=hi {
            if j != i {
                edges.push(Edge::new(i, j));
            }
            if options.stereo {
                edges.push(Edge::right(i, j));
            }
        }
    }
    let n = options.frames;
    let mut problem = DbaProblem {
        intrinsics: scene.intrinsics(),
        width: w,
        height: h,
        cam_from_world: cam_from_world.clone(),
        disps: disps.clone(),
        targets: vec![0.0; edges.len() * hw * 2],
        weights: vec![0.0; edges.len() * hw * 2],
        edges,
        eta: vec![DEFAULT_ETA; n * hw],
        fixed_poses: (0..n).map(|k| k == 0).collect(),
        fix_depths: false,
        pixel_mask: Some(disps.iter().map(|&d| d > 0.0).collect()),
        sensor: options.rgbd_alpha.map(|alpha| SensorDepth {
            disps: disps.clone(),
            alpha,
        }),
        right_from_left: options.stereo.then(|| scene.right_from_left()),
    };
    set_true_targets(&mut problem);
    Ok(SyntheticBa {
        problem,
        true_cam_from_world: cam_from_world,
        true_disps: disps,
    })
}

/// Sets every target to the exact projection at the problem's current poses and depths, with
/// unit weights (zero where the depth-ratio test fails or the pixel is masked).
pub fn set_true_targets(problem: &mut DbaProblem) {
    let hw = problem.pixels();
    for (ei, edge) in problem.edges.iter().enumerate() {
        let Some(c) = problem.camera_from_left(edge.target_camera) else {
            continue;
        };
        let g_ij =
            c * problem.cam_from_world[edge.target] * problem.cam_from_world[edge.source].inverse();
        for y in 0..problem.height {
            for x in 0..problem.width {
                let p = y * problem.width + x;
                let k = edge.source * hw + p;
                let off = (ei * hw + p) * 2;
                let pp = project_pixel(problem, &g_ij, x as f64, y as f64, problem.disps[k]);
                let ok = problem.pixel_valid(k)
                    && pp.depth_ratio > DROID_MIN_DEPTH_RATIO
                    && pp.uv.is_finite();
                let wt = if ok { 1.0 } else { 0.0 };
                problem.targets[off] = if ok { pp.uv.x } else { 0.0 };
                problem.targets[off + 1] = if ok { pp.uv.y } else { 0.0 };
                problem.weights[off] = wt;
                problem.weights[off + 1] = wt;
            }
        }
    }
}

fn random_unit(rng: &mut ChaCha8Rng) -> DVec3 {
    loop {
        let v = DVec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let n = v.length();
        if n > 0.1 && n <= 1.0 {
            return v / n;
        }
    }
}

/// Perturbs every free pose by exactly `translation_m` (camera centre, random direction) and
/// `rotation_rad` (random axis), and every free inverse depth by a factor uniform in
/// `[1 − disp_rel, 1 + disp_rel]`.
pub fn perturb(
    problem: &mut DbaProblem,
    translation_m: f64,
    rotation_rad: f64,
    disp_rel: f64,
    seed: u64,
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for k in 0..problem.num_frames() {
        if problem.fixed_poses[k] {
            continue;
        }
        let world_from_cam = problem.cam_from_world[k].inverse();
        let rot = So3::exp(random_unit(&mut rng) * rotation_rad);
        let moved = Se3::new(
            rot * world_from_cam.rotation,
            world_from_cam.translation + random_unit(&mut rng) * translation_m,
        );
        problem.cam_from_world[k] = moved.inverse();
    }
    if !problem.fix_depths {
        for d in problem.disps.iter_mut() {
            *d *= 1.0 + rng.random_range(-disp_rel..=disp_rel);
        }
    }
}

/// Replaces a `fraction` of the weighted targets by uniformly random pixels of the grid with
/// weight `weight` (both coordinates). Returns the number replaced.
pub fn add_outliers(problem: &mut DbaProblem, fraction: f64, weight: f64, seed: u64) -> usize {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (w, h) = (problem.width as f64, problem.height as f64);
    let mut count = 0;
    for k in 0..problem.targets.len() / 2 {
        if problem.weights[2 * k] == 0.0 || rng.random::<f64>() >= fraction {
            continue;
        }
        problem.targets[2 * k] = rng.random_range(0.0..w);
        problem.targets[2 * k + 1] = rng.random_range(0.0..h);
        problem.weights[2 * k] = weight;
        problem.weights[2 * k + 1] = weight;
        count += 1;
    }
    count
}
