//! The global backend (DROID-SLAM §3.4, `droid_backend.py`): BA over every keyframe still in
//! the buffer, the first of them fixed, with neighbourhood edges of `backend.radius`, plus
//! proximity edges when `backend.proximity` is on for the mode (by default the revisits
//! among DROID's, `backend.revisit_factor`; [`proximity_pairs`]), for
//! `system.backend_iters` update rounds (by default 20 in mono, 6 otherwise) on the
//! on-the-fly correlation. A pass runs at the end of
//! the run, and every [`crate::config::BackendConfig::period`] keyframes during it (default
//! half the keyframe buffer, so that every keyframe takes part in one before it is frozen).
//!
//! # Retrieval edges
//! With `backend.retrieval` on for the mode, a pass also joins the keyframe pairs whose images
//! are alike ([`super::places`]: bag-of-words retrieval normalised by each keyframe's
//! temporal neighbours, DPV-SLAM §3.3), whatever their current poses say, so that a revisit
//! after drift still gets an edge. The edge budget of a pass stays
//! `backend.max_factors_per_keyframe · n`, `n` keyframes in the pass: the retrieval pairs take
//! it first (by decreasing score, both directions each), the proximity edges get the rest,
//! and a pair already among the retrieval ones is not added again.

use super::SlamError;
use super::places::RetrievalParams;
use super::rounds::Rounds;
use super::setup::Setup;
use super::video::KeyframeBuffer;

/// The backend stage: the passes run so far.
#[derive(Debug, Default)]
pub(crate) struct Backend {
    /// Global passes run so far.
    pub passes: usize,
    /// Keyframes there were at the last pass.
    keyframes_at_last_pass: usize,
    /// Proximity edges the last pass added.
    pub proximity_edges: usize,
    /// Retrieval edges the last pass added (both directions counted, as the proximity ones).
    pub retrieval_edges: usize,
}

impl Backend {
    /// Whether a periodic pass is due with `keyframes` keyframes.
    pub fn due(&self, setup: &Setup, keyframes: usize) -> bool {
        let period = setup.config.backend.period(setup.config.video.buffer);
        period > 0 && keyframes - self.keyframes_at_last_pass >= period
    }

    /// Follows the removal of keyframe `r` ([`super::frontend::Removal`]).
    pub fn keyframe_removed(&mut self, r: usize) {
        if r < self.keyframes_at_last_pass {
            self.keyframes_at_last_pass -= 1;
        }
    }

    /// One global pass: BA over every keyframe still in the buffer (the first of them fixed),
    /// neighbourhood edges of `backend.radius` plus the retrieval and proximity edges when
    /// enabled (module docs), with
    /// [`crate::config::SystemTuning::backend_iters`] update rounds. At the end of the run, and every
    /// [`crate::config::BackendConfig::period`] keyframes during it.
    pub fn global_pass(
        &mut self,
        setup: &Setup,
        rounds: &mut Rounds,
        video: &mut KeyframeBuffer,
    ) -> Result<(), SlamError> {
        let n = video.len();
        let first_active = video.first_active();
        if n - first_active >= 2 && setup.backend_iters() > 0 {
            let b = &setup.config.backend;
            let budget = b.max_factors_per_keyframe * (n - first_active);
            let mut extra = if b.retrieval_for(setup.mode) {
                retrieval_edges(setup, video, first_active, n, budget)
            } else {
                Vec::new()
            };
            let retrieval = extra.len();
            if retrieval > 0 {
                tracing::info!(
                    retrieval_edges = retrieval,
                    keyframes = n - first_active,
                    "global pass: retrieval edges added"
                );
            }
            if b.proximity_for(setup.mode) && budget > retrieval {
                let seen: std::collections::HashSet<(usize, usize)> =
                    extra.iter().copied().collect();
                let proximity = proximity_pairs(
                    setup,
                    video,
                    first_active,
                    n,
                    b.radius,
                    b.nms,
                    b.thresh_px,
                    budget - retrieval,
                )?;
                extra.extend(proximity.into_iter().filter(|e| !seen.contains(e)));
            }
            let (cached_edges, cached_bytes) = rounds.cache_size();
            tracing::debug!(
                keyframes = n - first_active,
                proximity_edges = extra.len() - retrieval,
                retrieval_edges = retrieval,
                cached_edges,
                cached_bytes,
                "global pass"
            );
            self.proximity_edges = extra.len() - retrieval;
            self.retrieval_edges = retrieval;
            rounds.window_ba(
                setup,
                video,
                first_active,
                n,
                b.radius,
                &extra,
                1,
                setup.backend_iters(),
            )?;
            self.passes += 1;
        }
        self.keyframes_at_last_pass = n;
        Ok(())
    }
}

/// The retrieval edges of a pass over keyframes `start..end` (module docs,
/// [`super::places::KeyframePlaces::retrieval_pairs`]): pairs at least `radius + 2` (and
/// `backend.min_gap`) keyframes apart whose current orientations differ by at most
/// `backend.retrieval_max_angle_deg`, by decreasing score, both directions of each, at most
/// `budget` edges.
pub(crate) fn retrieval_edges(
    setup: &Setup,
    video: &KeyframeBuffer,
    start: usize,
    end: usize,
    budget: usize,
) -> Vec<(usize, usize)> {
    let b = &setup.config.backend;
    let params = RetrievalParams {
        min_score: b.retrieval_min_score,
        neighbour_factor: b.retrieval_neighbour_factor,
        per_keyframe: b.retrieval_per_keyframe,
        min_gap: (b.radius + 2).max(b.min_gap),
    };
    let max_angle_rad = b.retrieval_max_angle_deg.to_radians();
    let keyframes: Vec<&super::video::Keyframe> = video.iter().collect();
    video
        .places()
        .retrieval_pairs(start, end, &params)
        .into_iter()
        .filter(|p| {
            let (a, c) = (
                &keyframes[p.i].cam_from_world,
                &keyframes[p.j].cam_from_world,
            );
            (a.rotation * c.rotation.inverse()).angle() <= max_angle_rad
        })
        .take(budget / 2)
        .flat_map(|p| [(p.i, p.j), (p.j, p.i)])
        .collect()
}

/// DROID's proximity edges (`add_proximity_factors`, [`crate::graph`]) over keyframes
/// `start..end`: non-neighbour pairs by increasing frame distance below `thresh_px` (with
/// `backend.revisit_factor`, only revisits by [`KeyframeBuffer::pose_motion`]), with
/// non-maximum suppression `nms` around the temporal neighbours within `radius`, at most
/// `budget` edges in all. Both directions of each accepted pair are returned, nothing nearer
/// than `radius + 2` keyframes: the caller has the neighbourhood of `radius` (DROID's rule also
/// adds the pairs `radius + 1` apart, which on KITTI's forward motion made the global pass
/// worse: `docs/defaults.md`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn proximity_pairs(
    setup: &Setup,
    video: &KeyframeBuffer,
    start: usize,
    end: usize,
    radius: usize,
    nms: usize,
    thresh_px: f64,
    budget: usize,
) -> Result<Vec<(usize, usize)>, SlamError> {
    let mut graph: crate::graph::FactorGraph<()> = crate::graph::FactorGraph::new();
    graph.add_neighborhood_factors(start, end, radius);
    let mut params = crate::graph::ProximityParams::new(start, start, end, radius, nms, thresh_px);
    params.max_distance_px = setup.config.graph.max_distance_px;
    params.max_factors = Some(budget);
    params.min_gap = setup.config.backend.min_gap;
    params.revisit_factor = setup.config.backend.revisit_factor;
    let distance = |i: usize, j: usize| video.frame_distance(setup, i, j);
    let depths: Vec<f64> = (0..end)
        .map(|k| {
            if k < start {
                0.0
            } else {
                video.median_depth(k)
            }
        })
        .collect();
    let motion = |j: usize, k: usize| video.pose_motion(j, k, depths[j]);
    graph
        .add_proximity_factors_with(&params, &distance, Some(&motion))
        .map_err(|e| SlamError::Input(format!("proximity graph: {e}")))?;
    Ok(graph
        .edges()
        .iter()
        .filter(|e| e.ii != e.jj && e.ii.abs_diff(e.jj) > radius + 1)
        .map(|e| (e.ii, e.jj))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SlamConfig, SlamMode};
    use crate::features::FeatureMap;
    use crate::geometry::{Se3, So3};
    use crate::sim::{SimConfig, SimScene};
    use crate::slam::places::PlaceEncoder;
    use crate::slam::video::{FrameData, Keyframe};
    use crate::update::Luma;
    use glam::{DQuat, DVec3};
    use std::sync::Arc;

    /// Keyframes out along the path before it turns back.
    const OUT: usize = 8;
    /// Sim frames between keyframes.
    const STEP: usize = 6;
    /// Grid stride.
    const STRIDE: usize = 8;

    /// Keyframes `0..=2·OUT` on the sim's hand-held path out and back: keyframe `OUT + m` is
    /// at frame `STEP · (OUT − m) + 1`, one frame from keyframe `OUT − m`'s. Each keyframe's
    /// estimated `world_from_cam` is `drift(k)` times the true one; its inverse depths are the
    /// rendered ones at the cell centres.
    fn out_and_back(drift: &dyn Fn(usize) -> Se3) -> (Setup, KeyframeBuffer) {
        let scene = SimScene::new(&SimConfig {
            frames: STEP * OUT + 2,
            supersample: false,
            ..SimConfig::default()
        })
        .unwrap();
        let (w, h) = (
            scene.config().width as usize,
            scene.config().height as usize,
        );
        let (gw, gh) = (w / STRIDE, h / STRIDE);
        let s = 1.0 / STRIDE as f64;
        let mut config = SlamConfig::default();
        config.backend.retrieval = Some(true);
        let setup = Setup {
            tuning: config.system,
            config,
            mode: SlamMode::Rgbd,
            stride: STRIDE,
            grid_k: scene.intrinsics().scaled(s, s),
            gw,
            gh,
            rig: None,
        };
        let encoder = PlaceEncoder::new(
            crate::place::Vocabulary::builtin(),
            crate::config::DEFAULT_RETRIEVAL_FEATURES,
        )
        .unwrap();
        let mut video = KeyframeBuffer::new(4 * OUT, encoder.n_words());
        for k in 0..=2 * OUT {
            let frame = if k <= OUT {
                STEP * k
            } else {
                STEP * (2 * OUT - k) + 1
            };
            let world_from_cam = scene.pose(frame);
            let (rgb, depth) = scene.render_pose(&world_from_cam);
            let disp: Vec<f64> = (0..gw * gh)
                .map(|c| {
                    let (x, y) = (c % gw * STRIDE + STRIDE / 2, c / gw * STRIDE + STRIDE / 2);
                    let d = f64::from(depth.data[y * w + x]);
                    if d > 0.0 { 1.0 / d } else { 0.0 }
                })
                .collect();
            let known = disp.iter().map(|&d| d > 0.0).collect();
            let bow = encoder.encode(&image::imageops::grayscale(&rgb)).unwrap();
            video.push(
                Keyframe {
                    data: FrameData {
                        tstamp_secs: scene.timestamp_secs(frame),
                        frame_id: k as u64,
                        context: None,
                        luma: Luma {
                            width: 0,
                            height: 0,
                            data: Vec::new(),
                        },
                        features: Arc::new(FeatureMap {
                            height: gh,
                            width: gw,
                            dim: 1,
                            data: Vec::new(),
                        }),
                        right: None,
                        sensor_disp: None,
                    },
                    cam_from_world: (drift(k) * world_from_cam).inverse(),
                    disp,
                    known,
                    estimated: vec![false; gw * gh],
                    frozen: false,
                    color: image::RgbImage::new(gw as u32, gh as u32),
                },
                Some(bow),
            );
        }
        (setup, video)
    }

    /// The revisit pairs `(k, 2·OUT − k)` at least `radius + 2` apart among `edges`.
    fn revisits(setup: &Setup, edges: &[(usize, usize)]) -> Vec<(usize, usize)> {
        let gap = setup.config.backend.radius + 2;
        edges
            .iter()
            .copied()
            .filter(|&(i, j)| i < j && i + j == 2 * OUT && j - i >= gap)
            .collect()
    }

    fn proximity(setup: &Setup, video: &KeyframeBuffer) -> Vec<(usize, usize)> {
        let b = &setup.config.backend;
        let n = video.len();
        let budget = b.max_factors_per_keyframe * n;
        proximity_pairs(setup, video, 0, n, b.radius, b.nms, b.thresh_px, budget).unwrap()
    }

    /// After drift on the way back, frame distance finds none of the revisits it finds with
    /// the true poses; retrieval, which reads only the images, finds them either way.
    #[test]
    fn retrieval_finds_revisits_that_frame_distance_misses_after_drift() {
        // Drift along the way back: a turn about the vertical and a shift, growing with the
        // keyframes since the turning point.
        let drift = |k: usize| {
            let t = k.saturating_sub(OUT) as f64 / OUT as f64;
            Se3::new(
                So3::from_quat(DQuat::from_rotation_y(0.6 * t)),
                DVec3::new(0.8 * t, 0.0, 0.3 * t),
            )
        };
        let (setup, exact) = out_and_back(&|_| Se3::IDENTITY);
        let (_, drifted) = out_and_back(&drift);
        let n = exact.len();
        let budget = setup.config.backend.max_factors_per_keyframe * n;
        assert!(
            !revisits(&setup, &proximity(&setup, &exact)).is_empty(),
            "frame distance finds no revisit even at the true poses"
        );
        assert!(
            revisits(&setup, &proximity(&setup, &drifted)).is_empty(),
            "frame distance still finds revisits after drift"
        );
        for video in [&exact, &drifted] {
            let edges = retrieval_edges(&setup, video, 0, n, budget);
            let found = revisits(&setup, &edges);
            assert!(!found.is_empty(), "retrieval found no revisit: {edges:?}");
            // Both directions, nothing inside the neighbourhood, within the budget.
            assert!(edges.iter().all(|&(i, j)| edges.contains(&(j, i))));
            assert!(
                edges
                    .iter()
                    .all(|&(i, j)| i.abs_diff(j) >= setup.config.backend.radius + 2)
            );
            assert!(edges.len() <= budget);
        }
        // A budget of one pair keeps the best-scoring one only.
        assert_eq!(retrieval_edges(&setup, &drifted, 0, n, 3).len(), 2);
    }
}
