//! The seam between a run ([`super::run::run_dataset`]) and what estimates the trajectory.
//!
//! A [`Pipeline`] takes the frames in order, one at a time; with each it sees the next frame
//! when there is one (the run reads a frame ahead), so it can prepare that frame while it
//! finishes the current one. [`Pipeline::finish`] hands back the products the run writes (every
//! frame's `world_from_cam`, the keyframes, a point cloud) and the pipeline's own statistics,
//! which the run flattens into `summary.json` beside its common keys
//! ([`super::summary::RunSummary`]). The dense system is one implementation
//! ([`super::dense::DensePipeline`]); any other needs only this trait.

use crate::Trajectory;
use crate::config::SlamMode;
use crate::io::Frame;
use crate::io::ply::PointCloud;

/// A pipeline's own statistics: serialized into `summary.json` next to the run's common keys
/// (so their names must differ from [`super::summary::RunSummary`]'s), and shown in the
/// terminal table.
pub trait PipelineStats: serde::Serialize + Clone + std::fmt::Debug + Send {
    /// Seconds per processing stage, in the order the table lists them after the input wait.
    fn stage_secs(&self) -> Vec<(&'static str, f64)> {
        Vec::new()
    }

    /// The pipeline's own lines of the terminal table, each ending in a newline.
    fn table_lines(&self) -> String {
        String::new()
    }
}

/// What a pipeline hands back at the end of a run.
#[derive(Clone, Debug)]
pub struct PipelineOutput<S> {
    /// `world_from_cam` of every processed input frame (`trajectory.tum`).
    pub trajectory: Trajectory,
    /// `world_from_cam` of the keyframes (`keyframes.tum`).
    pub keyframes: Trajectory,
    /// World points (`points.ply`).
    pub points: PointCloud,
    /// Frames processed.
    pub frames: usize,
    /// Input indices of the frames whose tracking was lost.
    pub lost_frames: Vec<usize>,
    /// The pipeline's own statistics.
    pub stats: S,
}

/// A trajectory estimator a run drives: frames in, poses, keyframes, points and statistics
/// out.
pub trait Pipeline: Send {
    /// The statistics [`Pipeline::finish`] reports.
    type Stats: PipelineStats;
    /// What a failed frame or a failed finish reports.
    type Error: std::error::Error + Send + Sync + 'static;

    /// A short name, `summary.json`'s `pipeline`.
    fn name(&self) -> &str;

    /// The sensor mode the pipeline runs in (`summary.json`'s `mode`; a monocular trajectory
    /// is compared with the ground truth up to scale).
    fn mode(&self) -> SlamMode;

    /// The compute backend in use, `summary.json`'s `backend` (`wgpu` or `cpu`).
    fn backend(&self) -> &str;

    /// The GPU adapter in use, when there is one.
    fn adapter(&self) -> Option<&str> {
        None
    }

    /// Processes `frame`; `next` is the frame that follows it, `None` for the last one. A
    /// failure ends the run with the frames before this one.
    fn process(&mut self, frame: &Frame, next: Option<&Frame>) -> Result<(), Self::Error>;

    /// Why the pipeline gave up, once it has: the run then stops and finishes with the frames
    /// so far.
    fn stopped(&self) -> Option<&str> {
        None
    }

    /// Ends the run over the frames processed so far.
    fn finish(self) -> Result<PipelineOutput<Self::Stats>, Self::Error>;
}
