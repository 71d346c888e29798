//! The reports of a batch: `results.csv`, `results.json` and `report.md`, built from the job
//! folders alone ([`collect`]), so that a batch run here and one run elsewhere
//! (`--emit-jobs`) report alike.
//!
//! Per job ([`JobResult`]): the figures of its `summary.json` (ATE after the summary's
//! alignment, SE3 for metric modes and Sim3 for mono; the orientation-aligned rotation RMSE;
//! RPE over one frame; frames, tracked frames, keyframes, fps, peak RSS) and the
//! **still-camera ATE** of its ground truth ([`still_camera_ate`]).
//!
//! Still camera: a constant estimate has all its positions at one point, so neither SE3 nor
//! Sim3 alignment can do better than put that point at the centroid `c` of the matched
//! ground-truth positions `p_i`: its ATE is `sqrt(mean_i |p_i − c|²)`. The matched positions
//! are the ground-truth poses that [`crate::eval::associate()`] pairs with the stamps of the
//! run's `trajectory.tum` (evo's association, [`crate::eval::DEFAULT_MAX_DIFF_SECS`]).
//!
//! Per mode ([`ModeSummary`]): mean ATE, rotation and fps over the jobs that finished with
//! accuracy, and the job with the largest ATE. Against a baseline batch ([`compare`]), per
//! job the changes of ATE, rotation and fps; a job whose ATE or rotation grew by more than
//! [`WORSE_RATIO`] − 1 (10 %) is marked worse.
//!
//! Units: metres, degrees, frames per second and MiB in the CSV and JSON; the Markdown
//! report writes ATE and RPE in millimetres.

use super::BatchError;
use super::suite::JobSpec;
use crate::Trajectory;
use crate::eval::{DEFAULT_MAX_DIFF_SECS, associate};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A job whose ATE or rotation error exceeds its baseline's times this is marked worse.
pub const WORSE_RATIO: f64 = 1.10;

/// `job.json` in a job's folder: what the folder's result was computed from.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobRecord {
    /// [`JobSpec::hash`] of `job`.
    pub hash: String,
    /// The job's position in its suite (orders the reports).
    pub index: usize,
    /// The job.
    pub job: JobSpec,
}

/// How a job ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    /// `summary.json` is complete.
    Ok,
    /// The run stopped early (`"partial": true`).
    Partial,
    /// No readable `summary.json`.
    Failed,
}

impl JobStatus {
    /// The lowercase name.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::Partial => "partial",
            Self::Failed => "failed",
        }
    }
}

/// One job's row of the reports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobResult {
    /// Job name.
    pub name: String,
    /// Sensor mode.
    pub mode: String,
    /// Dataset layout.
    pub format: String,
    /// Dataset folder.
    pub path: PathBuf,
    /// How it ended.
    pub status: JobStatus,
    /// Why it failed or stopped early.
    pub error: Option<String>,
    /// Frames read.
    pub frames: Option<usize>,
    /// Frames tracked.
    pub tracked_frames: Option<usize>,
    /// Keyframes at the end.
    pub keyframes: Option<usize>,
    /// Alignment of the ATE (`se3`, `sim3`).
    pub alignment: Option<String>,
    /// ATE RMSE, metres.
    pub ate_m: Option<f64>,
    /// Rotation RMSE after the best constant rotation, degrees.
    pub rotation_deg: Option<f64>,
    /// RPE translation RMSE over one frame, metres.
    pub rpe_m: Option<f64>,
    /// Frames per second.
    pub fps: Option<f64>,
    /// Peak resident memory, MiB.
    pub peak_rss_mib: Option<f64>,
    /// Still-camera ATE of the same ground-truth poses, metres.
    pub still_ate_m: Option<f64>,
    /// The suite's bounds this job broke ([`check_bounds`]); empty when it met them or had
    /// none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub out_of_bounds: Vec<String>,
}

/// Per-mode aggregate over the jobs with an ATE.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModeSummary {
    /// Sensor mode.
    pub mode: String,
    /// Jobs of this mode.
    pub jobs: usize,
    /// Of them, with an ATE.
    pub scored: usize,
    /// Mean ATE, metres.
    pub mean_ate_m: Option<f64>,
    /// Mean rotation error, degrees.
    pub mean_rotation_deg: Option<f64>,
    /// Mean fps.
    pub mean_fps: Option<f64>,
    /// The job with the largest ATE, and that ATE.
    pub worst: Option<(String, f64)>,
}

/// One job against its baseline.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobDelta {
    /// Job name.
    pub name: String,
    /// Baseline ATE, metres.
    pub base_ate_m: Option<f64>,
    /// ATE change, metres.
    pub d_ate_m: Option<f64>,
    /// Baseline rotation, degrees.
    pub base_rotation_deg: Option<f64>,
    /// Rotation change, degrees.
    pub d_rotation_deg: Option<f64>,
    /// Baseline fps.
    pub base_fps: Option<f64>,
    /// fps change.
    pub d_fps: Option<f64>,
    /// ATE or rotation above [`WORSE_RATIO`] times the baseline's, or a job that succeeded in
    /// the baseline and has no ATE now.
    pub worse: bool,
    /// The baseline has no job of this name.
    pub new: bool,
}

/// Everything the reports hold (`results.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BatchReport {
    /// The batch folder.
    pub dir: PathBuf,
    /// Per job, in suite order.
    pub jobs: Vec<JobResult>,
    /// Per mode, in order of first appearance.
    pub modes: Vec<ModeSummary>,
    /// The baseline folder, when compared.
    pub baseline: Option<PathBuf>,
    /// Per-job deltas against it.
    pub deltas: Vec<JobDelta>,
}

impl BatchReport {
    /// Jobs that did not end [`JobStatus::Ok`].
    pub fn failures(&self) -> usize {
        self.jobs
            .iter()
            .filter(|j| j.status != JobStatus::Ok)
            .count()
    }

    /// Jobs marked worse than the baseline.
    pub fn worse(&self) -> usize {
        self.deltas.iter().filter(|d| d.worse).count()
    }

    /// Jobs that broke one of their bounds.
    pub fn out_of_bounds(&self) -> usize {
        self.jobs
            .iter()
            .filter(|j| !j.out_of_bounds.is_empty())
            .count()
    }
}

/// Checks each job against its bounds (matched by name; jobs without bounds are not checked):
/// a job breaks them when it did not end ok, lost frames, has no figure a bound needs, or
/// exceeds a bound. Fills [`JobResult::out_of_bounds`].
pub fn check_bounds(jobs: &mut [JobResult], bounds: &[(String, super::suite::Bounds)]) {
    for j in jobs.iter_mut() {
        let Some((_, b)) = bounds.iter().find(|(n, b)| *n == j.name && !b.is_empty()) else {
            continue;
        };
        let mut broken = Vec::new();
        if j.status != JobStatus::Ok {
            broken.push(format!("status {}", j.status.as_str()));
        }
        if j.tracked_frames.is_none() || j.tracked_frames != j.frames {
            broken.push(format!(
                "tracked {} of {} frames",
                opt(j.tracked_frames),
                opt(j.frames)
            ));
        }
        let mut check =
            |what: &str, value: Option<f64>, max: Option<f64>, scale: f64, unit: &str| {
                if let Some(max) = max {
                    match value {
                        Some(v) if v <= max => {}
                        Some(v) => broken.push(format!(
                            "{what} {:.2}{unit} > {:.2}{unit}",
                            v * scale,
                            max * scale
                        )),
                        None => broken.push(format!("no {what}")),
                    }
                }
            };
        check("ATE", j.ate_m, b.max_ate_m, 1e3, " mm");
        check("rotation", j.rotation_deg, b.max_rotation_deg, 1.0, "°");
        let ratio = j.ate_m.zip(j.still_ate_m).map(|(a, s)| a / s.max(1e-12));
        check("ATE / still-camera ATE", ratio, b.max_still_ratio, 1.0, "");
        j.out_of_bounds = broken;
    }
}

/// The ATE of a camera that never moves (see the module docs) over the ground-truth poses
/// associated with `stamps`; `None` when none match.
pub fn still_camera_ate(ground_truth: &Trajectory, stamps: &[f64]) -> Option<f64> {
    let still = Trajectory {
        stamps_secs: stamps.to_vec(),
        world_from_cam: vec![crate::geometry::Se3::IDENTITY; stamps.len()],
    };
    let pairs = associate(ground_truth, &still, DEFAULT_MAX_DIFF_SECS, 0.0);
    if pairs.is_empty() {
        return None;
    }
    let positions: Vec<glam::DVec3> = pairs
        .iter()
        .map(|&(r, _)| ground_truth.world_from_cam[r].translation)
        .collect();
    let n = positions.len() as f64;
    let centroid = positions.iter().copied().sum::<glam::DVec3>() / n;
    let mean_sq = positions
        .iter()
        .map(|p| (*p - centroid).length_squared())
        .sum::<f64>()
        / n;
    Some(mean_sq.sqrt())
}

/// Reads the `job.json` of every job folder in `dir` (all of them, or those named in `only`)
/// and builds the report (its `dir` made absolute), against `baseline` (an earlier batch
/// folder, [`read_baseline`]) when given.
pub fn collect(
    dir: &Path,
    only: Option<&[String]>,
    baseline: Option<&Path>,
) -> Result<BatchReport, BatchError> {
    let entries = std::fs::read_dir(dir).map_err(|e| BatchError::io(dir.to_path_buf(), e))?;
    let mut records = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| BatchError::io(dir.to_path_buf(), e))?;
        let file = entry.path().join("job.json");
        if !file.is_file() {
            continue;
        }
        let record = read_record(&file)?;
        if only.is_some_and(|names| !names.contains(&record.job.name)) {
            continue;
        }
        records.push((entry.path(), record));
    }
    records.sort_by(|(_, a), (_, b)| (a.index, &a.job.name).cmp(&(b.index, &b.job.name)));
    let jobs: Vec<JobResult> = records
        .iter()
        .map(|(folder, r)| job_result(folder, &r.job))
        .collect();
    let modes = mode_summaries(&jobs);
    let deltas = match baseline {
        Some(b) => compare(&jobs, &read_baseline(b)?.jobs),
        None => Vec::new(),
    };
    Ok(BatchReport {
        dir: super::suite::absolute(dir),
        jobs,
        modes,
        baseline: baseline.map(Path::to_path_buf),
        deltas,
    })
}

/// Reads a `job.json`.
pub fn read_record(file: &Path) -> Result<JobRecord, BatchError> {
    let text = std::fs::read_to_string(file).map_err(|e| BatchError::io(file.to_path_buf(), e))?;
    serde_json::from_str(&text).map_err(|e| BatchError::parse(file.to_path_buf(), e.to_string()))
}

/// An earlier batch's results: its `DIR/results.json`, or, without one, what [`collect`]
/// finds in its job folders.
pub fn read_baseline(dir: &Path) -> Result<BatchReport, BatchError> {
    if dir.join("results.json").is_file() {
        read_results(dir)
    } else {
        collect(dir, None, None)
    }
}

/// Reads an earlier batch's `DIR/results.json`.
pub fn read_results(dir: &Path) -> Result<BatchReport, BatchError> {
    let file = dir.join("results.json");
    let text = std::fs::read_to_string(&file).map_err(|e| BatchError::io(file.to_path_buf(), e))?;
    serde_json::from_str(&text).map_err(|e| BatchError::parse(file, e.to_string()))
}

/// The row of the job `spec` whose folder is `folder`.
pub fn job_result(folder: &Path, spec: &JobSpec) -> JobResult {
    let mut r = JobResult {
        name: spec.name.clone(),
        mode: spec.mode.clone(),
        format: spec.format.clone(),
        path: spec.path.clone(),
        status: JobStatus::Failed,
        error: None,
        frames: None,
        tracked_frames: None,
        keyframes: None,
        alignment: None,
        ate_m: None,
        rotation_deg: None,
        rpe_m: None,
        fps: None,
        peak_rss_mib: None,
        still_ate_m: None,
        out_of_bounds: Vec::new(),
    };
    let summary = match read_summary(folder) {
        Ok(s) => s,
        Err(e) => {
            r.error = Some(log_error(folder).unwrap_or(e));
            return r;
        }
    };
    let uint = |v: &serde_json::Value| v.as_u64().map(|n| n as usize);
    r.frames = uint(&summary["frames"]);
    r.tracked_frames = uint(&summary["tracked_frames"]);
    r.keyframes = uint(&summary["keyframes"]);
    r.fps = summary["fps"].as_f64();
    r.peak_rss_mib = summary["peak_rss_bytes"]
        .as_f64()
        .map(|b| b / (1024.0 * 1024.0));
    let acc = &summary["accuracy"];
    r.alignment = acc["alignment"].as_str().map(str::to_string);
    r.ate_m = acc["ate_rmse_m"].as_f64();
    r.rotation_deg = acc["rotation_rmse_deg_orientation_aligned"].as_f64();
    r.rpe_m = acc["rpe_trans_rmse_m"].as_f64();
    if summary["partial"].as_bool() == Some(false) {
        r.status = JobStatus::Ok;
    } else {
        r.status = JobStatus::Partial;
        r.error = Some(
            summary["stop_reason"]
                .as_str()
                .unwrap_or("summary.json is not marked complete")
                .to_string(),
        );
    }
    let scoring = scoring_inputs(folder, spec);
    if let Some(align) = spec.align.as_deref()
        && r.alignment.as_deref() != Some(align)
    {
        rescore(&scoring, align, &mut r);
    }
    r.still_ate_m = scoring
        .ok()
        .and_then(|(gt, est)| still_camera_ate(&gt, &est.stamps_secs));
    r
}

/// The job's ground truth and its `trajectory.tum`, read once for the scores that need them.
fn scoring_inputs(folder: &Path, spec: &JobSpec) -> Result<(Trajectory, Trajectory), String> {
    let format = spec.dataset_format().map_err(|e| e.to_string())?;
    let dataset = crate::io::open_dataset(&spec.path, format, &crate::io::LoadOptions::default())
        .map_err(|e| e.to_string())?;
    let gt = dataset
        .ground_truth()
        .ok_or_else(|| format!("{} has no ground truth", spec.path.display()))?
        .clone();
    let file = folder.join("trajectory.tum");
    let est = Trajectory::read_tum(&file).map_err(|e| format!("{}: {e}", file.display()))?;
    Ok((gt, est))
}

/// Scores the job's `trajectory.tum` again with the job's own alignment (`align`), in place
/// of the run's; without ground truth or a trajectory the accuracy is cleared and the job
/// marked failed with the reason.
fn rescore(scoring: &Result<(Trajectory, Trajectory), String>, align: &str, r: &mut JobResult) {
    let alignment = if align == "sim3" {
        crate::eval::Alignment::Sim3
    } else {
        crate::eval::Alignment::Se3
    };
    let opts = crate::eval::EvalOptions {
        alignment,
        ..crate::eval::EvalOptions::default()
    };
    let scored = scoring
        .as_ref()
        .map_err(String::clone)
        .and_then(|(gt, est)| crate::eval::evaluate(gt, est, &opts).map_err(|e| e.to_string()));
    match scored {
        Ok(e) => {
            r.alignment = Some(align.to_string());
            r.ate_m = Some(e.ate.rmse);
            r.rotation_deg = Some(e.rotation_rmse_deg_orientation_aligned);
            r.rpe_m = Some(e.rpe_trans.rmse);
        }
        Err(e) => {
            r.ate_m = None;
            r.rotation_deg = None;
            r.rpe_m = None;
            r.status = JobStatus::Failed;
            r.error = Some(format!("scoring with {align}: {e}"));
        }
    }
}

fn read_summary(folder: &Path) -> Result<serde_json::Value, String> {
    let file = folder.join("summary.json");
    let text = std::fs::read_to_string(&file).map_err(|e| format!("no summary.json: {e}"))?;
    serde_json::from_str(&text).map_err(|e| format!("summary.json: {e}"))
}

/// The last `error:` line of the job's `log.txt`.
fn log_error(folder: &Path) -> Option<String> {
    let log = std::fs::read_to_string(folder.join("log.txt")).ok()?;
    log.lines()
        .rev()
        .find_map(|l| l.trim().strip_prefix("error:"))
        .map(|e| e.trim().to_string())
}

/// Mean and worst per mode (see the module docs).
pub fn mode_summaries(jobs: &[JobResult]) -> Vec<ModeSummary> {
    let mut modes: Vec<&str> = Vec::new();
    for j in jobs {
        if !modes.contains(&j.mode.as_str()) {
            modes.push(&j.mode);
        }
    }
    modes
        .into_iter()
        .map(|mode| {
            let of_mode: Vec<&JobResult> = jobs.iter().filter(|j| j.mode == mode).collect();
            let scored: Vec<&JobResult> = of_mode
                .iter()
                .copied()
                .filter(|j| j.status == JobStatus::Ok && j.ate_m.is_some())
                .collect();
            let mean = |f: fn(&JobResult) -> Option<f64>| {
                let v: Vec<f64> = scored.iter().filter_map(|j| f(j)).collect();
                (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
            };
            let worst = scored
                .iter()
                .filter_map(|j| j.ate_m.map(|a| (j.name.clone(), a)))
                .max_by(|a, b| a.1.total_cmp(&b.1));
            ModeSummary {
                mode: mode.to_string(),
                jobs: of_mode.len(),
                scored: scored.len(),
                mean_ate_m: mean(|j| j.ate_m),
                mean_rotation_deg: mean(|j| j.rotation_deg),
                mean_fps: mean(|j| j.fps),
                worst,
            }
        })
        .collect()
}

/// Per-job deltas of `jobs` against `baseline` (matched by name).
pub fn compare(jobs: &[JobResult], baseline: &[JobResult]) -> Vec<JobDelta> {
    let diff = |a: Option<f64>, b: Option<f64>| a.zip(b).map(|(a, b)| a - b);
    let grew = |a: Option<f64>, b: Option<f64>| match (a, b) {
        (Some(a), Some(b)) => a > b * WORSE_RATIO,
        _ => false,
    };
    jobs.iter()
        .map(|j| {
            let Some(b) = baseline.iter().find(|b| b.name == j.name) else {
                return JobDelta {
                    name: j.name.clone(),
                    base_ate_m: None,
                    d_ate_m: None,
                    base_rotation_deg: None,
                    d_rotation_deg: None,
                    base_fps: None,
                    d_fps: None,
                    worse: false,
                    new: true,
                };
            };
            let lost = b.ate_m.is_some() && (j.ate_m.is_none() || j.status != JobStatus::Ok);
            JobDelta {
                name: j.name.clone(),
                base_ate_m: b.ate_m,
                d_ate_m: diff(j.ate_m, b.ate_m),
                base_rotation_deg: b.rotation_deg,
                d_rotation_deg: diff(j.rotation_deg, b.rotation_deg),
                base_fps: b.fps,
                d_fps: diff(j.fps, b.fps),
                worse: lost || grew(j.ate_m, b.ate_m) || grew(j.rotation_deg, b.rotation_deg),
                new: false,
            }
        })
        .collect()
}

/// Writes `results.csv`, `results.json` and `report.md` into the report's folder.
pub fn write_reports(report: &BatchReport) -> Result<(), BatchError> {
    let write = |name: &str, text: &str| {
        let file = report.dir.join(name);
        crate::fsutil::write_atomic(&file, |w| w.write_all(text.as_bytes()))
            .map_err(|e| BatchError::io(file, e))
    };
    write("results.csv", &to_csv(report))?;
    let json = serde_json::to_string_pretty(report)
        .map_err(|e| BatchError::parse(report.dir.join("results.json"), e.to_string()))?;
    write("results.json", &format!("{json}\n"))?;
    write("report.md", &to_markdown(report))?;
    Ok(())
}

fn opt<T: std::fmt::Display>(v: Option<T>) -> String {
    v.map(|v| v.to_string()).unwrap_or_default()
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// `results.csv`: one row per job, SI units; the baseline columns are empty without one.
pub fn to_csv(report: &BatchReport) -> String {
    let mut s = String::from(
        "name,mode,format,status,frames,tracked_frames,keyframes,alignment,ate_m,still_ate_m,\
         rotation_deg,rpe_m,fps,peak_rss_mib,d_ate_m,d_rotation_deg,d_fps,worse,error\n",
    );
    for j in &report.jobs {
        let d = report.deltas.iter().find(|d| d.name == j.name);
        let fields = [
            j.name.clone(),
            j.mode.clone(),
            j.format.clone(),
            j.status.as_str().to_string(),
            opt(j.frames),
            opt(j.tracked_frames),
            opt(j.keyframes),
            opt(j.alignment.as_deref()),
            opt(j.ate_m),
            opt(j.still_ate_m),
            opt(j.rotation_deg),
            opt(j.rpe_m),
            opt(j.fps),
            opt(j.peak_rss_mib),
            opt(d.and_then(|d| d.d_ate_m)),
            opt(d.and_then(|d| d.d_rotation_deg)),
            opt(d.and_then(|d| d.d_fps)),
            opt(d.map(|d| d.worse)),
            opt(j.error.as_deref()),
        ];
        let line: Vec<String> = fields.iter().map(|f| csv_field(f)).collect();
        s += &line.join(",");
        s.push('\n');
    }
    s
}

fn mm(v: Option<f64>) -> String {
    v.map(|v| format!("{:.1}", v * 1e3)).unwrap_or("–".into())
}

fn fixed(v: Option<f64>, digits: usize) -> String {
    v.map(|v| format!("{v:.digits$}")).unwrap_or("–".into())
}

fn signed(v: Option<f64>, scale: f64, digits: usize) -> String {
    v.map(|v| format!("{:+.digits$}", v * scale))
        .unwrap_or("–".into())
}

fn percent(d: Option<f64>, base: Option<f64>) -> String {
    match (d, base) {
        (Some(d), Some(b)) if b != 0.0 => format!(" ({:+.0} %)", 100.0 * d / b),
        _ => String::new(),
    }
}

fn cell(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

/// `report.md`.
pub fn to_markdown(report: &BatchReport) -> String {
    let mut s = String::new();
    let failed = report.failures();
    let _ = writeln!(
        s,
        "# densa batch\n\n{} jobs, {} ok, {} not ok. ATE: SE3-aligned (Sim3 for mono), as \
         `summary.json`; still camera: the ATE of a camera that never moves on the same \
         ground-truth poses; rotation: RMSE after the best constant rotation; RPE over one \
         frame.\n",
        report.jobs.len(),
        report.jobs.len() - failed,
        failed
    );
    s += "| job | mode | status | frames | tracked | KFs | ATE [mm] | still camera [mm] | rotation [°] | RPE [mm] | fps | peak RSS [MiB] |\n";
    s += "|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    for j in &report.jobs {
        let align = match j.alignment.as_deref() {
            Some("sim3") if j.mode != "mono" => " (sim3)",
            _ => "",
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {}{} | {} | {} | {} | {} | {} |",
            cell(&j.name),
            j.mode,
            j.status.as_str(),
            opt(j.frames),
            opt(j.tracked_frames),
            opt(j.keyframes),
            mm(j.ate_m),
            align,
            mm(j.still_ate_m),
            fixed(j.rotation_deg, 2),
            mm(j.rpe_m),
            fixed(j.fps, 1),
            fixed(j.peak_rss_mib, 0),
        );
    }
    s += "\n## Per mode\n\n| mode | jobs | scored | mean ATE [mm] | mean rotation [°] | mean fps | worst job (ATE [mm]) |\n|---|---|---|---|---|---|---|\n";
    for m in &report.modes {
        let worst = m
            .worst
            .as_ref()
            .map(|(n, a)| format!("{} ({:.1})", cell(n), a * 1e3))
            .unwrap_or("–".into());
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} |",
            m.mode,
            m.jobs,
            m.scored,
            mm(m.mean_ate_m),
            fixed(m.mean_rotation_deg, 2),
            fixed(m.mean_fps, 1),
            worst
        );
    }
    if report.out_of_bounds() > 0 {
        s += "\n## Out of bounds\n\n";
        for j in report.jobs.iter().filter(|j| !j.out_of_bounds.is_empty()) {
            let _ = writeln!(s, "- {}: {}", cell(&j.name), j.out_of_bounds.join("; "));
        }
    }
    if let Some(base) = &report.baseline {
        let _ = writeln!(
            s,
            "\n## Against {}\n\n{} of {} jobs worse (ATE or rotation up by more than {:.0} %, or no \
             longer scored).\n\n| job | ATE [mm] | Δ ATE [mm] | rotation [°] | Δ rotation [°] | fps | Δ fps | |\n|---|---|---|---|---|---|---|---|",
            base.display(),
            report.worse(),
            report.deltas.len(),
            (WORSE_RATIO - 1.0) * 100.0
        );
        for d in &report.deltas {
            let j = report.jobs.iter().find(|j| j.name == d.name);
            let flag = if d.new {
                "new"
            } else if d.worse {
                "**WORSE**"
            } else {
                ""
            };
            let _ = writeln!(
                s,
                "| {} | {} | {}{} | {} | {}{} | {} | {}{} | {} |",
                cell(&d.name),
                mm(j.and_then(|j| j.ate_m)),
                signed(d.d_ate_m, 1e3, 1),
                percent(d.d_ate_m, d.base_ate_m),
                fixed(j.and_then(|j| j.rotation_deg), 2),
                signed(d.d_rotation_deg, 1.0, 2),
                percent(d.d_rotation_deg, d.base_rotation_deg),
                fixed(j.and_then(|j| j.fps), 1),
                signed(d.d_fps, 1.0, 1),
                percent(d.d_fps, d.base_fps),
                flag
            );
        }
    }
    let failures: Vec<&JobResult> = report
        .jobs
        .iter()
        .filter(|j| j.status != JobStatus::Ok)
        .collect();
    if !failures.is_empty() {
        s += "\n## Not ok\n\n";
        for j in failures {
            let _ = writeln!(
                s,
                "- `{}` ({}): {} (log: `{}/log.txt`)",
                j.name,
                j.status.as_str(),
                cell(j.error.as_deref().unwrap_or("unknown error")),
                j.name
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(name: &str, ate: f64, rot: f64) -> JobResult {
        JobResult {
            name: name.into(),
            mode: "rgbd".into(),
            format: "tum".into(),
            path: PathBuf::new(),
            status: JobStatus::Ok,
            error: None,
            frames: Some(10),
            tracked_frames: Some(10),
            keyframes: Some(3),
            alignment: Some("se3".into()),
            ate_m: Some(ate),
            rotation_deg: Some(rot),
            rpe_m: Some(0.001),
            fps: Some(10.0),
            peak_rss_mib: Some(100.0),
            still_ate_m: Some(0.04),
            out_of_bounds: Vec::new(),
        }
    }

    #[test]
    fn bounds_catch_a_frozen_estimate_and_lost_frames() {
        use crate::app::batch::suite::Bounds;
        let bounds = Bounds {
            max_ate_m: Some(0.015),
            max_rotation_deg: Some(1.5),
            max_still_ratio: Some(0.5),
        };
        let mut frozen = row("frozen", 0.04, 0.5);
        let mut lost = row("lost", 0.01, 0.5);
        lost.tracked_frames = Some(7);
        let mut good = row("good", 0.01, 0.5);
        let mut free = row("free", 1.0, 90.0);
        let named = |n: &str| (n.to_string(), bounds.clone());
        let all = [named("frozen"), named("lost"), named("good")];
        let mut jobs = [frozen.clone(), lost.clone(), good.clone(), free.clone()];
        check_bounds(&mut jobs, &all);
        [frozen, lost, good, free] = jobs;
        assert_eq!(frozen.out_of_bounds.len(), 2, "{:?}", frozen.out_of_bounds);
        assert!(frozen.out_of_bounds[1].starts_with("ATE / still-camera ATE 1.00"));
        assert_eq!(lost.out_of_bounds, ["tracked 7 of 10 frames"]);
        assert!(good.out_of_bounds.is_empty());
        assert!(free.out_of_bounds.is_empty(), "no bounds, not checked");
        let report = BatchReport {
            dir: PathBuf::new(),
            jobs: vec![frozen, lost, good, free],
            modes: Vec::new(),
            baseline: None,
            deltas: Vec::new(),
        };
        assert_eq!(report.out_of_bounds(), 2);
        assert!(
            to_markdown(&report).contains("## Out of bounds\n\n- frozen: ATE 40.00 mm > 15.00 mm")
        );
    }

    #[test]
    fn worse_beyond_ten_percent() {
        let base = [
            row("a", 0.010, 1.0),
            row("b", 0.010, 1.0),
            row("c", 0.010, 1.0),
        ];
        let now = [
            row("a", 0.0105, 1.05),
            row("b", 0.0115, 1.0),
            row("c", 0.010, 1.2),
            row("d", 0.1, 1.0),
        ];
        let d = compare(&now, &base);
        let worse: Vec<bool> = d.iter().map(|d| d.worse).collect();
        assert_eq!(worse, [false, true, true, false]);
        assert!(d[3].new);
        assert!((d[1].d_ate_m.unwrap() - 0.0015).abs() < 1e-12);
    }

    #[test]
    fn mode_mean_and_worst() {
        let mut failed = row("f", 9.0, 9.0);
        failed.status = JobStatus::Failed;
        let jobs = [row("a", 0.01, 1.0), row("b", 0.03, 3.0), failed];
        let m = mode_summaries(&jobs);
        assert_eq!(m.len(), 1);
        assert_eq!((m[0].jobs, m[0].scored), (3, 2));
        assert!((m[0].mean_ate_m.unwrap() - 0.02).abs() < 1e-12);
        assert_eq!(m[0].worst.as_ref().unwrap().0, "b");
    }

    #[test]
    fn csv_quotes_fields() {
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"x\""), "\"say \"\"x\"\"\"");
        assert_eq!(csv_field("plain"), "plain");
    }
}
