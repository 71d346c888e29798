//! The model manifest, `models/manifest.toml`: one `[[model]]` table per ONNX model.
//!
//! ## Format
//! ```toml
//! [[model]]
//! name = "droid_fnet"            # unique; what code asks for
//! file = "droid_fnet.onnx"       # relative to the manifest's folder
//! licence = "BSD-3-Clause"       # of the weights (and the architecture)
//! sha256 = "9f2c…"               # optional; 64 hex digits, checked when the model opens
//! opset = 17                     # optional, informational
//! notes = "…"                    # optional, free text
//!
//! [model.normalization]          # optional: x = (scale · u8 − mean[c]) / std[c]
//! scale = 0.00392156862745098    # 1/255
//! mean = [0.485, 0.456, 0.406]   # per channel, RGB order
//! std = [0.229, 0.224, 0.225]
//!
//! [[model.inputs]]               # in the model's order
//! name = "image"
//! dtype = "f32"                  # f32 | f16 | i64
//! shape = ["batch", 3, "height", "width"]   # a number is fixed; a name or -1 is dynamic
//!
//! [[model.outputs]]
//! name = "fmap"
//! dtype = "f32"
//! shape = ["batch", 128, "h8", "w8"]
//!
//! [model.meta]                   # optional: the model's own contract (free-form table)
//! stride = 8
//! ```
//!
//! Dynamic dimensions with the same name must agree between the tensors given to one run
//! ([`crate::net::session::NetSession::run`] checks it). Unknown keys are an error (typos
//! would otherwise be ignored); model-specific facts go into `meta`.

use super::NetError;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The manifest's file name inside a model folder.
pub const MANIFEST_FILE: &str = "manifest.toml";
/// Hex digits of a SHA-256 digest.
const SHA256_HEX_LEN: usize = 64;

/// A tensor element type.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    /// 32-bit float.
    F32,
    /// 16-bit float (IEEE half).
    F16,
    /// 64-bit signed integer (indices).
    I64,
}

impl DType {
    /// The manifest spelling (`f32`, `f16`, `i64`).
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
            Self::I64 => "i64",
        }
    }
}

/// One dimension of a declared shape.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Dim {
    /// A fixed size, or `-1` for an anonymous dynamic dimension.
    Fixed(i64),
    /// A named dynamic dimension (`"batch"`, `"height"`).
    Named(String),
}

impl Dim {
    /// The fixed size, when there is one.
    pub fn fixed(&self) -> Option<usize> {
        match self {
            Self::Fixed(n) if *n >= 0 => Some(*n as usize),
            _ => None,
        }
    }
}

impl std::fmt::Display for Dim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Fixed(n) => write!(f, "{n}"),
            Self::Named(s) => write!(f, "{s}"),
        }
    }
}

/// A declared input or output.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TensorSpec {
    /// The tensor's name in the ONNX graph.
    pub name: String,
    /// Element type.
    pub dtype: DType,
    /// Shape; its length is the rank.
    pub shape: Vec<Dim>,
}

impl TensorSpec {
    /// The shape for display: `[batch, 3, height, width]`.
    pub fn shape_string(&self) -> String {
        let dims: Vec<String> = self.shape.iter().map(Dim::to_string).collect();
        format!("[{}]", dims.join(", "))
    }
}

/// Input normalisation: `x = (scale · v − mean[c]) / std[c]` per channel `c`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    /// Multiplier applied to the raw value first (`1/255` for u8 images).
    #[serde(default = "unit_scale")]
    pub scale: f32,
    /// Per-channel mean (after `scale`).
    pub mean: Vec<f32>,
    /// Per-channel standard deviation (after `scale`), all `> 0`.
    pub std: Vec<f32>,
}

fn unit_scale() -> f32 {
    1.0
}

/// One model of the manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelEntry {
    /// Unique name code asks for.
    pub name: String,
    /// The ONNX file, relative to the manifest's folder.
    pub file: PathBuf,
    /// Licence of the weights (and architecture).
    pub licence: String,
    /// SHA-256 of the file (lowercase hex), checked at load when given.
    #[serde(default)]
    pub sha256: Option<String>,
    /// ONNX opset the file was exported with (informational).
    #[serde(default)]
    pub opset: Option<u32>,
    /// Free-text notes (how it was produced).
    #[serde(default)]
    pub notes: Option<String>,
    /// Input normalisation, for image inputs.
    #[serde(default)]
    pub normalization: Option<Normalization>,
    /// Declared inputs, in the model's order.
    pub inputs: Vec<TensorSpec>,
    /// Declared outputs, in the model's order.
    pub outputs: Vec<TensorSpec>,
    /// Model-specific contract (free-form).
    #[serde(default)]
    pub meta: toml::Table,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ManifestFile {
    #[serde(default)]
    model: Vec<ModelEntry>,
}

/// A parsed, validated manifest.
#[derive(Clone, Debug, PartialEq)]
pub struct Manifest {
    /// The manifest file it was read from.
    pub path: PathBuf,
    /// Its models, in file order.
    pub models: Vec<ModelEntry>,
}

impl Manifest {
    /// Reads `path`: a manifest file, or a folder holding [`MANIFEST_FILE`].
    pub fn load(path: &Path) -> Result<Self, NetError> {
        let file = if path.is_dir() {
            path.join(MANIFEST_FILE)
        } else {
            path.to_path_buf()
        };
        let text =
            crate::fsutil::read_regular_to_string(&file).map_err(|e| NetError::Manifest {
                path: file.clone(),
                message: format!("cannot read it: {e}"),
            })?;
        Self::parse(&text, &file)
    }

    /// Parses manifest text; `path` names the file in errors and anchors relative `file`s.
    pub fn parse(text: &str, path: &Path) -> Result<Self, NetError> {
        let bad = |message: String| NetError::Manifest {
            path: path.to_path_buf(),
            message,
        };
        let parsed: ManifestFile =
            toml::from_str(text).map_err(|e| bad(format!("not a valid manifest: {e}")))?;
        let manifest = Self {
            path: path.to_path_buf(),
            models: parsed.model,
        };
        manifest.validate().map_err(bad)?;
        Ok(manifest)
    }

    fn validate(&self) -> Result<(), String> {
        let mut names = std::collections::BTreeSet::new();
        for (k, m) in self.models.iter().enumerate() {
            let at = format!("model[{k}]");
            if m.name.trim().is_empty() {
                return Err(format!("{at}.name: expected a non-empty name"));
            }
            if !names.insert(m.name.as_str()) {
                return Err(format!("{at}.name: `{}` appears twice", m.name));
            }
            let at = format!("model `{}`", m.name);
            if m.file.as_os_str().is_empty() || m.file.is_absolute() {
                return Err(format!(
                    "{at}.file: expected a path relative to the manifest, got `{}`",
                    m.file.display()
                ));
            }
            if let Some(h) = &m.sha256
                && (h.len() != SHA256_HEX_LEN || !h.chars().all(|c| c.is_ascii_hexdigit()))
            {
                return Err(format!(
                    "{at}.sha256: expected {SHA256_HEX_LEN} hex digits, got `{h}`"
                ));
            }
            if let Some(n) = &m.normalization {
                if n.mean.len() != n.std.len() || n.mean.is_empty() {
                    return Err(format!(
                        "{at}.normalization: expected mean and std of the same non-zero \
                         length, got {} and {}",
                        n.mean.len(),
                        n.std.len()
                    ));
                }
                let positive = |v: f32| v.is_finite() && v > 0.0;
                let ok = n.std.iter().all(|s| positive(*s))
                    && n.mean.iter().all(|v| v.is_finite())
                    && positive(n.scale);
                if !ok {
                    return Err(format!(
                        "{at}.normalization: expected finite values with std > 0 and scale > 0"
                    ));
                }
            }
            for (side, specs) in [("inputs", &m.inputs), ("outputs", &m.outputs)] {
                if specs.is_empty() {
                    return Err(format!("{at}.{side}: expected at least one tensor"));
                }
                let mut seen = std::collections::BTreeSet::new();
                for s in specs {
                    if !seen.insert(s.name.as_str()) {
                        return Err(format!("{at}.{side}: `{}` appears twice", s.name));
                    }
                    if let Some(d) = s
                        .shape
                        .iter()
                        .find(|d| matches!(d, Dim::Fixed(n) if *n < -1))
                    {
                        return Err(format!(
                            "{at}.{side}.{}.shape: expected sizes >= 0, -1 or names, got {d}",
                            s.name
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    /// The folder relative model files are resolved against.
    pub fn dir(&self) -> &Path {
        self.path.parent().unwrap_or_else(|| Path::new("."))
    }

    /// The entry called `name`.
    pub fn model(&self, name: &str) -> Result<&ModelEntry, NetError> {
        self.models
            .iter()
            .find(|m| m.name == name)
            .ok_or_else(|| NetError::Manifest {
                path: self.path.clone(),
                message: format!(
                    "no model named `{name}` (it has: {})",
                    self.models
                        .iter()
                        .map(|m| m.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            })
    }

    /// The file of `entry`, resolved against the manifest's folder.
    pub fn model_path(&self, entry: &ModelEntry) -> PathBuf {
        self.dir().join(&entry.file)
    }
}

/// Lowercase hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    let digest = sha2::Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
[[model]]
name = "a"
file = "a.onnx"
licence = "MIT"
[model.normalization]
scale = 0.5
mean = [0.1, 0.2, 0.3]
std = [1.0, 2.0, 3.0]
[[model.inputs]]
name = "x"
dtype = "f32"
shape = ["batch", 3, -1, "w"]
[[model.outputs]]
name = "y"
dtype = "i64"
shape = [4]
[model.meta]
stride = 8
"#;

    #[test]
    fn parses_dims_dtypes_and_meta() {
        let m = Manifest::parse(GOOD, Path::new("/m/manifest.toml")).unwrap();
        let e = m.model("a").unwrap();
        assert_eq!(e.inputs[0].shape[0], Dim::Named("batch".into()));
        assert_eq!(e.inputs[0].shape[1].fixed(), Some(3));
        assert_eq!(e.inputs[0].shape[2].fixed(), None);
        assert_eq!(e.outputs[0].dtype, DType::I64);
        assert_eq!(e.meta.get("stride").and_then(|v| v.as_integer()), Some(8));
        assert_eq!(m.model_path(e), Path::new("/m/a.onnx"));
        assert_eq!(e.inputs[0].shape_string(), "[batch, 3, -1, w]");
    }

    #[test]
    fn bad_fields_are_named() {
        let cases = [
            (GOOD.replace("dtype = \"f32\"", "dtype = \"f64\""), "f64"),
            (
                GOOD.replace("std = [1.0, 2.0, 3.0]", "std = [1.0]"),
                "normalization",
            ),
            (
                GOOD.replace("std = [1.0, 2.0, 3.0]", "std = [1.0, 0.0, 1.0]"),
                "std > 0",
            ),
            (
                GOOD.replace("licence = \"MIT\"", "licence = \"MIT\"\nsha256 = \"xyz\""),
                "sha256",
            ),
            (
                GOOD.replace("file = \"a.onnx\"", "file = \"/abs.onnx\""),
                "file",
            ),
            (
                GOOD.replace("licence = \"MIT\"", "licence = \"MIT\"\nlicense = \"x\""),
                "license",
            ),
            (
                format!("{GOOD}{}", GOOD.replace("[model.meta]\nstride = 8", "")),
                "twice",
            ),
            (GOOD.replace("shape = [4]", "shape = [-3]"), "-3"),
        ];
        for (text, needle) in cases {
            let err = Manifest::parse(&text, Path::new("m.toml"))
                .unwrap_err()
                .to_string();
            assert!(err.contains(needle), "`{needle}` not in: {err}");
            assert!(err.contains("m.toml"), "{err}");
        }
        let err = Manifest::parse(GOOD, Path::new("m.toml"))
            .unwrap()
            .model("b")
            .unwrap_err()
            .to_string();
        assert!(err.contains("`b`") && err.contains("a"), "{err}");
    }

    #[test]
    fn the_repository_manifest_is_valid() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/manifest.toml");
        let m = Manifest::load(&path).unwrap();
        for name in ["droid_fnet", "droid_cnet", "droid_update"] {
            assert!(m.model(name).is_ok(), "{name}");
        }
    }

    #[test]
    fn sha256_of_known_text() {
        // FIPS 180-2 example "abc".
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
