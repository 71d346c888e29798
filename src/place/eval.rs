//! Precision and recall of place recognition on a sequence with ground truth
//! (`densa vocab eval`), as the DBoW2 paper evaluates it (Gálvez-López & Tardós 2012, §VI).
//!
//! Every `every`-th frame is a query: its ORB features ([`crate::sparse::OrbExtractor`], the
//! sparse pipeline's defaults) through the vocabulary, scored against the database of the
//! earlier queries except those of the last `exclude_secs` seconds. The best entry's score is
//! normalised by the query's score against the previous query (DBoW2's `η = s(v_t, v_j) /
//! s(v_t, v_{t−Δt})`); a query *detects* a loop when `η` reaches the threshold. A detection
//! is **true** when the two ground-truth poses are within `max_distance_m` and
//! `max_angle_deg`; a query **has** a loop when some database entry is. Precision: true
//! detections over detections; recall: true detections over queries that have a loop.

use super::database::PlaceDatabase;
use super::vocab::Vocabulary;
use crate::geometry::Se3;
use crate::io::Dataset;
use crate::sparse::{OrbConfig, OrbExtractor};

/// Settings of [`evaluate`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlaceEvalParams {
    /// Query every this many frames.
    pub every: usize,
    /// Entries newer than this before the query are not searched, seconds.
    pub exclude_secs: f64,
    /// A true loop's largest distance between the two cameras, metres.
    pub max_distance_m: f64,
    /// A true loop's largest angle between the two cameras, degrees.
    pub max_angle_deg: f64,
    /// ORB features per frame.
    pub features: usize,
}

impl Default for PlaceEvalParams {
    fn default() -> Self {
        Self {
            every: 5,
            exclude_secs: 3.0,
            max_distance_m: 0.3,
            max_angle_deg: 30.0,
            features: 1000,
        }
    }
}

/// One query's outcome.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct QueryOutcome {
    /// The query's frame.
    pub frame: usize,
    /// The best entry's frame, if the database had one sharing words.
    pub best_frame: Option<usize>,
    /// Its normalised score `η`.
    pub normalised_score: f64,
    /// The best entry is a true loop.
    pub best_is_true: bool,
    /// Some entry of the database is a true loop.
    pub has_loop: bool,
}

/// Precision and recall at one threshold.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct PrPoint {
    /// Threshold on `η`.
    pub threshold: f64,
    /// Detections.
    pub detections: usize,
    /// True detections over detections (1 without detections).
    pub precision: f64,
    /// True detections over queries that have a loop.
    pub recall: f64,
}

/// Every query's outcome and the precision-recall curve over `thresholds`.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PlaceEvalReport {
    /// Queries made.
    pub queries: usize,
    /// Queries with a true loop in the database.
    pub queries_with_loop: usize,
    /// Per query.
    pub outcomes: Vec<QueryOutcome>,
    /// Per threshold.
    pub curve: Vec<PrPoint>,
}

fn angle_deg(a: &Se3, b: &Se3) -> f64 {
    (a.rotation.inverse() * b.rotation).angle().to_degrees()
}

/// The ground-truth pose nearest in time to `t` within 20 ms.
fn pose_at(gt: &[(f64, Se3)], t: f64) -> Option<Se3> {
    let i = gt.partition_point(|(s, _)| *s < t);
    [i.checked_sub(1), Some(i)]
        .into_iter()
        .flatten()
        .filter_map(|k| gt.get(k))
        .filter(|(s, _)| (s - t).abs() <= 0.02)
        .min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()))
        .map(|(_, p)| *p)
}

/// Evaluates `vocab` on `dataset` (module docs); `progress(i)` after each query.
pub fn evaluate(
    dataset: &dyn Dataset,
    vocab: &Vocabulary,
    params: &PlaceEvalParams,
    thresholds: &[f64],
    progress: &dyn Fn(usize),
) -> Result<PlaceEvalReport, String> {
    let gt = dataset
        .ground_truth()
        .ok_or_else(|| format!("{}: no ground truth to score against", dataset.name()))?;
    let gt: Vec<(f64, Se3)> = gt.iter().map(|(t, p)| (t, *p)).collect();
    let extractor = OrbExtractor::new(OrbConfig {
        n_features: params.features,
        ..OrbConfig::default()
    })
    .map_err(|e| format!("ORB: {e}"))?;
    let mut db = PlaceDatabase::new(vocab.n_words());
    // (frame, stamp, pose, bow) of the queries so far.
    let mut entries: Vec<(usize, f64, Se3, super::BowVector)> = Vec::new();
    let mut outcomes = Vec::new();
    for (q, i) in (0..dataset.len()).step_by(params.every.max(1)).enumerate() {
        let frame = dataset.frame(i).map_err(|e| e.to_string())?;
        let Some(pose) = pose_at(&gt, frame.tstamp_secs) else {
            continue;
        };
        let grey = image::imageops::grayscale(&frame.image);
        let features = extractor
            .extract(&grey)
            .map_err(|e| format!("frame {i}: {e}"))?;
        let (bow, _) = vocab.transform(&features.descriptors, 0);
        let newest = entries
            .iter()
            .rposition(|e| e.1 <= frame.tstamp_secs - params.exclude_secs);
        if let Some(last) = newest {
            let searchable = last + 1;
            let is_true = |k: usize| {
                let p = &entries[k].2;
                (p.translation - pose.translation).length() <= params.max_distance_m
                    && angle_deg(p, &pose) <= params.max_angle_deg
            };
            let best = db.best(&bow, 1, &|e| e >= searchable);
            let previous = entries.last().map(|e| bow.score(&e.3)).unwrap_or(0.0);
            let (best_frame, eta, best_true) = match best.first() {
                Some(m) => (
                    Some(entries[m.entry].0),
                    if previous > 0.0 {
                        m.score / previous
                    } else {
                        0.0
                    },
                    is_true(m.entry),
                ),
                None => (None, 0.0, false),
            };
            outcomes.push(QueryOutcome {
                frame: i,
                best_frame,
                normalised_score: eta,
                best_is_true: best_true,
                has_loop: (0..searchable).any(is_true),
            });
        }
        db.add(entries.len(), bow.clone());
        entries.push((i, frame.tstamp_secs, pose, bow));
        progress(q);
    }
    let with_loop = outcomes.iter().filter(|o| o.has_loop).count();
    let curve = thresholds
        .iter()
        .map(|&threshold| {
            let detected: Vec<&QueryOutcome> = outcomes
                .iter()
                .filter(|o| o.best_frame.is_some() && o.normalised_score >= threshold)
                .collect();
            let tp = detected.iter().filter(|o| o.best_is_true).count();
            PrPoint {
                threshold,
                detections: detected.len(),
                precision: if detected.is_empty() {
                    1.0
                } else {
                    tp as f64 / detected.len() as f64
                },
                recall: if with_loop == 0 {
                    0.0
                } else {
                    tp as f64 / with_loop as f64
                },
            }
        })
        .collect();
    Ok(PlaceEvalReport {
        queries: outcomes.len(),
        queries_with_loop: with_loop,
        outcomes,
        curve,
    })
}
