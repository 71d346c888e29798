//! `summary.json`: what a run reports, for scripts and for the terminal.
//!
//! The keys every run has ([`RunSummary`]) come first; the pipeline's own statistics
//! ([`super::pipeline::PipelineStats`]) follow at the same level. Accuracy is the ATE after
//! aligning the trajectory to the ground truth ([`crate::eval`]): Sim3 for monocular runs,
//! whose scale is free, SE3 otherwise.

use super::pipeline::PipelineStats;
use crate::config::SlamMode;
use crate::eval::Alignment;

/// ATE figures in the summary when the dataset has ground truth.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AccuracySummary {
    /// Alignment used (`sim3` for mono, else `se3`).
    pub alignment: Alignment,
    /// Matched poses.
    pub matched: usize,
    /// ATE RMSE, metres.
    pub ate_rmse_m: f64,
    /// Rotation error RMSE after alignment, degrees.
    pub rotation_rmse_deg: f64,
    /// Rotation error RMSE after an orientation-only alignment, degrees (well defined also
    /// when the position fit leaves the orientation free; see
    /// [`crate::eval::EvalReport::rotation_rmse_deg_orientation_aligned`]).
    pub rotation_rmse_deg_orientation_aligned: f64,
    /// RPE translation RMSE over one frame, metres.
    pub rpe_trans_rmse_m: f64,
    /// Scale of the Sim3 alignment (1 for SE3).
    pub scale: f64,
    /// RMS distance of the matched ground-truth positions from their mean, metres
    /// ([`crate::eval::EvalReport::reference_spread_m`]).
    pub reference_spread_m: f64,
    /// What makes these figures less reliable than they look (e.g. an alignment rotation
    /// that positions spanning a few centimetres leave poorly determined).
    pub warnings: Vec<String>,
}

/// `scoring_skipped` of a dataset without ground truth.
pub const NO_GROUND_TRUTH: &str = "the dataset has no ground truth";

/// Fraction of the frames above which a run counts as mostly lost ([`Verdict::MostlyLost`]).
pub const MOSTLY_LOST_FRACTION: f64 = 0.5;

/// What a run's outputs are worth, in one word (`summary.json`'s `verdict`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Every frame was processed and most were tracked.
    Complete,
    /// The run stopped early (`stop_reason`); most of the frames it processed were tracked.
    Partial,
    /// More than [`MOSTLY_LOST_FRACTION`] of the frames were lost: the trajectory is mostly
    /// guesses, whether or not the run reached the last frame.
    MostlyLost,
}

impl Verdict {
    /// The verdict of a run over `frames` frames of which `tracked` were tracked.
    pub fn of(frames: usize, tracked: usize, stopped_early: bool) -> Self {
        let lost = frames.saturating_sub(tracked);
        if lost as f64 > MOSTLY_LOST_FRACTION * frames as f64 {
            Self::MostlyLost
        } else if stopped_early {
            Self::Partial
        } else {
            Self::Complete
        }
    }

    /// The name in `summary.json`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Complete => "complete",
            Self::Partial => "partial",
            Self::MostlyLost => "mostly_lost",
        }
    }
}

/// `summary.json` of a run whose pipeline reports `S`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RunSummary<S> {
    /// Dataset name.
    pub dataset: String,
    /// The pipeline's name ([`super::pipeline::Pipeline::name`]).
    pub pipeline: String,
    /// Sensor mode.
    pub mode: SlamMode,
    /// `complete`, `partial` or `mostly_lost` ([`Verdict`]).
    pub verdict: Verdict,
    /// Frames read.
    pub frames: usize,
    /// Keyframes at the end.
    pub keyframes: usize,
    /// Frames tracked (not lost).
    pub tracked_frames: usize,
    /// Input indices of frames whose tracking was lost.
    pub lost_frames: Vec<usize>,
    /// True when the run stopped before the last frame.
    pub partial: bool,
    /// Why it stopped early.
    pub stop_reason: Option<String>,
    /// Wall time from the pipeline's setup to its finish, seconds.
    pub wall_s: f64,
    /// Frames per second over the whole run.
    pub fps: f64,
    /// Seconds the pipeline waited for input frames: they are read and decoded on a separate
    /// thread, [`crate::io::PREFETCH_FRAMES`] ahead ([`crate::io::for_each_prefetched`]), so
    /// this is the decoding time the processing did not hide.
    pub input_s: f64,
    /// Peak resident memory of the process, bytes (Linux `VmHWM`; `None` elsewhere).
    pub peak_rss_bytes: Option<u64>,
    /// Compute backend in use: `wgpu` or `cpu` ([`super::pipeline::Pipeline::backend`]).
    pub backend: String,
    /// GPU adapter name, when the GPU backend is used.
    pub adapter: Option<String>,
    /// Points written to points.ply.
    pub points: usize,
    /// Accuracy against ground truth, when the dataset has it.
    pub accuracy: Option<AccuracySummary>,
    /// `ate_rmse_m`, repeated at the top level for scripts.
    pub ate_rmse_m: Option<f64>,
    /// Why the run was not scored (`accuracy` is `null`): no ground truth, a ground-truth file
    /// that does not parse (naming the file and line), or a trajectory it cannot be compared
    /// with; `null` when it was scored.
    pub scoring_skipped: Option<String>,
    /// The pipeline's own statistics, at the top level of `summary.json`.
    #[serde(flatten)]
    pub stats: S,
    /// The folder the outputs were written to: the output folder, or its `partial/` folder
    /// for a partial run beside a complete one ([`super::run`]). Not part of `summary.json`.
    #[serde(skip)]
    pub out_dir: std::path::PathBuf,
}

/// Peak resident set size from `/proc/self/status` (`VmHWM`), bytes.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

impl<S: PipelineStats> RunSummary<S> {
    /// A short table for the terminal.
    pub fn to_table(&self) -> String {
        let mut s = format!(
            "dataset {} | pipeline {} | mode {} | frames {} (tracked {}, lost {}) | keyframes {} | {:.1} fps ({:.2} s)\n",
            self.dataset,
            self.pipeline,
            self.mode.as_str(),
            self.frames,
            self.tracked_frames,
            self.lost_frames.len(),
            self.keyframes,
            self.fps,
            self.wall_s
        );
        s += &format!("stages [s]: input {:.2}", self.input_s);
        for (name, secs) in self.stats.stage_secs() {
            s += &format!(", {name} {secs:.2}");
        }
        s += "\n";
        s += &self.stats.table_lines();
        s += &format!(
            "backend {}{}\n",
            self.backend,
            self.adapter
                .as_ref()
                .map(|a| format!(" ({a})"))
                .unwrap_or_default()
        );
        if let Some(a) = &self.accuracy {
            s += &format!(
                "ATE ({}) {:.4} m | rotation {:.3} deg (orientation-aligned {:.3} deg) | RPE {:.4} m | scale {:.4} | matched {}\n",
                a.alignment,
                a.ate_rmse_m,
                a.rotation_rmse_deg,
                a.rotation_rmse_deg_orientation_aligned,
                a.rpe_trans_rmse_m,
                a.scale,
                a.matched
            );
            for w in &a.warnings {
                s += &format!("WARNING: {w}\n");
            }
        }
        if let Some(r) = &self.scoring_skipped
            && self.accuracy.is_none()
            && r != NO_GROUND_TRUTH
        {
            s += &format!("not scored: {r}\n");
        }
        if self.verdict == Verdict::MostlyLost {
            s += &format!(
                "WARNING: {} of {} frames lost: the trajectory is mostly guesses\n",
                self.lost_frames.len(),
                self.frames
            );
        }
        if let Some(m) = self.peak_rss_bytes {
            s += &format!("peak RSS {:.1} MiB\n", m as f64 / (1024.0 * 1024.0));
        }
        if let Some(r) = &self.stop_reason {
            s += &format!("PARTIAL: {r}\n");
        }
        s
    }
}
