//! Guided matching of map points to keypoints (ORB-SLAM T-RO 2015 §V-B, §V-D, §VI-C,
//! ORB-SLAM2 §III): by projection from a pose guess into a window, by descriptor against a
//! keyframe, and the fusion of duplicate points.
//!
//! Distances: a match needs a Hamming distance of at most [`TH_HIGH`] (projection searches)
//! or [`TH_LOW`] (descriptor searches, fusion, triangulation). A point with a right
//! coordinate is also checked against the keypoint's: `|u_R − û_R| ≤ r`.
//!
//! **Orientation consistency.** Between two images the keypoint angles of true matches differ
//! by about the same rotation: the differences are binned in [`HISTOGRAM_BINS`] bins of 12°
//! and only matches in the three fullest bins survive (a bin under a tenth of the fullest
//! does not count).

use super::frame::SparseFrame;
use super::map::{KeyFrameId, PointId, SparseMap};
use crate::geometry::camera::Intrinsics;
use crate::geometry::se3::Se3;
use glam::{DVec2, DVec3};

/// Largest descriptor distance of a projection match.
pub const TH_HIGH: u32 = 100;
/// Largest descriptor distance of a descriptor, fusion or triangulation match.
pub const TH_LOW: u32 = 50;
/// Bins of the orientation histogram.
pub const HISTOGRAM_BINS: usize = 30;

/// The camera model of the searches: pinhole intrinsics and `bf` (baseline · fx of the real
/// or virtual stereo pair; 0 in mono, where right coordinates are not used).
#[derive(Clone, Copy, Debug)]
pub struct SearchCamera {
    /// Intrinsics of the (undistorted) images.
    pub intrinsics: Intrinsics,
    /// Baseline times fx, metres · pixels.
    pub bf: f64,
    /// Image size, pixels.
    pub size: (u32, u32),
}

impl SearchCamera {
    /// Whether there is no (real or virtual) stereo pair.
    pub fn mono(&self) -> bool {
        self.bf <= 0.0
    }

    /// The pixel of camera-frame point `pc` (`None` behind the camera or outside the image).
    pub fn project(&self, pc: DVec3) -> Option<DVec2> {
        if pc.z <= 0.0 {
            return None;
        }
        let k = &self.intrinsics;
        let u = k.fx * pc.x / pc.z + k.cx;
        let v = k.fy * pc.y / pc.z + k.cy;
        let (w, h) = (f64::from(self.size.0), f64::from(self.size.1));
        (u >= 0.0 && v >= 0.0 && u < w && v < h).then_some(DVec2::new(u, v))
    }
}

/// The orientation filter of the module docs.
#[derive(Clone, Debug)]
pub struct RotationHistogram {
    bins: Vec<Vec<usize>>,
}

impl Default for RotationHistogram {
    fn default() -> Self {
        Self {
            bins: vec![Vec::new(); HISTOGRAM_BINS],
        }
    }
}

impl RotationHistogram {
    /// Records match `id` whose keypoint angles differ by `a1 − a0` (radians).
    pub fn add(&mut self, a0: f32, a1: f32, id: usize) {
        let deg = (a1 - a0).to_degrees().rem_euclid(360.0);
        let bin = ((deg / 360.0 * HISTOGRAM_BINS as f32) as usize).min(HISTOGRAM_BINS - 1);
        self.bins[bin].push(id);
    }

    /// The ids outside the three fullest bins (the matches to drop).
    pub fn rejected(&self) -> Vec<usize> {
        let mut order: Vec<usize> = (0..HISTOGRAM_BINS).collect();
        order.sort_by(|&a, &b| self.bins[b].len().cmp(&self.bins[a].len()).then(a.cmp(&b)));
        let max = self.bins[order[0]].len();
        let mut keep = [false; HISTOGRAM_BINS];
        keep[order[0]] = true;
        for &b in &order[1..3] {
            if self.bins[b].len() as f64 > 0.1 * max as f64 {
                keep[b] = true;
            }
        }
        let mut out: Vec<usize> = (0..HISTOGRAM_BINS)
            .filter(|&b| !keep[b])
            .flat_map(|b| self.bins[b].iter().copied())
            .collect();
        out.sort_unstable();
        out
    }

    /// The matches of `pairs` that pass the filter, in their order; `angles` gives a match's
    /// two keypoint angles `(a0, a1)`.
    pub fn consistent<T>(pairs: Vec<T>, angles: impl Fn(&T) -> (f32, f32)) -> Vec<T> {
        let mut hist = Self::default();
        for (k, m) in pairs.iter().enumerate() {
            let (a0, a1) = angles(m);
            hist.add(a0, a1, k);
        }
        let rejected = hist.rejected();
        pairs
            .into_iter()
            .enumerate()
            .filter(|(k, _)| rejected.binary_search(k).is_err())
            .map(|(_, m)| m)
            .collect()
    }
}

/// A frame being tracked: its features and the map point each keypoint is matched to.
#[derive(Clone, Debug)]
pub struct TrackedFrame {
    /// The features.
    pub frame: SparseFrame,
    /// Matched map point per keypoint.
    pub points: Vec<Option<PointId>>,
    /// Whether the pose optimisation rejected the match.
    pub outlier: Vec<bool>,
}

impl TrackedFrame {
    /// A frame with no matches.
    pub fn new(frame: SparseFrame) -> Self {
        let n = frame.len();
        Self {
            frame,
            points: vec![None; n],
            outlier: vec![false; n],
        }
    }

    /// Matches (outliers included).
    pub fn n_matches(&self) -> usize {
        self.points.iter().flatten().count()
    }

    /// Matches the pose optimisation kept.
    pub fn n_inliers(&self) -> usize {
        self.points
            .iter()
            .zip(&self.outlier)
            .filter(|(p, o)| p.is_some() && !**o)
            .count()
    }

    /// Whether point `p` is already matched.
    pub fn has_point(&self, p: PointId) -> bool {
        self.points.contains(&Some(p))
    }
}

/// Best and second-best distance of `descriptor` among `candidates` of `frame` that pass
/// `accept`; `(index, best, second, level of the best, level of the second)`.
pub(super) fn best_of(
    frame: &SparseFrame,
    descriptor: &super::Descriptor,
    candidates: &[usize],
    mut accept: impl FnMut(usize) -> bool,
) -> Option<(usize, u32, u32, u8, Option<u8>)> {
    let mut best: Option<(usize, u32)> = None;
    let mut second = (u32::MAX, None);
    for &i in candidates {
        if !accept(i) {
            continue;
        }
        let d = super::hamming_distance(descriptor, &frame.descriptors[i]);
        match best {
            Some((_, b)) if d >= b => {
                if d < second.0 {
                    second = (d, Some(frame.keypoints[i].level));
                }
            }
            Some((bi, b)) => {
                second = (b, Some(frame.keypoints[bi].level));
                best = Some((i, d));
            }
            None => best = Some((i, d)),
        }
    }
    best.map(|(i, d)| (i, d, second.0, frame.keypoints[i].level, second.1))
}

/// Matches the points of the last frame to `current` by projecting them with the predicted
/// pose `cam_from_world` (tracking with the motion model, ORB-SLAM T-RO 2015 §V-B). The window
/// is `radius_px · s` (`s` the octave scale of the last frame's keypoint); with depth, a
/// camera moving forward (backward) looks on the same or finer (coarser) levels only.
/// Returns the matches made.
pub fn match_last_frame(
    map: &SparseMap,
    current: &mut TrackedFrame,
    last: &TrackedFrame,
    last_cam_from_world: &Se3,
    cam_from_world: &Se3,
    camera: &SearchCamera,
    radius_px: f32,
) -> usize {
    let mono = camera.mono();
    let n_levels = map.n_levels() as u8;
    // Camera motion along the last frame's optical axis.
    let last_from_current = *last_cam_from_world * cam_from_world.inverse();
    let tz = last_from_current.translation.z;
    let forward = !mono && tz > camera.bf / camera.intrinsics.fx;
    let backward = !mono && -tz > camera.bf / camera.intrinsics.fx;
    let mut hist = RotationHistogram::default();
    let mut made = 0;
    for (i, p) in last.points.iter().enumerate() {
        let Some(p) = *p else { continue };
        if last.outlier[i] || map.points[p].bad {
            continue;
        }
        let point = &map.points[p];
        let pc = cam_from_world.act(point.position);
        let Some(uv) = camera.project(pc) else {
            continue;
        };
        let last_level = last.frame.keypoints[i].level;
        let radius = radius_px * map.level_scale(last_level) as f32;
        let (lo, hi) = if forward {
            (last_level, n_levels - 1)
        } else if backward {
            (0, last_level)
        } else {
            (
                last_level.saturating_sub(1),
                (last_level + 1).min(n_levels - 1),
            )
        };
        let candidates = current
            .frame
            .in_area(uv.x as f32, uv.y as f32, radius, lo, hi);
        let ur = (!mono).then(|| uv.x - camera.bf / pc.z);
        let found = best_of(&current.frame, &point.descriptor, &candidates, |j| {
            if current.points[j].is_some_and(|q| !map.points[q].observations.is_empty()) {
                return false;
            }
            match (ur, current.frame.u_right_px[j]) {
                (Some(a), Some(b)) => (a - f64::from(b)).abs() <= f64::from(radius),
                _ => true,
            }
        });
        if let Some((j, d, ..)) = found
            && d <= TH_HIGH
        {
            current.points[j] = Some(p);
            current.outlier[j] = false;
            hist.add(
                last.frame.keypoints[i].angle_rad,
                current.frame.keypoints[j].angle_rad,
                j,
            );
            made += 1;
        }
    }
    for j in hist.rejected() {
        current.points[j] = None;
        made -= 1;
    }
    made
}

/// Whether point `p` can be seen from `cam_from_world`: in front, inside the image, within its
/// distance range and at less than 60° from its mean viewing direction (ORB-SLAM T-RO 2015
/// §V-D, steps 1–4). Returns the pixel, the predicted level and the view cosine.
pub fn in_frustum(
    map: &SparseMap,
    p: PointId,
    cam_from_world: &Se3,
    centre: DVec3,
    camera: &SearchCamera,
) -> Option<(DVec2, f64, u8, f64)> {
    let point = &map.points[p];
    let pc = cam_from_world.act(point.position);
    let uv = camera.project(pc)?;
    let po = point.position - centre;
    let dist = po.length();
    if dist < 0.8 * point.min_distance || dist > 1.2 * point.max_distance {
        return None;
    }
    let cos = po.dot(point.normal) / dist;
    if cos < 0.5 {
        return None;
    }
    Some((uv, pc.z, map.predict_level(p, dist), cos))
}

/// Matches `points` (the local map) into `current` by projection from `cam_from_world`
/// (ORB-SLAM T-RO 2015 §V-D): each point in the frustum ([`in_frustum`]) is searched in a
/// window of `radius_px · f · s` around its projection (`f` = 2.5 when it is seen head-on,
/// cosine > 0.998, else 4; `s` the octave scale of its predicted level) on the predicted level
/// and the one below, with a ratio test of 0.8 against the second best on the same level.
/// Points already matched are skipped; each point in the frustum is counted as visible.
/// Returns the matches made.
pub fn match_local_points(
    map: &mut SparseMap,
    current: &mut TrackedFrame,
    points: &[PointId],
    cam_from_world: &Se3,
    camera: &SearchCamera,
    radius_px: f32,
) -> usize {
    let mono = camera.mono();
    let centre = cam_from_world.inverse().translation;
    // The points the frame holds already (`points` has no repeats, so those matched below
    // need not join).
    let held: std::collections::HashSet<PointId> =
        current.points.iter().flatten().copied().collect();
    let mut made = 0;
    for &p in points {
        if map.points[p].bad || held.contains(&p) {
            continue;
        }
        let Some((uv, z, level, cos)) = in_frustum(map, p, cam_from_world, centre, camera) else {
            continue;
        };
        map.points[p].visible += 1;
        let f = if cos > 0.998 { 2.5 } else { 4.0 };
        let radius = radius_px * f * map.level_scale(level) as f32;
        let candidates = current.frame.in_area(
            uv.x as f32,
            uv.y as f32,
            radius,
            level.saturating_sub(1),
            level,
        );
        let ur = (!mono).then(|| uv.x - camera.bf / z);
        let descriptor = map.points[p].descriptor;
        let found = best_of(&current.frame, &descriptor, &candidates, |j| {
            if current.points[j].is_some_and(|q| !map.points[q].observations.is_empty()) {
                return false;
            }
            match (ur, current.frame.u_right_px[j]) {
                (Some(a), Some(b)) => (a - f64::from(b)).abs() <= f64::from(radius),
                _ => true,
            }
        });
        if let Some((j, d, second, level1, level2)) = found {
            if d > TH_HIGH {
                continue;
            }
            if level2 == Some(level1) && d as f64 > 0.8 * second as f64 {
                continue;
            }
            current.points[j] = Some(p);
            current.outlier[j] = false;
            made += 1;
        }
    }
    made
}

/// Matches the keypoints of `current` to the map points of keyframe `kf` by descriptor alone
/// (when no pose guess can be trusted: tracking the reference keyframe, relocalisation):
/// nearest neighbour with distance at most [`TH_LOW`], ratio `ratio` to the second, and the
/// orientation filter. Returns `(keypoint of current, point)` pairs.
pub fn match_keyframe_by_descriptor(
    map: &SparseMap,
    kf: KeyFrameId,
    current: &SparseFrame,
    ratio: f64,
) -> Vec<(usize, PointId)> {
    let keyframe = &map.keyframes[kf];
    let kf_points: Vec<(usize, PointId)> = keyframe
        .points
        .iter()
        .enumerate()
        .filter_map(|(i, p)| p.filter(|&p| !map.points[p].bad).map(|p| (i, p)))
        .collect();
    // For each keypoint of the current frame, the best keyframe point.
    let mut best_for_point: std::collections::BTreeMap<PointId, (usize, u32)> = Default::default();
    for (j, d) in current.descriptors.iter().enumerate() {
        let mut best = (u32::MAX, usize::MAX, 0usize);
        let mut second = u32::MAX;
        for &(i, p) in &kf_points {
            let dist = super::hamming_distance(d, &keyframe.frame.descriptors[i]);
            if dist < best.0 {
                second = best.0;
                best = (dist, i, p);
            } else if dist < second {
                second = dist;
            }
        }
        if best.0 > TH_LOW || (best.0 as f64) >= ratio * second as f64 {
            continue;
        }
        let p = best.2;
        // One keypoint per point: the nearest.
        match best_for_point.get(&p) {
            Some(&(_, dist)) if dist <= best.0 => {}
            _ => {
                best_for_point.insert(p, (j, best.0));
            }
        }
    }
    let mut pairs: Vec<(usize, PointId)> = best_for_point
        .into_iter()
        .map(|(p, (j, _))| (j, p))
        .collect();
    pairs.sort_unstable();
    RotationHistogram::consistent(pairs, |&(j, p)| {
        let i = map.points[p].observation_in(kf).unwrap_or(0);
        (
            keyframe.frame.keypoints[i].angle_rad,
            current.keypoints[j].angle_rad,
        )
    })
}

/// Projects `points` into keyframe `kf` and merges each with the keypoint it lands on
/// (ORB-SLAM T-RO 2015 §VI-E, "local mapping": duplicates are fused): a window of `3 · s`
/// pixels on the predicted level ± 1, reprojection error gated by χ² (5.99 without, 7.8 with a
/// right coordinate), distance at most [`TH_LOW`]. Where the keypoint already has a point the
/// one with more observations survives; otherwise the keypoint is added as an observation.
/// Returns the points fused or added.
pub fn fuse(
    map: &mut SparseMap,
    kf: KeyFrameId,
    points: &[PointId],
    camera: &SearchCamera,
) -> usize {
    let mono = camera.mono();
    let cam_from_world = map.keyframes[kf].cam_from_world;
    let centre = map.keyframes[kf].centre();
    let mut changed = 0;
    for &p in points {
        if map.points[p].bad || map.points[p].observation_in(kf).is_some() {
            continue;
        }
        let Some((uv, z, level, _)) = in_frustum(map, p, &cam_from_world, centre, camera) else {
            continue;
        };
        let radius = 3.0 * map.level_scale(level) as f32;
        let frame = &map.keyframes[kf].frame;
        let candidates = frame.in_area(
            uv.x as f32,
            uv.y as f32,
            radius,
            level.saturating_sub(1),
            (level + 1).min(map.n_levels() as u8 - 1),
        );
        let ur = uv.x - camera.bf / z;
        let descriptor = map.points[p].descriptor;
        let mut best: Option<(usize, u32)> = None;
        for &j in &candidates {
            let kp = &frame.keypoints[j];
            let inv_sigma2 = 1.0 / map.level_sigma2(kp.level);
            let ex = uv.x - f64::from(kp.x_px);
            let ey = uv.y - f64::from(kp.y_px);
            let chi2 = match (mono, frame.u_right_px[j]) {
                (false, Some(kur)) => {
                    let er = ur - f64::from(kur);
                    (ex * ex + ey * ey + er * er) * inv_sigma2 > 7.8
                }
                _ => (ex * ex + ey * ey) * inv_sigma2 > 5.99,
            };
            if chi2 {
                continue;
            }
            let d = super::hamming_distance(&descriptor, &frame.descriptors[j]);
            if best.is_none_or(|(_, b)| d < b) {
                best = Some((j, d));
            }
        }
        let Some((j, d)) = best else { continue };
        if d > TH_LOW {
            continue;
        }
        match map.keyframes[kf].points[j] {
            Some(q) if !map.points[q].bad => {
                if map.n_obs(q) > map.n_obs(p) {
                    map.replace_point(p, q);
                } else {
                    map.replace_point(q, p);
                }
            }
            _ => {
                map.add_observation(p, kf, j);
                map.update_descriptor(p);
                map.update_normal_and_depth(p);
            }
        }
        changed += 1;
    }
    changed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_histogram_keeps_the_three_fullest_bins() {
        let mut h = RotationHistogram::default();
        let mut id = 0;
        // 20 matches rotated by 10°, 5 by 40°, 3 by 100°, 1 by 200° (under a tenth of 20).
        for (n, deg) in [(20, 10.0f32), (5, 40.0), (3, 100.0), (1, 200.0)] {
            for _ in 0..n {
                h.add(0.3, 0.3 + deg.to_radians(), id);
                id += 1;
            }
        }
        assert_eq!(h.rejected(), vec![28]);
        let mut g = RotationHistogram::default();
        for i in 0..10 {
            g.add(0.0, 0.05, i);
        }
        g.add(0.0, 3.0, 10);
        // The second bin has 1, not more than a tenth of 10.
        assert_eq!(g.rejected(), vec![10]);
    }

    #[test]
    fn a_projection_outside_the_image_or_behind_is_none() {
        let camera = SearchCamera {
            intrinsics: Intrinsics::from_array([100.0, 100.0, 50.0, 40.0]),
            bf: 8.0,
            size: (100, 80),
        };
        assert!(camera.project(DVec3::new(0.0, 0.0, -1.0)).is_none());
        assert!(camera.project(DVec3::new(1.0, 0.0, 1.0)).is_none());
        let uv = camera.project(DVec3::new(0.1, -0.2, 2.0)).unwrap();
        assert!((uv - DVec2::new(55.0, 30.0)).length() < 1e-12);
    }
}
