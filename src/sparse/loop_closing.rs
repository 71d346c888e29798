//! Loop closing of the sparse pipeline (ORB-SLAM T-RO 2015 §VII; ORB-SLAM2's
//! `LoopClosing.cc`), on densa's place recognition ([`crate::place`]).
//!
//! For each new keyframe `K` (after local mapping):
//! 1. **Detection**: `K`'s bag-of-words vector is scored against the database, excluding the
//!    keyframes connected to `K` (covisibility weight ≥ 15); the least score between `K` and
//!    those keyframes is the floor; candidates are grouped with their covisible keyframes
//!    ([`PlaceDatabase::candidates`]) and kept once consistent over 3 keyframes in a row
//!    ([`Consistency`]).
//! 2. **Verification**: descriptor matches between `K` and the candidate `L` under the same
//!    vocabulary node (the direct index), the 3-D positions of the matched map points,
//!    RANSAC over three pairs of a similarity `S: world_K → world_L` (Umeyama; rigid in the
//!    metric modes, a scale too in mono), inliers by reprojection error in both images (χ² of
//!    9.21 at the keypoint's level), at least 20; then the map points of `L` and its
//!    neighbours projected into `K` with the corrected pose: at least 40 matches in all.
//! 3. **Correction**: `K` and its connected keyframes `K_c` move by `S`
//!    (`cam_from_world ← cam_from_world · S⁻¹`) and their points by `S`; the matched loop
//!    points replace their duplicates and the loop side's points are fused into `K_c`; the
//!    essential graph (the temporal chain of keyframes, covisibility edges of weight ≥ 100
//!    measured before the correction, and the new loop links measured after it) is optimised
//!    over Sim(3) with `L` fixed ([`super::pose_graph`]); every point follows its reference
//!    keyframe; a global bundle adjustment follows (by the caller).
//!
//! A similarity's scale is folded into a camera pose as ORB-SLAM does: the rigid pose of
//! `S = [sR | t]` is `[R | t / s]`.

use super::map::{KeyFrameId, PointId, SparseMap};
use super::pose_graph::{PoseEdge, optimise};
use super::search::{RotationHistogram, SearchCamera, TH_LOW};
use crate::geometry::Se3;
use crate::geometry::sim3::Sim3;
use crate::place::{
    BowVector, CandidateParams, Consistency, FeatureVector, PlaceDatabase, Vocabulary,
};
use glam::{DVec2, DVec3};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

/// Covisibility weight of a "connected" keyframe (ORB-SLAM: 15).
const CONNECTED_MIN_WEIGHT: usize = 15;
/// Keyframes a loop candidate is grouped with (its best covisible ones).
const GROUP_NEIGHBOURS: usize = 10;
/// Consecutive consistent detections before a candidate is verified.
const CONSISTENCY_REQUIRED: usize = 3;
/// Keyframes after the map starts, and after a loop closes, before loops are searched.
const MIN_KEYFRAMES_BETWEEN: usize = 10;
/// Descriptor matches under the same vocabulary node needed to try a candidate.
const MIN_BOW_MATCHES: usize = 20;
/// RANSAC inliers needed.
const MIN_RANSAC_INLIERS: usize = 20;
/// Matches needed after the projection search.
const MIN_LOOP_MATCHES: usize = 40;
/// RANSAC iterations.
const RANSAC_ITERATIONS: usize = 300;
/// χ² threshold of one reprojection (2 degrees of freedom, 99 %).
const CHI2_REPROJECTION: f64 = 9.21;
/// Covisibility weight of an essential-graph edge (ORB-SLAM: 100).
const ESSENTIAL_MIN_WEIGHT: usize = 100;
/// Pose-graph iterations (ORB-SLAM: 20).
const POSE_GRAPH_ITERATIONS: usize = 20;
/// Vocabulary levels above the words of the direct index (ORB-SLAM: 4 of 6, here 2 of 4).
pub const DIRECT_INDEX_LEVELS_UP: usize = 2;

/// A loop that was closed.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct LoopClosure {
    /// Input frame of the keyframe that closed it.
    pub frame: usize,
    /// Input frame of the keyframe it was matched to.
    pub loop_frame: usize,
    /// Map point matches that verified it.
    pub matches: usize,
    /// Movement of the closing keyframe's centre, metres (map units in mono).
    pub correction_m: f64,
    /// Rotation of the closing keyframe, degrees.
    pub correction_deg: f64,
    /// Scale of the correction (1 in the metric modes).
    pub scale: f64,
}

/// A verified loop: the candidate keyframe, `S: world_K → world_L` and the
/// `(keypoint of K, loop point)` matches.
type VerifiedLoop = (KeyFrameId, Sim3, Vec<(usize, PointId)>);

/// Place recognition and loop correction for the sparse map (module docs).
pub struct LoopCloser {
    vocab: Arc<Vocabulary>,
    db: PlaceDatabase,
    bows: BTreeMap<KeyFrameId, (BowVector, FeatureVector)>,
    consistency: Consistency,
    last_loop: Option<KeyFrameId>,
    camera: SearchCamera,
    mono: bool,
    seed: u64,
    /// Loops closed so far.
    pub loops: Vec<LoopClosure>,
}

impl std::fmt::Debug for LoopCloser {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoopCloser")
            .field("entries", &self.db.len())
            .field("loops", &self.loops.len())
            .finish()
    }
}

fn to_rigid(s: &Sim3) -> Se3 {
    Se3::new(s.rotation, s.translation / s.scale)
}

impl LoopCloser {
    /// A loop closer over `vocab` for a map seen by `camera` (`mono`: scale is free).
    pub fn new(vocab: Arc<Vocabulary>, camera: SearchCamera, mono: bool, seed: u64) -> Self {
        Self {
            db: PlaceDatabase::new(vocab.n_words()),
            vocab,
            bows: BTreeMap::new(),
            consistency: Consistency::new(CONSISTENCY_REQUIRED),
            last_loop: None,
            camera,
            mono,
            seed,
            loops: Vec::new(),
        }
    }

    /// The bag-of-words vector and direct index of `descriptors`.
    pub fn transform(&self, descriptors: &[super::Descriptor]) -> (BowVector, FeatureVector) {
        self.vocab.transform(descriptors, DIRECT_INDEX_LEVELS_UP)
    }

    fn bow_of(&mut self, map: &SparseMap, kf: KeyFrameId) -> &(BowVector, FeatureVector) {
        if !self.bows.contains_key(&kf) {
            let b = self.transform(&map.keyframes[kf].frame.descriptors);
            self.bows.insert(kf, b);
        }
        &self.bows[&kf]
    }

    /// Adds keyframe `kf` to the database without searching for a loop.
    pub fn add_keyframe(&mut self, map: &SparseMap, kf: KeyFrameId) {
        let bow = self.bow_of(map, kf).0.clone();
        self.db.add(kf, bow);
    }

    /// Keyframes to try when relocalising a frame of `descriptors`, best first (ORB-SLAM
    /// T-RO 2015 §V-C): the database's candidates among the good keyframes, grouped with their
    /// covisible keyframes.
    pub fn relocalisation_candidates(
        &self,
        map: &SparseMap,
        descriptors: &[super::Descriptor],
    ) -> Vec<KeyFrameId> {
        let (bow, _) = self.transform(descriptors);
        let params = CandidateParams::default();
        self.db
            .candidates(&bow, &params, &|e| map.keyframes[e].bad, &|e| {
                best_neighbours(map, e)
            })
            .into_iter()
            .map(|m| m.entry)
            .collect()
    }

    /// Searches for a loop at the new keyframe `kf`, closes it when one verifies (module docs)
    /// and adds `kf` to the database. Returns the loop closed.
    pub fn process(&mut self, map: &mut SparseMap, kf: KeyFrameId) -> Option<LoopClosure> {
        // Earlier keyframes not yet in the database (the map's first ones) go in; removed ones
        // leave it.
        for k in 0..kf {
            let bad = map.keyframes[k].bad;
            if bad && self.bows.remove(&k).is_some() {
                self.db.remove(k);
            } else if !bad && self.db.bow(k).is_none() {
                self.add_keyframe(map, k);
            }
        }
        let result = self.detect(map, kf);
        self.add_keyframe(map, kf);
        let (candidate, s, matches) = result?;
        let closure = self.correct(map, kf, candidate, &s, &matches);
        self.last_loop = Some(kf);
        self.consistency.reset();
        tracing::info!(
            frame = closure.frame,
            loop_frame = closure.loop_frame,
            matches = closure.matches,
            correction_m = closure.correction_m,
            correction_deg = closure.correction_deg,
            "loop closed"
        );
        self.loops.push(closure);
        Some(closure)
    }

    /// Detection and verification: the candidate, `S` and the `(keypoint of kf, loop point)`
    /// matches.
    fn detect(&mut self, map: &SparseMap, kf: KeyFrameId) -> Option<VerifiedLoop> {
        if map.keyframes.len() <= MIN_KEYFRAMES_BETWEEN
            || self
                .last_loop
                .is_some_and(|l| kf < l + MIN_KEYFRAMES_BETWEEN)
        {
            return None;
        }
        let bow = self.bow_of(map, kf).0.clone();
        let connected: BTreeSet<KeyFrameId> = map
            .covisible(kf, CONNECTED_MIN_WEIGHT)
            .into_iter()
            .map(|(k, _)| k)
            .collect();
        let min_score = connected
            .iter()
            .filter_map(|&c| {
                let b = self.bows.get(&c)?;
                Some(bow.score(&b.0))
            })
            .fold(f64::INFINITY, f64::min);
        let params = CandidateParams {
            min_score: if min_score.is_finite() {
                min_score
            } else {
                0.0
            },
            ..CandidateParams::default()
        };
        let candidates = self.db.candidates(
            &bow,
            &params,
            &|e| e == kf || connected.contains(&e) || map.keyframes[e].bad,
            &|e| best_neighbours(map, e),
        );
        let groups: Vec<(KeyFrameId, BTreeSet<KeyFrameId>)> = candidates
            .iter()
            .map(|m| {
                let mut g: BTreeSet<KeyFrameId> = map
                    .covisible(m.entry, CONNECTED_MIN_WEIGHT)
                    .into_iter()
                    .map(|(k, _)| k)
                    .collect();
                g.insert(m.entry);
                (m.entry, g)
            })
            .collect();
        let accepted = self.consistency.update(&groups);
        for candidate in accepted {
            if let Some((s, matches)) = self.verify(map, kf, candidate) {
                return Some((candidate, s, matches));
            }
        }
        None
    }

    /// Descriptor matches of `kf`'s map points to `candidate`'s under the same vocabulary
    /// node: distance at most [`TH_LOW`], ratio 0.75, one per loop point, orientation filter.
    fn bow_matches(
        &mut self,
        map: &SparseMap,
        kf: KeyFrameId,
        candidate: KeyFrameId,
    ) -> Vec<(usize, PointId)> {
        let fa = self.bow_of(map, kf).1.clone();
        let fb = self.bow_of(map, candidate).1.clone();
        let (a, b) = (&map.keyframes[kf], &map.keyframes[candidate]);
        let good = |p: Option<PointId>| p.filter(|&p| !map.points[p].bad);
        let mut best_for_point: BTreeMap<PointId, (usize, u32)> = BTreeMap::new();
        for (ia, ib) in fa.common(&fb) {
            for &i in ia {
                if good(a.points[i]).is_none() {
                    continue;
                }
                let Some((j, d, second, _, _)) =
                    super::search::best_of(&b.frame, &a.frame.descriptors[i], ib, |j| {
                        good(b.points[j]).is_some()
                    })
                else {
                    continue;
                };
                if d > TH_LOW || f64::from(d) >= 0.75 * f64::from(second) {
                    continue;
                }
                let p = b.points[j].expect("checked above");
                if best_for_point.get(&p).is_none_or(|&(_, bd)| d < bd) {
                    best_for_point.insert(p, (i, d));
                }
            }
        }
        let mut pairs: Vec<(usize, PointId)> = best_for_point
            .into_iter()
            .map(|(p, (i, _))| (i, p))
            .collect();
        pairs.sort_unstable();
        RotationHistogram::consistent(pairs, |&(i, p)| {
            let j = map.points[p].observation_in(candidate).unwrap_or(0);
            (
                a.frame.keypoints[i].angle_rad,
                b.frame.keypoints[j].angle_rad,
            )
        })
    }

    /// Whether the pair passes the reprojection test under `s` (module docs).
    fn reprojects(
        &self,
        map: &SparseMap,
        (kf, candidate): (KeyFrameId, KeyFrameId),
        s: &Sim3,
        s_inv: &Sim3,
        (i, p): (usize, PointId),
    ) -> bool {
        let a = &map.keyframes[kf];
        let b = &map.keyframes[candidate];
        let Some(j) = map.points[p].observation_in(candidate) else {
            return false;
        };
        let Some(q) = a.points[i] else { return false };
        let check = |pose: &Se3, x: DVec3, kp: &super::KeyPoint| -> bool {
            let Some(uv) = self.camera.project(pose.act(x)) else {
                return false;
            };
            let e = uv - DVec2::new(f64::from(kp.x_px), f64::from(kp.y_px));
            e.length_squared() / map.level_sigma2(kp.level) <= CHI2_REPROJECTION
        };
        check(
            &a.cam_from_world,
            s_inv.act(map.points[p].position),
            &a.frame.keypoints[i],
        ) && check(
            &b.cam_from_world,
            s.act(map.points[q].position),
            &b.frame.keypoints[j],
        )
    }

    /// Geometric verification of `candidate` for `kf` (module docs, step 2).
    fn verify(
        &mut self,
        map: &SparseMap,
        kf: KeyFrameId,
        candidate: KeyFrameId,
    ) -> Option<(Sim3, Vec<(usize, PointId)>)> {
        let matches = self.bow_matches(map, kf, candidate);
        if matches.len() < MIN_BOW_MATCHES {
            return None;
        }
        let a = &map.keyframes[kf];
        let src: Vec<DVec3> = matches
            .iter()
            .map(|&(i, _)| map.points[a.points[i].expect("matched")].position)
            .collect();
        let dst: Vec<DVec3> = matches
            .iter()
            .map(|&(_, p)| map.points[p].position)
            .collect();
        let fit = |idx: &[usize]| -> Option<Sim3> {
            let s: Vec<DVec3> = idx.iter().map(|&k| src[k]).collect();
            let d: Vec<DVec3> = idx.iter().map(|&k| dst[k]).collect();
            let t = crate::eval::align::umeyama(&s, &d, self.mono).ok()?;
            (t.scale.is_finite() && t.scale > 0.0 && t.translation.is_finite()).then_some(t)
        };
        let inliers_of = |s: &Sim3| -> Vec<usize> {
            let s_inv = s.inverse();
            (0..matches.len())
                .filter(|&k| self.reprojects(map, (kf, candidate), s, &s_inv, matches[k]))
                .collect()
        };
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
            self.seed ^ ((kf as u64) << 20) ^ candidate as u64,
        );
        let n = matches.len();
        let mut best: Option<(usize, Sim3)> = None;
        for _ in 0..RANSAC_ITERATIONS {
            let (x, y, z) = (
                rng.random_range(0..n),
                rng.random_range(0..n),
                rng.random_range(0..n),
            );
            if x == y || y == z || x == z {
                continue;
            }
            let Some(s) = fit(&[x, y, z]) else { continue };
            let k = inliers_of(&s).len();
            if best.as_ref().is_none_or(|(b, _)| k > *b) {
                best = Some((k, s));
            }
        }
        let (k, s) = best?;
        if k < MIN_RANSAC_INLIERS {
            return None;
        }
        let s = fit(&inliers_of(&s)).unwrap_or(s);
        let inliers = inliers_of(&s);
        if inliers.len() < MIN_RANSAC_INLIERS {
            return None;
        }
        let mut kept: Vec<(usize, PointId)> = inliers.iter().map(|&k| matches[k]).collect();
        // More matches: the loop side's points projected with the corrected pose.
        let corrected = a.cam_from_world * to_rigid(&s.inverse());
        let loop_points = neighbourhood_points(map, candidate);
        let taken_kp: BTreeSet<usize> = kept.iter().map(|m| m.0).collect();
        let taken_pt: BTreeSet<PointId> = kept.iter().map(|m| m.1).collect();
        let extra = self.project_points(map, kf, &corrected, &loop_points, &taken_kp, &taken_pt);
        kept.extend(extra);
        if kept.len() < MIN_LOOP_MATCHES {
            return None;
        }
        kept.sort_unstable();
        Some((s, kept))
    }

    /// Matches of `points` projected into keyframe `kf` posed at `cam_from_world`: a window of
    /// 10 pixels times the octave scale of the predicted level, distance at most [`TH_LOW`],
    /// keypoints and points in `taken_*` skipped.
    fn project_points(
        &self,
        map: &SparseMap,
        kf: KeyFrameId,
        cam_from_world: &Se3,
        points: &[PointId],
        taken_kp: &BTreeSet<usize>,
        taken_pt: &BTreeSet<PointId>,
    ) -> Vec<(usize, PointId)> {
        let frame = &map.keyframes[kf].frame;
        let centre = cam_from_world.inverse().translation;
        let mut best_for_kp: BTreeMap<usize, (PointId, u32)> = BTreeMap::new();
        for &p in points {
            if taken_pt.contains(&p) {
                continue;
            }
            let Some((uv, _, level, _)) =
                super::search::in_frustum(map, p, cam_from_world, centre, &self.camera)
            else {
                continue;
            };
            let radius = 10.0 * map.level_scale(level) as f32;
            let cands = frame.in_area(
                uv.x as f32,
                uv.y as f32,
                radius,
                level.saturating_sub(1),
                (level + 1).min(map.n_levels() as u8 - 1),
            );
            let mut best: Option<(usize, u32)> = None;
            for j in cands {
                if taken_kp.contains(&j) {
                    continue;
                }
                let d = super::hamming_distance(&map.points[p].descriptor, &frame.descriptors[j]);
                if best.is_none_or(|(_, b)| d < b) {
                    best = Some((j, d));
                }
            }
            if let Some((j, d)) = best
                && d <= TH_LOW
                && best_for_kp.get(&j).is_none_or(|&(_, bd)| d < bd)
            {
                best_for_kp.insert(j, (p, d));
            }
        }
        best_for_kp.into_iter().map(|(j, (p, _))| (j, p)).collect()
    }

    /// The correction (module docs, step 3).
    fn correct(
        &mut self,
        map: &mut SparseMap,
        kf: KeyFrameId,
        candidate: KeyFrameId,
        s: &Sim3,
        matches: &[(usize, PointId)],
    ) -> LoopClosure {
        let s_inv = s.inverse();
        let n = map.keyframes.len();
        let old: Vec<Sim3> = (0..n)
            .map(|k| Sim3::from_se3(&map.keyframes[k].cam_from_world))
            .collect();
        let before_centre = map.keyframes[kf].centre();
        let before_rotation = map.keyframes[kf].cam_from_world.rotation;
        // K_c: the closing keyframe and its connected keyframes.
        let mut window: BTreeSet<KeyFrameId> = map
            .covisible(kf, CONNECTED_MIN_WEIGHT)
            .into_iter()
            .map(|(k, _)| k)
            .collect();
        window.insert(kf);
        window.remove(&candidate);
        let covis_before: BTreeMap<KeyFrameId, BTreeSet<KeyFrameId>> = window
            .iter()
            .map(|&k| (k, map.covisible(k, 1).into_iter().map(|(o, _)| o).collect()))
            .collect();
        let essential_before: Vec<(KeyFrameId, KeyFrameId)> = (0..n)
            .filter(|&k| !map.keyframes[k].bad)
            .flat_map(|k| {
                map.covisible(k, ESSENTIAL_MIN_WEIGHT)
                    .into_iter()
                    .filter(move |&(o, _)| o < k)
                    .map(move |(o, _)| (k, o))
                    .collect::<Vec<_>>()
            })
            .collect();
        // Move K_c and its points by S.
        let mut corrected_points: BTreeSet<PointId> = BTreeSet::new();
        for &k in &window {
            for p in map.keyframes[k].points.iter().flatten() {
                if !map.points[*p].bad {
                    corrected_points.insert(*p);
                }
            }
        }
        for &p in &corrected_points {
            map.points[p].position = s.act(map.points[p].position);
        }
        let mut values = old.clone();
        for &k in &window {
            values[k] = old[k] * s_inv;
            map.keyframes[k].cam_from_world = to_rigid(&values[k]);
        }
        for &p in &corrected_points {
            map.update_normal_and_depth(p);
        }
        // Loop fusion: the matched loop points replace their duplicates in K, the loop side's
        // points are fused into K_c.
        for &(i, p) in matches {
            if map.points[p].bad {
                continue;
            }
            match map.keyframes[kf].points[i] {
                Some(q) if q == p => {}
                Some(q) if !map.points[q].bad => map.replace_point(q, p),
                _ => {
                    if map.points[p].observation_in(kf).is_none() {
                        map.add_observation(p, kf, i);
                    }
                }
            }
            if !map.points[p].bad {
                map.update_descriptor(p);
                map.update_normal_and_depth(p);
            }
        }
        let loop_points = neighbourhood_points(map, candidate);
        for &k in &window {
            if !map.keyframes[k].bad {
                super::search::fuse(map, k, &loop_points, &self.camera);
            }
        }
        // The essential graph.
        let good: Vec<KeyFrameId> = (0..n).filter(|&k| !map.keyframes[k].bad).collect();
        let mut edges: Vec<PoseEdge> = Vec::new();
        let mut seen: BTreeSet<(KeyFrameId, KeyFrameId)> = BTreeSet::new();
        let mut push = |edges: &mut Vec<PoseEdge>, i: usize, j: usize, m: Sim3| {
            let key = (i.max(j), i.min(j));
            if i != j && seen.insert(key) {
                edges.push(PoseEdge {
                    i,
                    j,
                    i_from_j: m,
                    weight: 1.0,
                });
            }
        };
        // New loop links, measured after the correction.
        for &k in &window {
            if map.keyframes[k].bad {
                continue;
            }
            for (o, _) in map.covisible(k, 1) {
                if !window.contains(&o) && !covis_before[&k].contains(&o) {
                    push(&mut edges, k, o, values[k] * values[o].inverse());
                }
            }
        }
        push(
            &mut edges,
            kf,
            candidate,
            values[kf] * values[candidate].inverse(),
        );
        // The temporal chain and the strong covisibility links, measured before it.
        // The chain stands in for ORB-SLAM's spanning tree, whose edges are kept beside the
        // loop links: where a loop link joins the same two keyframes, the two measurements
        // disagree by the loop's error, which the optimisation spreads along the chain.
        for w in good.windows(2) {
            edges.push(PoseEdge {
                i: w[1],
                j: w[0],
                i_from_j: old[w[1]] * old[w[0]].inverse(),
                weight: 1.0,
            });
        }
        for &(k, o) in &essential_before {
            if !map.keyframes[k].bad && !map.keyframes[o].bad {
                push(&mut edges, k, o, old[k] * old[o].inverse());
            }
        }
        let index: BTreeMap<KeyFrameId, usize> =
            good.iter().enumerate().map(|(i, &k)| (k, i)).collect();
        let mut nodes: Vec<Sim3> = good.iter().map(|&k| values[k]).collect();
        let fixed: Vec<bool> = good.iter().map(|&k| k == candidate).collect();
        let graph_edges: Vec<PoseEdge> = edges
            .iter()
            .filter_map(|e| {
                Some(PoseEdge {
                    i: *index.get(&e.i)?,
                    j: *index.get(&e.j)?,
                    ..*e
                })
            })
            .collect();
        let report = optimise(
            &mut nodes,
            &fixed,
            &graph_edges,
            !self.mono,
            POSE_GRAPH_ITERATIONS,
        );
        tracing::debug!(?report, edges = graph_edges.len(), "essential graph");
        // Points follow their reference keyframe: the first good keyframe observing them.
        for (p, point) in map.points.iter_mut().enumerate() {
            if point.bad {
                continue;
            }
            let reference = std::iter::once(point.first_keyframe)
                .chain(point.observations.iter().map(|o| o.0))
                .find(|&k| index.contains_key(&k));
            let Some(r) = reference else { continue };
            let base = if corrected_points.contains(&p) {
                old[r] * s_inv
            } else {
                old[r]
            };
            let moved = nodes[index[&r]].inverse().act(base.act(point.position));
            if moved.is_finite() {
                point.position = moved;
            }
        }
        for (i, &k) in good.iter().enumerate() {
            map.keyframes[k].cam_from_world = to_rigid(&nodes[i]);
        }
        let corrected_points_all: Vec<PointId> = (0..map.points.len())
            .filter(|&p| !map.points[p].bad)
            .collect();
        for p in corrected_points_all {
            map.update_normal_and_depth(p);
        }
        let after = &map.keyframes[kf];
        LoopClosure {
            frame: after.frame.index,
            loop_frame: map.keyframes[candidate].frame.index,
            matches: matches.len(),
            correction_m: (after.centre() - before_centre).length(),
            correction_deg: (after.cam_from_world.rotation.inverse() * before_rotation)
                .angle()
                .to_degrees(),
            scale: s.scale,
        }
    }
}

/// The best covisible keyframes of `kf` ([`GROUP_NEIGHBOURS`]).
fn best_neighbours(map: &SparseMap, kf: KeyFrameId) -> Vec<KeyFrameId> {
    map.covisible(kf, 1)
        .into_iter()
        .take(GROUP_NEIGHBOURS)
        .map(|(k, _)| k)
        .collect()
}

/// The good points of `kf` and of its best covisible keyframes, by increasing id.
fn neighbourhood_points(map: &SparseMap, kf: KeyFrameId) -> Vec<PointId> {
    let mut set: BTreeSet<PointId> = BTreeSet::new();
    for k in std::iter::once(kf).chain(best_neighbours(map, kf)) {
        for &p in map.keyframes[k].points.iter().flatten() {
            if !map.points[p].bad {
                set.insert(p);
            }
        }
    }
    set.into_iter().collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Intrinsics;
    use crate::geometry::so3::So3;
    use crate::sparse::frame::SparseFrame;
    use crate::sparse::orb::{KeyPoint, OrbFeatures};
    use rand::{Rng, SeedableRng};

    const W: u32 = 640;
    const H: u32 = 480;

    fn camera() -> SearchCamera {
        SearchCamera {
            intrinsics: Intrinsics::from_array([400.0, 400.0, 319.5, 239.5]),
            bf: 40.0,
            size: (W, H),
        }
    }

    /// World points with a descriptor each: on a cylinder of radius 5 m around the origin, or
    /// (`wall`) on the plane z = 3 for x in −10..30 m.
    fn world(seed: u64, wall: bool) -> (Vec<DVec3>, Vec<super::super::Descriptor>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = if wall { 6000 } else { 2500 };
        let pts = (0..n)
            .map(|_| {
                if wall {
                    return DVec3::new(
                        rng.random_range(-10.0..30.0),
                        rng.random_range(-1.2..1.2),
                        3.0,
                    );
                }
                let a = rng.random_range(0.0..std::f64::consts::TAU);
                DVec3::new(5.0 * a.cos(), rng.random_range(-1.2..1.2), 5.0 * a.sin())
            })
            .collect();
        let desc = (0..n).map(|_| rng.random()).collect();
        (pts, desc)
    }

    /// `cam_from_world` of a camera at `centre` looking along `yaw` (radians about −y, from +z).
    fn looking(centre: DVec3, yaw: f64) -> Se3 {
        Se3::new(So3::exp(DVec3::new(0.0, -yaw, 0.0)), centre).inverse()
    }

    /// Keyframes after a point's first keyframe that still match it: later ones make a new
    /// point for the same world point (tracking that lost the earlier map to drift).
    const TRACK_WINDOW: usize = 5;

    /// A map built along `truth` (cam_from_world per keyframe) with a drift of the world
    /// accumulated per keyframe ([`TRACK_WINDOW`]; `linked`: every keyframe matches every
    /// earlier point instead). Returns the map.
    fn drifted_map(truth: &[Se3], linked: bool, seed: u64, wall: bool) -> SparseMap {
        let (pts, desc) = world(seed, wall);
        let cam = camera();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 1);
        let drift_step = Se3::new(
            So3::exp(DVec3::new(0.0, 0.0009, 0.0)),
            DVec3::new(0.005, 0.0, 0.0),
        );
        let mut drift = Se3::IDENTITY;
        let mut map = SparseMap::new(1.2, 8);
        // The newest map point of each world point, with the keyframe that made it.
        let mut made: Vec<Option<(PointId, usize)>> = vec![None; pts.len()];
        for (k, t) in truth.iter().enumerate() {
            // A drift of the world seen by keyframe k: its points sit at drift · p.
            let estimate = *t * drift.inverse();
            let world_drift = drift;
            drift = drift_step * drift;
            let mut keypoints = Vec::new();
            let mut descriptors = Vec::new();
            let mut depth = Vec::new();
            let mut which = Vec::new();
            for (w, p) in pts.iter().enumerate() {
                let pc = t.act(*p);
                let Some(uv) = cam.project(pc) else { continue };
                if pc.z < 0.5 {
                    continue;
                }
                keypoints.push(KeyPoint {
                    x_px: uv.x as f32,
                    y_px: uv.y as f32,
                    level: 0,
                    scale: 1.0,
                    angle_rad: 0.0,
                    response: 1.0,
                });
                let mut d = desc[w];
                for _ in 0..3 {
                    let b = rng.random_range(0..256);
                    d[b / 8] ^= 1 << (b % 8);
                }
                descriptors.push(d);
                depth.push(pc.z as f32);
                which.push(w);
            }
            let frame = SparseFrame::new(
                k,
                k as f64,
                OrbFeatures {
                    keypoints,
                    descriptors,
                },
                depth,
                cam.bf,
                &image::RgbImage::new(W, H),
            );
            let kf = map.add_keyframe(frame, estimate);
            for (i, &w) in which.iter().enumerate() {
                match made[w] {
                    Some((p, c)) if linked || k - c <= TRACK_WINDOW => {
                        map.add_observation(p, kf, i)
                    }
                    _ => made[w] = Some((map.add_point(world_drift.act(pts[w]), kf, i), k)),
                }
            }
        }
        for p in 0..map.points.len() {
            map.update_descriptor(p);
            map.update_normal_and_depth(p);
        }
        map
    }

    fn centre_errors(map: &SparseMap, truth: &[Se3]) -> Vec<f64> {
        truth
            .iter()
            .enumerate()
            .map(|(k, t)| (map.keyframes[k].centre() - t.inverse().translation).length())
            .collect()
    }

    fn run(map: &mut SparseMap) -> Vec<LoopClosure> {
        let mut closer = LoopCloser::new(Vocabulary::builtin(), camera(), false, 0);
        for k in 0..map.keyframes.len() {
            closer.process(map, k);
        }
        closer.loops
    }

    #[test]
    fn a_drifted_return_to_the_start_is_closed() {
        // A circle of 1 m radius, looking outwards, 10° a keyframe, then 150° more.
        let truth: Vec<Se3> = (0..51)
            .map(|k| {
                let a = (k as f64 * 10.0).to_radians();
                looking(DVec3::new(a.sin(), 0.0, a.cos()), a)
            })
            .collect();
        let mut map = drifted_map(&truth, false, 7, false);
        let before = centre_errors(&map, &truth);
        let loops = run(&mut map);
        assert!(!loops.is_empty(), "no loop closed");
        let first = loops[0];
        assert!(first.frame >= 30 && first.loop_frame < 5, "{first:?}");
        assert!(first.correction_m > 0.05, "{first:?}");
        let after = centre_errors(&map, &truth);
        let rms = |e: &[f64]| (e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64).sqrt();
        let (b, a) = (rms(&before[36..]), rms(&after[36..]));
        assert!(a < b / 3.0, "second pass: {b:.3} m before, {a:.3} m after");
        assert!(
            rms(&after) < rms(&before) / 3.0,
            "{:.3} -> {:.3}",
            rms(&before),
            rms(&after)
        );
    }

    #[test]
    fn a_path_that_never_returns_closes_no_loop() {
        // A straight line along a wall, 0.4 m a keyframe, over 20 m of it.
        let truth: Vec<Se3> = (0..50)
            .map(|k| looking(DVec3::new(-6.0 + 0.4 * k as f64, 0.0, 0.0), 0.0))
            .collect();
        let mut map = drifted_map(&truth, true, 8, true);
        assert!(run(&mut map).is_empty());
    }
}
