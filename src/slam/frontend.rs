//! The frontend (DROID-SLAM §3.4): after each new keyframe, update rounds over the newest
//! keyframes.
//!
//! - **Window** (default, `frontend.edges = "window"`): BA over the last
//!   `min(frontend.window, system.frontend_window)` keyframes, with edges between keyframes
//!   at most `frontend.radius` apart (both directions; plus each keyframe's stereo edge), for
//!   `system.frontend_iters` update rounds of `ba.iterations` Gauss–Newton steps each. The
//!   oldest keyframe of the window is fixed (the gauge). Every round re-evaluates every edge.
//! - **Factor graph** (`frontend.edges = "graph"`, DROID's `droid_frontend.py` `__update`),
//!   kept from call to call: active edges older than `frontend.max_age` rounds retire;
//!   proximity edges run from the newest `frontend.new_edge_lookback` keyframes to the last
//!   `frontend.window` ones ([`crate::graph::FactorGraph::add_proximity_factors`]), the
//!   oldest active edges retiring to keep at most `frontend.max_factors`; the rounds cover
//!   every keyframe an active edge touches, with the retired edges whose ends are both at
//!   least `t0 − frontend.inactive_margin` at the targets and weights they kept, the
//!   keyframes before `t0` (one past the oldest active source) held fixed.
//!
//! Two more of DROID's steps, off by default: the **redundant-keyframe test**
//! (`frontend.keyframe_thresh_px`, [`Frontend::remove_redundant_keyframe`]) and a **warm-up
//! pass** over the first `frontend.warmup` keyframes (`frontend.init_iters`, DROID's
//! `__initialize`). The defaults and the measurements behind them: `docs/defaults.md`.

use super::SlamError;
use super::rounds::{EdgeOutputs, RetiredEdge, Rounds};
use super::setup::Setup;
use super::video::{FrameData, KeyframeBuffer};
use crate::ba::Edge as BaEdge;
use crate::config::FrontendEdges;
use crate::geometry::Se3;

/// A keyframe the redundant-keyframe test removed: the stages that index keyframes follow it.
pub(crate) struct Removal {
    /// The index it had.
    pub removed: usize,
    /// The keyframe before it, which its frames are re-referenced to.
    pub kept: usize,
    /// `cam_from_world[removed] · cam_from_world[kept]⁻¹`, at removal.
    pub r_from_a: Se3,
    /// Its own frame's data, which can wait for the refill like any tracked frame.
    pub data: FrameData,
}

/// The frontend stage (see the module docs).
#[derive(Default)]
pub(crate) struct Frontend {
    /// The factor graph (`frontend.edges = "graph"`), with each edge's last targets.
    graph: crate::graph::FactorGraph<EdgeOutputs>,
    /// Keyframes the redundant-keyframe test removed.
    pub removed: usize,
    /// Whether the warm-up pass is behind (run or skipped).
    warmed_up: bool,
    /// The keyframes the warm-up pass ran over, once it has run.
    pub warm_up_keyframes: Option<usize>,
}

impl Frontend {
    /// The factor graph (`frontend.edges = "graph"`).
    #[cfg(test)]
    pub fn graph(&self) -> &crate::graph::FactorGraph<EdgeOutputs> {
        &self.graph
    }

    /// Bytes of the targets the factor graph keeps.
    pub fn memory_bytes(&self) -> usize {
        self.graph
            .edges()
            .iter()
            .chain(self.graph.inactive())
            .map(|e| e.payload.memory_bytes())
            .sum()
    }

    /// The warm-up pass, once the map holds `frontend.warmup` keyframes (it runs once).
    pub fn warm_up(
        &mut self,
        setup: &Setup,
        rounds: &mut Rounds,
        video: &mut KeyframeBuffer,
    ) -> Result<(), SlamError> {
        if !self.warmed_up && video.len() >= setup.config.frontend.warmup {
            self.warmed_up = true;
            self.warm_up_pass(setup, rounds, video)?;
        }
        Ok(())
    }

    /// The frontend's rounds for a new keyframe: windowed BA over the last keyframes, or the
    /// factor graph's rounds with `frontend.edges = "graph"` ([`Self::graph_frontend`]).
    pub fn run(
        &mut self,
        setup: &Setup,
        rounds: &mut Rounds,
        video: &mut KeyframeBuffer,
    ) -> Result<(), SlamError> {
        let n = video.len();
        if n < 2 && setup.rig.is_none() {
            return Ok(());
        }
        if setup.config.frontend.edges == FrontendEdges::Graph {
            return self.graph_frontend(setup, rounds, video);
        }
        let window = setup
            .config
            .frontend
            .window
            .min(setup.tuning.frontend_window)
            .max(2);
        let first_active = video.first_active();
        let start = n.saturating_sub(window).max(first_active);
        rounds.window_ba(
            setup,
            video,
            start,
            n,
            setup.config.frontend.radius,
            &[],
            1,
            setup.frontend_iters(),
        )
    }

    /// The frontend on DROID's factor graph (`droid_frontend.py`, `__update`;
    /// `frontend.edges = "graph"`):
    /// 1. active edges older than `frontend.max_age` update rounds retire;
    /// 2. proximity edges from the newest `frontend.new_edge_lookback` keyframes to the last
    ///    `frontend.window` ones ([`crate::graph::FactorGraph::add_proximity_factors`]: the
    ///    temporal neighbours within `frontend.radius` + 1 in both directions, then pairs by
    ///    increasing frame distance below `frontend.thresh_px` with suppression
    ///    `frontend.nms`), the oldest active edges retiring to keep at most
    ///    `frontend.max_factors`;
    /// 3. the rounds: a BA over every keyframe the active edges touch, with the retired edges
    ///    whose ends are both at least `t0 − frontend.inactive_margin` added at the targets
    ///    and weights they kept, where `t0` is one past the oldest active edge's source; the
    ///    keyframes before `t0` are held fixed (DROID's `t0 = ii.min() + 1`).
    ///
    /// Each active edge ages by one per round and keeps its last target and weight.
    fn graph_frontend(
        &mut self,
        setup: &Setup,
        rounds: &mut Rounds,
        video: &mut KeyframeBuffer,
    ) -> Result<(), SlamError> {
        let f = setup.config.frontend.clone();
        let n = video.len();
        let first_active = video.first_active();
        let mut graph = std::mem::take(&mut self.graph);
        graph.retire_older_than(f.max_age);
        let t0 = n.saturating_sub(f.new_edge_lookback).max(first_active);
        let t1 = n.saturating_sub(f.window).max(first_active);
        let mut params =
            crate::graph::ProximityParams::new(t0, t1, n, f.radius, f.nms, f.thresh_px);
        params.max_distance_px = setup.config.graph.max_distance_px;
        params.max_factors = Some(f.max_factors);
        params.retire_oldest = true;
        let added = graph.add_proximity_factors(&params, &|i, j| video.frame_distance(setup, i, j));
        // Frozen keyframes take no part any more: the ones frozen since the last call, and
        // those the new keyframes' temporal neighbours reach (DROID does not clamp them to
        // the window).
        graph.rm_factors(|e| e.ii < first_active || e.jj < first_active, false);
        graph.rm_inactive(|e| e.ii < first_active || e.jj < first_active);
        let result = added
            .map_err(|e| SlamError::Input(format!("frontend graph: {e}")))
            .and_then(|_| Self::graph_rounds(setup, rounds, video, &mut graph, first_active));
        self.graph = graph;
        result
    }

    /// Step 3 of [`Self::graph_frontend`].
    fn graph_rounds(
        setup: &Setup,
        rounds_: &mut Rounds,
        video: &mut KeyframeBuffer,
        graph: &mut crate::graph::FactorGraph<EdgeOutputs>,
        first_active: usize,
    ) -> Result<(), SlamError> {
        let margin = setup.config.frontend.inactive_margin;
        let Some(oldest) = graph.edges().iter().map(|e| e.ii).min() else {
            return Ok(());
        };
        let t_fixed = (oldest + 1).max(first_active + 1);
        let t_min = t_fixed.saturating_sub(margin).max(first_active);
        // Retired edges can only take part again while both ends are at least `t_min`, which
        // does not decrease: drop the others and their targets.
        graph.rm_inactive(|e| e.ii < t_min || e.jj < t_min);
        // Retired edges that ran at least one round (they have targets to keep).
        let usable: Vec<_> = graph
            .inactive()
            .iter()
            .filter(|e| !e.payload.target.is_empty())
            .collect();
        let mut kfs: Vec<usize> = graph
            .edges()
            .iter()
            .chain(usable.iter().copied())
            .flat_map(|e| [e.ii, e.jj])
            .collect();
        kfs.sort_unstable();
        kfs.dedup();
        let slot = |k: usize| {
            kfs.binary_search(&k)
                .expect("edge end in the call's keyframes")
        };
        let mut edges: Vec<BaEdge> = graph
            .edges()
            .iter()
            .map(|e| BaEdge::new(slot(e.ii), slot(e.jj)))
            .collect();
        if setup.rig.is_some() {
            edges.extend((0..kfs.len()).map(|a| BaEdge::right(a, a)));
        }
        let retired: Vec<RetiredEdge<'_>> = usable
            .iter()
            .map(|e| RetiredEdge {
                edge: BaEdge::new(slot(e.ii), slot(e.jj)),
                target: &e.payload.target,
                weight: &e.payload.weight,
            })
            .collect();
        let fixed: Vec<bool> = kfs.iter().map(|&k| k < t_fixed).collect();
        let rounds = setup.frontend_iters();
        let active = graph.len();
        let hw = setup.cells();
        let out = rounds_.ba_rounds(setup, video, &kfs, edges, &retired, &fixed, rounds)?;
        drop(retired);
        if let Some(out) = out {
            for (e, (_, _, age, state)) in graph.edges_mut().enumerate().take(active) {
                *age += rounds as u32;
                let r = 2 * e * hw..2 * (e + 1) * hw;
                state.target.clear();
                state.target.extend_from_slice(&out.target[r.clone()]);
                state.weight.clear();
                state.weight.extend_from_slice(&out.weight[r]);
            }
        }
        Ok(())
    }

    /// DROID's redundant-keyframe test, after the frontend (`droid_frontend.py`): when the
    /// second-newest keyframe `r` lies within `frontend.keyframe_thresh_px` of the one
    /// before it ([`Self::frame_distance`]), it is removed (0 disables the test). The frames
    /// tracked against it, its own frame among them, are re-referenced to its predecessor
    /// `a` at the poses they have now (`cam_from_a = cam_from_r · r_from_a`), and its own
    /// frame joins those waiting for the refill. Unlike DROID the frontend's rounds all run
    /// before the test (DROID splits them into `iters1` before and `iters2` after it).
    /// Returns the removal for the other stages to follow ([`Removal`]).
    pub fn remove_redundant_keyframe(
        &mut self,
        setup: &Setup,
        video: &mut KeyframeBuffer,
    ) -> Option<Removal> {
        let thresh = setup.config.frontend.keyframe_thresh_px;
        let n = video.len();
        if thresh <= 0.0 || n < 3 {
            return None;
        }
        let (a, r) = (n - 3, n - 2);
        if video[a].frozen || video[r].frozen {
            return None;
        }
        let distance = video.frame_distance(setup, a, r);
        if distance >= thresh {
            return None;
        }
        let r_from_a = video[r].cam_from_world * video[a].cam_from_world.inverse();
        let removed = video.remove(r);
        self.graph.rm_keyframe(r);
        self.removed += 1;
        tracing::debug!(keyframe = r, distance, "redundant keyframe removed");
        Some(Removal {
            removed: r,
            kept: a,
            r_from_a,
            data: removed.data,
        })
    }

    /// DROID's initialisation (`droid_frontend.py`, `__initialize`), once the map holds
    /// `frontend.warmup` keyframes: `frontend.init_iters` update rounds over all of them with
    /// neighbourhood edges of `frontend.init_radius`, then as many again with the proximity
    /// edges below `frontend.thresh_px` added (DROID's `add_proximity_factors(0, 0, rad=2,
    /// nms=2, thresh=frontend_thresh)`); the first keyframe is held fixed. densa tracks and
    /// windows every keyframe from the first one on, so this is a joint pass over the start
    /// of the map rather than its only initialisation. `init_iters = 0` skips it.
    fn warm_up_pass(
        &mut self,
        setup: &Setup,
        rounds: &mut Rounds,
        video: &mut KeyframeBuffer,
    ) -> Result<(), SlamError> {
        let f = setup.config.frontend.clone();
        let n = video.len();
        let first_active = video.first_active();
        if f.init_iters == 0 || n - first_active < 2 {
            return Ok(());
        }
        self.warm_up_keyframes = Some(n - first_active);
        rounds.window_ba(
            setup,
            video,
            first_active,
            n,
            f.init_radius,
            &[],
            1,
            f.init_iters,
        )?;
        let budget = f.max_factors.max(n * (2 * f.init_radius + 1));
        let proximity = super::backend::proximity_pairs(
            setup,
            video,
            first_active,
            n,
            2,
            2,
            f.thresh_px,
            budget,
        )?;
        tracing::debug!(
            keyframes = n,
            proximity_edges = proximity.len(),
            "warm-up pass"
        );
        rounds.window_ba(
            setup,
            video,
            first_active,
            n,
            f.init_radius,
            &proximity,
            1,
            f.init_iters,
        )
    }
}
