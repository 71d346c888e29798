//! Running a whole dataset and writing its outputs (`densa run`, `densa demo`).
//!
//! `OUT/trajectory.tum` (every processed frame, `world_from_cam`), `OUT/keyframes.tum`,
//! `OUT/points.ply` and `OUT/summary.json`, each written atomically. When a frame fails
//! midway the system still finishes on the frames so far, writes every output, and marks the
//! summary `"partial": true` with the reason.

use super::{Slam, SlamError, SlamMode, SlamResult, StageSecs};
use crate::config::SlamConfig;
use crate::eval::{Alignment, EvalOptions, evaluate};
use crate::io::{Dataset, Frame};
use std::path::Path;
use std::time::Instant;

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
}

/// `summary.json`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RunSummary {
    /// Dataset name.
    pub dataset: String,
    /// Sensor mode.
    pub mode: SlamMode,
    /// Frames read.
    pub frames: usize,
    /// Keyframes at the end.
    pub keyframes: usize,
    /// Proximity (non-neighbour) edges of the global backend pass.
    pub backend_proximity_edges: usize,
    /// Global backend passes: the periodic ones (`backend.every`) and the final one.
    pub backend_passes: usize,
    /// Keyframes the frontend's redundant-keyframe test removed (`frontend.keyframe_thresh_px`).
    pub removed_keyframes: usize,
    /// The keyframes the frontend's warm-up pass ran over (`frontend.init_iters` > 0), `None`
    /// when it did not run.
    pub warm_up_keyframes: Option<usize>,
    /// Frames tracked (not lost).
    pub tracked_frames: usize,
    /// Input indices of frames whose tracking was lost.
    pub lost_frames: Vec<usize>,
    /// True when the run stopped before the last frame.
    pub partial: bool,
    /// Why it stopped early.
    pub stop_reason: Option<String>,
    /// Wall time, seconds.
    pub wall_s: f64,
    /// Frames per second over the whole run.
    pub fps: f64,
    /// Seconds per stage.
    pub stages: StageSecs,
    /// Seconds the system waited for input frames: they are read and decoded on a separate
    /// thread, [`crate::io::PREFETCH_FRAMES`] ahead ([`crate::io::for_each_prefetched`]), so
    /// this is the decoding time the processing did not hide.
    pub input_s: f64,
    /// Peak resident memory of the process, bytes (Linux `VmHWM`; `None` elsewhere).
    pub peak_rss_bytes: Option<u64>,
    /// Bytes the keyframe store held at the end ([`super::Slam::memory_bytes`]).
    pub keyframe_memory_bytes: usize,
    /// Compute backend in use: `wgpu` or `cpu` ([`super::Slam::backend_name`]).
    pub backend: String,
    /// GPU adapter name, when the GPU backend is used.
    pub adapter: Option<String>,
    /// Points written to points.ply.
    pub points: usize,
    /// Accuracy against ground truth, when the dataset has it.
    pub accuracy: Option<AccuracySummary>,
    /// `ate_rmse_m`, repeated at the top level for scripts.
    pub ate_rmse_m: Option<f64>,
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

/// Peak resident set size from `/proc/self/status` (`VmHWM`), bytes.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Options of [`run_dataset`].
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

/// Errors of a run: bad setup, or an output that could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The system could not start.
    #[error(transparent)]
    Slam(#[from] SlamError),
    /// The depth prior could not be set up.
    #[error(transparent)]
    Prior(#[from] crate::prior::PriorError),
    /// An output could not be written.
    #[error("writing {path}: {message}")]
    Write {
        /// The file.
        path: std::path::PathBuf,
        /// What failed.
        message: String,
    },
}

fn write_err(path: &Path, e: impl std::fmt::Display) -> RunError {
    RunError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// The GPU context a run uses, from [`RunOptions::backend`] and [`RunOptions::adapter`]:
/// `None` for the CPU backend. `auto` declines software adapters
/// ([`wgpu::DeviceType::Cpu`], e.g. lavapipe): they run the same kernels several times slower
/// than the CPU backend. The reason for a CPU fallback is logged.
pub fn resolve_run_backend(
    backend: &str,
    adapter: Option<&str>,
) -> Result<Option<std::sync::Arc<crate::gpu::GpuContext>>, SlamError> {
    use crate::gpu::{BackendRequest, GpuContext, GpuOptions};
    let request: BackendRequest = backend.parse().map_err(|e| {
        SlamError::Input(format!(
            "backend: {e} (RunOptions::backend / --backend: expected auto, gpu or cpu)"
        ))
    })?;
    let options = GpuOptions {
        adapter: adapter.map(str::to_string),
        ..GpuOptions::default()
    };
    let ctx = match request {
        BackendRequest::Cpu => return Ok(None),
        BackendRequest::Gpu => GpuContext::new(&options)?,
        BackendRequest::Auto => match GpuContext::new(&options) {
            Ok(ctx) if ctx.info.device_type == wgpu::DeviceType::Cpu => {
                tracing::info!(
                    adapter = %ctx.info.name,
                    "backend auto: the adapter found is a software one, slower than the CPU backend; using the CPU (--backend gpu uses it)"
                );
                return Ok(None);
            }
            Ok(ctx) => ctx,
            Err(e) => {
                tracing::info!(reason = %e, "backend auto: no usable GPU; using the CPU backend");
                return Ok(None);
            }
        },
    };
    tracing::info!(adapter = %ctx.info.name, "SLAM on the GPU backend");
    Ok(Some(std::sync::Arc::new(ctx)))
}

/// Runs the system over every frame of `dataset`, calling `progress(i)` after each, and
/// writes the outputs. A frame that fails ends the run early with partial outputs.
pub fn run_dataset(
    dataset: &dyn Dataset,
    options: &RunOptions,
    mut progress: impl FnMut(usize) + Send,
) -> Result<(RunSummary, SlamResult), RunError> {
    let started = Instant::now();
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
                "prior mode needs a depth model (--depth-model FILE or simulated[:seed])".into(),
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
    let backend = slam.backend_name().to_string();
    let adapter = slam.gpu().map(|ctx| ctx.info.name.clone());
    let mut stop_reason = None;
    // The whole run on a rayon worker: the parallel loops it starts then go to the other
    // workers directly, instead of each waking the pool from outside and sleeping until it
    // is done (tens of thousands of such hand-offs per run).
    let (input_s, result) = rayon::scope(|_| {
        // A frame is tracked once the next one has arrived, which is prepared meanwhile
        // (`Slam::track_ahead`); the last one with none.
        let mut step = |slam: &mut Slam,
                        (i, frame): (usize, Frame),
                        next: Option<&Frame>,
                        stop_reason: &mut Option<String>| {
            if let Err(e) = slam.track_ahead(&frame, next) {
                *stop_reason = Some(format!("frame {i}: {e}"));
                return false;
            }
            if let Some(reason) = slam.stopped() {
                *stop_reason = Some(reason.to_string());
                return false;
            }
            progress(i);
            true
        };
        let mut held: Option<(usize, Frame)> = None;
        let input_s = crate::io::for_each_prefetched(dataset, |i, frame| match frame {
            Ok(frame) => match held.replace((i, frame)) {
                Some(prev) => step(
                    &mut slam,
                    prev,
                    held.as_ref().map(|(_, f)| f),
                    &mut stop_reason,
                ),
                None => true,
            },
            Err(e) => {
                // The frames before the failed one are still tracked.
                if let Some(prev) = held.take() {
                    step(&mut slam, prev, None, &mut stop_reason);
                }
                stop_reason.get_or_insert_with(|| format!("frame {i}: {e}"));
                false
            }
        });
        if let Some(prev) = held.take().filter(|_| stop_reason.is_none()) {
            step(&mut slam, prev, None, &mut stop_reason);
        }
        (input_s, slam.finish())
    });
    let result = result?;
    let wall_s = started.elapsed().as_secs_f64();
    let alignment = if options.mode == SlamMode::Mono {
        Alignment::Sim3
    } else {
        Alignment::Se3
    };
    let accuracy = dataset.ground_truth().and_then(|gt| {
        let opts = EvalOptions {
            alignment,
            ..EvalOptions::default()
        };
        match evaluate(gt, &result.trajectory, &opts) {
            Ok(r) => Some(AccuracySummary {
                alignment,
                matched: r.matched_pairs,
                ate_rmse_m: r.ate.rmse,
                rotation_rmse_deg: r.rotation_rmse_deg,
                rotation_rmse_deg_orientation_aligned: r.rotation_rmse_deg_orientation_aligned,
                rpe_trans_rmse_m: r.rpe_trans.rmse,
                scale: r.ref_from_est[7],
            }),
            Err(e) => {
                tracing::warn!(error = %e, "could not evaluate against the ground truth");
                None
            }
        }
    });
    let summary = RunSummary {
        dataset: dataset.name().to_string(),
        mode: options.mode,
        frames: result.frames,
        keyframes: result.keyframes.len(),
        backend_proximity_edges: result.backend_proximity_edges,
        backend_passes: result.backend_passes,
        removed_keyframes: result.removed_keyframes,
        warm_up_keyframes: result.warm_up_keyframes,
        tracked_frames: result.frames - result.lost_frames.len(),
        lost_frames: result.lost_frames.clone(),
        partial: stop_reason.is_some(),
        stop_reason,
        wall_s,
        fps: result.frames as f64 / wall_s.max(1e-9),
        stages: result.stages,
        input_s,
        peak_rss_bytes: peak_rss_bytes(),
        keyframe_memory_bytes: result.memory_bytes,
        backend,
        adapter,
        points: result.points.points.len(),
        ate_rmse_m: accuracy.as_ref().map(|a| a.ate_rmse_m),
        accuracy,
        prior: result.prior.clone(),
        rolling_shutter_readout_s: result.rolling_shutter_readout_s,
        reused_output_fraction: result.target_reuse.fraction(),
        tracking_reused_output_fraction: result.track_reuse.fraction(),
    };
    write_outputs(&options.out, &summary, &result)?;
    Ok((summary, result))
}

/// Writes the four outputs atomically.
pub fn write_outputs(
    out: &Path,
    summary: &RunSummary,
    result: &SlamResult,
) -> Result<(), RunError> {
    std::fs::create_dir_all(out).map_err(|e| write_err(out, e))?;
    let p = out.join("trajectory.tum");
    result
        .trajectory
        .write_tum(&p)
        .map_err(|e| write_err(&p, e))?;
    let p = out.join("keyframes.tum");
    result
        .keyframes
        .write_tum(&p)
        .map_err(|e| write_err(&p, e))?;
    let p = out.join("points.ply");
    crate::io::ply::write_ply(&p, &result.points).map_err(|e| write_err(&p, e))?;
    let p = out.join("summary.json");
    crate::fsutil::write_atomic(&p, |w| {
        serde_json::to_writer_pretty(&mut *w, summary).map_err(std::io::Error::other)?;
        writeln!(w)
    })
    .map_err(|e| write_err(&p, e))?;
    Ok(())
}

impl RunSummary {
    /// A short table for the terminal.
    pub fn to_table(&self) -> String {
        let mut s = format!(
            "dataset {} | mode {} | frames {} (tracked {}, lost {}) | keyframes {} | {:.1} fps ({:.2} s)\n",
            self.dataset,
            self.mode.as_str(),
            self.frames,
            self.tracked_frames,
            self.lost_frames.len(),
            self.keyframes,
            self.fps,
            self.wall_s
        );
        s += &format!(
            "stages [s]: input {:.2}, features {:.2}, tracking {:.2}, frontend {:.2}, backend {:.2}, refill {:.2}\n",
            self.input_s,
            self.stages.features,
            self.stages.tracking,
            self.stages.frontend,
            self.stages.backend,
            self.stages.refill
        );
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
        if let Some(m) = self.peak_rss_bytes {
            s += &format!("peak RSS {:.1} MiB\n", m as f64 / (1024.0 * 1024.0));
        }
        if let Some(r) = &self.stop_reason {
            s += &format!("PARTIAL: {r}\n");
        }
        s
    }
}
