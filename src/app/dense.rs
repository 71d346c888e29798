//! The dense system ([`crate::slam::Slam`]) as a [`Pipeline`], and the run `densa run` and
//! `densa demo` make with it ([`run_dense`]).
//!
//! Each frame goes to [`Slam::track_ahead`] with the next one, so that the next frame is
//! prepared while the current one is finished; the trajectory is the same to the bit as
//! [`Slam::track`] frame by frame.

use super::pipeline::{Pipeline, PipelineOutput, PipelineStats};
use super::run::{RunError, RunResult, resolve_run_backend, run_dataset};
use super::summary::RunSummary;
use crate::config::{SlamConfig, SlamMode};
use crate::io::{Dataset, DatasetFormat, Frame};
use crate::prior::ModelSpec;
use crate::slam::{Slam, SlamError, StageSecs};
use std::path::Path;

/// Options of a dense run ([`run_dense`]).
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Sensor mode.
    pub mode: SlamMode,
    /// System configuration (a preset, possibly overlaid from TOML).
    pub config: SlamConfig,
    /// Output folder (created).
    pub out: std::path::PathBuf,
    /// The compute backend asked for: `auto`, `gpu` (alias `wgpu`) or `cpu`
    /// ([`crate::gpu::BackendRequest`]). `auto` takes a hardware GPU when one works, and the
    /// CPU otherwise (also when the only adapter is a software one such as lavapipe, which is
    /// slower than the CPU backend; see [`resolve_run_backend`]); `gpu` takes any working
    /// adapter, software ones included, and is an error without one. `summary.json` reports
    /// what was used.
    pub backend: String,
    /// The GPU adapter to pick: the first whose name contains this text (`None`: env
    /// `DENSA_ADAPTER`, else wgpu's default).
    pub adapter: Option<String>,
    /// The depth prior's models (`--depth-model`, `--metric-model`); required by prior mode,
    /// configured by `config.prior`.
    pub prior: Option<crate::prior::PriorSpec>,
}

/// The dense system's statistics in `summary.json`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DenseStats {
    /// Proximity (non-neighbour) edges of the global backend pass.
    pub backend_proximity_edges: usize,
    /// Retrieval edges of the last global backend pass (`backend.retrieval`).
    pub backend_retrieval_edges: usize,
    /// Global backend passes: the periodic ones (`backend.every`) and the final one.
    pub backend_passes: usize,
    /// Keyframes the frontend's redundant-keyframe test removed (`frontend.keyframe_thresh_px`).
    pub removed_keyframes: usize,
    /// Input frame indices of the frames tracking lost and relocalisation registered against
    /// an earlier keyframe (the lost ones are `lost_frames`; the rest were tracked).
    pub relocalised_frames: Vec<usize>,
    /// The keyframes the frontend's warm-up pass ran over (`frontend.init_iters` > 0), `None`
    /// when it did not run.
    pub warm_up_keyframes: Option<usize>,
    /// Seconds per stage.
    pub stages: StageSecs,
    /// Bytes the keyframe store held at the end ([`Slam::memory_bytes`]).
    pub keyframe_memory_bytes: usize,
    /// Prior mode: the scale recovery method, the model names and the per-keyframe fits.
    pub prior: Option<crate::prior::PriorSummary>,
    /// The rolling-shutter readout the frames were rectified for, seconds over the delivered
    /// rows (`input.readout_s` scaled by the crop); `null` for global-shutter input.
    pub rolling_shutter_readout_s: Option<f64>,
    /// Fraction of the frontend and backend rounds' operator outputs (valid edge pixels)
    /// reused from an earlier round instead of evaluated (`system.reuse_tol_cells`); `null`
    /// when none was reused or evaluated.
    pub reused_output_fraction: Option<f64>,
    /// The same for the rounds of tracking a frame (and of the refill's re-tracking).
    pub tracking_reused_output_fraction: Option<f64>,
}

/// The summary of a dense run.
pub type DenseRunSummary = RunSummary<DenseStats>;

impl PipelineStats for DenseStats {
    fn stage_secs(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("features", self.stages.features),
            ("tracking", self.stages.tracking),
            ("frontend", self.stages.frontend),
            ("backend", self.stages.backend),
            ("refill", self.stages.refill),
        ]
    }

    fn table_lines(&self) -> String {
        let mut s = String::new();
        if let Some(f) = self.reused_output_fraction {
            s += &format!(
                "operator outputs reused: {:.1} % in BA rounds, {:.1} % in tracking\n",
                1e2 * f,
                1e2 * self.tracking_reused_output_fraction.unwrap_or(0.0)
            );
        }
        if let Some(r) = self.rolling_shutter_readout_s {
            s += &format!(
                "rolling shutter: rectified ({:.1} ms readout over the rows used)\n",
                1e3 * r
            );
        }
        if let Some(p) = &self.prior {
            let fitted = p
                .fits
                .iter()
                .filter(|f| f.status == crate::prior::FitStatus::Fitted)
                .count();
            s += &format!(
                "prior: {} ({}{}) | {} calls, {} fitted\n",
                p.method,
                p.depth_model,
                p.metric_model
                    .as_ref()
                    .map(|m| format!(" + {m}"))
                    .unwrap_or_default(),
                p.fits.len(),
                fitted
            );
        }
        s
    }
}

/// The dense system behind the [`Pipeline`] trait.
pub struct DensePipeline {
    slam: Slam,
    mode: SlamMode,
}

impl DensePipeline {
    /// The system for `dataset` (its intrinsics, image size and stereo rig) with `options`'
    /// mode, configuration, depth prior and compute backend.
    pub fn new(dataset: &dyn Dataset, options: &RunOptions) -> Result<Self, RunError> {
        let rig = dataset.stereo().map(|s| s.right_from_left);
        let mut slam = match (options.mode, &options.prior) {
            (SlamMode::Prior, Some(spec)) => Slam::with_prior(
                options.config.clone(),
                dataset.intrinsics(),
                dataset.image_size(),
                crate::prior::DepthPrior::from_spec(spec, options.config.prior)?,
            )?,
            (SlamMode::Prior, None) => {
                return Err(SlamError::Input(
                    "prior mode needs a depth model (--depth-model FILE or simulated[:seed])"
                        .into(),
                )
                .into());
            }
            _ => Slam::new(
                options.config.clone(),
                options.mode,
                dataset.intrinsics(),
                dataset.image_size(),
                rig,
            )?,
        };
        slam.set_gpu(resolve_run_backend(
            &options.backend,
            options.adapter.as_deref(),
        )?);
        Ok(Self {
            slam,
            mode: options.mode,
        })
    }
}

impl Pipeline for DensePipeline {
    type Stats = DenseStats;
    type Error = SlamError;

    fn name(&self) -> &str {
        "dense"
    }

    fn mode(&self) -> SlamMode {
        self.mode
    }

    fn backend(&self) -> &str {
        self.slam.backend_name()
    }

    fn adapter(&self) -> Option<&str> {
        self.slam.gpu().map(|ctx| ctx.info.name.as_str())
    }

    fn process(&mut self, frame: &Frame, next: Option<&Frame>) -> Result<(), SlamError> {
        self.slam.track_ahead(frame, next)
    }

    fn stopped(&self) -> Option<&str> {
        self.slam.stopped()
    }

    fn finish(self) -> Result<PipelineOutput<DenseStats>, SlamError> {
        let result = self.slam.finish()?;
        Ok(PipelineOutput {
            stats: DenseStats {
                backend_proximity_edges: result.backend_proximity_edges,
                backend_retrieval_edges: result.backend_retrieval_edges,
                backend_passes: result.backend_passes,
                removed_keyframes: result.removed_keyframes,
                relocalised_frames: result.relocalised_frames,
                warm_up_keyframes: result.warm_up_keyframes,
                stages: result.stages,
                keyframe_memory_bytes: result.memory_bytes,
                prior: result.prior,
                rolling_shutter_readout_s: result.rolling_shutter_readout_s,
                reused_output_fraction: result.target_reuse.fraction(),
                tracking_reused_output_fraction: result.track_reuse.fraction(),
            },
            trajectory: result.trajectory,
            keyframes: result.keyframes,
            points: result.points,
            frames: result.frames,
            lost_frames: result.lost_frames,
        })
    }
}

/// Smallest width and height densa runs on, pixels, both in the source image files and after
/// preprocessing: 6 cells of the 1/8-resolution grid (smaller grids leave the correlation
/// pyramid's coarse levels and the frame graph nothing to work with).
pub const MIN_IMAGE_SIDE_PX: u32 = 48;

/// Errors unless `dataset`'s images are at least [`MIN_IMAGE_SIDE_PX`] on each side: the
/// source file (its real size, before any resize) and the images as delivered.
pub fn check_image_size(dataset: &dyn Dataset) -> Result<(), RunError> {
    let min = MIN_IMAGE_SIDE_PX;
    let small = |(w, h): (u32, u32)| w < min || h < min;
    let needed = format!(
        "densa needs images of at least {min}x{min} pixels ({c}x{c} cells of its \
         1/8-resolution grid)",
        c = min / 8
    );
    let delivered = dataset.image_size();
    if let Some((file, (w, h))) = dataset.source_image() {
        if small((w, h)) {
            return Err(RunError::Input(format!(
                "{}: image is {w}x{h} pixels, too small: {needed}",
                file.display()
            )));
        }
        if small(delivered) {
            return Err(RunError::Input(format!(
                "{}: image is {w}x{h} pixels, {}x{} after the resize and crop of the \
                 configuration ([input]), too small: {needed}",
                file.display(),
                delivered.0,
                delivered.1
            )));
        }
    } else if small(delivered) {
        return Err(RunError::Input(format!(
            "{}: images are {}x{} pixels, too small: {needed}",
            dataset.name(),
            delivered.0,
            delivered.1
        )));
    }
    Ok(())
}

/// Checks, before a run, that `dataset`'s images are large enough ([`check_image_size`]) and
/// that it has what `options.mode` reads: depth maps for `rgbd`
/// and for `prior` with a simulated model (which degrades the true depth), a stereo pair for
/// `stereo`, a depth model for `prior`. `source` (the dataset's folder and layout) lets the
/// message name the missing file; the message also names a mode that would work.
pub fn check_mode_inputs(
    dataset: &dyn Dataset,
    options: &RunOptions,
    source: Option<(&Path, DatasetFormat)>,
) -> Result<(), RunError> {
    check_image_size(dataset)?;
    let has_depth = dataset.has_depth();
    // Depth the folder has though the dataset was opened without it (as for stereo).
    let lists_depth = has_depth || source.is_some_and(|(dir, format)| format.lists_depth(dir));
    let has_stereo = dataset.stereo().is_some();
    let no_depth = || match source {
        Some((dir, format)) => format.missing_depth(dir),
        None => format!("dataset {} has no depth maps", dataset.name()),
    };
    let no_stereo = || match source {
        Some((dir, format)) => format.missing_stereo(dir),
        None => format!("dataset {} has no stereo pair", dataset.name()),
    };
    let other_modes = |instead_of: SlamMode| {
        let mut modes = vec!["mono"];
        if has_stereo {
            modes.push("stereo");
        }
        if lists_depth {
            modes.push("rgbd");
        }
        let modes: Vec<String> = modes
            .into_iter()
            .filter(|m| *m != instead_of.as_str())
            .map(|m| format!("--mode {m}"))
            .collect();
        modes.join(" or ")
    };
    let fail = |message: String| Err(RunError::Input(message));
    match options.mode {
        SlamMode::Rgbd if !has_depth => fail(format!(
            "--mode rgbd needs depth images: {}; use {} (or --mode prior with --depth-model FILE.onnx)",
            no_depth(),
            other_modes(SlamMode::Rgbd)
        )),
        SlamMode::Stereo if !has_stereo => fail(format!(
            "--mode stereo needs a stereo pair: {}; use {}",
            no_stereo(),
            other_modes(SlamMode::Stereo)
        )),
        SlamMode::Prior => match &options.prior {
            None => fail(
                "--mode prior needs a depth model: --depth-model FILE.onnx or simulated[:seed]"
                    .into(),
            ),
            Some(spec) => {
                let simulated = std::iter::once(&spec.depth_model)
                    .chain(&spec.metric_model)
                    .any(|m| matches!(m, ModelSpec::Simulated { .. }));
                if simulated && !has_depth {
                    fail(format!(
                        "--mode prior with a simulated model (the default --depth-model) needs \
                         the dataset's depth images: {}; pass --depth-model FILE.onnx \
                         (and an ONNX --metric-model, if any), or use {}",
                        no_depth(),
                        other_modes(SlamMode::Prior)
                    ))
                } else {
                    Ok(())
                }
            }
        },
        _ => Ok(()),
    }
}

/// Runs the dense system over every frame of `dataset` with `options` ([`run_dataset`]),
/// calling `progress(i)` after each, and writes the outputs into `options.out`. What the mode
/// reads is checked first ([`check_mode_inputs`]).
pub fn run_dense(
    dataset: &dyn Dataset,
    options: &RunOptions,
    progress: impl FnMut(usize) + Send,
) -> RunResult<DenseStats> {
    check_mode_inputs(dataset, options, None)?;
    run_dataset(
        dataset,
        &options.out,
        || DensePipeline::new(dataset, options),
        progress,
    )
}
