//! The keyframe buffer (DROID-SLAM's "depth video", §3.3–3.4): the keyframes that bundle
//! adjustment optimises and the frame graph indexes, and DROID's frame distance between them.
//!
//! # Per keyframe `k`
//! - [`FrameData`]: the input frame's stamp and index, luma at input resolution, features on
//!   the 1/`s` grid (channel-last `[H/s, W/s, D]`), the right image and its features (stereo),
//!   the sensor inverse depth on the grid (`0` where unknown: RGB-D, or the depth prior) and
//!   the context network's maps (learned operator).
//! - `cam_from_world`, and `disp`, the inverse depth per grid cell, with `known`: the cells
//!   whose inverse depth is measured (sensor) or estimated by BA rather than filled in.
//! - `color`: the image at grid resolution, for the point cloud.
//!
//! Keyframes are ordered by time. Only the newest `video.buffer` keep their images and
//! features ([`KeyframeBuffer::push`] freezes the oldest active one beyond that): a frozen
//! keyframe keeps its pose and depths but takes part in no BA, so memory grows by a few KiB
//! per keyframe beyond the buffer. [`KeyframeBuffer::remove`] shifts later keyframes down by
//! one, matching [`crate::graph::FactorGraph::rm_keyframe`].
//!
//! # Frame distance
//! [`KeyframeBuffer::frame_distance`] is DROID's `distance(beta)` with `beta = graph.beta` (`depth_video.py`): the mean
//! induced flow of `i`'s known cells in `j`, mixing the full motion and its translation only
//! (`beta` on the full flow), averaged over both directions.

use super::places::KeyframePlaces;
use super::setup::Setup;
use crate::features::FeatureMap;
use crate::geometry::{Se3, transfer};
use crate::place::BowVector;
use crate::update::Luma;
use glam::DVec2;
use image::RgbImage;
use std::sync::Arc;

/// Per-frame data the system keeps for a keyframe (and for a frame waiting for the refill).
pub(crate) struct FrameData {
    pub tstamp_secs: f64,
    /// The input frame index: a stable id for the learned operator's per-edge state.
    pub frame_id: u64,
    /// cnet's hidden-state init and context (learned operator only).
    pub context: Option<crate::net::ContextMaps>,
    pub luma: Luma,
    /// Shared, so that a BA call can borrow the maps of its keyframes while it updates their
    /// poses and depths, without copying them.
    pub features: Arc<FeatureMap>,
    pub right: Option<(Luma, Arc<FeatureMap>)>,
    pub sensor_disp: Option<Vec<f64>>,
}

impl FrameData {
    /// Bytes of the images, features, depths and context held.
    pub fn memory_bytes(&self) -> usize {
        let luma = |l: &Luma| l.data.len() * std::mem::size_of::<f32>();
        let feats = |f: &FeatureMap| f.data.len() * std::mem::size_of::<f32>();
        luma(&self.luma)
            + feats(&self.features)
            + self.right.as_ref().map_or(0, |(l, f)| luma(l) + feats(f))
            + self.sensor_disp.as_ref().map_or(0, |v| v.len() * 8)
            + self
                .context
                .as_ref()
                .map_or(0, crate::net::ContextMaps::memory_bytes)
    }
}

/// One keyframe (see the module docs).
pub(crate) struct Keyframe {
    pub data: FrameData,
    pub cam_from_world: Se3,
    pub disp: Vec<f64>,
    /// Cells whose inverse depth is measured (sensor) or estimated by BA, not filled in.
    pub known: Vec<bool>,
    /// Cells whose inverse depth a BA edge observed with confidence
    /// (`system.confident_weight`): in mono, where every cell is `known`, the ones that are
    /// estimates rather than guesses.
    pub estimated: Vec<bool>,
    /// Images and features released to bound memory; the pose and depths stay, but the
    /// keyframe no longer takes part in any BA.
    pub frozen: bool,
    /// The image at grid resolution, for the point cloud's colours.
    pub color: RgbImage,
}

impl Keyframe {
    /// Bytes held.
    pub fn memory_bytes(&self) -> usize {
        self.data.memory_bytes()
            + self.disp.len() * 8
            + self.known.len()
            + self.estimated.len()
            + self.color.as_raw().len()
    }

    /// Drops everything a BA needs but the pose and depths.
    fn freeze(&mut self) {
        self.frozen = true;
        self.data.luma.data = Vec::new();
        let f = &self.data.features;
        self.data.features = Arc::new(FeatureMap {
            data: Vec::new(),
            height: f.height,
            width: f.width,
            dim: f.dim,
        });
        self.data.right = None;
        self.data.sensor_disp = None;
        self.data.context = None;
    }
}

/// The keyframes in time order (see the module docs).
pub(crate) struct KeyframeBuffer {
    keyframes: Vec<Keyframe>,
    /// Most keyframes that keep their images and features (`video.buffer`).
    active: usize,
    /// The keyframes' bag-of-words vectors, indexed like the keyframes.
    places: KeyframePlaces,
}

impl std::ops::Index<usize> for KeyframeBuffer {
    type Output = Keyframe;
    fn index(&self, k: usize) -> &Keyframe {
        &self.keyframes[k]
    }
}

impl std::ops::IndexMut<usize> for KeyframeBuffer {
    fn index_mut(&mut self, k: usize) -> &mut Keyframe {
        &mut self.keyframes[k]
    }
}

impl KeyframeBuffer {
    /// An empty buffer whose newest `active` keyframes keep their images and features, and
    /// whose place database is for a vocabulary of `n_words` words (0 when no keyframe has a
    /// bag-of-words vector).
    pub fn new(active: usize, n_words: usize) -> Self {
        Self {
            keyframes: Vec::new(),
            active,
            places: KeyframePlaces::new(n_words),
        }
    }

    /// Number of keyframes.
    pub fn len(&self) -> usize {
        self.keyframes.len()
    }

    /// Whether there is none.
    pub fn is_empty(&self) -> bool {
        self.keyframes.is_empty()
    }

    /// The keyframes, oldest first.
    pub fn iter(&self) -> std::slice::Iter<'_, Keyframe> {
        self.keyframes.iter()
    }

    /// Appends `kf` with its bag-of-words vector, if it has one, and returns its index;
    /// beyond the buffer's count of active keyframes the oldest active one is frozen (the
    /// frozen keyframes are the oldest ones; they keep their vectors).
    pub fn push(&mut self, kf: Keyframe, bow: Option<BowVector>) -> usize {
        self.keyframes.push(kf);
        self.places.push(bow);
        let k = self.keyframes.len() - 1;
        let first_active = self.first_active();
        if k + 1 - first_active > self.active {
            self.keyframes[first_active].freeze();
        }
        k
    }

    /// Removes keyframe `k` and its place entry; later ones shift down by one.
    pub fn remove(&mut self, k: usize) -> Keyframe {
        self.places.remove(k);
        self.keyframes.remove(k)
    }

    /// The keyframes' place database, indexed like the keyframes.
    pub fn places(&self) -> &KeyframePlaces {
        &self.places
    }

    /// The oldest keyframe still in the buffer: the frozen ones come first.
    pub fn first_active(&self) -> usize {
        self.keyframes.iter().take_while(|k| k.frozen).count()
    }

    /// The frame ids of the keyframes that are not frozen.
    pub fn live_ids(&self) -> std::collections::HashSet<u64> {
        self.keyframes
            .iter()
            .filter(|k| !k.frozen)
            .map(|k| k.data.frame_id)
            .collect()
    }

    /// Bytes the keyframes and their place database hold.
    pub fn memory_bytes(&self) -> usize {
        self.keyframes
            .iter()
            .map(Keyframe::memory_bytes)
            .sum::<usize>()
            + self.places.memory_bytes()
    }

    /// Mean induced flow (grid px) of keyframe `i`'s known cells under `j_from_i`; `None`
    /// when fewer than a quarter of the cells land in front of the camera.
    pub fn mean_flow(&self, setup: &Setup, i: usize, j_from_i: &Se3) -> Option<f64> {
        let (grid_k, gw, gh) = (&setup.grid_k, setup.gw, setup.gh);
        let kf = &self.keyframes[i];
        let (mut sum, mut count) = (0.0, 0usize);
        for y in 0..gh {
            for x in 0..gw {
                let k = y * gw + x;
                if !kf.known[k] {
                    continue;
                }
                let p0 = DVec2::new(x as f64, y as f64);
                let q = transfer(grid_k, j_from_i, p0, kf.disp[k]);
                if q.z > crate::ba::problem::DROID_MIN_DEPTH_RATIO {
                    let uv = grid_k.proj(q.truncate(), None);
                    if uv.is_finite() {
                        sum += (uv - p0).length();
                        count += 1;
                    }
                }
            }
        }
        (count * 4 >= gw * gh).then(|| sum / count as f64)
    }

    /// Median depth of keyframe `k`'s known cells, metres (1 without any).
    pub fn median_depth(&self, k: usize) -> f64 {
        let kf = &self.keyframes[k];
        let mut d: Vec<f64> = kf
            .disp
            .iter()
            .zip(&kf.known)
            .filter(|(d, k)| **k && **d > 0.0)
            .map(|(d, _)| 1.0 / d)
            .collect();
        if d.is_empty() {
            return 1.0;
        }
        let mid = d.len() / 2;
        *d.select_nth_unstable_by(mid, f64::total_cmp).1
    }

    /// The motion from keyframe `j` to `k` as one number: the distance between their camera
    /// centres over `depth_j` (keyframe `j`'s median depth) plus the angle of their relative
    /// rotation, radians; the angle a scene point at `depth_j` moves by, roughly.
    pub fn pose_motion(&self, j: usize, k: usize, depth_j: f64) -> f64 {
        pose_motion(
            &self.keyframes[j].cam_from_world,
            &self.keyframes[k].cam_from_world,
            depth_j,
        )
    }

    /// DROID's frame distance of keyframes `i`, `j` (see the module docs); infinite when
    /// either direction is unobservable.
    pub fn frame_distance(&self, setup: &Setup, i: usize, j: usize) -> f64 {
        let beta = setup.config.graph.beta;
        let one_way = |a: usize, b: usize| -> Option<f64> {
            let b_from_a =
                self.keyframes[b].cam_from_world * self.keyframes[a].cam_from_world.inverse();
            let full = self.mean_flow(setup, a, &b_from_a)?;
            let trans = self.mean_flow(setup, a, &Se3::from_translation(b_from_a.translation))?;
            Some(beta * full + (1.0 - beta) * trans)
        };
        match (one_way(i, j), one_way(j, i)) {
            (Some(a), Some(b)) => 0.5 * (a + b),
            _ => f64::INFINITY,
        }
    }
}

/// The motion between two camera poses as one number: the distance between their centres over
/// `depth` plus the angle of their relative rotation, radians ([`KeyframeBuffer::pose_motion`]).
pub fn pose_motion(a_from_world: &Se3, b_from_world: &Se3, depth: f64) -> f64 {
    let a_from_b = *a_from_world * b_from_world.inverse();
    a_from_b.translation.length() / depth.max(1e-6) + a_from_b.rotation.angle()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SlamConfig, SlamMode};
    use crate::geometry::Intrinsics;
    use glam::DVec3;

    const GW: usize = 8;
    const GH: usize = 6;

    fn setup() -> Setup {
        let config = SlamConfig::default();
        Setup {
            tuning: config.system,
            config,
            mode: SlamMode::Rgbd,
            stride: 8,
            grid_k: Intrinsics::new(6.0, 6.0, 3.5, 2.5),
            gw: GW,
            gh: GH,
            rig: None,
        }
    }

    fn keyframe(id: u64, cam_from_world: Se3) -> Keyframe {
        Keyframe {
            data: FrameData {
                tstamp_secs: id as f64,
                frame_id: id,
                context: None,
                luma: Luma {
                    width: 8 * GW,
                    height: 8 * GH,
                    data: vec![0.5; 64 * GW * GH],
                },
                features: Arc::new(FeatureMap {
                    height: GH,
                    width: GW,
                    dim: 4,
                    data: vec![0.25; GW * GH * 4],
                }),
                right: None,
                sensor_disp: Some(vec![0.5; GW * GH]),
            },
            cam_from_world,
            disp: vec![0.5; GW * GH],
            known: vec![true; GW * GH],
            estimated: vec![false; GW * GH],
            frozen: false,
            color: RgbImage::new(GW as u32, GH as u32),
        }
    }

    #[test]
    fn the_oldest_active_keyframes_freeze_beyond_the_buffer_and_keep_pose_and_depths() {
        let mut video = KeyframeBuffer::new(3, 0);
        for id in 0..5 {
            assert_eq!(video.push(keyframe(id, Se3::IDENTITY), None), id as usize);
        }
        assert_eq!(video.first_active(), 2);
        assert!(video[0].frozen && video[1].frozen && !video[2].frozen);
        assert!(video[0].data.luma.data.is_empty() && video[0].data.features.data.is_empty());
        assert!(video[0].data.sensor_disp.is_none());
        assert_eq!(video[0].disp.len(), GW * GH);
        assert_eq!(video[0].data.features.dim, 4);
        assert_eq!(video.live_ids(), [2, 3, 4].into_iter().collect());
        let frozen = video[0].memory_bytes();
        assert!(frozen < video[4].memory_bytes());
        assert_eq!(
            video.memory_bytes(),
            2 * frozen + 3 * video[4].memory_bytes() + video.places().memory_bytes()
        );
        let removed = video.remove(3);
        assert_eq!(removed.data.frame_id, 3);
        assert_eq!(video[3].data.frame_id, 4);
        assert_eq!(video.len(), 4);
    }

    #[test]
    fn the_place_database_follows_keyframe_removal() {
        let mut video = KeyframeBuffer::new(8, 16);
        let bow = |w: u32| BowVector(vec![(w, 0.5), (w + 1, 0.5)]);
        for id in 0..5 {
            video.push(keyframe(id, Se3::IDENTITY), Some(bow(2 * id as u32)));
        }
        assert_eq!(video.places().len(), 5);
        video.remove(1);
        assert_eq!(video.places().len(), video.len());
        for k in 0..video.len() {
            let id = video[k].data.frame_id as u32;
            assert_eq!(video.places().bow(k), Some(&bow(2 * id)), "keyframe {k}");
        }
        // Keyframe 3 (frame 4) finds itself only under its new index.
        video.push(keyframe(5, Se3::IDENTITY), Some(bow(8)));
        let q = video.places().query(4, &|_| false);
        assert_eq!(q.len(), 1);
        assert_eq!((q[0].0, video[q[0].0].data.frame_id), (3, 4));
    }

    #[test]
    fn frame_distance_is_zero_at_the_same_pose_and_grows_with_translation() {
        let s = setup();
        let mut video = KeyframeBuffer::new(8, 0);
        video.push(keyframe(0, Se3::IDENTITY), None);
        video.push(keyframe(1, Se3::IDENTITY), None);
        video.push(
            keyframe(2, Se3::from_translation(DVec3::new(0.1, 0.0, 0.0))),
            None,
        );
        video.push(
            keyframe(3, Se3::from_translation(DVec3::new(0.2, 0.0, 0.0))),
            None,
        );
        assert_eq!(video.frame_distance(&s, 0, 1), 0.0);
        // A sideways move of t at inverse depth d shifts every pixel by fx · t · d.
        let d02 = video.frame_distance(&s, 0, 2);
        assert!((d02 - 6.0 * 0.1 * 0.5).abs() < 1e-9, "{d02}");
        assert!((video.frame_distance(&s, 2, 0) - d02).abs() < 1e-12);
        assert!(video.frame_distance(&s, 0, 3) > d02);
        // Behind the camera: unobservable.
        video.push(
            keyframe(4, Se3::from_translation(DVec3::new(0.0, 0.0, -5.0))),
            None,
        );
        assert_eq!(video.frame_distance(&s, 0, 4), f64::INFINITY);
    }
}
