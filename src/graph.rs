//! The frame graph over keyframe indices (DROID-SLAM §3.3, "frame graph").
//!
//! An edge `(ii, jj)` says that keyframe `ii` is reprojected into keyframe `jj` (a flow field
//! `ii → jj` revised by the update operator and fed to bundle adjustment). Edges carry an `age`
//! (updates survived) and a generic payload `P` (for example the edge's hidden state, targets
//! and weights), which moves with the edge.
//!
//! # Invariants
//! - Active and inactive edges are each kept **sorted by `(ii, jj)`** with no duplicates, and
//!   no pair is both active and inactive: results do not depend on insertion order. Indices
//!   into [`FactorGraph::edges`] are valid until the next structural change.
//! - An edge that is active or inactive is never added again (as in DROID-SLAM, a retired edge
//!   keeps taking part through the inactive store, see [`FactorGraph::inactive_within`]).
//!
//! # Edge rules
//! - Neighbourhood ([`FactorGraph::add_neighborhood_factors`]): both directions of every pair
//!   in `[t0, t1)` with `0 < |i − j| ≤ radius`.
//! - Proximity ([`FactorGraph::add_proximity_factors`]), DROID's rule: candidates `(i, j)` with
//!   `i ∈ [t0, t_end)`, `j ∈ [t1, t_end)`, `i − j > radius + 1`; the temporal neighbours
//!   `j ∈ [i − radius − 1, i)` of every `i ∈ [t0, t_end)` are added in both directions; the
//!   candidates are visited by increasing frame distance `d(i, j)` (ties by `(i, j)`) and
//!   accepted while `d ≤ thresh` (and `d ≤ max_distance`), in both directions. Every existing
//!   or accepted pair `(i, j)` suppresses the candidates `(i + di, j + dj)` with
//!   `|di| + |dj| ≤ max(min(|i − j| − 2, nms), 0)` (non-maximum suppression).
//! - Revisits ([`ProximityParams::revisit_factor`] `= ρ`, off in DROID's rule): a candidate
//!   `(i, j)`, `j < i`, is kept only when the camera went farther from `j` in between and
//!   came back: `max_{j<k<i} m(j, k) ≥ ρ · m(j, i)` for a motion measure `m`
//!   ([`FactorGraph::add_proximity_factors_with`]; the frame distance by default). Forward
//!   motion moves steadily away (`m(j, k)` grows with `k`), so it adds no such edge; a camera
//!   going back and forth over a scene does.
//! - Budget: when `max_factors` is given and the active edges plus the new ones exceed it, the
//!   oldest active edges (highest age, ties by `(ii, jj)`) retire to the inactive store so that
//!   `max_factors − new` remain.
//! - Removing keyframe `k` ([`FactorGraph::rm_keyframe`]) drops every edge touching it (active
//!   and inactive) and shifts every index `> k` down by one, as DROID-SLAM does when the
//!   frontend removes a redundant keyframe.

use std::collections::HashSet;

/// The suppression radius ignores this many frames of temporal distance:
/// `max(min(|i − j| − NMS_TEMPORAL_OFFSET, nms), 0)` (DROID-SLAM `factor_graph.py`).
pub const NMS_TEMPORAL_OFFSET: i64 = 2;
/// Default `max_distance_px` of proximity candidates (`factor_graph.py`: `d > 100` is dropped).
pub const DEFAULT_MAX_DISTANCE_PX: f64 = 100.0;

/// Errors of the frame graph.
#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    /// An edge refers to a pose that does not exist.
    #[error("edge ({ii}, {jj}) refers to a pose >= {num_poses}")]
    IndexOutOfRange {
        /// Source keyframe.
        ii: usize,
        /// Target keyframe.
        jj: usize,
        /// Number of poses.
        num_poses: usize,
    },
    /// A keyframe range with its start after its end.
    #[error(
        "invalid keyframe window: expected t0 <= t_end and t1 <= t_end, got t0 {t0}, t1 {t1}, t_end {t_end}"
    )]
    InvalidWindow {
        /// First source keyframe.
        t0: usize,
        /// First target keyframe.
        t1: usize,
        /// One past the last keyframe.
        t_end: usize,
    },
    /// A mask whose length differs from the number of active edges.
    #[error("edge mask has {got} entries, expected {expected} (one per active edge)")]
    MaskLength {
        /// Number of active edges.
        expected: usize,
        /// Length given.
        got: usize,
    },
}

/// A directed edge `ii → jj` with its age and payload.
#[derive(Clone, Debug, PartialEq)]
pub struct Edge<P = ()> {
    /// Source keyframe.
    pub ii: usize,
    /// Target keyframe.
    pub jj: usize,
    /// Number of updates survived.
    pub age: u32,
    /// Per-edge data owned by the caller.
    pub payload: P,
}

impl<P> Edge<P> {
    fn key(&self) -> (usize, usize) {
        (self.ii, self.jj)
    }

    /// True when the edge touches keyframe `k`.
    pub fn touches(&self, k: usize) -> bool {
        self.ii == k || self.jj == k
    }
}

/// Parameters of [`FactorGraph::add_proximity_factors`] (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct ProximityParams {
    /// First source keyframe `t0`.
    pub t0: usize,
    /// First target keyframe `t1`.
    pub t1: usize,
    /// One past the last keyframe (DROID: the video counter).
    pub t_end: usize,
    /// Temporal neighbourhood radius.
    pub radius: usize,
    /// Non-maximum suppression radius.
    pub nms: usize,
    /// Largest accepted frame distance (1/8-grid pixels).
    pub thresh_px: f64,
    /// Candidates above this distance are never considered.
    pub max_distance_px: f64,
    /// Stop accepting once the new edge list exceeds this (DROID's `max_factors`); with
    /// [`ProximityParams::retire_oldest`] it also bounds the active edges.
    pub max_factors: Option<usize>,
    /// Retire the oldest active edges to stay within `max_factors` (DROID's `remove`).
    pub retire_oldest: bool,
    /// Add the stereo self-edges `(i, i)`.
    pub stereo: bool,
    /// Candidates are at least this many keyframes apart (in any case more than
    /// `radius + 1`, DROID's rule, which 0 keeps).
    pub min_gap: usize,
    /// Keep only revisits (module docs) with this factor; `None`: every candidate.
    pub revisit_factor: Option<f64>,
}

impl ProximityParams {
    /// Parameters with DROID's defaults for the rest: `max_distance_px` 100, no budget,
    /// monocular.
    pub fn new(
        t0: usize,
        t1: usize,
        t_end: usize,
        radius: usize,
        nms: usize,
        thresh_px: f64,
    ) -> Self {
        Self {
            t0,
            t1,
            t_end,
            radius,
            nms,
            thresh_px,
            max_distance_px: DEFAULT_MAX_DISTANCE_PX,
            max_factors: None,
            retire_oldest: false,
            stereo: false,
            min_gap: 0,
            revisit_factor: None,
        }
    }
}

/// For each pose, the active edges touching it: `edges[ptrs[k]..ptrs[k + 1]]` (edge indices,
/// increasing). A self-edge `(k, k)` is listed once.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CsrByPose {
    /// `num_poses + 1` offsets.
    pub ptrs: Vec<usize>,
    /// Edge indices into [`FactorGraph::edges`].
    pub edges: Vec<usize>,
}

impl CsrByPose {
    /// Edge indices touching pose `k` (empty past the end).
    pub fn of(&self, k: usize) -> &[usize] {
        match (self.ptrs.get(k), self.ptrs.get(k + 1)) {
            (Some(&a), Some(&b)) => &self.edges[a..b],
            _ => &[],
        }
    }
}

/// The frame graph: active edges (used by the current updates) and the inactive store.
#[derive(Clone, Debug, PartialEq)]
pub struct FactorGraph<P = ()> {
    active: Vec<Edge<P>>,
    inactive: Vec<Edge<P>>,
}

impl<P> Default for FactorGraph<P> {
    fn default() -> Self {
        Self {
            active: Vec::new(),
            inactive: Vec::new(),
        }
    }
}

impl<P> FactorGraph<P> {
    /// An empty graph.
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of active edges.
    pub fn len(&self) -> usize {
        self.active.len()
    }

    /// True without active edges.
    pub fn is_empty(&self) -> bool {
        self.active.is_empty()
    }

    /// Active edges, sorted by `(ii, jj)`.
    pub fn edges(&self) -> &[Edge<P>] {
        &self.active
    }

    /// Active edges, mutable (to update payloads; the pairs must not be changed).
    pub fn edges_mut(&mut self) -> impl Iterator<Item = (usize, usize, &mut u32, &mut P)> {
        self.active
            .iter_mut()
            .map(|e| (e.ii, e.jj, &mut e.age, &mut e.payload))
    }

    /// Inactive (retired) edges, sorted by `(ii, jj)`.
    pub fn inactive(&self) -> &[Edge<P>] {
        &self.inactive
    }

    /// Inactive edges whose both ends are `>= t_min` (DROID uses `t_min = t0 − 3` to let
    /// retired edges constrain the window).
    pub fn inactive_within(&self, t_min: usize) -> impl Iterator<Item = &Edge<P>> {
        self.inactive
            .iter()
            .filter(move |e| e.ii >= t_min && e.jj >= t_min)
    }

    /// Source indices of the active edges.
    pub fn ii(&self) -> Vec<usize> {
        self.active.iter().map(|e| e.ii).collect()
    }

    /// Target indices of the active edges.
    pub fn jj(&self) -> Vec<usize> {
        self.active.iter().map(|e| e.jj).collect()
    }

    /// Index of the active edge `(ii, jj)`.
    pub fn find(&self, ii: usize, jj: usize) -> Option<usize> {
        self.active.binary_search_by_key(&(ii, jj), Edge::key).ok()
    }

    /// True when `(ii, jj)` is active or inactive.
    pub fn contains_any(&self, ii: usize, jj: usize) -> bool {
        self.find(ii, jj).is_some()
            || self
                .inactive
                .binary_search_by_key(&(ii, jj), Edge::key)
                .is_ok()
    }

    /// Indices of the active edges touching keyframe `k`, increasing.
    pub fn edges_touching(&self, k: usize) -> Vec<usize> {
        (0..self.active.len())
            .filter(|&e| self.active[e].touches(k))
            .collect()
    }

    /// For each of `num_poses` poses, the active edges touching it (an error names an edge
    /// that refers to a pose `>= num_poses`).
    pub fn csr_by_pose(&self, num_poses: usize) -> Result<CsrByPose, GraphError> {
        let mut counts = vec![0usize; num_poses + 1];
        for e in &self.active {
            if e.ii >= num_poses || e.jj >= num_poses {
                return Err(GraphError::IndexOutOfRange {
                    ii: e.ii,
                    jj: e.jj,
                    num_poses,
                });
            }
            counts[e.ii + 1] += 1;
            if e.jj != e.ii {
                counts[e.jj + 1] += 1;
            }
        }
        for k in 0..num_poses {
            counts[k + 1] += counts[k];
        }
        let ptrs = counts.clone();
        let mut next = counts;
        let mut edges = vec![0usize; ptrs[num_poses]];
        // Edges are visited in increasing index order, so each pose's list is increasing.
        for (idx, e) in self.active.iter().enumerate() {
            edges[next[e.ii]] = idx;
            next[e.ii] += 1;
            if e.jj != e.ii {
                edges[next[e.jj]] = idx;
                next[e.jj] += 1;
            }
        }
        Ok(CsrByPose { ptrs, edges })
    }

    /// Ages every active edge by one update (DROID: `age += 1` in `update`).
    pub fn increment_age(&mut self) {
        self.active.iter_mut().for_each(|e| e.age += 1);
    }

    /// Retires the active edges with `age > max_age` to the inactive store; returns how many.
    pub fn retire_older_than(&mut self, max_age: u32) -> usize {
        self.rm_factors(|e| e.age > max_age, true)
    }

    /// Removes the active edges for which `remove` is true, storing them as inactive when
    /// `store`; returns how many were removed.
    pub fn rm_factors(&mut self, remove: impl Fn(&Edge<P>) -> bool, store: bool) -> usize {
        let (gone, kept): (Vec<_>, Vec<_>) = std::mem::take(&mut self.active)
            .into_iter()
            .partition(|e| remove(e));
        self.active = kept;
        let n = gone.len();
        if store {
            self.inactive.extend(gone);
            self.inactive.sort_by_key(Edge::key);
        }
        n
    }

    /// Drops the inactive edges `remove` selects (for good); returns how many.
    pub fn rm_inactive(&mut self, remove: impl Fn(&Edge<P>) -> bool) -> usize {
        let before = self.inactive.len();
        self.inactive.retain(|e| !remove(e));
        before - self.inactive.len()
    }

    /// [`FactorGraph::rm_factors`] with one flag per active edge.
    pub fn rm_factors_mask(&mut self, mask: &[bool], store: bool) -> Result<usize, GraphError> {
        if mask.len() != self.active.len() {
            return Err(GraphError::MaskLength {
                expected: self.active.len(),
                got: mask.len(),
            });
        }
        let old = std::mem::take(&mut self.active);
        let mut gone = Vec::new();
        for (e, &m) in old.into_iter().zip(mask) {
            if m {
                gone.push(e);
            } else {
                self.active.push(e);
            }
        }
        let n = gone.len();
        if store {
            self.inactive.extend(gone);
            self.inactive.sort_by_key(Edge::key);
        }
        Ok(n)
    }

    /// Drops every edge (active and inactive) touching keyframe `k` and shifts the indices
    /// `> k` down by one. Returns the number of active edges dropped.
    pub fn rm_keyframe(&mut self, k: usize) -> usize {
        let shift = |e: &mut Edge<P>| {
            if e.ii > k {
                e.ii -= 1;
            }
            if e.jj > k {
                e.jj -= 1;
            }
        };
        self.inactive.retain(|e| !e.touches(k));
        self.inactive.iter_mut().for_each(shift);
        let before = self.active.len();
        self.active.retain(|e| !e.touches(k));
        self.active.iter_mut().for_each(shift);
        // The shift is strictly increasing on the remaining indices, so the order holds.
        debug_assert!(self.active.windows(2).all(|w| w[0].key() < w[1].key()));
        before - self.active.len()
    }
}

impl<P: Default> FactorGraph<P> {
    /// Adds the pairs that are neither active nor inactive (duplicates in `pairs` count once),
    /// with age 0 and a default payload. With `max_factors`, the oldest active edges first
    /// retire so that at most `max_factors − new` stay (see the module docs). Returns the
    /// number added.
    pub fn add_edges(&mut self, pairs: &[(usize, usize)], max_factors: Option<usize>) -> usize {
        let mut seen = HashSet::new();
        let mut new: Vec<(usize, usize)> = pairs
            .iter()
            .copied()
            .filter(|&(i, j)| !self.contains_any(i, j) && seen.insert((i, j)))
            .collect();
        new.sort_unstable();
        if let Some(max) = max_factors
            && self.active.len() + new.len() > max
        {
            let keep = max.saturating_sub(new.len());
            // Rank by (age descending, then key) and retire all but the `keep` youngest.
            let mut order: Vec<usize> = (0..self.active.len()).collect();
            order.sort_by(|&a, &b| {
                let (ea, eb) = (&self.active[a], &self.active[b]);
                ea.age.cmp(&eb.age).then(ea.key().cmp(&eb.key()))
            });
            let mut mask = vec![false; self.active.len()];
            for &idx in order.iter().skip(keep) {
                mask[idx] = true;
            }
            // The mask has one entry per active edge by construction.
            let _ = self.rm_factors_mask(&mask, true);
        }
        let n = new.len();
        self.active.extend(new.into_iter().map(|(ii, jj)| Edge {
            ii,
            jj,
            age: 0,
            payload: P::default(),
        }));
        self.active.sort_by_key(Edge::key);
        n
    }

    /// Both directions of every pair in `[t0, t1)` with `0 < |i − j| ≤ radius`; returns the
    /// number added.
    pub fn add_neighborhood_factors(&mut self, t0: usize, t1: usize, radius: usize) -> usize {
        let mut pairs = Vec::new();
        for i in t0..t1 {
            for j in t0..t1 {
                let d = i.abs_diff(j);
                if d > 0 && d <= radius {
                    pairs.push((i, j));
                }
            }
        }
        self.add_edges(&pairs, None)
    }

    /// DROID-SLAM's proximity rule (see the module docs); `distance(i, j)` is the frame
    /// distance of keyframes `i > j` (DROID: bidirectional mean flow). Returns the number of
    /// edges added.
    pub fn add_proximity_factors(
        &mut self,
        params: &ProximityParams,
        distance: &dyn Fn(usize, usize) -> f64,
    ) -> Result<usize, GraphError> {
        self.add_proximity_factors_with(params, distance, None)
    }

    /// [`Self::add_proximity_factors`] with the motion measure `motion(j, k)` of the revisit
    /// rule (module docs; `None`: the frame distance `distance(k, j)`).
    pub fn add_proximity_factors_with(
        &mut self,
        params: &ProximityParams,
        distance: &dyn Fn(usize, usize) -> f64,
        motion: Option<&dyn Fn(usize, usize) -> f64>,
    ) -> Result<usize, GraphError> {
        let motion = |j: usize, k: usize| match motion {
            Some(m) => m(j, k),
            None => distance(k, j),
        };
        let &ProximityParams {
            t0,
            t1,
            t_end,
            radius,
            nms,
            ..
        } = params;
        if t0 > t_end || t1 > t_end {
            return Err(GraphError::InvalidWindow { t0, t1, t_end });
        }
        let cols = t_end - t1;
        let cell = |i: usize, j: usize| (i - t0) * cols + (j - t1);
        let mut suppressed = vec![false; (t_end - t0) * cols];
        let in_grid = |i: i64, j: i64| {
            i >= t0 as i64 && i < t_end as i64 && j >= t1 as i64 && j < t_end as i64
        };
        let suppress = |sup: &mut [bool], i: usize, j: usize| {
            let r = (i.abs_diff(j) as i64 - NMS_TEMPORAL_OFFSET)
                .min(nms as i64)
                .max(0);
            for di in -r..=r {
                for dj in -r..=r {
                    if di.abs() + dj.abs() <= r {
                        let (i1, j1) = (i as i64 + di, j as i64 + dj);
                        if in_grid(i1, j1) {
                            sup[cell(i1 as usize, j1 as usize)] = true;
                        }
                    }
                }
            }
        };
        for e in self.active.iter().chain(self.inactive.iter()) {
            suppress(&mut suppressed, e.ii, e.jj);
        }
        let mut es: Vec<(usize, usize)> = Vec::new();
        for i in t0..t_end {
            if params.stereo {
                es.push((i, i));
            }
            for j in i.saturating_sub(radius + 1)..i {
                es.push((i, j));
                es.push((j, i));
                if j >= t1 {
                    suppressed[cell(i, j)] = true;
                }
            }
        }
        // Candidates: i − j > radius + 1 (nearer pairs are the neighbourhood above).
        let mut cands: Vec<(f64, usize, usize)> = Vec::new();
        // With the revisit rule, `excursion[j - t1][i - j]` = max over j < k < i of m(j, k)
        // and `reach[j - t1][i - j]` = m(j, i).
        let (excursion, reach): (Vec<Vec<f64>>, Vec<Vec<f64>>) = match params.revisit_factor {
            None => (Vec::new(), Vec::new()),
            Some(_) => (t1..t_end)
                .map(|j| {
                    let mut run = vec![0.0f64; t_end - j];
                    let mut to = vec![0.0f64; t_end - j];
                    for k in j + 1..t_end {
                        let m = motion(j, k);
                        to[k - j] = if m.is_nan() { f64::INFINITY } else { m };
                        if k + 1 < t_end {
                            run[k + 1 - j] = run[k - j].max(to[k - j]);
                        }
                    }
                    (run, to)
                })
                .unzip(),
        };
        for i in t0..t_end {
            for j in t1..t_end {
                if j + radius + 1 < i && i - j >= params.min_gap && !suppressed[cell(i, j)] {
                    let d = distance(i, j);
                    let revisit = params
                        .revisit_factor
                        .is_none_or(|rho| excursion[j - t1][i - j] >= rho * reach[j - t1][i - j]);
                    if d.is_finite() && d <= params.max_distance_px && revisit {
                        cands.push((d, i, j));
                    }
                }
            }
        }
        cands.sort_by(|a, b| a.0.total_cmp(&b.0).then((a.1, a.2).cmp(&(b.1, b.2))));
        for (d, i, j) in cands {
            if d > params.thresh_px {
                break;
            }
            if params.max_factors.is_some_and(|m| es.len() > m) {
                break;
            }
            if suppressed[cell(i, j)] {
                continue;
            }
            es.push((i, j));
            es.push((j, i));
            suppress(&mut suppressed, i, j);
        }
        let budget = if params.retire_oldest {
            params.max_factors
        } else {
            None
        };
        Ok(self.add_edges(&es, budget))
    }
}
