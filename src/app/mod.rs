//! The application layer: what the `densa` command runs on top of the engine. It depends on
//! the engine, never the reverse.
//!
//! A run ([`run::run_dataset`]) reads a dataset's frames, feeds them to a [`Pipeline`] (frames
//! in, with one frame of look-ahead; poses, keyframes, points and the pipeline's own statistics
//! out) and writes `trajectory.tum`, `keyframes.tum`, `points.ply` and `summary.json`
//! ([`summary::RunSummary`]). The dense system is the pipeline `densa run` uses
//! ([`dense::DensePipeline`], [`dense::run_dense`]). Benchmarks of the kernels and networks
//! are in [`bench`](mod@bench); suites of runs, each in its own process, with their reports in
//! [`batch`].

pub mod batch;
pub mod bench;
pub mod dense;
pub mod ekf;
pub mod pipeline;
pub mod run;
pub mod sparse;
pub mod summary;

pub use dense::{
    DensePipeline, DenseRunSummary, DenseStats, MIN_IMAGE_SIDE_PX, RunOptions, check_image_size,
    check_mode_inputs, run_dense,
};
pub use ekf::{EkfPipeline, EkfStats, run_ekf};
pub use pipeline::{Pipeline, PipelineOutput, PipelineStats};
pub use run::{
    RunError, RunResult, resolve_run_backend, run_dataset, signal_name, stop_on_signals,
    stop_signal, write_outputs,
};
pub use sparse::{SparsePipeline, SparseStats, run_sparse};
pub use summary::{AccuracySummary, RunSummary, Verdict, peak_rss_bytes};
