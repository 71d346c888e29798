//! The sparse system ([`crate::sparse::SparseSlam`]) as a [`Pipeline`], and the run `densa
//! run --pipeline sparse` makes with it ([`run_sparse`]). It reads the same input and writes
//! the same outputs as the dense pipeline; its statistics add the features and matches per
//! frame, the map's size and the feature-count setting.

use super::dense::{RunOptions, check_mode_inputs};
use super::pipeline::{Pipeline, PipelineOutput, PipelineStats};
use super::run::{RunError, RunResult, run_dataset};
use crate::config::SlamMode;
use crate::io::{Dataset, Frame};
use crate::sparse::system::{FrameCounts, SparseStageSecs};
use crate::sparse::{SparseSlam, SparseSlamError};

/// The sparse system's statistics in `summary.json`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SparseStats {
    /// Whether the feature count adapted to the motion (`sparse.adaptive`).
    pub adaptive_features: bool,
    /// Per frame: features asked for, features extracted, map-point matches kept.
    pub per_frame: FrameCounts,
    /// Mean features extracted per frame.
    pub mean_features: f64,
    /// Mean map-point matches per tracked frame.
    pub mean_matches: f64,
    /// Map points at the end.
    pub map_points: usize,
    /// Keyframes made in all (`keyframes` counts those left after culling).
    pub keyframes_made: usize,
    /// Keyframes culled as redundant.
    pub keyframes_culled: usize,
    /// Input indices of the frames registered by relocalisation.
    pub relocalised_frames: Vec<usize>,
    /// Seconds per stage.
    pub stages: SparseStageSecs,
    /// Prior mode: the scale recovery method, the model names and the per-frame fits.
    pub prior: Option<crate::prior::PriorSummary>,
    /// The loops closed: the frames of the two keyframes, the matches that verified the loop
    /// and the size of the correction.
    pub loops: Vec<crate::sparse::loop_closing::LoopClosure>,
}

impl PipelineStats for SparseStats {
    fn stage_secs(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("features", self.stages.features),
            ("tracking", self.stages.tracking),
            ("mapping", self.stages.mapping),
            ("loop_closing", self.stages.loop_closing),
        ]
    }

    fn table_lines(&self) -> String {
        format!(
            "sparse: {:.0} features/frame ({}), {:.0} matches/frame, {} map points, {} keyframes \
             made, {} culled, {} loops closed\n",
            self.mean_features,
            if self.adaptive_features {
                "adaptive"
            } else {
                "fixed"
            },
            self.mean_matches,
            self.map_points,
            self.keyframes_made,
            self.keyframes_culled,
            self.loops.len()
        )
    }
}

/// The sparse system behind the [`Pipeline`] trait.
pub struct SparsePipeline {
    slam: SparseSlam,
    mode: SlamMode,
}

impl SparsePipeline {
    /// The system for `dataset` (its intrinsics, image size and stereo baseline) with
    /// `options`' mode, `config.sparse` and depth prior. The sparse system runs on the CPU:
    /// `options.backend` must be `auto` or `cpu`.
    pub fn new(dataset: &dyn Dataset, options: &RunOptions) -> Result<Self, RunError> {
        let backend = options.backend.to_ascii_lowercase();
        if !matches!(backend.as_str(), "auto" | "cpu") {
            return Err(RunError::Input(format!(
                "--backend {}: the sparse pipeline runs on the CPU (use --backend cpu or auto)",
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
        let slam = SparseSlam::new(
            options.config.sparse.clone(),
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

impl Pipeline for SparsePipeline {
    type Stats = SparseStats;
    type Error = SparseSlamError;

    fn name(&self) -> &str {
        "sparse"
    }

    fn mode(&self) -> SlamMode {
        self.mode
    }

    fn backend(&self) -> &str {
        "cpu"
    }

    fn process(&mut self, frame: &Frame, _next: Option<&Frame>) -> Result<(), SparseSlamError> {
        self.slam.track(frame)
    }

    fn finish(self) -> Result<PipelineOutput<SparseStats>, SparseSlamError> {
        let r = self.slam.finish();
        let mean = |v: &[usize]| {
            let nz: Vec<usize> = v.iter().copied().filter(|&x| x > 0).collect();
            if nz.is_empty() {
                0.0
            } else {
                nz.iter().sum::<usize>() as f64 / nz.len() as f64
            }
        };
        Ok(PipelineOutput {
            stats: SparseStats {
                adaptive_features: r.adaptive_features,
                mean_features: mean(&r.counts.features),
                mean_matches: mean(&r.counts.matches),
                per_frame: r.counts,
                map_points: r.map_points,
                keyframes_made: r.keyframes_made,
                keyframes_culled: r.keyframes_culled,
                relocalised_frames: r.relocalised_frames,
                stages: r.stages,
                prior: r.prior,
                loops: r.loops,
            },
            trajectory: r.trajectory,
            keyframes: r.keyframes,
            points: r.points,
            frames: r.frames,
            lost_frames: r.lost_frames,
        })
    }
}

/// Runs the sparse system over every frame of `dataset` with `options` ([`run_dataset`]),
/// calling `progress(i)` after each, and writes the outputs into `options.out`. What the mode
/// reads is checked first ([`check_mode_inputs`]).
pub fn run_sparse(
    dataset: &dyn Dataset,
    options: &RunOptions,
    progress: impl FnMut(usize) + Send,
) -> RunResult<SparseStats> {
    check_mode_inputs(dataset, options, None)?;
    run_dataset(
        dataset,
        &options.out,
        || SparsePipeline::new(dataset, options),
        progress,
    )
}
