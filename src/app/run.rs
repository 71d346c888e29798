//! Running a whole dataset through a [`Pipeline`] and writing its outputs (`densa run`,
//! `densa demo`).
//!
//! `OUT/trajectory.tum` (every processed frame, `world_from_cam`), `OUT/keyframes.tum`,
//! `OUT/points.ply` and `OUT/summary.json`. When a frame fails midway, the pipeline gives up
//! ([`Pipeline::stopped`]) or the process is asked to stop ([`stop_on_signals`]: SIGINT,
//! SIGTERM), the pipeline still finishes on the frames so far, every output is written, and
//! the summary is marked `"partial": true` with the reason.
//!
//! The outputs are one set ([`crate::fsutil::StagedDir`]): the output folder and a staging
//! folder inside it are made before the pipeline is set up (so an unusable `OUT` fails at
//! once), the files are written there, and moved into place only when all are written, the
//! summary removed first and moved in last: a folder with a `summary.json` never mixes two
//! runs. A partial run never replaces a complete one (an `OUT/summary.json` with
//! `"partial": false`): it goes to `OUT/partial/` instead ([`RunSummary::out_dir`]).
//!
//! The frames are read and decoded ahead on a loader thread ([`crate::io::for_each_prefetched`]);
//! a frame is processed once the next one has arrived, which the pipeline sees with it, and
//! the last one with none.

use super::pipeline::{Pipeline, PipelineOutput, PipelineStats};
use super::summary::{AccuracySummary, RunSummary, Verdict, peak_rss_bytes};
use crate::config::SlamMode;
use crate::eval::{Alignment, EvalOptions, evaluate};
use crate::fsutil::StagedDir;
use crate::io::{Dataset, Frame};
use crate::slam::SlamError;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// Errors of a run: bad setup, a pipeline that could not finish, or an output that could not
/// be written.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The dense system could not start.
    #[error(transparent)]
    Slam(#[from] SlamError),
    /// The depth prior could not be set up.
    #[error(transparent)]
    Prior(#[from] crate::prior::PriorError),
    /// The pipeline failed to finish ([`Pipeline::finish`]).
    #[error(transparent)]
    Pipeline(Box<dyn std::error::Error + Send + Sync>),
    /// The dataset lacks what the mode reads (depth, a stereo pair, a depth model).
    #[error("{0}")]
    Input(String),
    /// The output folder cannot be used.
    #[error(transparent)]
    OutputDir(#[from] crate::fsutil::OutputDirError),
    /// An output could not be written.
    #[error("writing {path}: {message}")]
    Write {
        /// The file.
        path: std::path::PathBuf,
        /// What failed.
        message: String,
    },
}

/// What [`run_dataset`] returns: the summary and the pipeline's products.
pub type RunResult<S> = Result<(RunSummary<S>, PipelineOutput<S>), RunError>;

/// A [`RunError::Write`] for `path`; the message leaves out the path when `e` starts with it
/// (the trajectory and PLY writers' errors name their file), so that it is named once.
fn write_err(path: &Path, e: impl std::fmt::Display) -> RunError {
    let message = e.to_string();
    let prefix = format!("{}: ", path.display());
    let message = match message.strip_prefix(&prefix) {
        Some(rest) => rest.to_string(),
        None => message,
    };
    RunError::Write {
        path: path.to_path_buf(),
        message,
    }
}

/// The signal that asked the run to stop (0: none), shared with the handlers.
fn stop_flag() -> &'static Arc<AtomicUsize> {
    static FLAG: std::sync::OnceLock<Arc<AtomicUsize>> = std::sync::OnceLock::new();
    FLAG.get_or_init(|| Arc::new(AtomicUsize::new(0)))
}

/// Makes SIGINT and SIGTERM stop [`run_dataset`] at the next frame instead of ending the
/// process: the run finishes on the frames so far and writes them, marked partial with the
/// signal as the stop reason. A second signal while the flag is set ends the process at once
/// (exit status 1), for a finish that takes too long. Without this the signals keep their
/// default action.
pub fn stop_on_signals() -> std::io::Result<()> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    static INSTALLED: std::sync::Mutex<bool> = std::sync::Mutex::new(false);
    let mut installed = INSTALLED.lock().unwrap_or_else(|e| e.into_inner());
    if *installed {
        return Ok(());
    }
    let signalled = Arc::new(std::sync::atomic::AtomicBool::new(false));
    for signal in [SIGINT, SIGTERM] {
        // The actions run in this order: the shutdown sees the flag as the earlier signals
        // left it.
        signal_hook::flag::register_conditional_shutdown(signal, 1, Arc::clone(&signalled))?;
        signal_hook::flag::register(signal, Arc::clone(&signalled))?;
        signal_hook::flag::register_usize(signal, Arc::clone(stop_flag()), signal as usize)?;
    }
    *installed = true;
    Ok(())
}

/// The signal ([`stop_on_signals`]) that asked the run to stop, if any.
pub fn stop_signal() -> Option<i32> {
    match stop_flag().load(Ordering::SeqCst) {
        0 => None,
        s => i32::try_from(s).ok(),
    }
}

/// The usual name of a stop signal (`SIGINT`, `SIGTERM`), else `signal N`.
pub fn signal_name(signal: i32) -> String {
    match signal {
        signal_hook::consts::SIGINT => "SIGINT".into(),
        signal_hook::consts::SIGTERM => "SIGTERM".into(),
        s => format!("signal {s}"),
    }
}

/// The GPU context a run uses, from a `--backend` request (`auto`, `gpu` (alias `wgpu`) or
/// `cpu`, [`crate::gpu::BackendRequest`]) and an adapter name filter: `None` for the CPU
/// backend. `auto` declines software adapters ([`wgpu::DeviceType::Cpu`], e.g. lavapipe):
/// they run the same kernels several times slower than the CPU backend. The reason for a CPU
/// fallback is logged.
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

/// Runs the pipeline that `setup` builds over every frame of `dataset`, calling
/// `progress(i)` after each, and writes the outputs into `out` (made, with its staging
/// folder, before `setup`). The wall time counts from `setup` on. A frame that fails, a
/// pipeline that stops, or a stop signal ([`stop_on_signals`]) ends the run early with partial
/// outputs.
pub fn run_dataset<P: Pipeline>(
    dataset: &dyn Dataset,
    out: &Path,
    setup: impl FnOnce() -> Result<P, RunError>,
    mut progress: impl FnMut(usize) + Send,
) -> RunResult<P::Stats> {
    let staged = StagedDir::create(out)?;
    if let Some(why) = dataset.ground_truth_unusable() {
        tracing::warn!("ground truth not used, the run will not be scored: {why}");
    }
    let started = Instant::now();
    let mut pipeline = setup()?;
    let name = pipeline.name().to_string();
    let mode = pipeline.mode();
    let backend = pipeline.backend().to_string();
    let adapter = pipeline.adapter().map(str::to_string);
    let mut stop_reason = None;
    // The whole run on a rayon worker: the parallel loops it starts then go to the other
    // workers directly, instead of each waking the pool from outside and sleeping until it
    // is done (tens of thousands of such hand-offs per run).
    let (input_s, output) = rayon::scope(|_| {
        let mut step = |pipeline: &mut P,
                        (i, frame): (usize, Frame),
                        next: Option<&Frame>,
                        stop_reason: &mut Option<String>| {
            if let Some(signal) = stop_signal() {
                *stop_reason = Some(format!("interrupted by {}", signal_name(signal)));
                return false;
            }
            if let Err(e) = pipeline.process(&frame, next) {
                *stop_reason = Some(format!("frame {i}: {e}"));
                return false;
            }
            if let Some(reason) = pipeline.stopped() {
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
                    &mut pipeline,
                    prev,
                    held.as_ref().map(|(_, f)| f),
                    &mut stop_reason,
                ),
                None => true,
            },
            Err(e) => {
                // The frames before the failed one are still processed.
                if let Some(prev) = held.take() {
                    step(&mut pipeline, prev, None, &mut stop_reason);
                }
                stop_reason.get_or_insert_with(|| format!("frame {i}: {e}"));
                false
            }
        });
        if let Some(prev) = held.take().filter(|_| stop_reason.is_none()) {
            step(&mut pipeline, prev, None, &mut stop_reason);
        }
        (input_s, pipeline.finish())
    });
    let output = output.map_err(|e| RunError::Pipeline(Box::new(e)))?;
    let wall_s = started.elapsed().as_secs_f64();
    let (accuracy, scoring_skipped) = match evaluate_run(dataset, mode, &output) {
        Ok(a) => (Some(a), None),
        Err(reason) => (None, Some(reason)),
    };
    let tracked_frames = output.frames.saturating_sub(output.lost_frames.len());
    let verdict = Verdict::of(output.frames, tracked_frames, stop_reason.is_some());
    if verdict == Verdict::MostlyLost {
        tracing::warn!(
            "{} of {} frames lost: the trajectory is mostly guesses",
            output.lost_frames.len(),
            output.frames
        );
    }
    let mut summary = RunSummary {
        verdict,
        scoring_skipped,
        dataset: dataset.name().to_string(),
        pipeline: name,
        mode,
        frames: output.frames,
        keyframes: output.keyframes.len(),
        tracked_frames,
        lost_frames: output.lost_frames.clone(),
        partial: stop_reason.is_some(),
        stop_reason,
        wall_s,
        fps: output.frames as f64 / wall_s.max(1e-9),
        input_s,
        peak_rss_bytes: peak_rss_bytes(),
        backend,
        adapter,
        points: output.points.points.len(),
        ate_rmse_m: accuracy.as_ref().map(|a| a.ate_rmse_m),
        accuracy,
        stats: output.stats.clone(),
        out_dir: PathBuf::new(),
    };
    summary.out_dir = write_staged(staged, &summary, &output)?;
    Ok((summary, output))
}

/// The trajectory's accuracy against the dataset's ground truth, or why the run is not
/// scored: no ground truth, a ground-truth file that does not parse, or a trajectory that
/// cannot be compared with it (logged).
fn evaluate_run<S>(
    dataset: &dyn Dataset,
    mode: SlamMode,
    output: &PipelineOutput<S>,
) -> Result<AccuracySummary, String> {
    let alignment = if mode == SlamMode::Mono {
        Alignment::Sim3
    } else {
        Alignment::Se3
    };
    let gt = match (dataset.ground_truth(), dataset.ground_truth_unusable()) {
        (Some(gt), _) => gt,
        (None, Some(why)) => return Err(format!("ground truth unusable: {why}")),
        (None, None) => return Err(super::summary::NO_GROUND_TRUTH.into()),
    };
    let opts = EvalOptions {
        alignment,
        ..EvalOptions::default()
    };
    match evaluate(gt, &output.trajectory, &opts) {
        Ok(r) => {
            for w in &r.warnings {
                tracing::warn!("accuracy: {w}");
            }
            Ok(AccuracySummary {
                alignment,
                matched: r.matched_pairs,
                ate_rmse_m: r.ate.rmse,
                rotation_rmse_deg: r.rotation_rmse_deg,
                rotation_rmse_deg_orientation_aligned: r.rotation_rmse_deg_orientation_aligned,
                rpe_trans_rmse_m: r.rpe_trans.rmse,
                scale: r.ref_from_est[7],
                reference_spread_m: r.reference_spread_m,
                warnings: r.warnings,
            })
        }
        Err(e) => {
            tracing::warn!(error = %e, "could not evaluate against the ground truth");
            Err(format!("could not evaluate against the ground truth: {e}"))
        }
    }
}

/// The names of a run's outputs, the summary (the set's marker) last.
const OUTPUT_FILES: [&str; 3] = ["trajectory.tum", "keyframes.tum", "points.ply"];
/// The summary, moved into place last.
const SUMMARY_FILE: &str = "summary.json";

/// Writes the four outputs into `out` as one set (module docs), and returns the folder they
/// went to: `out`, or `out/partial` for a partial run beside a complete one.
pub fn write_outputs<S: PipelineStats>(
    out: &Path,
    summary: &RunSummary<S>,
    output: &PipelineOutput<S>,
) -> Result<PathBuf, RunError> {
    write_staged(StagedDir::create(out)?, summary, output)
}

/// Whether `dir/summary.json` is the summary of a complete run (`"partial": false`).
fn holds_complete_run(dir: &Path) -> bool {
    std::fs::read_to_string(dir.join(SUMMARY_FILE))
        .ok()
        .and_then(|text| serde_json::from_str::<serde_json::Value>(&text).ok())
        .is_some_and(|v| v["partial"] == serde_json::Value::Bool(false))
}

fn write_staged<S: PipelineStats>(
    staged: StagedDir,
    summary: &RunSummary<S>,
    output: &PipelineOutput<S>,
) -> Result<PathBuf, RunError> {
    let dir = staged.path();
    let p = dir.join(OUTPUT_FILES[0]);
    output
        .trajectory
        .write_tum(&p)
        .map_err(|e| write_err(&p, e))?;
    let p = dir.join(OUTPUT_FILES[1]);
    output
        .keyframes
        .write_tum(&p)
        .map_err(|e| write_err(&p, e))?;
    let p = dir.join(OUTPUT_FILES[2]);
    crate::io::ply::write_ply(&p, &output.points).map_err(|e| write_err(&p, e))?;
    let p = dir.join(SUMMARY_FILE);
    crate::fsutil::write_atomic(&p, |w| {
        serde_json::to_writer_pretty(&mut *w, summary).map_err(std::io::Error::other)?;
        writeln!(w)
    })
    .map_err(|e| write_err(&p, e))?;
    let out = staged.dir().to_path_buf();
    let dest = if summary.partial && holds_complete_run(&out) {
        out.join("partial")
    } else {
        out
    };
    staged
        .commit(&dest, &OUTPUT_FILES, SUMMARY_FILE)
        .map_err(|e| write_err(&dest, e))?;
    Ok(dest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_write_error_names_its_file_once() {
        let path = Path::new("/out/.staging/trajectory.tum");
        let inner = crate::trajectory::TrajectoryError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::from(std::io::ErrorKind::PermissionDenied),
        };
        let msg = write_err(path, inner).to_string();
        assert_eq!(msg.matches("trajectory.tum").count(), 1, "{msg}");
        assert!(
            msg.starts_with("writing /out/.staging/trajectory.tum: "),
            "{msg}"
        );
        let other = write_err(path, "disk full").to_string();
        assert_eq!(other, "writing /out/.staging/trajectory.tum: disk full");
    }
}
