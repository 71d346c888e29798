//! The `densa` command line: `demo | run | batch | eval | bench | info | config`.
//!
//! `anyhow` lives here only; the library returns typed errors.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use densa::Trajectory;
use densa::app::{RunOptions, run_dense};
use densa::eval::{Alignment, EvalOptions};
use densa::gpu::{BackendRequest, GpuOptions};
use densa::io::ply::{PointCloud, write_ply};
use densa::sim::{SimConfig, SimDataset, SimPath, SimScene};
use densa::slam::SlamMode;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;
use std::time::Instant;
use tracing_subscriber::EnvFilter;

/// mimalloc keeps freed pages for reuse: the per-frame image planes (a few hundred KiB each)
/// otherwise go back to the kernel and fault in again, zeroed, on the next frame.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser, Debug)]
#[command(
    name = "densa",
    version,
    about = "Dense, differentiable visual SLAM (DROID-SLAM style) on any GPU through wgpu, or on the CPU",
    long_about = "densa estimates a camera trajectory, dense depth and a point cloud from a \
                  monocular, stereo or RGB-D sequence.\n\n\
                  Start with `densa demo` (a built-in synthetic scene, no files needed), check your \
                  machine with `densa info`, and score a trajectory against ground truth with \
                  `densa eval GT EST`.\n\n\
                  Logging: -v / -vv, or RUST_LOG=densa=debug.\n\n\
                  Exit status: 0 done; 1 an error (a run that stopped early has written the \
                  frames so far, marked partial); 3 a run that lost most of its frames (its \
                  outputs are written, verdict mostly_lost); 130 / 143 a run stopped by SIGINT / \
                  SIGTERM (the frames so far are written)."
)]
struct Cli {
    /// Compute backend: `auto` uses a hardware GPU when one works and the CPU otherwise (a
    /// software adapter such as lavapipe is slower than the CPU backend); `gpu` uses any
    /// working adapter, software ones included; `cpu` the CPU backend.
    #[arg(long, global = true, default_value = "auto", value_parser = parse_backend)]
    backend: BackendRequest,
    /// Pick the GPU adapter whose name contains this text (also: env DENSA_ADAPTER).
    #[arg(long, global = true)]
    adapter: Option<String>,
    /// More log output (-v: info, -vv: debug, -vvv: trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Only errors; no progress bars.
    #[arg(short, long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

fn parse_backend(s: &str) -> std::result::Result<BackendRequest, String> {
    s.parse().map_err(|e| format!("{e}"))
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Render the built-in synthetic scene and write its outputs (no files needed).
    Demo(DemoArgs),
    /// Run SLAM on a dataset folder (TUM RGB-D, EuRoC, KITTI or an image folder).
    Run(RunArgs),
    /// Run a suite of sequences (a TOML list of `densa run` jobs), resumably, and report
    /// them (docs/batch.md).
    Batch(BatchArgs),
    /// Score an estimated trajectory against ground truth (ATE, rotation error, RPE), as evo does.
    Eval(EvalArgs),
    /// Benchmarks of the compute kernels (corr, ba, net, orb, place).
    Bench(BenchArgs),
    /// Show GPU adapters, their limits and features, and whether ONNX Runtime was found.
    Info(InfoArgs),
    /// Print the effective configuration as TOML, each setting with its documentation.
    Config(ConfigArgs),
    /// Place-recognition vocabularies: `densa vocab train IMAGES... --out vocab.bin`.
    Vocab(VocabArgs),
}

#[derive(Args, Debug)]
struct VocabArgs {
    #[command(subcommand)]
    command: VocabCommand,
}

#[derive(Subcommand, Debug)]
enum VocabCommand {
    /// Train a bag-of-words vocabulary on the ORB features of images (files, or folders searched
    /// for .png/.jpg).
    Train(VocabTrainArgs),
    /// Precision and recall of place recognition on a sequence with ground truth (a true loop:
    /// the two cameras within --max-distance-m and --max-angle-deg).
    Eval(VocabEvalArgs),
}

#[derive(Args, Debug)]
struct VocabEvalArgs {
    /// Dataset folder.
    dir: PathBuf,
    /// Dataset layout: tum, euroc, kitti or folder.
    #[arg(long, default_value = "tum")]
    format: String,
    /// Vocabulary file (.bin, or ORB-SLAM's ORBvoc.txt); default: the built-in one.
    #[arg(long)]
    vocab: Option<PathBuf>,
    /// Query every n-th frame.
    #[arg(long, default_value_t = 5)]
    every: usize,
    /// Frames of the last this many seconds before a query are not searched.
    #[arg(long, default_value_t = 3.0)]
    exclude_secs: f64,
    /// Largest distance of a true loop, metres.
    #[arg(long, default_value_t = 0.3)]
    max_distance_m: f64,
    /// Largest angle of a true loop, degrees.
    #[arg(long, default_value_t = 30.0)]
    max_angle_deg: f64,
    /// Print JSON (every query and the curve).
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct VocabTrainArgs {
    /// Images or folders of images.
    #[arg(required = true)]
    images: Vec<PathBuf>,
    /// Output vocabulary file.
    #[arg(long)]
    out: PathBuf,
    /// Branching factor.
    #[arg(long, default_value_t = 10)]
    k: usize,
    /// Levels below the root (at most k^levels words).
    #[arg(long, default_value_t = 5)]
    levels: usize,
    /// ORB features per image.
    #[arg(long, default_value_t = 1000)]
    features: usize,
    /// Seed of the clustering.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args, Debug)]
struct ConfigArgs {
    /// Starting configuration: droid, tum, euroc or kitti (default: from --format, else droid).
    #[arg(long)]
    preset: Option<String>,
    /// Dataset layout whose preset to start from: tum, euroc, kitti or folder.
    #[arg(long)]
    format: Option<String>,
    /// TOML file overlaid on the preset (only the keys it names change).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Sensor mode (mono, stereo, rgbd or prior): also print the settings whose default
    /// depends on the mode with that mode's values.
    #[arg(long)]
    mode: Option<String>,
}

#[derive(Args, Debug)]
struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "out/demo")]
    out: PathBuf,
    /// Number of frames (default 100; with --path vehicle one lap plus 1.5 s: 760 at 30 fps).
    #[arg(long)]
    frames: Option<usize>,
    /// Image width in pixels.
    #[arg(long, default_value_t = 320)]
    width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Texture seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera path.
    #[arg(long, value_enum, default_value_t = DemoPath::Handheld)]
    path: DemoPath,
    /// Keep every n-th pixel (in x and y) of every n-th frame in the point cloud.
    #[arg(long, default_value_t = 4)]
    ply_stride: usize,
    /// Also write each frame's RGB (and right image) as PNG under OUT/images.
    #[arg(long)]
    save_images: bool,
    /// Sensor mode the SLAM run uses: mono, stereo, rgbd or prior.
    #[arg(long, default_value = "rgbd")]
    mode: String,
    /// The pipeline: dense (DROID-SLAM-style, the default), sparse (ORB-SLAM2-style) or ekf
    /// (MonoDepth-vSLAM-style filter).
    #[arg(long, value_enum, default_value_t = PipelineArg::Dense)]
    pipeline: PipelineArg,
    /// TOML file overlaid on the default configuration (only the keys it names change; the
    /// input is never resized).
    #[arg(long)]
    config: Option<PathBuf>,
    #[command(flatten)]
    prior: PriorArgs,
    #[command(flatten)]
    update: UpdateArgs,
    #[command(flatten)]
    ekf: EkfArgs,
}

/// Update-operator options.
#[derive(Args, Debug)]
struct UpdateArgs {
    /// Update operator: classical (weight-free, default) or learned (DROID-SLAM's networks
    /// from ONNX; needs --weights).
    #[arg(long)]
    update: Option<String>,
    /// Weights folder of the learned operator: manifest.toml + droid_{fnet,cnet,update}.onnx
    /// (see models/README.md).
    #[arg(long)]
    weights: Option<PathBuf>,
    /// ONNX Runtime execution provider: cpu, cuda, tensorrt, coreml or directml.
    #[arg(long)]
    provider: Option<String>,
}

impl UpdateArgs {
    /// Overlays the options on `config.update`.
    fn apply(&self, config: &mut densa::config::SlamConfig) -> Result<()> {
        if let Some(u) = &self.update {
            config.update.operator = u.parse().with_context(|| format!("--update {u}"))?;
        }
        if let Some(w) = &self.weights {
            config.update.weights = Some(w.clone());
        }
        if let Some(p) = &self.provider {
            config.update.provider = p.parse().with_context(|| format!("--provider {p}"))?;
        }
        if config.update.operator == densa::update::OperatorKind::Learned
            && config.update.weights.is_none()
        {
            bail!("--update learned needs --weights DIR (a folder with manifest.toml)");
        }
        Ok(())
    }
}

/// Depth-prior options (`--mode prior`).
#[derive(Args, Debug)]
struct PriorArgs {
    /// Depth model for --mode prior: an ONNX file, or `simulated[:seed]` (the dataset's true
    /// depth degraded like a relative network; needs a dataset with depth). Default in prior
    /// mode: simulated.
    #[arg(long)]
    depth_model: Option<String>,
    /// Metric model for the periodic reference (ONNX file or `simulated[:seed]`).
    #[arg(long)]
    metric_model: Option<String>,
    /// Scale recovery: review (the review paper's eqs. 1-4) or robust (overrides prior.method).
    #[arg(long)]
    prior_method: Option<String>,
}

impl PriorArgs {
    /// The models for `mode`, and the method override applied to `config`.
    fn apply(
        &self,
        mode: SlamMode,
        config: &mut densa::config::SlamConfig,
    ) -> Result<Option<densa::prior::PriorSpec>> {
        if mode != SlamMode::Prior {
            if self.depth_model.is_some() || self.metric_model.is_some() {
                bail!("--depth-model and --metric-model need --mode prior");
            }
            return Ok(None);
        }
        if let Some(m) = &self.prior_method {
            config.prior.method = m.parse().with_context(|| format!("--prior-method {m}"))?;
        }
        let depth_model = self
            .depth_model
            .as_deref()
            .unwrap_or("simulated")
            .parse()
            .context("--depth-model")?;
        let metric_model = match &self.metric_model {
            Some(m) => Some(m.parse().context("--metric-model")?),
            None => None,
        };
        Ok(Some(densa::prior::PriorSpec {
            depth_model,
            metric_model,
        }))
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum DemoPath {
    /// Hand-held wander with smooth 6-DoF motion.
    Handheld,
    /// An arc around the centre object.
    Orbit,
    /// A camera that does not move.
    Static,
    /// A car-height camera driving a closed street loop (one lap is 23.8 s).
    Vehicle,
}

/// Which pipeline a run uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum PipelineArg {
    /// The dense system (correlation volumes and dense bundle adjustment).
    Dense,
    /// The sparse system (ORB features, tracking and local mapping).
    Sparse,
    /// The filter system (an EKF over the camera and inverse-depth landmarks).
    Ekf,
}

/// Filter-pipeline options (`--pipeline ekf`).
#[derive(Args, Debug)]
struct EkfArgs {
    /// Motion model of --pipeline ekf: cv6 (6-DoF constant velocity) or cvtr (a vehicle's
    /// constant velocity and turn rate; the camera's mounting is ekf.vehicle_from_cam).
    /// Overrides ekf.motion_model.
    #[arg(long)]
    motion_model: Option<String>,
}

impl EkfArgs {
    /// Overlays the options on `config.ekf`.
    fn apply(&self, config: &mut densa::config::SlamConfig) -> Result<()> {
        if let Some(m) = &self.motion_model {
            config.ekf.motion_model = m.parse().map_err(|e: String| anyhow::anyhow!(e))?;
        }
        Ok(())
    }
}

#[derive(Args, Debug)]
struct RunArgs {
    /// Dataset folder.
    dir: PathBuf,
    /// Dataset layout: tum, euroc, kitti or folder.
    #[arg(long, default_value = "tum")]
    format: String,
    /// Sensor mode: mono, stereo, rgbd or prior.
    #[arg(long, default_value = "rgbd")]
    mode: String,
    /// The pipeline: dense (DROID-SLAM-style, the default), sparse (ORB-SLAM2-style) or ekf
    /// (MonoDepth-vSLAM-style filter); sparse and ekf read the source resolution.
    #[arg(long, value_enum, default_value_t = PipelineArg::Dense)]
    pipeline: PipelineArg,
    /// Starting configuration: droid, tum, euroc or kitti (default: from --format).
    #[arg(long)]
    preset: Option<String>,
    /// TOML file overlaid on the preset (only the keys it names change).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Take every n-th input frame (overrides the preset's input.stride).
    #[arg(long)]
    stride: Option<usize>,
    /// At most this many frames (overrides input.max_frames).
    #[arg(long)]
    max_frames: Option<usize>,
    /// Output folder: trajectory.tum, keyframes.tum, points.ply, summary.json.
    #[arg(long, default_value = "out/run")]
    out: PathBuf,
    #[command(flatten)]
    prior: PriorArgs,
    #[command(flatten)]
    update: UpdateArgs,
    #[command(flatten)]
    ekf: EkfArgs,
}

#[derive(Args, Debug)]
struct BatchArgs {
    /// Suite file (TOML, `[[job]]` tables; see docs/batch.md).
    #[arg(required_unless_present = "collect")]
    suite: Option<PathBuf>,
    /// Batch folder: one folder per job, and results.csv, results.json, report.md.
    #[arg(long, required_unless_present = "collect")]
    out: Option<PathBuf>,
    /// Jobs run at a time.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    jobs: u64,
    /// An earlier batch folder: report per-job changes and mark jobs more than 10 % worse.
    #[arg(long)]
    baseline: Option<PathBuf>,
    /// Print one shell command per job (for GNU parallel, a Slurm array, ...) instead of
    /// running them.
    #[arg(long, conflicts_with_all = ["collect", "baseline"])]
    emit_jobs: bool,
    /// Build the reports of the batch folder DIR from its finished job folders; runs nothing.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["suite", "out"])]
    collect: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct EvalArgs {
    /// Ground-truth trajectory (TUM format: `t tx ty tz qx qy qz qw`, world_from_cam).
    gt: PathBuf,
    /// Estimated trajectory (TUM format).
    est: PathBuf,
    /// Alignment of the estimate to the ground truth before ATE: se3, sim3 (monocular) or none.
    #[arg(long, default_value = "se3")]
    align: String,
    /// Largest timestamp difference for a match, seconds (evo's default).
    #[arg(long, default_value_t = 0.01)]
    max_diff: f64,
    /// Frame delta of the RPE.
    #[arg(long, default_value_t = 1)]
    delta: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct BenchArgs {
    /// What to benchmark: corr, ba, net, orb or place.
    what: String,
    /// Timed runs per figure (default: the benchmark's own).
    #[arg(long)]
    repeats: Option<usize>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
    /// corr only: the shapes to time, `EDGESxHxW` comma-separated (default: 1, 8, 32 edges at
    /// 48x64 and 30x40).
    #[arg(long)]
    shapes: Option<String>,
    /// orb only: the frame to time (default: the first TUM fr1/xyz frame under DENSA_DATA).
    #[arg(long)]
    image: Option<PathBuf>,
    /// place only: database sizes, keyframes, comma-separated (default 1000,10000).
    #[arg(long, value_delimiter = ',')]
    sizes: Option<Vec<usize>>,
    /// place only: descriptors per synthetic keyframe (default 700).
    #[arg(long)]
    descriptors: Option<usize>,
    /// place only: random descriptors instead of perturbed ORB descriptors of TUM fr1/xyz
    /// frames (no data needed).
    #[arg(long)]
    random: bool,
}

#[derive(Args, Debug)]
struct InfoArgs {
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

fn init_logging(verbose: u8, quiet: bool) {
    let default = match (quiet, verbose) {
        (true, _) => "error",
        (false, 0) => "warn",
        (false, 1) => "densa=info,warn",
        (false, 2) => "densa=debug,info",
        _ => "trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}

fn progress(len: u64, quiet: bool, what: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    let style =
        ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} ({per_sec}, eta {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
    bar.set_style(style);
    bar.set_message(what.to_string());
    bar
}

/// Set once stdout is closed (`densa run … | head`): later output is dropped, the work goes on.
static STDOUT_CLOSED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
/// Set once a write to stdout failed otherwise (e.g. a full disk): reported at once, and the
/// process exits with status 1 when its work is done.
static STDOUT_FAILED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Writes `text` to stdout. A closed stdout (broken pipe) silences the rest of the output
/// quietly; any other write error is reported on stderr once and makes the exit status 1.
/// Neither stops the command, so its files are still written.
fn write_stdout(text: std::fmt::Arguments<'_>) {
    use std::io::Write as _;
    use std::sync::atomic::Ordering;
    if STDOUT_CLOSED.load(Ordering::Relaxed) || STDOUT_FAILED.load(Ordering::Relaxed) {
        return;
    }
    let mut stdout = std::io::stdout().lock();
    if let Err(e) = stdout.write_fmt(text).and_then(|()| stdout.flush()) {
        if e.kind() == std::io::ErrorKind::BrokenPipe {
            STDOUT_CLOSED.store(true, Ordering::Relaxed);
        } else {
            STDOUT_FAILED.store(true, Ordering::Relaxed);
            eprintln!("error: writing to stdout: {e}");
        }
    }
}

/// `println!` through [`write_stdout`]: never panics on a closed or failing stdout.
macro_rules! out {
    ($($arg:tt)*) => {
        write_stdout(format_args!("{}\n", format_args!($($arg)*)))
    };
}

/// `print!` through [`write_stdout`].
macro_rules! out_raw {
    ($($arg:tt)*) => {
        write_stdout(format_args!($($arg)*))
    };
}

/// A run stopped by a signal: the outputs are written; the process exits with `128 + signal`
/// (130 for SIGINT, 143 for SIGTERM), as a shell reports a command the signal ended.
#[derive(Debug)]
struct Interrupted {
    /// The signal.
    signal: i32,
    /// Where the outputs went.
    written: String,
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "interrupted by {}; the frames so far were written to {} and marked partial",
            densa::app::signal_name(self.signal),
            self.written
        )
    }
}

impl std::error::Error for Interrupted {}

/// A run that lost most of its frames: the outputs are written (verdict `mostly_lost`); the
/// process exits with [`EXIT_MOSTLY_LOST`].
#[derive(Debug)]
struct MostlyLost {
    /// Frames lost.
    lost: usize,
    /// Frames read.
    frames: usize,
    /// Where the outputs went.
    written: String,
}

/// Exit status of a run that lost most of its frames.
const EXIT_MOSTLY_LOST: i32 = 3;

impl std::fmt::Display for MostlyLost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "tracking lost {} of {} frames; the outputs were written to {} with the verdict \
             mostly_lost",
            self.lost, self.frames, self.written
        )
    }
}

impl std::error::Error for MostlyLost {}

/// Points `XDG_RUNTIME_DIR` at a private folder when it is unset or not a folder: the Vulkan
/// loader's window-system layers (libwayland) print `error: XDG_RUNTIME_DIR is invalid or not
/// set in the environment.` while densa only lists adapters, which reads like a failure of a
/// run that succeeds. The folder (`$TMPDIR/densa-runtime-UID`, mode 0700) is only ever empty.
/// Called first in `main`, before any thread exists (`set_var` is unsound beside other threads
/// reading the environment).
fn ensure_runtime_dir() {
    let valid = std::env::var_os("XDG_RUNTIME_DIR")
        .map(PathBuf::from)
        .is_some_and(|d| d.is_absolute() && d.is_dir());
    if valid {
        return;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::{DirBuilderExt, MetadataExt};
        let uid = std::fs::metadata("/proc/self").map(|m| m.uid()).ok();
        let Some(uid) = uid else { return };
        let dir = std::env::temp_dir().join(format!("densa-runtime-{uid}"));
        let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
        let ours = std::fs::symlink_metadata(&dir)
            .is_ok_and(|m| m.is_dir() && m.uid() == uid && m.mode() & 0o077 == 0);
        if ours {
            // SAFETY: no other thread exists yet (see above).
            unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
        }
    }
}

/// `e` and its causes joined by `: `, as anyhow's `{:#}`, but without a cause whose text the
/// message already holds: errors that print their source (`{path}: {source}`) and also return
/// it from `source()` would otherwise show it twice.
fn error_chain(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let part = cause.to_string();
        if text.contains(&part) {
            continue;
        }
        if !text.is_empty() {
            text.push_str(": ");
        }
        text.push_str(&part);
    }
    text
}

fn main() {
    ensure_runtime_dir();
    let cli = Cli::parse();
    init_logging(cli.verbose, cli.quiet);
    if let Err(e) = dispatch(&cli) {
        if let Some(Interrupted { signal, .. }) = e.downcast_ref::<Interrupted>() {
            eprintln!("{e}");
            std::process::exit(128 + signal);
        }
        if e.downcast_ref::<MostlyLost>().is_some() {
            eprintln!("error: {e}");
            std::process::exit(EXIT_MOSTLY_LOST);
        }
        eprintln!("error: {}", error_chain(&e));
        std::process::exit(1);
    }
    if STDOUT_FAILED.load(std::sync::atomic::Ordering::Relaxed) {
        std::process::exit(1);
    }
}

fn dispatch(cli: &Cli) -> Result<()> {
    let gpu_options = GpuOptions {
        adapter: cli.adapter.clone(),
        ..GpuOptions::default()
    };
    match &cli.command {
        Command::Demo(a) => demo(a, &backend_choice(cli), cli.quiet),
        Command::Run(a) => run(a, &backend_choice(cli), cli.quiet),
        Command::Batch(a) => batch(a, &backend_choice(cli), cli.quiet),
        Command::Eval(a) => eval(a),
        Command::Bench(a) => bench(a, cli.backend),
        Command::Info(a) => info(a, &gpu_options, cli.backend),
        Command::Config(a) => print_config(a),
        Command::Vocab(a) => match &a.command {
            VocabCommand::Train(t) => vocab_train(t, cli.quiet),
            VocabCommand::Eval(e) => vocab_eval(e, cli.quiet),
        },
    }
}

/// `--backend` and `--adapter` for the SLAM system (resolved in
/// `densa::app::resolve_run_backend`).
struct BackendChoice {
    request: BackendRequest,
    adapter: Option<String>,
}

fn backend_choice(cli: &Cli) -> BackendChoice {
    BackendChoice {
        request: cli.backend,
        adapter: cli.adapter.clone(),
    }
}

fn demo(a: &DemoArgs, backend: &BackendChoice, quiet: bool) -> Result<()> {
    let path = match a.path {
        DemoPath::Handheld => SimPath::Handheld,
        DemoPath::Orbit => SimPath::Orbit,
        DemoPath::Static => SimPath::Static,
        DemoPath::Vehicle => SimPath::Vehicle,
    };
    let config = SimConfig {
        width: a.width,
        height: a.height,
        frames: a
            .frames
            .unwrap_or_else(|| path.default_frames(densa::sim::DEFAULT_FPS)),
        path,
        seed: a.seed,
        ..SimConfig::default()
    };
    if a.ply_stride == 0 {
        bail!("--ply-stride must be at least 1");
    }
    let scene = SimScene::new(&config).context("invalid demo scene")?;
    densa::fsutil::create_output_dir(&a.out)?;
    if a.save_images {
        std::fs::create_dir_all(a.out.join("images"))?;
    }
    let mode: SlamMode = a.mode.parse()?;
    let started = Instant::now();
    let mut cloud = PointCloud::default();
    for i in (0..scene.len()).step_by(a.ply_stride) {
        let frame = scene
            .render_with(
                i,
                densa::sim::RenderOptions {
                    right: a.save_images,
                },
            )
            .with_context(|| format!("rendering frame {i}"))?;
        let (points, colors) = scene.points_from_depth(&frame, a.ply_stride)?;
        cloud
            .points
            .extend(points.iter().map(|p| p.as_vec3().to_array()));
        cloud.colors.extend(colors);
        if a.save_images {
            let dir = a.out.join("images");
            densa::io::image_io::save_rgb(&dir.join(format!("{i:06}_left.png")), &frame.rgb)?;
            if let Some(right) = &frame.right_rgb {
                densa::io::image_io::save_rgb(&dir.join(format!("{i:06}_right.png")), right)?;
            }
        }
    }
    let gt = scene.ground_truth();
    gt.write_tum(&a.out.join("groundtruth.tum"))?;
    write_ply(&a.out.join("points_gt.ply"), &cloud)?;
    out!(
        "densa demo: synthetic {}, {} frames of {}x{} ({:.2} s for the ground-truth cloud)",
        if path == SimPath::Vehicle {
            "street"
        } else {
            "room"
        },
        scene.len(),
        a.width,
        a.height,
        started.elapsed().as_secs_f64()
    );
    out!(
        "  {}  ground-truth trajectory (TUM)",
        a.out.join("groundtruth.tum").display()
    );
    out!(
        "  {}  {} points from the true depth",
        a.out.join("points_gt.ply").display(),
        cloud.points.len()
    );
    let mut slam_config = match &a.config {
        Some(path) => {
            densa::config::SlamConfig::from_toml_file(path, densa::config::Preset::Droid)?
        }
        None => densa::config::SlamConfig::default(),
    };
    slam_config.input.resize = densa::config::InputResize::None;
    if path == SimPath::Vehicle {
        // The filter's vehicle model sees the street camera as it is mounted.
        slam_config.ekf.vehicle_from_cam = densa::sim::vehicle::VEHICLE_FROM_CAM.to_storage();
    }
    let prior = a.prior.apply(mode, &mut slam_config)?;
    a.update.apply(&mut slam_config)?;
    a.ekf.apply(&mut slam_config)?;
    let dataset = SimDataset::new(scene, mode == SlamMode::Stereo);
    run_and_report(
        &dataset,
        a.pipeline,
        mode,
        slam_config,
        prior,
        &a.out,
        backend,
        quiet,
        None,
    )
}

fn run(a: &RunArgs, backend: &BackendChoice, quiet: bool) -> Result<()> {
    use densa::config::{Preset, SlamConfig};
    let format: densa::io::DatasetFormat = a
        .format
        .parse()
        .with_context(|| format!("--format {}", a.format))?;
    let mode: SlamMode = a.mode.parse()?;
    let preset = match &a.preset {
        Some(p) => Preset::from_name(p)?,
        None => Preset::for_format(format),
    };
    let base = match a.pipeline {
        PipelineArg::Dense => preset.config(),
        PipelineArg::Sparse | PipelineArg::Ekf => preset.config().for_sparse_pipeline(),
    };
    let mut config = match &a.config {
        Some(path) => SlamConfig::overlay_toml_file(base, path)?,
        None => base,
    };
    if let Some(s) = a.stride {
        config.input.stride = s;
    }
    if a.max_frames.is_some() {
        config.input.max_frames = a.max_frames;
    }
    let prior = a.prior.apply(mode, &mut config)?;
    a.update.apply(&mut config)?;
    a.ekf.apply(&mut config)?;
    config.validate()?;
    // The resize rule needs the source size: open once as is (without the right images and
    // depth maps, which it does not read), then with the load options.
    let probe_options = densa::io::LoadOptions {
        load_right: false,
        load_depth: false,
        ..densa::io::LoadOptions::default()
    };
    let probe = densa::io::open_dataset(&a.dir, format, &probe_options)
        .with_context(|| format!("opening {}", a.dir.display()))?;
    // Before the resize, which would report a tiny image by its resized size.
    densa::app::check_image_size(probe.as_ref())?;
    let (w, h) = probe.image_size();
    drop(probe);
    let mut load = config.input.load_options(w, h);
    // Only what the mode reads: depth for rgbd and for prior mode's simulated models (which
    // degrade the true depth), the right image for stereo.
    load.load_depth = matches!(mode, SlamMode::Rgbd | SlamMode::Prior);
    load.load_right = mode == SlamMode::Stereo;
    let dataset = densa::io::open_dataset(&a.dir, format, &load)
        .with_context(|| format!("opening {}", a.dir.display()))?;
    run_and_report(
        dataset.as_ref(),
        a.pipeline,
        mode,
        config,
        prior,
        &a.out,
        backend,
        quiet,
        Some((&a.dir, format)),
    )
}

/// `densa config`: the preset (from `--preset`, else `--format`), overlaid with `--config`,
/// resolved for `--mode`, as commented TOML.
fn print_config(a: &ConfigArgs) -> Result<()> {
    use densa::config::{Preset, SlamConfig};
    let preset = match (&a.preset, &a.format) {
        (Some(p), _) => Preset::from_name(p)?,
        (None, Some(f)) => Preset::for_format(f.parse().with_context(|| format!("--format {f}"))?),
        (None, None) => Preset::Droid,
    };
    let mut config = match &a.config {
        Some(path) => SlamConfig::from_toml_file(path, preset)?,
        None => preset.config(),
    };
    let mut origin = format!("--preset {}", preset.as_str());
    if let Some(path) = &a.config {
        origin.push_str(&format!(" --config {}", path.display()));
    }
    if let Some(m) = &a.mode {
        let mode: SlamMode = m.parse()?;
        config = config.resolved_for(mode);
        origin.push_str(&format!(" --mode {}", mode.as_str()));
    }
    out_raw!("# densa config {origin}\n{}", config.to_commented_toml()?);
    Ok(())
}

/// Runs the dense system on `dataset` into `out` and prints its summary. `source` (the
/// dataset's folder and layout) names the missing file when the mode does not fit the data.
/// SIGINT and SIGTERM stop the run at the next frame; the frames so far are written, and the
/// error is [`Interrupted`].
#[allow(clippy::too_many_arguments)]
fn run_and_report(
    dataset: &dyn densa::io::Dataset,
    pipeline: PipelineArg,
    mode: SlamMode,
    config: densa::config::SlamConfig,
    prior: Option<densa::prior::PriorSpec>,
    out: &std::path::Path,
    backend: &BackendChoice,
    quiet: bool,
    source: Option<(&std::path::Path, densa::io::DatasetFormat)>,
) -> Result<()> {
    let (w, h) = dataset.image_size();
    tracing::info!(
        frames = dataset.len(),
        width = w,
        height = h,
        mode = mode.as_str(),
        "running"
    );
    let bar = progress(dataset.len() as u64, quiet, "slam");
    let options = RunOptions {
        mode,
        config,
        out: out.to_path_buf(),
        backend: backend.request.as_str().to_string(),
        adapter: backend.adapter.clone(),
        prior,
    };
    densa::app::check_mode_inputs(dataset, &options, source)?;
    densa::app::stop_on_signals().context("installing the SIGINT/SIGTERM handlers")?;
    match pipeline {
        PipelineArg::Dense => {
            let (summary, _) = run_dense(dataset, &options, |_| bar.inc(1))?;
            bar.finish_and_clear();
            report_run(summary, out)
        }
        PipelineArg::Sparse => {
            let (summary, _) = densa::app::run_sparse(dataset, &options, |_| bar.inc(1))?;
            bar.finish_and_clear();
            report_run(summary, out)
        }
        PipelineArg::Ekf => {
            let (summary, _) = densa::app::run_ekf(dataset, &options, |_| bar.inc(1))?;
            bar.finish_and_clear();
            report_run(summary, out)
        }
    }
}

/// Prints a finished run's table and turns an interrupted, mostly lost or partial run into
/// its error.
fn report_run<S: densa::app::PipelineStats>(
    summary: densa::app::RunSummary<S>,
    out: &std::path::Path,
) -> Result<()> {
    out_raw!("{}", summary.to_table());
    out!("outputs in {}", summary.out_dir.display());
    // Where the partial outputs went, and the complete run they did not replace.
    let written = if summary.out_dir == out {
        summary.out_dir.display().to_string()
    } else {
        format!(
            "{} (the complete earlier run in {} is kept)",
            summary.out_dir.display(),
            out.display()
        )
    };
    if let Some(signal) = densa::app::stop_signal().filter(|_| summary.partial) {
        return Err(Interrupted { signal, written }.into());
    }
    if summary.verdict == densa::app::summary::Verdict::MostlyLost {
        return Err(MostlyLost {
            lost: summary.lost_frames.len(),
            frames: summary.frames,
            written,
        }
        .into());
    }
    if summary.partial {
        bail!(
            "the run stopped early ({}); the trajectory so far was written to {written} and marked partial",
            summary.stop_reason.as_deref().unwrap_or("unknown reason")
        );
    }
    Ok(())
}

/// `densa batch`: runs (or emits, or collects) a suite; fails when a job is not ok.
fn batch(a: &BatchArgs, backend: &BackendChoice, quiet: bool) -> Result<()> {
    use densa::app::batch::{self, BackendSpec, BuildId, JobEvent, Suite};
    let report = if let Some(dir) = &a.collect {
        let report = batch::collect(dir, None, a.baseline.as_deref())?;
        batch::write_reports(&report)?;
        report
    } else {
        let (Some(file), Some(out)) = (&a.suite, &a.out) else {
            bail!("densa batch needs SUITE and --out (or --collect DIR)");
        };
        let exe = std::env::current_exe().context("locating the densa executable")?;
        let spec = BackendSpec {
            backend: backend.request.as_str().to_string(),
            adapter: backend.adapter.clone(),
        };
        let suite = Suite::from_file(file, &spec, &BuildId::of_executable(&exe))?;
        if a.emit_jobs {
            for (i, job) in suite.jobs.iter().enumerate() {
                out!("{}", batch::shell_command(&exe, out, job, i));
            }
            return Ok(());
        }
        let bar = progress(suite.jobs.len() as u64, quiet, "jobs");
        let options = batch::BatchOptions {
            exe,
            out: out.clone(),
            jobs: usize::try_from(a.jobs).unwrap_or(usize::MAX),
        };
        let outcome = batch::run_batch(
            &suite,
            &options,
            a.baseline.as_deref(),
            |event| match event {
                JobEvent::Skipped(name) => {
                    if !quiet {
                        bar.suspend(|| eprintln!("{name}: complete in {}, skipped", out.display()));
                    }
                    bar.inc(1);
                }
                JobEvent::Started(name) => bar.set_message(name.clone()),
                JobEvent::Finished(name, ok) => {
                    if !ok {
                        let log = out.join(name).join("log.txt");
                        bar.suspend(|| eprintln!("{name}: failed (log: {})", log.display()));
                    }
                    bar.inc(1);
                }
            },
        )?;
        bar.finish_and_clear();
        out!(
            "densa batch: {} jobs, {} run, {} skipped (complete)",
            suite.jobs.len(),
            outcome.ran,
            outcome.skipped
        );
        outcome.report
    };
    out!("reports in {}", report.dir.join("report.md").display());
    let worse = report.worse();
    if worse > 0 {
        out!("{worse} jobs worse than the baseline (marked in report.md)");
    }
    let broken = report.out_of_bounds();
    if broken > 0 {
        bail!(
            "{broken} of {} jobs out of their bounds (see {})",
            report.jobs.len(),
            report.dir.join("report.md").display()
        );
    }
    let failed = report.failures();
    if failed > 0 {
        bail!(
            "{failed} of {} jobs not ok (see {})",
            report.jobs.len(),
            report.dir.join("report.md").display()
        );
    }
    Ok(())
}

fn eval(a: &EvalArgs) -> Result<()> {
    let alignment: Alignment = a
        .align
        .parse()
        .with_context(|| format!("--align {}", a.align))?;
    let gt = Trajectory::read_tum(&a.gt)?;
    let est = Trajectory::read_tum(&a.est)?;
    // Each file's own shortfall, named; what only the pair shows names both.
    let needed = if alignment == Alignment::None {
        1
    } else {
        densa::eval::align::MIN_ALIGNMENT_POSES
    };
    for (path, t) in [(&a.gt, &gt), (&a.est, &est)] {
        if t.is_empty() {
            bail!(
                "{}: no poses (expected lines `timestamp tx ty tz qx qy qz qw`)",
                path.display()
            );
        }
        if t.len() < needed {
            bail!(
                "{}: {} poses; the {alignment} alignment needs at least {needed}",
                path.display(),
                t.len()
            );
        }
    }
    let options = EvalOptions {
        alignment,
        max_diff_secs: a.max_diff,
        rpe_delta_frames: a.delta,
        ..EvalOptions::default()
    };
    let report = densa::eval::evaluate(&gt, &est, &options)
        .with_context(|| format!("scoring {} against {}", a.est.display(), a.gt.display()))?;
    if a.json {
        out!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        out!("{}", report.to_table());
    }
    Ok(())
}

fn vocab_eval(a: &VocabEvalArgs, quiet: bool) -> Result<()> {
    let format: densa::io::DatasetFormat = a.format.parse()?;
    let options = densa::io::LoadOptions {
        load_right: false,
        load_depth: false,
        ..densa::io::LoadOptions::default()
    };
    let dataset = densa::io::open_dataset(&a.dir, format, &options)
        .with_context(|| format!("opening {}", a.dir.display()))?;
    let vocab = match &a.vocab {
        Some(p) => std::sync::Arc::new(densa::place::Vocabulary::load_any(p)?),
        None => densa::place::Vocabulary::builtin(),
    };
    let params = densa::place::eval::PlaceEvalParams {
        every: a.every,
        exclude_secs: a.exclude_secs,
        max_distance_m: a.max_distance_m,
        max_angle_deg: a.max_angle_deg,
        ..Default::default()
    };
    let n = dataset.len().div_ceil(a.every.max(1));
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(n as u64)
    };
    let thresholds: Vec<f64> = (0..=12).map(|k| 0.3 + 0.1 * k as f64).collect();
    let report =
        densa::place::eval::evaluate(dataset.as_ref(), &vocab, &params, &thresholds, &|q| {
            bar.set_position(q as u64 + 1)
        })
        .map_err(|e| anyhow::anyhow!(e))?;
    bar.finish_and_clear();
    if a.json {
        out!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    out!(
        "{} queries, {} with a true loop in the database (within {} m and {}°)",
        report.queries,
        report.queries_with_loop,
        a.max_distance_m,
        a.max_angle_deg
    );
    out!("| η threshold | detections | precision | recall |");
    out!("|---|---|---|---|");
    for p in &report.curve {
        out!(
            "| {:.1} | {} | {:.3} | {:.3} |",
            p.threshold,
            p.detections,
            p.precision,
            p.recall
        );
    }
    Ok(())
}

fn vocab_train(a: &VocabTrainArgs, quiet: bool) -> Result<()> {
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(1000)
    };
    bar.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:40}] {percent:>3}% {elapsed}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let params = densa::place::VocabParams {
        k: a.k,
        levels: a.levels,
        seed: a.seed,
    };
    let started = Instant::now();
    let (vocab, stats) =
        densa::place::train::train_from_images(&a.images, params, a.features, &|stage, f| {
            bar.set_message(stage.to_string());
            bar.set_position((f * 1000.0) as u64);
        })?;
    bar.finish_and_clear();
    vocab
        .save(&a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    out!(
        "{}: {} words ({} nodes, k {}, {} levels) from {} descriptors of {} images in {:.1} s",
        a.out.display(),
        vocab.n_words(),
        vocab.n_nodes(),
        vocab.k(),
        vocab.levels(),
        stats.descriptors,
        stats.images,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

fn bench(a: &BenchArgs, backend: BackendRequest) -> Result<()> {
    let gpu = backend != BackendRequest::Cpu;
    match a.what.as_str() {
        "corr" => {
            let defaults = densa::app::bench::corr::BenchOptions::default();
            let options = densa::app::bench::corr::BenchOptions {
                gpu,
                repeats: a.repeats.unwrap_or(defaults.repeats),
                shapes: match &a.shapes {
                    Some(s) => densa::app::bench::corr::parse_shapes(s)?,
                    None => defaults.shapes.clone(),
                },
                ..defaults
            };
            let report = densa::app::bench::corr::run(&options)?;
            if a.json {
                out!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                out!("{}", report.table());
            }
            Ok(())
        }
        "ba" => {
            let options = densa::app::bench::ba::BaBenchOptions {
                gpu,
                repeats: a
                    .repeats
                    .unwrap_or(densa::app::bench::ba::BaBenchOptions::default().repeats),
                ..densa::app::bench::ba::BaBenchOptions::default()
            };
            let report = densa::app::bench::ba::run(&options)?;
            if a.json {
                out!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                out!("{}", report.table());
            }
            Ok(())
        }
        "net" => {
            let defaults = densa::app::bench::net::NetBenchOptions::default();
            let options = densa::app::bench::net::NetBenchOptions {
                repeats: a.repeats.unwrap_or(defaults.repeats),
                ..defaults
            };
            let report = densa::app::bench::net::run(&options)?;
            if a.json {
                out!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                out_raw!("{}", report.table());
            }
            Ok(())
        }
        "orb" => {
            let defaults = densa::app::bench::orb::OrbBenchOptions::default();
            let options = densa::app::bench::orb::OrbBenchOptions {
                image: a.image.clone(),
                repeats: a.repeats.unwrap_or(defaults.repeats),
                ..defaults
            };
            let report = densa::app::bench::orb::run(&options)?;
            if a.json {
                out!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                out_raw!("{}", report.table());
            }
            Ok(())
        }
        "place" => {
            use densa::app::bench::place::{DescriptorSource, PlaceBenchOptions, run};
            let defaults = PlaceBenchOptions::default();
            let options = PlaceBenchOptions {
                sizes: a.sizes.clone().unwrap_or(defaults.sizes.clone()),
                descriptors: a.descriptors.unwrap_or(defaults.descriptors),
                source: if a.random {
                    DescriptorSource::Random
                } else {
                    DescriptorSource::Tum
                },
                repeats: a.repeats.unwrap_or(defaults.repeats),
                ..defaults
            };
            let report = run(&options)?;
            if a.json {
                out!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                out_raw!("{}", report.table());
            }
            Ok(())
        }
        other => bail!("unknown benchmark `{other}`: expected corr, ba, net, orb or place"),
    }
}

fn info(a: &InfoArgs, gpu_options: &GpuOptions, backend: BackendRequest) -> Result<()> {
    let adapters = densa::gpu::list_adapters();
    let ort = densa::net::runtime::status();
    let resolved = match densa::gpu::resolve_backend(backend, gpu_options) {
        Ok(r) => match r.gpu() {
            Some(ctx) => format!("gpu: {}", ctx.report().short()),
            None => "cpu".to_string(),
        },
        Err(e) => format!("unavailable: {e}"),
    };
    if a.json {
        let v = serde_json::json!({
            "densa_version": env!("CARGO_PKG_VERSION"),
            "backend_request": backend.as_str(),
            "backend": resolved,
            "adapters": adapters,
            "onnxruntime": ort,
            "cpu_threads": rayon::current_num_threads(),
        });
        out!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    out!("densa {}", env!("CARGO_PKG_VERSION"));
    out!("backend (--backend {}): {resolved}", backend.as_str());
    out!("CPU threads: {}", rayon::current_num_threads());
    if adapters.is_empty() {
        out!(
            "GPU adapters: none found (install a Vulkan driver, e.g. mesa-vulkan-drivers for lavapipe)"
        );
    }
    for (i, ad) in adapters.iter().enumerate() {
        out!("GPU adapter {i}: {}", ad.short());
        out!("  driver: {} {}", ad.driver, ad.driver_info);
        out!(
            "  limits: storage binding {} MiB, buffer {} MiB, workgroup storage {} KiB, invocations/workgroup {}, workgroup size {}x{}x{}, workgroups/dim {}, storage buffers/stage {}",
            ad.max_storage_buffer_binding_size >> 20,
            ad.max_buffer_size >> 20,
            ad.max_compute_workgroup_storage_size >> 10,
            ad.max_compute_invocations_per_workgroup,
            ad.max_compute_workgroup_size_x,
            ad.max_compute_workgroup_size_y,
            ad.max_compute_workgroup_size_z,
            ad.max_compute_workgroups_per_dimension,
            ad.max_storage_buffers_per_shader_stage,
        );
        if let (Some(lo), Some(hi)) = (ad.subgroup_min_size, ad.subgroup_max_size) {
            out!("  subgroups: {lo}..{hi}");
        }
        out!("  features: {}", ad.features.join(", "));
    }
    match (&ort.version, &ort.path) {
        (Some(v), Some(p)) => out!(
            "ONNX Runtime: {v} at {} (ort needs API >= 1.{})",
            p.display(),
            ort.required_api_minor
        ),
        _ => out!(
            "ONNX Runtime: not available ({})",
            ort.error.as_deref().unwrap_or("unknown reason")
        ),
    }
    Ok(())
}
