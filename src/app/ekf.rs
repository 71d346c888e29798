//! The filter system ([`crate::ekf::EkfSlam`]) as a [`Pipeline`], and the run `densa run
//! --pipeline ekf` makes with it ([`run_ekf`]). It reads the same input and writes the same
//! outputs as the dense and sparse pipelines; its statistics add the landmarks, searches and
//! matches per frame, how long features stay tracked, the gating statistics and the loops.

use super::dense::{RunOptions, check_mode_inputs};
use super::pipeline::{Pipeline, PipelineOutput, PipelineStats};
use super::run::{RunError, RunResult, run_dataset};
use crate::config::SlamMode;
use crate::ekf::config::MotionKind;
use crate::ekf::system::{EkfFrameCounts, EkfSlam, EkfSlamError, EkfStageSecs, Retention};
use crate::io::{Dataset, Frame};

/// The filter system's statistics in `summary.json`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct EkfStats {
    /// The motion model (`cv6` or `cvtr`).
    pub motion_model: MotionKind,
    /// Per frame: features, landmarks, searches, candidates, matches, rejections, additions
    /// and search-ellipse sizes.
    pub per_frame: EkfFrameCounts,
    /// Mean landmarks in the state.
    pub mean_landmarks: f64,
    /// Mean landmarks searched per frame.
    pub mean_searched: f64,
    /// Mean matches used per frame.
    pub mean_matched: f64,
    /// Fraction of the candidate matches the 1-point RANSAC rejected.
    pub rejected_fraction: f64,
    /// Mean larger half-axis of the search ellipses, pixels.
    pub mean_search_px: f64,
    /// How long features stay tracked (the seed reports 85 % over 20 frames).
    pub retention: Retention,
    /// Seconds per stage.
    pub stages: EkfStageSecs,
    /// The loops closed.
    pub loops: Vec<crate::ekf::loops::LoopClosure>,
    /// Frames at which the filter restarted after lost frames (`ekf.restart_after_lost`).
    pub restarts: Vec<usize>,
}

impl PipelineStats for EkfStats {
    fn stage_secs(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("features", self.stages.features),
            ("predict", self.stages.predict),
            ("search", self.stages.search),
            ("update", self.stages.update),
            ("map", self.stages.map),
            ("loop_closing", self.stages.loop_closing),
        ]
    }

    fn table_lines(&self) -> String {
        format!(
            "ekf ({}): {:.0} landmarks, {:.0} searched/frame, {:.0} matched/frame, {:.1} % \
             rejected, ellipse {:.1} px, {:.0} % of landmarks tracked > 20 frames, {} loops \
             closed, {} restarts\n",
            self.motion_model.as_str(),
            self.mean_landmarks,
            self.mean_searched,
            self.mean_matched,
            100.0 * self.rejected_fraction,
            self.mean_search_px,
            100.0 * self.retention.over_20_frames,
            self.loops.len(),
            self.restarts.len()
        )
    }
}

/// The filter system behind the [`Pipeline`] trait.
pub struct EkfPipeline {
    slam: EkfSlam,
    mode: SlamMode,
}

impl EkfPipeline {
    /// The system for `dataset` (its intrinsics, image size and stereo baseline) with
    /// `options`' mode, `config.ekf` and depth prior. It runs on the CPU: `options.backend`
    /// must be `auto` or `cpu`.
    pub fn new(dataset: &dyn Dataset, options: &RunOptions) -> Result<Self, RunError> {
        let backend = options.backend.to_ascii_lowercase();
        if !matches!(backend.as_str(), "auto" | "cpu") {
            return Err(RunError::Input(format!(
                "--backend {}: the ekf pipeline runs on the CPU (use --backend cpu or auto)",
                options.backend
            )));
        }
        let prior = match (options.mode, &options.prior) {
            (SlamMode::Prior, Some(spec)) => Some(
                crate::prior::DepthPrior::from_spec(spec, options.config.prior)
                    .map_err(|e| RunError::Input(e.to_string()))?,
            ),
            _ => None,
        };
        let slam = EkfSlam::new(
            options.config.ekf.clone(),
            options.mode,
            dataset.intrinsics(),
            dataset.image_size(),
            dataset.stereo().map(|s| s.baseline_m),
            prior,
        )
        .map_err(|e| RunError::Input(e.to_string()))?;
        Ok(Self {
            slam,
            mode: options.mode,
        })
    }
}

fn mean(v: &[usize]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<usize>() as f64 / v.len() as f64
    }
}

impl Pipeline for EkfPipeline {
    type Stats = EkfStats;
    type Error = EkfSlamError;

    fn name(&self) -> &str {
        "ekf"
    }

    fn mode(&self) -> SlamMode {
        self.mode
    }

    fn backend(&self) -> &str {
        "cpu"
    }

    fn process(&mut self, frame: &Frame, _next: Option<&Frame>) -> Result<(), EkfSlamError> {
        self.slam.track(frame)
    }

    fn finish(self) -> Result<PipelineOutput<EkfStats>, EkfSlamError> {
        let r = self.slam.finish();
        let c = &r.counts;
        let candidates: usize = c.candidates.iter().sum();
        let rejected: usize = c.rejected.iter().sum();
        let searched: Vec<f64> = c
            .mean_search_px
            .iter()
            .copied()
            .filter(|v| *v > 0.0)
            .collect();
        Ok(PipelineOutput {
            stats: EkfStats {
                motion_model: r.motion_model,
                mean_landmarks: mean(&c.landmarks),
                mean_searched: mean(&c.searched),
                mean_matched: mean(&c.matched),
                rejected_fraction: if candidates == 0 {
                    0.0
                } else {
                    rejected as f64 / candidates as f64
                },
                mean_search_px: if searched.is_empty() {
                    0.0
                } else {
                    searched.iter().sum::<f64>() / searched.len() as f64
                },
                per_frame: r.counts,
                retention: r.retention,
                stages: r.stages,
                loops: r.loops,
                restarts: r.restarts,
            },
            trajectory: r.trajectory,
            keyframes: r.keyframes,
            points: r.points,
            frames: r.frames,
            lost_frames: r.lost_frames,
        })
    }
}

/// Runs the filter system over every frame of `dataset` with `options` ([`run_dataset`]),
/// calling `progress(i)` after each, and writes the outputs into `options.out`. What the mode
/// reads is checked first ([`check_mode_inputs`]).
pub fn run_ekf(
    dataset: &dyn Dataset,
    options: &RunOptions,
    progress: impl FnMut(usize) + Send,
) -> RunResult<EkfStats> {
    check_mode_inputs(dataset, options, None)?;
    run_dataset(
        dataset,
        &options.out,
        || EkfPipeline::new(dataset, options),
        progress,
    )
}
