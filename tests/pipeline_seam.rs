//! The pipeline seam: a pipeline written against the public [`Pipeline`] trait alone (here one
//! that replays the dataset's ground truth) runs through the same [`run_dataset`] and output
//! writer as the dense system, reports its own statistics in `summary.json`, and ends a run
//! early with a partial summary when it gives up or a frame fails.

mod common;

use densa::Trajectory;
use densa::app::{Pipeline, PipelineOutput, PipelineStats, RunError, run_dataset, run_dense};
use densa::config::SlamMode;
use densa::io::Frame;
use densa::io::ply::PointCloud;
use densa::sim::{SimConfig, SimDataset};
use std::path::Path;

/// Why the replay fails a frame.
#[derive(Debug)]
struct ReplayError(String);

impl std::fmt::Display for ReplayError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "replay: {}", self.0)
    }
}

impl std::error::Error for ReplayError {}

/// The replay's statistics.
#[derive(Clone, Debug, serde::Serialize)]
struct ReplayStats {
    replayed_frames: usize,
    looked_ahead_frames: usize,
}

impl PipelineStats for ReplayStats {
    fn stage_secs(&self) -> Vec<(&'static str, f64)> {
        vec![("replay", 0.0)]
    }

    fn table_lines(&self) -> String {
        format!("replayed {} frames\n", self.replayed_frames)
    }
}

/// A pipeline whose pose for each frame is the ground truth at its timestamp; every
/// `KEYFRAME_EVERY`th frame is a keyframe and contributes its camera centre as a point.
struct Replay {
    truth: Trajectory,
    trajectory: Trajectory,
    keyframes: Trajectory,
    points: PointCloud,
    looked_ahead: usize,
    /// Gives up after this many frames.
    budget: Option<usize>,
    /// Fails this frame index.
    fail_at: Option<usize>,
    stopped: Option<String>,
}

const KEYFRAME_EVERY: usize = 4;

impl Replay {
    fn new(truth: &Trajectory) -> Self {
        Self {
            truth: truth.clone(),
            trajectory: Trajectory::new(),
            keyframes: Trajectory::new(),
            points: PointCloud::default(),
            looked_ahead: 0,
            budget: None,
            fail_at: None,
            stopped: None,
        }
    }
}

impl Pipeline for Replay {
    type Stats = ReplayStats;
    type Error = ReplayError;

    fn name(&self) -> &str {
        "replay"
    }

    fn mode(&self) -> SlamMode {
        SlamMode::Rgbd
    }

    fn backend(&self) -> &str {
        "cpu"
    }

    fn process(&mut self, frame: &Frame, next: Option<&Frame>) -> Result<(), ReplayError> {
        if Some(frame.index) == self.fail_at {
            return Err(ReplayError("the frame is refused".into()));
        }
        if frame.index != self.trajectory.len() {
            return Err(ReplayError(format!(
                "frame {} arrived after {} frames",
                frame.index,
                self.trajectory.len()
            )));
        }
        match next {
            Some(n) if n.index == frame.index + 1 => self.looked_ahead += 1,
            Some(n) => {
                return Err(ReplayError(format!(
                    "frame {} came with frame {} as the next one",
                    frame.index, n.index
                )));
            }
            None => {}
        }
        let (stamp, pose) = self
            .truth
            .iter()
            .find(|(t, _)| *t == frame.tstamp_secs)
            .ok_or_else(|| ReplayError(format!("no ground truth at {}", frame.tstamp_secs)))?;
        self.trajectory.push(stamp, *pose);
        if frame.index.is_multiple_of(KEYFRAME_EVERY) {
            self.keyframes.push(stamp, *pose);
            let c = pose.translation;
            self.points
                .points
                .push([c.x as f32, c.y as f32, c.z as f32]);
            self.points.colors.push([255, 255, 255]);
        }
        if self.budget == Some(self.trajectory.len()) {
            self.stopped = Some(format!(
                "replay budget of {} frames spent",
                self.trajectory.len()
            ));
        }
        Ok(())
    }

    fn stopped(&self) -> Option<&str> {
        self.stopped.as_deref()
    }

    fn finish(self) -> Result<PipelineOutput<ReplayStats>, ReplayError> {
        Ok(PipelineOutput {
            frames: self.trajectory.len(),
            lost_frames: Vec::new(),
            stats: ReplayStats {
                replayed_frames: self.trajectory.len(),
                looked_ahead_frames: self.looked_ahead,
            },
            trajectory: self.trajectory,
            keyframes: self.keyframes,
            points: self.points,
        })
    }
}

fn sim(frames: usize) -> SimDataset {
    common::sim_dataset(
        SimConfig {
            width: 64,
            height: 48,
            frames,
            ..SimConfig::default()
        },
        false,
    )
}

fn read_summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

fn gt(ds: &SimDataset) -> Trajectory {
    densa::io::Dataset::ground_truth(ds).unwrap().clone()
}

#[test]
fn a_second_pipeline_runs_through_the_seam() {
    let ds = sim(10);
    let truth = gt(&ds);
    let dir = tempfile::tempdir().unwrap();
    let mut seen = Vec::new();
    let (summary, output) = run_dataset(
        &ds,
        dir.path(),
        || Ok(Replay::new(&truth)),
        |i| seen.push(i),
    )
    .unwrap();
    assert_eq!(seen, (0..10).collect::<Vec<_>>());

    let traj = Trajectory::read_tum(&dir.path().join("trajectory.tum")).unwrap();
    assert_eq!(traj.stamps_secs, truth.stamps_secs);
    let kf = Trajectory::read_tum(&dir.path().join("keyframes.tum")).unwrap();
    assert_eq!(kf.len(), 3, "frames 0, 4 and 8");
    let cloud = densa::io::ply::read_ply(&dir.path().join("points.ply")).unwrap();
    assert_eq!(cloud.points.len(), 3);
    assert_eq!(output.trajectory, truth);

    let json = read_summary(dir.path());
    assert_eq!(json["pipeline"], "replay");
    assert_eq!(json["dataset"], "sim");
    assert_eq!(json["mode"], "rgbd");
    assert_eq!(json["backend"], "cpu");
    assert_eq!(json["frames"], 10);
    assert_eq!(json["tracked_frames"], 10);
    assert_eq!(json["keyframes"], 3);
    assert_eq!(json["points"], 3);
    assert_eq!(json["partial"], false);
    assert_eq!(json["replayed_frames"], 10);
    assert_eq!(
        json["looked_ahead_frames"], 9,
        "every frame but the last sees the next"
    );
    assert!(json.get("backend_passes").is_none(), "no dense statistics");
    assert_eq!(json["accuracy"]["matched"], 10);
    let ate = json["ate_rmse_m"].as_f64().unwrap();
    assert!(ate < 1e-9, "ATE of the ground truth itself: {ate}");
    assert_eq!(summary.ate_rmse_m, Some(ate));
    assert!(summary.to_table().contains("replayed 10 frames"));
}

#[test]
fn a_pipeline_that_gives_up_leaves_a_partial_run() {
    let ds = sim(10);
    let truth = gt(&ds);
    let dir = tempfile::tempdir().unwrap();
    let (summary, _) = run_dataset(
        &ds,
        dir.path(),
        || {
            Ok(Replay {
                budget: Some(6),
                ..Replay::new(&truth)
            })
        },
        |_| {},
    )
    .unwrap();
    assert!(summary.partial);
    let json = read_summary(dir.path());
    assert_eq!(json["partial"], true);
    assert_eq!(json["stop_reason"], "replay budget of 6 frames spent");
    assert_eq!(json["frames"], 6);
    assert_eq!(json["replayed_frames"], 6);
    let traj = Trajectory::read_tum(&dir.path().join("trajectory.tum")).unwrap();
    assert_eq!(traj.stamps_secs, truth.stamps_secs[..6]);
    assert_eq!(json["accuracy"]["matched"], 6);
    assert!(json["ate_rmse_m"].as_f64().unwrap() < 1e-9);
}

#[test]
fn a_failed_frame_ends_the_run_with_the_frames_before_it() {
    let ds = sim(8);
    let truth = gt(&ds);
    let dir = tempfile::tempdir().unwrap();
    let (summary, _) = run_dataset(
        &ds,
        dir.path(),
        || {
            Ok(Replay {
                fail_at: Some(3),
                ..Replay::new(&truth)
            })
        },
        |_| {},
    )
    .unwrap();
    assert_eq!(summary.frames, 3);
    assert_eq!(
        summary.stop_reason.as_deref(),
        Some("frame 3: replay: the frame is refused")
    );
    let traj = Trajectory::read_tum(&dir.path().join("trajectory.tum")).unwrap();
    assert_eq!(traj.len(), 3);
    assert!(summary.to_table().contains("PARTIAL: frame 3"));
}

#[test]
fn a_failed_setup_writes_nothing() {
    let ds = sim(4);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let err = run_dataset::<Replay>(
        &ds,
        &out,
        || Err(RunError::Slam(densa::slam::SlamError::Input("no".into()))),
        |_| {},
    )
    .expect_err("setup fails");
    assert!(err.to_string().contains("no"), "{err}");
    assert!(!out.exists());
}

/// The dense system through the seam keeps every `summary.json` key it reports, and names
/// itself.
#[test]
fn the_dense_pipeline_reports_its_keys() {
    let ds = common::sim_dataset(
        SimConfig {
            width: 160,
            height: 120,
            frames: 6,
            ..SimConfig::default()
        },
        false,
    );
    let dir = tempfile::tempdir().unwrap();
    let options = common::run_options(SlamMode::Rgbd, common::sim_slam_config(), dir.path(), "cpu");
    let (summary, output) = run_dense(&ds, &options, |_| {}).unwrap();
    let json = read_summary(dir.path());
    assert_eq!(json["pipeline"], "dense");
    let keys = [
        "dataset",
        "mode",
        "verdict",
        "frames",
        "keyframes",
        "backend_proximity_edges",
        "backend_retrieval_edges",
        "backend_passes",
        "removed_keyframes",
        "relocalised_frames",
        "warm_up_keyframes",
        "tracked_frames",
        "lost_frames",
        "partial",
        "stop_reason",
        "wall_s",
        "fps",
        "stages",
        "input_s",
        "peak_rss_bytes",
        "keyframe_memory_bytes",
        "backend",
        "adapter",
        "points",
        "accuracy",
        "ate_rmse_m",
        "scoring_skipped",
        "prior",
        "rolling_shutter_readout_s",
        "reused_output_fraction",
        "tracking_reused_output_fraction",
    ];
    let object = json.as_object().unwrap();
    for key in keys {
        assert!(object.contains_key(key), "summary.json lacks {key}");
    }
    assert_eq!(object.len(), keys.len() + 1, "{:?}", object.keys());
    for stage in [
        "features", "tracking", "frontend", "backend", "prior", "refill",
    ] {
        assert!(json["stages"][stage].is_f64(), "stages.{stage}");
    }
    assert_eq!(json["frames"], 6);
    assert_eq!(json["verdict"], "complete");
    assert!(json["scoring_skipped"].is_null(), "{json}");
    assert_eq!(json["backend_passes"], summary.stats.backend_passes);
    assert_eq!(
        json["keyframe_memory_bytes"],
        summary.stats.keyframe_memory_bytes
    );
    assert_eq!(output.trajectory.len(), 6);
}
