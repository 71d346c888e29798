//! The filter's keyframe history and its loop closure (seed 001: "loop closure detects
//! revisited locations" and "distributes the error across the trajectory").
//!
//! An EKF keeps only the current camera and a bounded set of landmarks, so the past lives
//! beside the state: a keyframe is kept whenever the camera has moved
//! `ekf.keyframe_translation_m` or turned `ekf.keyframe_rotation_deg` since the last one,
//! with its pose, its ORB features, their camera-frame points where the mode gives a depth,
//! and its bag-of-words vector ([`crate::place`]).
//!
//! A loop at a new keyframe `K`:
//! 1. **Detection** (as ORB-SLAM, T-RO 2015 §VII-A, with temporal neighbours instead of the
//!    covisibility graph): the keyframes of the last [`RECENT_KEYFRAMES`] are excluded; the
//!    score floor is the lowest score of `K` against its [`NEIGHBOURS`] predecessors; the
//!    database's candidates are grouped with their temporal neighbours and must be
//!    consistent over [`CONSISTENCY_REQUIRED`] keyframes in a row.
//! 2. **Verification**: descriptor matches under the same vocabulary node (distance ≤
//!    [`MAX_HAMMING`], ratio [`RATIO`]) between keypoints with depth in both keyframes, then
//!    RANSAC over 3-point rigid fits (Umeyama, [`crate::eval::align::umeyama`]) with a
//!    reprojection test in both keyframes (`χ² = 9.21` at the keypoint's octave); at least
//!    [`MIN_INLIERS`] inliers, refitted on them. It measures `cam_K_from_cam_L`.
//! 3. **Correction**: the pose graph over the history ([`crate::sparse::pose_graph`], SE(3):
//!    scale fixed) with the chain of consecutive keyframes (each edge their relative pose
//!    before the correction) and the loop edge, the candidate `L` fixed; each frame then
//!    takes the correction `new_world_from_kf · kf_from_old_world` of the keyframe before
//!    it, and the filter's state moves with `K`'s ([`super::filter::Filter::transform_world`]).
//!
//! Monocular runs have no depths, so they keep the history but close no loop.

use super::config::EkfConfig;
use crate::config::SlamMode;
use crate::geometry::Se3;
use crate::geometry::camera::Intrinsics;
use crate::geometry::sim3::Sim3;
use crate::place::{
    BowVector, CandidateParams, Consistency, FeatureVector, PlaceDatabase, Vocabulary,
};
use crate::sparse::loop_closing::DIRECT_INDEX_LEVELS_UP;
use crate::sparse::pose_graph::{PoseEdge, optimise};
use crate::sparse::{Descriptor, KeyPoint, hamming_distance};
use glam::{DVec2, DVec3};
use rand::{Rng, SeedableRng};
use std::collections::BTreeSet;
use std::sync::Arc;

pub use crate::sparse::loop_closing::LoopClosure;

/// Keyframes just before the current one that are never loop candidates.
pub const RECENT_KEYFRAMES: usize = 10;
/// Predecessors whose lowest score is the candidates' floor.
pub const NEIGHBOURS: usize = 3;
/// Keyframes in a row a candidate group must be detected in.
pub const CONSISTENCY_REQUIRED: usize = 3;
/// Largest descriptor distance of a verification match (ORB-SLAM's `TH_LOW`).
pub const MAX_HAMMING: u32 = 50;
/// Best-to-second-best distance ratio of a verification match.
pub const RATIO: f64 = 0.75;
/// RANSAC inliers a loop needs.
pub const MIN_INLIERS: usize = 20;
/// RANSAC iterations.
const RANSAC_ITERATIONS: usize = 300;
/// χ² threshold of one reprojection (2 degrees of freedom, 99 %).
const CHI2_REPROJECTION: f64 = 9.21;
/// Pose-graph iterations.
const POSE_GRAPH_ITERATIONS: usize = 20;
/// Weight of the loop edge relative to a chain edge.
const LOOP_EDGE_WEIGHT: f64 = 1.0;

/// One keyframe of the history.
#[derive(Clone, Debug)]
struct Keyframe {
    frame: usize,
    tstamp_secs: f64,
    world_from_cam: Se3,
    keypoints: Vec<KeyPoint>,
    descriptors: Vec<Descriptor>,
    /// Camera-frame point of each keypoint with a depth.
    points: Vec<Option<DVec3>>,
    fv: FeatureVector,
    bow: BowVector,
}

/// A loop correction: per keyframe of the history `new_world_from_old_world` (left
/// multiplied onto the poses it covers), and that of the current keyframe.
#[derive(Clone, Debug)]
pub struct Correction {
    /// One per keyframe, in history order.
    pub corrections: Vec<Se3>,
    /// The current keyframe's.
    pub current: Se3,
}

/// The keyframe history and its loop closure (module docs).
pub struct LoopCloser {
    vocab: Arc<Vocabulary>,
    db: PlaceDatabase,
    consistency: Consistency,
    keyframes: Vec<Keyframe>,
    intrinsics: Intrinsics,
    enabled: bool,
    translation_m: f64,
    rotation_rad: f64,
    scale_factor: f32,
    seed: u64,
    last_loop: Option<usize>,
    closures: Vec<LoopClosure>,
}

impl LoopCloser {
    /// A history over `vocab` for frames seen with `intrinsics` in `mode`.
    pub fn new(
        vocab: Arc<Vocabulary>,
        intrinsics: Intrinsics,
        mode: SlamMode,
        c: &EkfConfig,
    ) -> Self {
        Self {
            db: PlaceDatabase::new(vocab.n_words()),
            vocab,
            consistency: Consistency::new(CONSISTENCY_REQUIRED),
            keyframes: Vec::new(),
            intrinsics,
            enabled: c.loop_closing && mode != SlamMode::Mono,
            translation_m: c.keyframe_translation_m,
            rotation_rad: c.keyframe_rotation_deg.to_radians(),
            scale_factor: c.scale_factor,
            seed: c.seed,
            last_loop: None,
            closures: Vec::new(),
        }
    }

    /// The index of the newest keyframe.
    pub fn last_keyframe(&self) -> Option<usize> {
        self.keyframes.len().checked_sub(1)
    }

    /// The keyframes' timestamps and `world_from_cam` (the filter's world).
    pub fn keyframe_poses(&self) -> Vec<(f64, Se3)> {
        self.keyframes
            .iter()
            .map(|k| (k.tstamp_secs, k.world_from_cam))
            .collect()
    }

    /// The loops closed.
    pub fn closures(&self) -> &[LoopClosure] {
        &self.closures
    }

    /// Keeps the frame as a keyframe when it has moved far enough from the last one, and
    /// searches and closes a loop there (module docs). Returns the correction of a loop.
    pub fn consider(
        &mut self,
        input_index: usize,
        tstamp_secs: f64,
        world_from_cam: &Se3,
        keypoints: &[KeyPoint],
        descriptors: &[Descriptor],
        depths: &[f32],
    ) -> Option<Correction> {
        if let Some(last) = self.keyframes.last() {
            let rel = last.world_from_cam.inverse() * *world_from_cam;
            if rel.translation.length() < self.translation_m
                && rel.rotation.angle() < self.rotation_rad
            {
                return None;
            }
        }
        let (bow, fv) = self.vocab.transform(descriptors, DIRECT_INDEX_LEVELS_UP);
        let points = keypoints
            .iter()
            .zip(depths)
            .map(|(kp, &z)| {
                (z > 0.0).then(|| {
                    let x = (f64::from(kp.x_px) - self.intrinsics.cx) / self.intrinsics.fx;
                    let y = (f64::from(kp.y_px) - self.intrinsics.cy) / self.intrinsics.fy;
                    DVec3::new(x, y, 1.0) * f64::from(z)
                })
            })
            .collect();
        let k = self.keyframes.len();
        self.keyframes.push(Keyframe {
            frame: input_index,
            tstamp_secs,
            world_from_cam: *world_from_cam,
            keypoints: keypoints.to_vec(),
            descriptors: descriptors.to_vec(),
            points,
            fv,
            bow: bow.clone(),
        });
        let found = if self.enabled { self.detect(k) } else { None };
        self.db.add(k, bow);
        let (candidate, cur_from_cand, inliers) = found?;
        let correction = self.correct(k, candidate, &cur_from_cand);
        let moved = correction.current;
        self.closures.push(LoopClosure {
            frame: input_index,
            loop_frame: self.keyframes[candidate].frame,
            matches: inliers,
            correction_m: (moved.act(world_from_cam.translation) - world_from_cam.translation)
                .length(),
            correction_deg: moved.rotation.angle().to_degrees(),
            scale: 1.0,
        });
        self.last_loop = Some(k);
        self.consistency.reset();
        tracing::info!(
            frame = input_index,
            loop_frame = self.keyframes[candidate].frame,
            inliers,
            "loop closed"
        );
        Some(correction)
    }

    /// Steps 1 and 2: the candidate, `cam_K_from_cam_L` and the inlier count.
    fn detect(&mut self, k: usize) -> Option<(usize, Se3, usize)> {
        let since_loop = self.last_loop.map_or(usize::MAX, |l| k - l);
        if k <= RECENT_KEYFRAMES || since_loop <= RECENT_KEYFRAMES {
            return None;
        }
        let bow = &self.keyframes[k].bow;
        let min_score = (1..=NEIGHBOURS.min(k))
            .map(|d| bow.score(&self.keyframes[k - d].bow))
            .fold(f64::INFINITY, f64::min);
        let params = CandidateParams {
            min_score,
            ..CandidateParams::default()
        };
        let n = self.keyframes.len();
        let neighbours = |e: usize| -> Vec<usize> {
            (e.saturating_sub(2)..(e + 3).min(n))
                .filter(|&j| j != e)
                .collect()
        };
        let recent = k - RECENT_KEYFRAMES;
        let candidates = self
            .db
            .candidates(bow, &params, &|e| e >= recent, &neighbours);
        let groups: Vec<(usize, BTreeSet<usize>)> = candidates
            .iter()
            .map(|m| {
                let mut g: BTreeSet<usize> = neighbours(m.entry).into_iter().collect();
                g.insert(m.entry);
                (m.entry, g)
            })
            .collect();
        let consistent = self.consistency.update(&groups);
        for c in consistent {
            if let Some((t, inliers)) = self.verify(k, c) {
                return Some((c, t, inliers));
            }
        }
        None
    }

    /// Step 2 for keyframes `k` (current) and `c` (candidate).
    fn verify(&self, k: usize, c: usize) -> Option<(Se3, usize)> {
        let (a, b) = (&self.keyframes[k], &self.keyframes[c]);
        let mut pairs: Vec<(usize, usize)> = Vec::new();
        for (ia, ib) in a.fv.common(&b.fv) {
            for &i in ia {
                if a.points[i].is_none() {
                    continue;
                }
                let mut best = (usize::MAX, u32::MAX);
                let mut second = u32::MAX;
                for &j in ib {
                    if b.points[j].is_none() {
                        continue;
                    }
                    let d = hamming_distance(&a.descriptors[i], &b.descriptors[j]);
                    if d < best.1 {
                        second = best.1;
                        best = (j, d);
                    } else if d < second {
                        second = d;
                    }
                }
                if best.1 <= MAX_HAMMING && f64::from(best.1) < RATIO * f64::from(second) {
                    pairs.push((i, best.0));
                }
            }
        }
        if pairs.len() < MIN_INLIERS {
            return None;
        }
        let src: Vec<DVec3> = pairs
            .iter()
            .map(|&(_, j)| b.points[j].unwrap_or_default())
            .collect();
        let dst: Vec<DVec3> = pairs
            .iter()
            .map(|&(i, _)| a.points[i].unwrap_or_default())
            .collect();
        let inliers_of = |t: &Se3| -> Vec<usize> {
            let inv = t.inverse();
            (0..pairs.len())
                .filter(|&m| {
                    let (i, j) = pairs[m];
                    self.reprojects(t.act(src[m]), &a.keypoints[i])
                        && self.reprojects(inv.act(dst[m]), &b.keypoints[j])
                })
                .collect()
        };
        let mut rng =
            rand_chacha::ChaCha8Rng::seed_from_u64(self.seed ^ (k as u64) << 20 ^ c as u64);
        let mut best: Vec<usize> = Vec::new();
        for _ in 0..RANSAC_ITERATIONS {
            let mut sample = [0usize; 3];
            for s in sample.iter_mut() {
                *s = rng.random_range(0..pairs.len());
            }
            if sample[0] == sample[1] || sample[1] == sample[2] || sample[0] == sample[2] {
                continue;
            }
            let s_src: Vec<DVec3> = sample.iter().map(|&m| src[m]).collect();
            let s_dst: Vec<DVec3> = sample.iter().map(|&m| dst[m]).collect();
            let Ok(fit) = crate::eval::align::umeyama(&s_src, &s_dst, false) else {
                continue;
            };
            let inl = inliers_of(&fit.rigid());
            if inl.len() > best.len() {
                best = inl;
            }
        }
        if best.len() < MIN_INLIERS {
            return None;
        }
        let r_src: Vec<DVec3> = best.iter().map(|&m| src[m]).collect();
        let r_dst: Vec<DVec3> = best.iter().map(|&m| dst[m]).collect();
        let refined = crate::eval::align::umeyama(&r_src, &r_dst, false)
            .ok()?
            .rigid();
        let inliers = inliers_of(&refined);
        (inliers.len() >= MIN_INLIERS).then_some((refined, inliers.len()))
    }

    /// Whether camera point `p` projects within the χ² bound of keypoint `kp`.
    fn reprojects(&self, p: DVec3, kp: &KeyPoint) -> bool {
        if p.z <= 0.0 {
            return false;
        }
        let k = &self.intrinsics;
        let uv = DVec2::new(k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy);
        let e = uv - DVec2::new(f64::from(kp.x_px), f64::from(kp.y_px));
        let sigma2 = f64::from(self.scale_factor).powi(2 * i32::from(kp.level));
        e.length_squared() / sigma2 <= CHI2_REPROJECTION
    }

    /// Step 3: optimises the history and returns the corrections.
    fn correct(&mut self, k: usize, c: usize, cur_from_cand: &Se3) -> Correction {
        let n = self.keyframes.len();
        let mut nodes: Vec<Sim3> = self
            .keyframes
            .iter()
            .map(|kf| Sim3::from_se3(&kf.world_from_cam.inverse()))
            .collect();
        let mut edges: Vec<PoseEdge> = (1..n)
            .map(|j| PoseEdge {
                i: j - 1,
                j,
                i_from_j: nodes[j - 1] * nodes[j].inverse(),
                weight: 1.0,
            })
            .collect();
        edges.push(PoseEdge {
            i: k,
            j: c,
            i_from_j: Sim3::from_se3(cur_from_cand),
            weight: LOOP_EDGE_WEIGHT,
        });
        let mut fixed = vec![false; n];
        fixed[c] = true;
        optimise(&mut nodes, &fixed, &edges, true, POSE_GRAPH_ITERATIONS);
        let corrections: Vec<Se3> = self
            .keyframes
            .iter_mut()
            .zip(&nodes)
            .map(|(kf, node)| {
                let new_world_from_cam = node.inverse().rigid();
                let corr = new_world_from_cam * kf.world_from_cam.inverse();
                kf.world_from_cam = new_world_from_cam;
                corr
            })
            .collect();
        let current = corrections[k];
        Correction {
            corrections,
            current,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn intrinsics() -> Intrinsics {
        Intrinsics::from_array([300.0, 300.0, 160.0, 120.0])
    }

    /// A world of textured points and the features a camera at `world_from_cam` sees of it.
    fn view(
        world: &[(DVec3, Descriptor)],
        world_from_cam: &Se3,
    ) -> (Vec<KeyPoint>, Vec<Descriptor>, Vec<f32>) {
        let k = intrinsics();
        let cam_from_world = world_from_cam.inverse();
        let mut kps = Vec::new();
        let mut ds = Vec::new();
        let mut zs = Vec::new();
        for (p, d) in world {
            let q = cam_from_world.act(*p);
            if q.z < 0.3 {
                continue;
            }
            let u = k.fx * q.x / q.z + k.cx;
            let v = k.fy * q.y / q.z + k.cy;
            if !(0.0..320.0).contains(&u) || !(0.0..240.0).contains(&v) {
                continue;
            }
            kps.push(KeyPoint {
                x_px: u as f32,
                y_px: v as f32,
                level: 0,
                scale: 1.0,
                angle_rad: 0.0,
                response: 1.0,
            });
            ds.push(*d);
            zs.push(q.z as f32);
        }
        (kps, ds, zs)
    }

    fn random_world(seed: u64) -> Vec<(DVec3, Descriptor)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..3000)
            .map(|_| {
                // Points on a cylinder wall of radius 4 m around the origin.
                let a: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                let y: f64 = rng.random_range(-1.0..1.0);
                let mut d = [0u8; 32];
                rng.fill(&mut d);
                (DVec3::new(4.0 * a.cos(), y, 4.0 * a.sin()), d)
            })
            .collect()
    }

    /// The camera at angle `a` on a circle of radius 1 m, looking outwards.
    fn on_circle(a: f64) -> Se3 {
        let c = DVec3::new(a.cos(), 0.0, a.sin());
        let forward = DVec3::new(a.cos(), 0.0, a.sin());
        let down = DVec3::Y;
        let right = down.cross(forward);
        let r = glam::DMat3::from_cols(right, down, forward);
        Se3::new(crate::geometry::So3::from_matrix(r), c)
    }

    #[test]
    fn a_drifted_circle_is_closed_and_its_error_shrinks() {
        let world = random_world(3);
        let vocab = Vocabulary::builtin();
        let config = EkfConfig::default();
        let mut closer = LoopCloser::new(vocab, intrinsics(), SlamMode::Rgbd, &config);
        let steps = 80;
        let mut errors_before = Vec::new();
        let mut estimates = Vec::new();
        let mut truths = Vec::new();
        let mut closed = false;
        for s in 0..=steps + 15 {
            let a = std::f64::consts::TAU * s as f64 / steps as f64;
            let truth = on_circle(a);
            // A drift growing along the path: 2 cm and 0.2° per step.
            let drift = Se3::exp(&crate::geometry::se3::join_tangent(
                DVec3::new(0.02, 0.0, 0.0) * s as f64,
                DVec3::new(0.0, 0.0035, 0.0) * s as f64,
            ));
            let estimate = drift * truth;
            let (kps, ds, zs) = view(&world, &truth);
            truths.push(truth);
            estimates.push(estimate);
            errors_before.push((estimate.translation - truth.translation).length());
            if let Some(corr) = closer.consider(s, s as f64, &estimate, &kps, &ds, &zs) {
                closed = true;
                let _ = corr;
                break;
            }
        }
        assert!(closed, "no loop closed on a return to the start");
        let loop_closure = closer.closures()[0];
        assert!(loop_closure.loop_frame < 10, "{loop_closure:?}");
        // The corrected keyframes are closer to the truth than before.
        let (mut before, mut after) = (0.0, 0.0);
        for kf in &closer.keyframes {
            let truth = truths[kf.frame];
            before += (estimates[kf.frame].translation - truth.translation).length_squared();
            after += (kf.world_from_cam.translation - truth.translation).length_squared();
        }
        assert!(after < 0.25 * before, "before {before}, after {after}");
    }

    #[test]
    fn monocular_runs_close_no_loop() {
        let world = random_world(4);
        let mut closer = LoopCloser::new(
            Vocabulary::builtin(),
            intrinsics(),
            SlamMode::Mono,
            &EkfConfig::default(),
        );
        for s in 0..100 {
            let truth = on_circle(std::f64::consts::TAU * s as f64 / 80.0);
            let (kps, ds, zs) = view(&world, &truth);
            assert!(
                closer
                    .consider(s, s as f64, &truth, &kps, &ds, &zs)
                    .is_none()
            );
        }
        assert!(closer.closures().is_empty());
        assert!(closer.keyframe_poses().len() > 20);
    }
}
