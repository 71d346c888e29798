//! `densa bench net`: per-frame ONNX Runtime time of DROID-SLAM's networks: fnet and cnet on
//! one image plus one update iteration over [`NetBenchOptions::edges`] edges.
//!
//! Two model sets: the committed tiny test models (`tests/fixtures/net`, at their own small
//! size and at 384x512) and, when available, the real architecture from the folder in
//! [`REAL_WEIGHTS_ENV`] (export it with `tools/droid_export/droid_export.py --widths droid`;
//! it is ~16 MB and not committed), reported as "not available" otherwise. Times are the
//! median of [`NetBenchOptions::repeats`] runs after one warm-up run; inputs are
//! deterministic synthetic data (the networks' cost does not depend on the values).

use crate::net::NetError;
use crate::net::droid::DroidNetworks;
use crate::net::session::SessionOptions;
use crate::net::tensor::NET_STRIDE;
use crate::net::update::{FLOW_CHANNELS, UpdateNetInput};
use std::path::PathBuf;
use std::time::Instant;

/// Environment variable naming the real-size weights folder.
pub const REAL_WEIGHTS_ENV: &str = "DENSA_DROID_WEIGHTS";
/// The image size of the real-architecture figure, DROID-SLAM's `demo.py` input (height, width).
pub const REAL_SIZE_PX: (usize, usize) = (384, 512);
/// Default timed runs per figure.
pub const DEFAULT_REPEATS: usize = 5;

/// What to measure.
#[derive(Clone, Debug)]
pub struct NetBenchOptions {
    /// Timed runs per figure (median reported).
    pub repeats: usize,
    /// Edges in the update iteration (DROID's frontend has ~2 per new frame and ~20-60 per
    /// window iteration; 1 is the tracking edge).
    pub edges: usize,
    /// The committed tiny models.
    pub tiny_dir: PathBuf,
    /// The real-size models, when available.
    pub real_dir: Option<PathBuf>,
    /// ONNX Runtime threads (None: its default).
    pub threads: Option<usize>,
}

impl Default for NetBenchOptions {
    fn default() -> Self {
        Self {
            repeats: DEFAULT_REPEATS,
            edges: 1,
            tiny_dir: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net"),
            real_dir: std::env::var_os(REAL_WEIGHTS_ENV).map(PathBuf::from),
            threads: None,
        }
    }
}

/// One measured configuration.
#[derive(Clone, Debug, serde::Serialize)]
pub struct NetBenchRow {
    /// `tiny` or `droid`.
    pub models: String,
    /// Image height, pixels.
    pub height_px: usize,
    /// Image width, pixels.
    pub width_px: usize,
    /// Edges of the update.
    pub edges: usize,
    /// Median fnet time, ms (None: not available).
    pub fnet_ms: Option<f64>,
    /// Median cnet time, ms.
    pub cnet_ms: Option<f64>,
    /// Median update time, ms.
    pub update_ms: Option<f64>,
    /// Sum of the three, ms per frame.
    pub frame_ms: Option<f64>,
    /// Why not measured.
    pub note: Option<String>,
}

/// The report.
#[derive(Clone, Debug, serde::Serialize)]
pub struct NetBenchReport {
    /// ONNX Runtime library and version.
    pub runtime: String,
    /// CPU threads of this machine.
    pub cpu_threads: usize,
    /// Timed runs per figure.
    pub repeats: usize,
    /// The figures.
    pub rows: Vec<NetBenchRow>,
}

impl NetBenchReport {
    /// A text table.
    pub fn table(&self) -> String {
        let mut s = format!(
            "ONNX Runtime {} (CPU provider), {} CPU threads, median of {} runs\n",
            self.runtime, self.cpu_threads, self.repeats
        );
        s += "models   size      edges  fnet ms  cnet ms  update ms  per frame ms\n";
        let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
        for r in &self.rows {
            s += &format!(
                "{:<8} {:>4}x{:<4} {:>5}  {:>7}  {:>7}  {:>9}  {:>12}{}\n",
                r.models,
                r.width_px,
                r.height_px,
                r.edges,
                f(r.fnet_ms),
                f(r.cnet_ms),
                f(r.update_ms),
                f(r.frame_ms),
                r.note
                    .as_deref()
                    .map(|n| format!("  ({n})"))
                    .unwrap_or_default()
            );
        }
        s
    }
}

fn median_ms(mut f: impl FnMut() -> Result<(), NetError>, repeats: usize) -> Result<f64, NetError> {
    f()?;
    let mut t = Vec::with_capacity(repeats);
    for _ in 0..repeats.max(1) {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

fn measure(
    nets: &mut DroidNetworks,
    models: &str,
    (h, w): (usize, usize),
    o: &NetBenchOptions,
) -> Result<NetBenchRow, NetError> {
    let image = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let v = (x * 7 + y * 13) ^ (x * y);
        image::Rgb([(v % 251) as u8, (v % 241) as u8, (v % 239) as u8])
    });
    let fnet_ms = median_ms(|| nets.fnet.run(&[&image]).map(drop), o.repeats)?;
    let cnet_ms = median_ms(|| nets.cnet.run(&[&image]).map(drop), o.repeats)?;
    let (gh, gw) = (h / NET_STRIDE, w / NET_STRIDE);
    let e = o.edges.max(1);
    let hw = gh * gw;
    let u = &mut nets.update;
    let net = vec![0.1f32; e * u.hidden_dim() * hw];
    let inp = vec![0.2f32; e * u.context_dim() * hw];
    let corr = vec![0.05f32; e * u.corr_channels() * hw];
    let flow = vec![0.5f32; e * FLOW_CHANNELS * hw];
    let ii: Vec<i64> = (0..e as i64).map(|k| k / 2).collect();
    let x = UpdateNetInput {
        edges: e,
        height: gh,
        width: gw,
        net: &net,
        inp: &inp,
        corr: &corr,
        flow: &flow,
        ii: &ii,
    };
    let update_ms = median_ms(|| u.run(&x).map(drop), o.repeats)?;
    Ok(NetBenchRow {
        models: models.into(),
        height_px: h,
        width_px: w,
        edges: e,
        fnet_ms: Some(fnet_ms),
        cnet_ms: Some(cnet_ms),
        update_ms: Some(update_ms),
        frame_ms: Some(fnet_ms + cnet_ms + update_ms),
        note: None,
    })
}

/// Tiny sample size of the committed fixture (height, width).
const TINY_SIZE_PX: (usize, usize) = (48, 64);

/// Runs the benchmark.
pub fn run(o: &NetBenchOptions) -> Result<NetBenchReport, NetError> {
    let (path, version) = crate::net::runtime::init()?;
    let opts = SessionOptions {
        intra_threads: o.threads,
        ..SessionOptions::default()
    };
    let mut rows = Vec::new();
    let mut tiny = DroidNetworks::open(&o.tiny_dir, &opts)?;
    rows.push(measure(&mut tiny, "tiny", TINY_SIZE_PX, o)?);
    rows.push(measure(&mut tiny, "tiny", REAL_SIZE_PX, o)?);
    match &o.real_dir {
        Some(dir) => {
            let mut real = DroidNetworks::open(dir, &opts)?;
            rows.push(measure(&mut real, "droid", REAL_SIZE_PX, o)?);
        }
        None => rows.push(NetBenchRow {
            models: "droid".into(),
            height_px: REAL_SIZE_PX.0,
            width_px: REAL_SIZE_PX.1,
            edges: o.edges,
            fnet_ms: None,
            cnet_ms: None,
            update_ms: None,
            frame_ms: None,
            note: Some(format!(
                "not available: set {REAL_WEIGHTS_ENV} to a folder exported with \
                 tools/droid_export/droid_export.py --widths droid"
            )),
        }),
    }
    Ok(NetBenchReport {
        runtime: format!("{version} ({})", path.display()),
        cpu_threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
        repeats: o.repeats,
        rows,
    })
}
