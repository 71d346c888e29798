//! Reuse of the update operator's per-pixel outputs between update rounds of the windowed BA.
//!
//! A frontend round re-evaluates every edge of the window, but most of its pixels barely move
//! between rounds: nearly all of an old edge's pixels reproject within a few hundredths of a
//! grid cell of where they did in the previous round, while a few pixels (depth edges, newly
//! seen cells) move by cells (the measured fractions: docs/experiments.md). For an operator whose output at a pixel depends
//! only on that pixel's correlation window, its reprojection and the edge's two images
//! ([`crate::update::UpdateOperator::pixelwise`]; the weight-free operator), the absolute
//! target `x* = coords + Δ` found from a reprojection `q` is the same match when the
//! reprojection has moved by less than the tolerance `τ` since: the coarse-to-fine peak and the
//! Lucas–Kanade refinement converge to the same image position from any start inside their
//! basin, which is far wider than `τ`.
//!
//! So each edge, keyed by its two frames' ids (and the stereo camera), keeps per pixel the
//! reprojection it was last evaluated at, the target, the confidence and the damping. In a new
//! round a pixel is **reused** when it was valid then and is valid now, and its reprojection
//! has moved by at most `τ` grid cells along both axes since that evaluation; its revision is
//! `x* − q_now`, its confidence and damping the stored ones. Every other pixel is evaluated
//! afresh (its correlation is looked up and the operator run on it), and its entry replaced.
//! The stored reprojection is the one of the last evaluation, not of the last round, so a
//! pixel that drifts slowly is re-evaluated once the drift adds up to `τ`.
//!
//! The system keeps one cache for the frontend and backend. It holds every edge evaluated
//! between two keyframes that can still take part in a BA ([`TargetCache::retain_between`]:
//! not yet frozen out of the keyframe buffer), so an edge that left the frontend's window keeps
//! its outputs for the global backend, whose first round then evaluates only the pixels that
//! moved since. Its size is bounded by
//! the edges among the buffer's keyframes (about 34 kB per edge at a 40 x 30 grid); tracking a
//! frame uses a cache of its own for the rounds of that call. `summary.json` reports the
//! fractions reused (`reused_output_fraction`, `tracking_reused_output_fraction`).
//! Deterministic: entries are found by key, never iterated in hash order.

use std::collections::HashMap;

/// Identifies an edge across BA calls: the frames' input indices, and whether the target is
/// the right image of a stereo keyframe.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct EdgeKey {
    /// The source frame's input index.
    pub source_id: u64,
    /// The target frame's input index.
    pub target_id: u64,
    /// The target is the right image of `target_id`.
    pub right: bool,
}

/// One edge's last evaluation, per pixel.
#[derive(Clone, Debug)]
struct Entry {
    /// `[H·W, 2]` reprojection the pixel was evaluated at.
    coords: Vec<f32>,
    /// `[H·W, 2]` absolute target `coords + Δ`.
    target: Vec<f32>,
    /// `[H·W, 2]` confidence.
    weight: Vec<f32>,
    /// `[H·W]` damping.
    eta: Vec<f32>,
    /// `[H·W]` whether the pixel was valid (evaluated) then.
    valid: Vec<bool>,
}

impl Entry {
    /// An entry of `hw` pixels, none valid.
    fn empty(hw: usize) -> Self {
        Self {
            coords: vec![0.0; 2 * hw],
            target: vec![0.0; 2 * hw],
            weight: vec![0.0; 2 * hw],
            eta: vec![0.0; hw],
            valid: vec![false; hw],
        }
    }
}

/// The per-edge store (see the module docs).
#[derive(Clone, Debug)]
pub struct TargetCache {
    tolerance: f32,
    entries: HashMap<EdgeKey, Entry>,
}

/// The lookup coordinate of a pixel whose output is reused: beyond
/// [`crate::corr::FAR_COORD_PX`], so a backend that computes every pixel reads 0 there
/// cheaply.
pub const REUSED_COORD: f32 = 2.0 * crate::corr::FAR_COORD_PX;

/// One round's split of the pixels into reused and evaluated ones ([`TargetCache::plan`]).
#[derive(Clone, Debug)]
pub struct Plan {
    /// `[E·H·W]` pixels whose stored output is reused (the lookup may skip them).
    pub reuse: Vec<bool>,
    /// `[E, H·W, 2]` the reprojections, [`REUSED_COORD`] at reused pixels: the correlation
    /// lookup's input.
    pub lookup_coords: Vec<f32>,
    /// `[E·H·W]` valid and not reused: the operator's validity.
    pub evaluate: Vec<bool>,
}

/// How many pixels one round reused and evaluated.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ReuseCount {
    /// Pixels whose stored output was reused.
    pub reused: usize,
    /// Valid pixels evaluated afresh.
    pub evaluated: usize,
}

impl std::ops::AddAssign for ReuseCount {
    fn add_assign(&mut self, other: Self) {
        self.reused += other.reused;
        self.evaluated += other.evaluated;
    }
}

impl ReuseCount {
    /// `reused / (reused + evaluated)`; `None` when both are 0.
    pub fn fraction(&self) -> Option<f64> {
        let all = self.reused + self.evaluated;
        (all > 0).then(|| self.reused as f64 / all as f64)
    }
}

impl TargetCache {
    /// A cache that reuses pixels whose reprojection moved by at most `tolerance` grid cells
    /// (both axes); `tolerance = 0` reuses only pixels that did not move at all.
    pub fn new(tolerance: f32) -> Self {
        Self {
            tolerance,
            entries: HashMap::new(),
        }
    }

    /// The reuse mask `[E·H·W]` for the edges `keys` with reprojections `coords` (`[E, H·W,
    /// 2]`) and validity `valid` (`[E, H·W]`).
    pub fn reusable(&self, keys: &[EdgeKey], coords: &[f32], valid: &[bool]) -> Vec<bool> {
        let hw = valid.len() / keys.len().max(1);
        let mut reuse = vec![false; valid.len()];
        for (e, key) in keys.iter().enumerate() {
            let Some(entry) = self.entries.get(key) else {
                continue;
            };
            if entry.valid.len() != hw {
                continue;
            }
            let (cs, vs) = (
                &coords[e * 2 * hw..(e + 1) * 2 * hw],
                &valid[e * hw..(e + 1) * hw],
            );
            for (k, r) in reuse[e * hw..(e + 1) * hw].iter_mut().enumerate() {
                *r = vs[k]
                    && entry.valid[k]
                    && (cs[2 * k] - entry.coords[2 * k]).abs() <= self.tolerance
                    && (cs[2 * k + 1] - entry.coords[2 * k + 1]).abs() <= self.tolerance;
            }
        }
        reuse
    }

    /// [`Self::reusable`] with the lookup's coordinates and the operator's validity.
    pub fn plan(&self, keys: &[EdgeKey], coords: &[f32], valid: &[bool]) -> Plan {
        let reuse = self.reusable(keys, coords, valid);
        let mut lookup_coords = coords.to_vec();
        let mut evaluate = valid.to_vec();
        for (p, _) in reuse.iter().enumerate().filter(|(_, r)| **r) {
            lookup_coords[2 * p] = REUSED_COORD;
            lookup_coords[2 * p + 1] = REUSED_COORD;
            evaluate[p] = false;
        }
        Plan {
            reuse,
            lookup_coords,
            evaluate,
        }
    }

    /// Completes a round's operator output: reused pixels (`reuse`) get the stored target,
    /// confidence and damping, and every other pixel's output is stored with the reprojection
    /// it was evaluated at. `delta` and `weight` are `[E, H·W, 2]`, `eta` `[E, H·W]`.
    #[allow(clippy::too_many_arguments)]
    pub fn merge(
        &mut self,
        keys: &[EdgeKey],
        coords: &[f32],
        valid: &[bool],
        reuse: &[bool],
        delta: &mut [f32],
        weight: &mut [f32],
        eta: &mut [f32],
    ) -> ReuseCount {
        let hw = valid.len() / keys.len().max(1);
        let mut count = ReuseCount::default();
        for (e, key) in keys.iter().enumerate() {
            let entry = self.entries.entry(*key).or_insert_with(|| Entry::empty(hw));
            if entry.valid.len() != hw {
                *entry = Entry::empty(hw);
            }
            for k in 0..hw {
                let p = e * hw + k;
                if reuse[p] {
                    for a in 0..2 {
                        delta[2 * p + a] = entry.target[2 * k + a] - coords[2 * p + a];
                        weight[2 * p + a] = entry.weight[2 * k + a];
                    }
                    eta[p] = entry.eta[k];
                    count.reused += 1;
                } else {
                    for a in 0..2 {
                        entry.coords[2 * k + a] = coords[2 * p + a];
                        entry.target[2 * k + a] = coords[2 * p + a] + delta[2 * p + a];
                        entry.weight[2 * k + a] = weight[2 * p + a];
                    }
                    entry.eta[k] = eta[p];
                    entry.valid[k] = valid[p];
                    count.evaluated += usize::from(valid[p]);
                }
            }
        }
        count
    }

    /// [`Self::merge`] of a round's [`Plan`] into the operator's output.
    pub fn complete(
        &mut self,
        keys: &[EdgeKey],
        coords: &[f32],
        valid: &[bool],
        plan: &Plan,
        out: &mut crate::update::UpdateOutput,
    ) -> ReuseCount {
        self.merge(
            keys,
            coords,
            valid,
            &plan.reuse,
            &mut out.delta,
            &mut out.weight,
            &mut out.eta,
        )
    }

    /// Drops every edge that does not join two frames for which `live` holds (call after a
    /// BA with the ids of the keyframes that can still take part in one).
    pub fn retain_between(&mut self, live: impl Fn(u64) -> bool) {
        self.entries
            .retain(|k, _| live(k.source_id) && live(k.target_id));
    }

    /// Edges held.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when no edge is held.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Bytes held by the entries' buffers.
    pub fn memory_bytes(&self) -> usize {
        self.entries
            .values()
            .map(|e| {
                4 * (e.coords.len() + e.target.len() + e.weight.len() + e.eta.len()) + e.valid.len()
            })
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const KEY: EdgeKey = EdgeKey {
        source_id: 3,
        target_id: 5,
        right: false,
    };

    #[test]
    fn reuses_only_pixels_that_moved_less_than_the_tolerance() {
        let mut cache = TargetCache::new(0.05);
        let keys = [KEY];
        let coords = vec![1.0, 1.0, 2.0, 2.0, 3.0, 3.0];
        let valid = vec![true, true, false];
        // Nothing stored yet: nothing reused.
        let reuse = cache.reusable(&keys, &coords, &valid);
        assert_eq!(reuse, vec![false; 3]);
        let mut delta = vec![0.5, -0.5, 0.25, 0.25, 0.0, 0.0];
        let mut weight = vec![0.9, 0.9, 0.4, 0.4, 0.0, 0.0];
        let mut eta = vec![1e-3, 2e-3, 0.0];
        let n = cache.merge(
            &keys,
            &coords,
            &valid,
            &reuse,
            &mut delta,
            &mut weight,
            &mut eta,
        );
        assert_eq!(
            n,
            ReuseCount {
                reused: 0,
                evaluated: 2
            }
        );
        // Pixel 0 moves by 0.04 (reused), pixel 1 by 0.06 (evaluated), pixel 2 was invalid.
        let moved = vec![1.04, 1.0, 2.06, 2.0, 3.0, 3.0];
        let valid2 = vec![true, true, true];
        let reuse = cache.reusable(&keys, &moved, &valid2);
        assert_eq!(reuse, vec![true, false, false]);
        let mut delta = vec![9.0, 9.0, 0.1, 0.1, 0.2, 0.2];
        let mut weight = vec![9.0, 9.0, 0.3, 0.3, 0.5, 0.5];
        let mut eta = vec![9.0, 4e-3, 5e-3];
        let n = cache.merge(
            &keys,
            &moved,
            &valid2,
            &reuse,
            &mut delta,
            &mut weight,
            &mut eta,
        );
        assert_eq!(
            n,
            ReuseCount {
                reused: 1,
                evaluated: 2
            }
        );
        // The reused pixel keeps its absolute target 1.5, -0.5 + 1.0.
        assert!((delta[0] - (1.5 - 1.04)).abs() < 1e-6 && (delta[1] + 0.5).abs() < 1e-6);
        assert_eq!((weight[0], weight[1], eta[0]), (0.9, 0.9, 1e-3));
        assert_eq!((delta[2], weight[2], eta[1]), (0.1, 0.3, 4e-3));
        // Slow drift adds up: pixel 0 is compared with where it was evaluated (1.0), so a
        // further 0.02 (total 0.06) re-evaluates it.
        let drifted = vec![1.06, 1.0, 2.06, 2.0, 3.0, 3.0];
        assert_eq!(
            cache.reusable(&keys, &drifted, &valid2),
            vec![false, true, true]
        );
    }

    #[test]
    fn retain_keeps_only_the_edges_between_live_frames() {
        let mut cache = TargetCache::new(0.1);
        let other = EdgeKey {
            target_id: KEY.target_id + 10,
            ..KEY
        };
        let coords = vec![0.0; 2];
        let valid = vec![true];
        for key in [KEY, other] {
            let (mut d, mut w, mut e) = (vec![0.0; 2], vec![0.0; 2], vec![0.0]);
            cache.merge(&[key], &coords, &valid, &[false], &mut d, &mut w, &mut e);
        }
        assert_eq!(cache.len(), 2);
        cache.retain_between(|id| id != KEY.target_id);
        assert_eq!(cache.len(), 1);
        assert_eq!(cache.reusable(&[KEY], &coords, &valid), vec![false]);
        assert_eq!(cache.reusable(&[other], &coords, &valid), vec![true]);
        assert!(cache.memory_bytes() > 0);
    }
}
