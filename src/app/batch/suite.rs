//! Suite files of `densa batch`: a TOML list of jobs, each one `densa run`.
//!
//! ```toml
//! [[job]]
//! name = "tum_rpy_rgbd"                    # the job's folder under --out: [A-Za-z0-9_.-]
//! path = "${DENSA_DATA}/tum_rgbd_fr1_rpy"   # dataset folder
//! format = "tum"                           # tum, euroc, kitti or folder
//! mode = "rgbd"                            # mono, stereo, rgbd or prior
//! pipeline = "dense"                       # optional: dense (default), sparse or ekf
//! preset = "tum"                           # optional; default: the format's
//! config = { ba = { iterations = 4 } }     # optional: an inline overlay, or a file path
//! stride = 1                               # optional: --stride
//! max_frames = 20                          # optional: --max-frames
//! depth_model = "simulated"                # optional, prior mode only: --depth-model
//! align = "sim3"                           # optional: the report's ATE alignment (se3 or
//!                                          # sim3; default: sim3 for mono, se3 otherwise)
//! max_ate_m = 0.03                         # optional bounds ([`Bounds`]): ATE, metres,
//! max_rotation_deg = 2.0                   # rotation error, degrees,
//! max_still_ratio = 0.5                    # ATE over the still-camera ATE
//! ```
//!
//! Bounds are checked after the run, not part of it: a job that breaks one is reported with
//! what it broke, and the batch fails ([`crate::app::batch::report::check_bounds`]).
//!
//! Paths: `${DENSA_DATA}` expands to that environment variable (default `../shared/data`
//! relative to the current directory); a path still relative after that resolves against the
//! suite file's folder. The whole suite is checked before anything runs
//! ([`Suite::from_file`]): unknown keys, wrong types, unknown formats, modes, presets or
//! pipelines, a configuration overlay the configuration parser refuses, missing dataset or
//! config paths and duplicate names are errors that name the file and the job.
//!
//! A job resolves to a [`JobSpec`]: every setting that decides its result, the overlay as its
//! TOML text and the dataset as an absolute path, plus the densa version and build. Its
//! [`JobSpec::hash`] (SHA-256 of its JSON) is what `job.json` records and what resuming
//! compares.

use super::BatchError;
use crate::config::{Preset, SlamConfig, SlamMode};
use crate::io::DatasetFormat;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// The keys a `[[job]]` table may have.
pub const JOB_KEYS: [&str; 14] = [
    "name",
    "path",
    "format",
    "mode",
    "pipeline",
    "preset",
    "config",
    "stride",
    "max_frames",
    "depth_model",
    "align",
    "max_ate_m",
    "max_rotation_deg",
    "max_still_ratio",
];

/// What a job's result must meet (each unset bound is not checked); with any bound set, every
/// frame must also be tracked. Not part of [`JobSpec`]: changing a bound does not rerun a job.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    /// Largest ATE, metres.
    pub max_ate_m: Option<f64>,
    /// Largest orientation-aligned rotation RMSE, degrees.
    pub max_rotation_deg: Option<f64>,
    /// Largest ATE as a fraction of the still-camera ATE of the same ground truth (a frozen
    /// estimate scores 1).
    pub max_still_ratio: Option<f64>,
}

impl Bounds {
    /// Whether no bound is set.
    pub fn is_empty(&self) -> bool {
        self == &Self::default()
    }
}

/// The default pipeline of a job ([`crate::app::dense`]).
pub const DENSE_PIPELINE: &str = "dense";
/// The sparse pipeline ([`crate::app::sparse`]).
pub const SPARSE_PIPELINE: &str = "sparse";
/// The filter pipeline ([`crate::app::ekf`]).
pub const EKF_PIPELINE: &str = "ekf";

/// What identifies the binary that runs the jobs: its version, and a build identity (the
/// commit, or a digest of the executable) when known. Part of every [`JobSpec`], so that a
/// rebuilt densa reruns the jobs of an earlier batch instead of reusing them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BuildId {
    /// `CARGO_PKG_VERSION`.
    pub version: String,
    /// The build: a commit id, or `sha256:` and the first 16 hex digits of the executable's
    /// digest; `None` when unknown.
    pub build: Option<String>,
}

impl BuildId {
    /// This crate's version and the digest of `exe` (`None` when it cannot be read).
    pub fn of_executable(exe: &Path) -> Self {
        let build = std::fs::File::open(exe).ok().and_then(|mut f| {
            let mut hasher = Sha256::new();
            std::io::copy(&mut f, &mut hasher).ok()?;
            Some(format!("sha256:{}", &hex(&hasher.finalize())[..16]))
        });
        Self {
            version: env!("CARGO_PKG_VERSION").to_string(),
            build,
        }
    }
}

/// How the jobs reach a compute backend: the batch's `--backend` and `--adapter`, passed to
/// every `densa run`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BackendSpec {
    /// `auto`, `gpu` or `cpu`.
    pub backend: String,
    /// Adapter name filter.
    pub adapter: Option<String>,
}

impl Default for BackendSpec {
    fn default() -> Self {
        Self {
            backend: "auto".into(),
            adapter: None,
        }
    }
}

/// One job, resolved: everything that decides its result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobSpec {
    /// The job's name and its folder under the batch's output.
    pub name: String,
    /// Dataset folder, absolute.
    pub path: PathBuf,
    /// Dataset layout (`tum`, `euroc`, `kitti`, `folder`).
    pub format: String,
    /// Sensor mode (`mono`, `stereo`, `rgbd`, `prior`).
    pub mode: String,
    /// Pipeline (`dense` or `sparse`).
    pub pipeline: String,
    /// Preset name; `None`: the format's.
    pub preset: Option<String>,
    /// The configuration overlay, as TOML text (from the inline table or the file).
    pub config: Option<String>,
    /// `--stride`.
    pub stride: Option<usize>,
    /// `--max-frames`.
    pub max_frames: Option<usize>,
    /// `--depth-model` (prior mode).
    pub depth_model: Option<String>,
    /// The report's ATE alignment (`se3`, `sim3`) where it differs from the run's own (Sim3
    /// for mono, SE3 otherwise): for ground truth whose scale disagrees with the
    /// calibration. Not part of the run, and left out of the hash when unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub align: Option<String>,
    /// Backend and adapter.
    pub backend: BackendSpec,
    /// The densa that runs it.
    pub densa: BuildId,
}

impl JobSpec {
    /// SHA-256 of the spec's JSON (fields in declaration order), as 64 hex digits.
    pub fn hash(&self) -> String {
        // Serialising plain strings, numbers and options cannot fail.
        let json = serde_json::to_string(self).unwrap_or_default();
        hex(&Sha256::digest(json.as_bytes()))
    }

    /// The sensor mode.
    pub fn slam_mode(&self) -> Result<SlamMode, BatchError> {
        self.mode
            .parse()
            .map_err(|e| BatchError::Job(self.name.clone(), format!("mode: {e}")))
    }

    /// The dataset layout.
    pub fn dataset_format(&self) -> Result<DatasetFormat, BatchError> {
        self.format
            .parse()
            .map_err(|e| BatchError::Job(self.name.clone(), format!("format: {e}")))
    }
}

/// A parsed, checked suite.
#[derive(Clone, Debug)]
pub struct Suite {
    /// The suite file.
    pub file: PathBuf,
    /// Its jobs, in file order.
    pub jobs: Vec<JobSpec>,
    /// Each job's bounds, in the same order.
    pub bounds: Vec<Bounds>,
}

impl Suite {
    /// Reads and checks `file` (see the module docs), for `backend` and the densa `densa`.
    pub fn from_file(
        file: &Path,
        backend: &BackendSpec,
        densa: &BuildId,
    ) -> Result<Self, BatchError> {
        let text = std::fs::read_to_string(file).map_err(|e| BatchError::Suite {
            file: file.to_path_buf(),
            message: format!("cannot read: {e}"),
        })?;
        let base = file
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        Self::from_toml_str(&text, file, &base, backend, densa)
    }

    /// Parses suite text; `file` names it in errors and `base` is the folder relative paths
    /// resolve against.
    pub fn from_toml_str(
        text: &str,
        file: &Path,
        base: &Path,
        backend: &BackendSpec,
        densa: &BuildId,
    ) -> Result<Self, BatchError> {
        let err = |message: String| BatchError::Suite {
            file: file.to_path_buf(),
            message,
        };
        let table: toml::Table = text.parse().map_err(|e| err(format!("{e}")))?;
        for key in table.keys() {
            if key != "job" {
                return Err(err(format!(
                    "unknown top-level key `{key}` (a suite holds `[[job]]` tables only)"
                )));
            }
        }
        let Some(jobs) = table.get("job") else {
            return Err(err("no jobs: add `[[job]]` tables".into()));
        };
        let Some(jobs) = jobs.as_array() else {
            return Err(err("`job` must be an array of tables (`[[job]]`)".into()));
        };
        let base = absolute(base);
        let mut specs: Vec<JobSpec> = Vec::with_capacity(jobs.len());
        let mut bounds: Vec<Bounds> = Vec::with_capacity(jobs.len());
        for (i, job) in jobs.iter().enumerate() {
            let label = match job.get("name").and_then(toml::Value::as_str) {
                Some(n) => format!("job `{n}` (#{})", i + 1),
                None => format!("job #{}", i + 1),
            };
            let Some(job) = job.as_table() else {
                return Err(err(format!("{label}: not a table")));
            };
            let spec =
                parse_job(job, &base, backend, densa).map_err(|m| err(format!("{label}: {m}")))?;
            if let Some(first) = specs.iter().position(|s| s.name == spec.name) {
                return Err(err(format!(
                    "{label}: duplicate name (job #{} has it too)",
                    first + 1
                )));
            }
            specs.push(spec);
            bounds.push(parse_bounds(job).map_err(|m| err(format!("{label}: {m}")))?);
        }
        Ok(Self {
            file: file.to_path_buf(),
            jobs: specs,
            bounds,
        })
    }
}

fn parse_bounds(job: &toml::Table) -> Result<Bounds, String> {
    let bound = |key: &str| -> Result<Option<f64>, String> {
        match job.get(key) {
            None => Ok(None),
            Some(v) => match v.as_float().or_else(|| v.as_integer().map(|i| i as f64)) {
                Some(x) if x.is_finite() && x > 0.0 => Ok(Some(x)),
                _ => Err(format!("`{key}` must be a number > 0, found {v}")),
            },
        }
    };
    Ok(Bounds {
        max_ate_m: bound("max_ate_m")?,
        max_rotation_deg: bound("max_rotation_deg")?,
        max_still_ratio: bound("max_still_ratio")?,
    })
}

fn parse_job(
    job: &toml::Table,
    base: &Path,
    backend: &BackendSpec,
    densa: &BuildId,
) -> Result<JobSpec, String> {
    for key in job.keys() {
        if !JOB_KEYS.contains(&key.as_str()) {
            return Err(format!(
                "unknown key `{key}` (expected one of: {})",
                JOB_KEYS.join(", ")
            ));
        }
    }
    let string = |key: &str| -> Result<Option<String>, String> {
        match job.get(key) {
            None => Ok(None),
            Some(toml::Value::String(s)) => Ok(Some(s.clone())),
            Some(v) => Err(format!("`{key}` must be a string, found {}", v.type_str())),
        }
    };
    let count = |key: &str| -> Result<Option<usize>, String> {
        match job.get(key) {
            None => Ok(None),
            Some(toml::Value::Integer(n)) if *n >= 1 => Ok(Some(*n as usize)),
            Some(v) => Err(format!("`{key}` must be an integer >= 1, found {v}")),
        }
    };
    let required = |key: &str| -> Result<String, String> {
        string(key)?.ok_or_else(|| format!("missing key `{key}`"))
    };

    let name = required("name")?;
    check_name(&name)?;
    let raw_path = required("path")?;
    let path = resolve_path(&expand_data(&raw_path)?, base);
    if !path.is_dir() {
        let hint = if raw_path.contains("${DENSA_DATA}") {
            " (set DENSA_DATA to the folder of the datasets)"
        } else {
            ""
        };
        return Err(format!("dataset folder {} not found{hint}", path.display()));
    }
    let format = required("format")?;
    let parsed_format: DatasetFormat = format.parse().map_err(|e| format!("format: {e}"))?;
    let mode = required("mode")?;
    let parsed_mode: SlamMode = mode.parse().map_err(|e| format!("mode: {e}"))?;
    let pipeline = string("pipeline")?.unwrap_or_else(|| DENSE_PIPELINE.into());
    if ![DENSE_PIPELINE, SPARSE_PIPELINE, EKF_PIPELINE].contains(&pipeline.as_str()) {
        return Err(format!(
            "unknown pipeline `{pipeline}`: expected `{DENSE_PIPELINE}`, `{SPARSE_PIPELINE}` or \
             `{EKF_PIPELINE}`"
        ));
    }
    let preset = string("preset")?;
    let parsed_preset = match &preset {
        Some(p) => Preset::from_name(p).map_err(|e| e.to_string())?,
        None => Preset::for_format(parsed_format),
    };
    let config = match job.get("config") {
        None => None,
        Some(toml::Value::Table(t)) => {
            Some(toml::to_string(t).map_err(|e| format!("config: {e}"))?)
        }
        Some(toml::Value::String(file)) => {
            let file = resolve_path(&expand_data(file)?, base);
            Some(
                std::fs::read_to_string(&file)
                    .map_err(|e| format!("config file {}: {e}", file.display()))?,
            )
        }
        Some(v) => {
            return Err(format!(
                "`config` must be an inline table or a file path, found {}",
                v.type_str()
            ));
        }
    };
    if let Some(text) = &config {
        let base = if pipeline != DENSE_PIPELINE {
            parsed_preset.config().for_sparse_pipeline()
        } else {
            parsed_preset.config()
        };
        let c = SlamConfig::overlay_toml_str(base, text).map_err(|e| format!("config: {e}"))?;
        c.validate().map_err(|e| format!("config: {e}"))?;
    }
    let stride = count("stride")?;
    let max_frames = count("max_frames")?;
    let depth_model = match string("depth_model")? {
        None => None,
        Some(m) => {
            if parsed_mode != SlamMode::Prior {
                return Err("`depth_model` needs mode = \"prior\"".into());
            }
            match m
                .parse::<crate::prior::ModelSpec>()
                .map_err(|e| format!("depth_model: {e}"))?
            {
                crate::prior::ModelSpec::Onnx(p) => {
                    let p = resolve_path(&expand_data(&p.to_string_lossy())?, base);
                    if !p.is_file() {
                        return Err(format!("depth_model {} not found", p.display()));
                    }
                    Some(p.to_string_lossy().into_owned())
                }
                sim => Some(sim.to_string()),
            }
        }
    };
    let align = match string("align")? {
        None => None,
        Some(a) if a == "se3" || a == "sim3" => Some(a),
        Some(a) => {
            return Err(format!(
                "`align` must be \"se3\" or \"sim3\", found \"{a}\""
            ));
        }
    };
    Ok(JobSpec {
        name,
        path,
        format,
        mode,
        pipeline,
        preset,
        config,
        stride,
        max_frames,
        depth_model,
        align,
        backend: backend.clone(),
        densa: densa.clone(),
    })
}

/// A job name is a folder name: ASCII letters, digits, `_`, `-` and `.`, not starting with
/// `.`.
fn check_name(name: &str) -> Result<(), String> {
    let ok = !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'));
    if ok {
        Ok(())
    } else {
        Err(format!(
            "name `{name}`: use ASCII letters, digits, `_`, `-` and `.` (not first)"
        ))
    }
}

/// `${DENSA_DATA}` replaced by that variable, or by the absolute `../shared/data` of the
/// current directory; any other `${` is an error.
pub fn expand_data(s: &str) -> Result<String, String> {
    const VAR: &str = "${DENSA_DATA}";
    if !s.contains("${") {
        return Ok(s.to_string());
    }
    let root = match std::env::var_os("DENSA_DATA") {
        Some(v) if !v.is_empty() => absolute(Path::new(&v)),
        _ => absolute(Path::new("../shared/data")),
    };
    let out = s.replace(VAR, &root.to_string_lossy());
    if out.contains("${") {
        return Err(format!("`{s}`: the only variable a path may name is {VAR}"));
    }
    Ok(out)
}

fn resolve_path(s: &str, base: &Path) -> PathBuf {
    let p = PathBuf::from(s);
    if p.is_absolute() { p } else { base.join(p) }
}

/// `p` made absolute against the current directory (not canonicalised: links stay).
pub fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Suite, BatchError> {
        let dir = std::env::temp_dir();
        Suite::from_toml_str(
            text,
            Path::new("test.toml"),
            &dir,
            &BackendSpec::default(),
            &BuildId::default(),
        )
    }

    fn job(extra: &str) -> String {
        format!("[[job]]\nname = \"a\"\npath = \".\"\nformat = \"tum\"\nmode = \"rgbd\"\n{extra}")
    }

    #[test]
    fn parses_a_job_with_an_inline_config() {
        let s = parse(&job("stride = 2\nconfig = { ba = { iterations = 3 } }\n")).unwrap();
        assert_eq!(s.jobs.len(), 1);
        let j = &s.jobs[0];
        assert_eq!(
            (j.name.as_str(), j.stride, j.max_frames),
            ("a", Some(2), None)
        );
        assert!(j.path.is_absolute());
        assert_eq!(j.pipeline, "dense");
        let overlay = j.config.as_deref().unwrap();
        assert!(overlay.contains("iterations = 3"), "{overlay}");
    }

    #[test]
    fn unknown_key_is_named_with_file_and_job() {
        let e = parse(&job("strid = 1\n")).unwrap_err().to_string();
        assert!(e.contains("`strid`"), "{e}");
        assert!(e.contains("test.toml"), "{e}");
        assert!(e.contains("job `a`"), "{e}");
        let e = parse(&format!("jobs = 1\n{}", job("")))
            .unwrap_err()
            .to_string();
        assert!(e.contains("`jobs`"), "{e}");
    }

    #[test]
    fn refuses_bad_values() {
        for (extra, needle) in [
            ("pipeline = \"orb\"\n", "pipeline `orb`"),
            ("stride = 0\n", "`stride`"),
            ("preset = \"x\"\n", "x"),
            ("depth_model = \"simulated\"\n", "prior"),
            ("config = { ba = { nope = 1 } }\n", "nope"),
            ("config = 3\n", "`config`"),
        ] {
            let e = parse(&job(extra)).unwrap_err().to_string();
            assert!(e.contains(needle), "{extra}: {e}");
        }
        let e = parse(
            "[[job]]\nname = \"a\"\npath = \"/no/such/dir\"\nformat = \"tum\"\nmode = \"rgbd\"\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("/no/such/dir"), "{e}");
        let e = parse(&job("").replace("mode = \"rgbd\"\n", ""))
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing key `mode`"), "{e}");
    }

    #[test]
    fn duplicate_names_are_refused() {
        let e = parse(&format!("{}{}", job(""), job("")))
            .unwrap_err()
            .to_string();
        assert!(e.contains("duplicate") && e.contains("#2"), "{e}");
    }

    #[test]
    fn hash_follows_every_field() {
        let s = parse(&job("")).unwrap();
        let a = s.jobs[0].clone();
        assert_eq!(a.hash(), a.clone().hash());
        assert_eq!(a.hash().len(), 64);
        let mut b = a.clone();
        b.stride = Some(1);
        assert_ne!(a.hash(), b.hash());
        let mut c = a.clone();
        c.densa.build = Some("x".into());
        assert_ne!(a.hash(), c.hash());
        let mut d = a.clone();
        d.config = Some("[ba]\niterations = 2\n".into());
        assert_ne!(a.hash(), d.hash());
    }

    #[test]
    fn data_variable_expands() {
        let e = expand_data("${HOME}/x").unwrap_err();
        assert!(e.contains("DENSA_DATA"), "{e}");
        let p = expand_data("${DENSA_DATA}/tum").unwrap();
        assert!(Path::new(&p).is_absolute() && p.ends_with("/tum"), "{p}");
        assert_eq!(expand_data("rel/x").unwrap(), "rel/x");
    }
}
