//! Finding and loading the ONNX Runtime shared library.
//!
//! Search order ([`locate`]):
//! 1. `ORT_DYLIB_PATH` (a file; an error if it is set but missing);
//! 2. the `onnxruntime/capi/` folder of a pip-installed `onnxruntime` wheel, in the
//!    site-packages of `python3` (asked once with `python3 -c`), then in the usual pyenv,
//!    user and system site-packages folders.
//!
//! [`init`] loads the library once per process through `ort::init_from`; a library older than
//! the API version ort was built for is reported as an error.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The environment variable that names the ONNX Runtime shared library.
pub const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";
/// The library file name prefix inside the wheel's `capi/` folder.
const LIB_PREFIX: &str = "libonnxruntime.so";

/// Errors finding or loading ONNX Runtime, or running a network.
#[derive(Clone, Debug, thiserror::Error)]
pub enum NetError {
    /// No library was found.
    #[error(
        "ONNX Runtime library not found (looked in: {searched}). Install it with \
         `pip install onnxruntime==1.31.1` or set {ORT_DYLIB_ENV} to libonnxruntime.so"
    )]
    RuntimeNotFound {
        /// The places searched, joined for display.
        searched: String,
    },
    /// The library exists but could not be loaded.
    #[error("ONNX Runtime library {path}: {message}")]
    RuntimeLoad {
        /// The library file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// A model manifest could not be read or has a bad field.
    #[error("model manifest {path}: {message}")]
    Manifest {
        /// The manifest file.
        path: PathBuf,
        /// The field and what was expected.
        message: String,
    },
    /// A model file is missing or unreadable.
    #[error("model `{model}`: file {path}: {message}")]
    ModelFile {
        /// The manifest name of the model.
        model: String,
        /// The model file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The model file's SHA-256 differs from the manifest's.
    #[error("model `{model}`: file {path} has sha256 {actual}, the manifest expects {expected}")]
    Checksum {
        /// The manifest name of the model.
        model: String,
        /// The model file.
        path: PathBuf,
        /// The manifest's digest.
        expected: String,
        /// The file's digest.
        actual: String,
    },
    /// The model's inputs or outputs do not match the manifest entry (name, rank, dtype or
    /// a fixed dimension).
    #[error("model `{model}` ({path}): {side} `{tensor}`: {message}")]
    Signature {
        /// The manifest name of the model.
        model: String,
        /// The model file.
        path: PathBuf,
        /// `input` or `output`.
        side: &'static str,
        /// The tensor name.
        tensor: String,
        /// What differs (expected vs found).
        message: String,
    },
    /// The requested execution provider is not in this ONNX Runtime build, or failed to
    /// register.
    #[error("execution provider `{provider}`: {message} (this build has: {available})")]
    Provider {
        /// The provider asked for.
        provider: String,
        /// What went wrong.
        message: String,
        /// The providers this ONNX Runtime build offers.
        available: String,
    },
    /// ONNX Runtime failed to create a session.
    #[error("model `{model}` ({path}): ONNX Runtime could not open it: {message}")]
    Session {
        /// The manifest name of the model.
        model: String,
        /// The model file.
        path: PathBuf,
        /// ONNX Runtime's message.
        message: String,
    },
    /// A tensor given to or returned by a model has the wrong shape or type.
    #[error("model `{model}`: {message}")]
    Tensor {
        /// The manifest name of the model.
        model: String,
        /// Which tensor and what was expected.
        message: String,
    },
    /// ONNX Runtime failed while running a model.
    #[error("model `{model}`: run failed: {message}")]
    Run {
        /// The manifest name of the model.
        model: String,
        /// ONNX Runtime's message.
        message: String,
    },
}

/// What `densa info` reports about ONNX Runtime.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RuntimeStatus {
    /// The library file, when found.
    pub path: Option<PathBuf>,
    /// The library's version string (`1.31.1`), when it loaded.
    pub version: Option<String>,
    /// The ONNX Runtime API version ort needs (`1.<minor>`).
    pub required_api_minor: u32,
    /// Why it is not usable, when it is not.
    pub error: Option<String>,
}

fn site_packages_from_python() -> Option<PathBuf> {
    let out = std::process::Command::new("python3")
        .args([
            "-c",
            "import importlib.util as u, os; s = u.find_spec('onnxruntime'); \
             print(os.path.dirname(s.origin) if s and s.origin else '')",
        ])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    let text = String::from_utf8(out.stdout).ok()?;
    let dir = text.trim();
    (!dir.is_empty()).then(|| PathBuf::from(dir).join("capi"))
}

fn candidate_capi_dirs() -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    if let Some(d) = site_packages_from_python() {
        dirs.push(d);
    }
    let home = std::env::var_os("HOME").map(PathBuf::from);
    let mut roots: Vec<PathBuf> = vec!["/usr/lib".into(), "/usr/local/lib".into()];
    if let Some(h) = &home {
        roots.push(h.join(".local/lib"));
        if let Ok(entries) = std::fs::read_dir(h.join(".pyenv/versions")) {
            let mut versions: Vec<PathBuf> =
                entries.flatten().map(|e| e.path().join("lib")).collect();
            versions.sort();
            roots.extend(versions);
        }
    }
    for root in roots {
        let Ok(entries) = std::fs::read_dir(&root) else {
            continue;
        };
        let mut pys: Vec<PathBuf> = entries
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("python3"))
            })
            .collect();
        pys.sort();
        for py in pys {
            for sub in ["site-packages", "dist-packages"] {
                dirs.push(py.join(sub).join("onnxruntime/capi"));
            }
        }
    }
    dirs
}

fn library_in(dir: &Path) -> Option<PathBuf> {
    let mut libs: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with(LIB_PREFIX))
        })
        .collect();
    libs.sort();
    // Prefer the most specific name (libonnxruntime.so.1.31.1 over libonnxruntime.so).
    libs.pop()
}

/// Finds the ONNX Runtime shared library (see the module docs for the search order).
pub fn locate() -> Result<PathBuf, NetError> {
    if let Some(p) = std::env::var_os(ORT_DYLIB_ENV).filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(NetError::RuntimeLoad {
                path: p,
                message: format!("{ORT_DYLIB_ENV} names a file that does not exist"),
            })
        };
    }
    let dirs = candidate_capi_dirs();
    for d in &dirs {
        if let Some(lib) = library_in(d) {
            return Ok(lib);
        }
    }
    let mut searched: Vec<String> = vec![format!("${ORT_DYLIB_ENV}")];
    searched.extend(dirs.iter().take(4).map(|d| d.display().to_string()));
    Err(NetError::RuntimeNotFound {
        searched: searched.join(", "),
    })
}

static LOADED: OnceLock<Result<(PathBuf, String), NetError>> = OnceLock::new();

/// Loads ONNX Runtime once per process; returns the library path and its version string.
pub fn init() -> Result<(PathBuf, String), NetError> {
    LOADED
        .get_or_init(|| {
            let path = locate()?;
            let path = path.canonicalize().unwrap_or(path);
            // Loading the library is all this does; sessions build their environment later.
            let builder = ort::init_from(&path).map_err(|e| NetError::RuntimeLoad {
                path: path.clone(),
                message: e.to_string(),
            })?;
            drop(builder);
            let version = version_from_build_info(ort::info(), &path);
            Ok((path, version))
        })
        .clone()
}

/// The version from ORT's build string (`git-branch=rel-1.31.1`), else from the file name.
fn version_from_build_info(info: &str, path: &Path) -> String {
    if let Some(rest) = info.split("rel-").nth(1) {
        let v: String = rest
            .chars()
            .take_while(|c| c.is_ascii_digit() || *c == '.')
            .collect();
        if !v.is_empty() {
            return v;
        }
    }
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    name.strip_prefix(LIB_PREFIX)
        .map(|s| s.trim_start_matches('.').to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".into())
}

static ENVIRONMENT: OnceLock<Result<ort::environment::Environment, NetError>> = OnceLock::new();

/// The process-wide ONNX Runtime environment sessions are built in (loads the library first
/// with [`init`]).
pub fn environment() -> Result<ort::environment::Environment, NetError> {
    let (path, _) = init()?;
    ENVIRONMENT
        .get_or_init(|| {
            ort::environment::init()
                .with_name("densa")
                .build()
                .map_err(|e| NetError::RuntimeLoad {
                    path: path.clone(),
                    message: format!("creating the environment: {e}"),
                })
        })
        .clone()
}

/// The status `densa info` prints: found or not, version, and why not.
pub fn status() -> RuntimeStatus {
    let required_api_minor = ort::MINOR_VERSION;
    match init() {
        Ok((path, version)) => RuntimeStatus {
            path: Some(path),
            version: Some(version),
            required_api_minor,
            error: None,
        },
        Err(e) => RuntimeStatus {
            path: locate().ok(),
            version: None,
            required_api_minor,
            error: Some(e.to_string()),
        },
    }
}
