//! ONNX Runtime sessions checked against their manifest entry ([`super::manifest`]).
//!
//! ## Opening a model ([`NetSession::open`])
//! 1. ONNX Runtime is loaded ([`super::runtime::environment`]); a missing library is
//!    [`NetError::RuntimeNotFound`].
//! 2. The file is read (missing → [`NetError::ModelFile`]) and, when the entry has a `sha256`,
//!    its digest is compared ([`NetError::Checksum`]).
//! 3. The session is built with the chosen [`ExecutionProvider`]. **A provider other than
//!    `cpu` that this ONNX Runtime build lacks is an error, never a silent fallback**
//!    ([`NetError::Provider`], listing the providers the build has); a provider that is in
//!    the build but fails to register (no device, missing CUDA libraries) is an error too.
//!    ONNX Runtime may still place single operators the provider cannot run on the CPU; that
//!    is its normal partitioning, not a fallback of the session.
//! 4. The model's inputs and outputs are checked against the entry, in order: the same names
//!    (a missing, extra or renamed tensor is named), the same rank, the same dtype, and every
//!    dimension the manifest fixes must be fixed to the same size (or dynamic) in the model
//!    ([`NetError::Signature`]).
//!
//! ## Running ([`NetSession::run`])
//! Inputs are f32 or i64 buffers with their shapes ([`TensorInput`]), given in the manifest's
//! order; each is checked against its spec (rank, fixed dims, and named dims that must agree
//! across the inputs of one call) before ONNX Runtime sees it. Outputs come back as f32
//! [`Tensor`]s in the manifest's order. f16 tensors are declared and checked at load, but
//! `run` exchanges only f32 and i64 (an f16 tensor at run time is a [`NetError::Tensor`]).

use super::NetError;
use super::manifest::{DType, Dim, Manifest, ModelEntry, TensorSpec, sha256_hex};
use ort::ep::ExecutionProvider as _;
use ort::session::{Session, SessionInputValue};
use ort::value::{TensorElementType, TensorRef, ValueType};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Where a session runs.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum ExecutionProvider {
    /// ONNX Runtime's CPU provider (always present).
    #[default]
    Cpu,
    /// NVIDIA CUDA (onnxruntime-gpu builds).
    Cuda,
    /// NVIDIA TensorRT (onnxruntime-gpu builds with TensorRT).
    TensorRt,
    /// Apple CoreML (macOS builds).
    CoreMl,
    /// DirectML (Windows builds).
    DirectMl,
}

/// Every provider, in the order `densa info` lists them.
pub const PROVIDERS: [ExecutionProvider; 5] = [
    ExecutionProvider::Cpu,
    ExecutionProvider::Cuda,
    ExecutionProvider::TensorRt,
    ExecutionProvider::CoreMl,
    ExecutionProvider::DirectMl,
];

impl ExecutionProvider {
    /// The name used on the command line and in configs.
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Cpu => "cpu",
            Self::Cuda => "cuda",
            Self::TensorRt => "tensorrt",
            Self::CoreMl => "coreml",
            Self::DirectMl => "directml",
        }
    }

    /// Whether the loaded ONNX Runtime build has this provider (loads the library).
    pub fn is_available(&self) -> Result<bool, NetError> {
        super::runtime::init()?;
        let r = match self {
            Self::Cpu => return Ok(true),
            Self::Cuda => ort::ep::CUDA::is_available(),
            Self::TensorRt => ort::ep::TensorRT::is_available(),
            Self::CoreMl => ort::ep::CoreML::is_available(),
            Self::DirectMl => ort::ep::DirectML::is_available(),
        };
        r.map_err(|e| NetError::Provider {
            provider: self.as_str().into(),
            message: format!("cannot query the build: {e}"),
            available: String::from("?"),
        })
    }

    fn dispatch(&self) -> Option<ort::ep::ExecutionProviderDispatch> {
        match self {
            Self::Cpu => None,
            Self::Cuda => Some(ort::ep::CUDA::default().build()),
            Self::TensorRt => Some(ort::ep::TensorRT::default().build()),
            Self::CoreMl => Some(ort::ep::CoreML::default().build()),
            Self::DirectMl => Some(ort::ep::DirectML::default().build()),
        }
        .map(|d| d.error_on_failure())
    }
}

impl std::str::FromStr for ExecutionProvider {
    type Err = NetError;
    fn from_str(s: &str) -> Result<Self, NetError> {
        PROVIDERS
            .into_iter()
            .find(|p| p.as_str() == s.trim().to_ascii_lowercase())
            .ok_or_else(|| NetError::Provider {
                provider: s.into(),
                message: "unknown provider: expected cpu, cuda, tensorrt, coreml or directml"
                    .into(),
                available: available_providers(),
            })
    }
}

/// The providers of the loaded ONNX Runtime build, joined for display (`cpu, cuda`).
pub fn available_providers() -> String {
    PROVIDERS
        .iter()
        .filter(|p| p.is_available().unwrap_or(false))
        .map(|p| p.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

/// How to open a session.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SessionOptions {
    /// The execution provider (default CPU).
    pub provider: ExecutionProvider,
    /// Threads inside one operator; `None` lets ONNX Runtime choose (all cores).
    pub intra_threads: Option<usize>,
}

/// An f32 tensor: row-major values and their shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Sizes, outermost first.
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values, row-major.
    pub data: Vec<f32>,
}

impl Tensor {
    /// A tensor from parts; `None` when the sizes disagree.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Option<Self> {
        (shape.iter().product::<usize>() == data.len()).then_some(Self { shape, data })
    }
}

/// An input buffer for [`NetSession::run`].
#[derive(Clone, Copy, Debug)]
pub enum TensorInput<'a> {
    /// f32 values with their shape.
    F32 {
        /// Sizes, outermost first.
        shape: &'a [usize],
        /// Row-major values.
        data: &'a [f32],
    },
    /// i64 values with their shape (indices).
    I64 {
        /// Sizes, outermost first.
        shape: &'a [usize],
        /// Row-major values.
        data: &'a [i64],
    },
}

impl TensorInput<'_> {
    fn shape(&self) -> &[usize] {
        match self {
            Self::F32 { shape, .. } | Self::I64 { shape, .. } => shape,
        }
    }
    fn len(&self) -> usize {
        match self {
            Self::F32 { data, .. } => data.len(),
            Self::I64 { data, .. } => data.len(),
        }
    }
    fn dtype(&self) -> DType {
        match self {
            Self::F32 { .. } => DType::F32,
            Self::I64 { .. } => DType::I64,
        }
    }
}

/// An open model whose signature matches its manifest entry.
pub struct NetSession {
    session: Session,
    entry: ModelEntry,
    path: PathBuf,
    provider: ExecutionProvider,
}

impl std::fmt::Debug for NetSession {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NetSession")
            .field("model", &self.entry.name)
            .field("path", &self.path)
            .field("provider", &self.provider)
            .finish()
    }
}

fn element_dtype(t: TensorElementType) -> Option<DType> {
    match t {
        TensorElementType::Float32 => Some(DType::F32),
        TensorElementType::Float16 => Some(DType::F16),
        TensorElementType::Int64 => Some(DType::I64),
        _ => None,
    }
}

impl NetSession {
    /// Opens the manifest's model `name` (see the module docs for every check).
    pub fn open(
        manifest: &Manifest,
        name: &str,
        options: &SessionOptions,
    ) -> Result<Self, NetError> {
        let entry = manifest.model(name)?;
        Self::open_entry(entry, &manifest.model_path(entry), options)
    }

    /// Opens `path` as the model `entry` describes.
    pub fn open_entry(
        entry: &ModelEntry,
        path: &Path,
        options: &SessionOptions,
    ) -> Result<Self, NetError> {
        let env = super::runtime::environment()?;
        let model = entry.name.clone();
        let bytes = crate::fsutil::read_regular(path).map_err(|e| NetError::ModelFile {
            model: model.clone(),
            path: path.to_path_buf(),
            message: format!("cannot read it: {e}"),
        })?;
        if let Some(expected) = &entry.sha256 {
            let actual = sha256_hex(&bytes);
            if !actual.eq_ignore_ascii_case(expected) {
                return Err(NetError::Checksum {
                    model,
                    path: path.to_path_buf(),
                    expected: expected.to_ascii_lowercase(),
                    actual,
                });
            }
        }
        let session_err = |message: String| NetError::Session {
            model: model.clone(),
            path: path.to_path_buf(),
            message,
        };
        let mut builder = Session::builder(&env).map_err(|e| session_err(e.to_string()))?;
        if let Some(n) = options.intra_threads {
            builder = builder
                .with_intra_threads(n)
                .map_err(|e| session_err(e.to_string()))?;
        }
        if let Some(dispatch) = options.provider.dispatch() {
            let provider = options.provider.as_str().to_string();
            if !options.provider.is_available()? {
                return Err(NetError::Provider {
                    provider,
                    message: "not in this ONNX Runtime build".into(),
                    available: available_providers(),
                });
            }
            builder =
                builder
                    .with_execution_providers([dispatch])
                    .map_err(|e| NetError::Provider {
                        provider,
                        message: format!("failed to register: {e}"),
                        available: available_providers(),
                    })?;
        }
        let session = builder
            .commit_from_memory(&bytes)
            .map_err(|e| session_err(e.to_string()))?;
        let s = Self {
            session,
            entry: entry.clone(),
            path: path.to_path_buf(),
            provider: options.provider,
        };
        s.check_signature()?;
        Ok(s)
    }

    fn check_signature(&self) -> Result<(), NetError> {
        let sides = [
            ("input", &self.entry.inputs, self.session.inputs()),
            ("output", &self.entry.outputs, self.session.outputs()),
        ];
        for (side, specs, outlets) in sides {
            let err = |tensor: &str, message: String| NetError::Signature {
                model: self.entry.name.clone(),
                path: self.path.clone(),
                side,
                tensor: tensor.into(),
                message,
            };
            let names: Vec<&str> = outlets.iter().map(|o| o.name()).collect();
            for spec in specs.iter() {
                let Some(outlet) = outlets.iter().find(|o| o.name() == spec.name) else {
                    return Err(err(
                        &spec.name,
                        format!("not in the model (its {side}s: {})", names.join(", ")),
                    ));
                };
                let ValueType::Tensor { ty, shape, .. } = outlet.dtype() else {
                    return Err(err(
                        &spec.name,
                        format!("is not a tensor: {}", outlet.dtype()),
                    ));
                };
                if shape.len() != spec.shape.len() {
                    return Err(err(
                        &spec.name,
                        format!(
                            "rank {} in the model, the manifest expects rank {} {}",
                            shape.len(),
                            spec.shape.len(),
                            spec.shape_string()
                        ),
                    ));
                }
                let dtype = element_dtype(*ty);
                if dtype != Some(spec.dtype) {
                    return Err(err(
                        &spec.name,
                        format!(
                            "dtype {ty} in the model, the manifest expects {}",
                            spec.dtype.as_str()
                        ),
                    ));
                }
                for (k, (d, m)) in spec.shape.iter().zip(shape.iter()).enumerate() {
                    if let Some(n) = d.fixed()
                        && *m >= 0
                        && *m as usize != n
                    {
                        return Err(err(
                            &spec.name,
                            format!("dimension {k} is {m} in the model, the manifest fixes {n}"),
                        ));
                    }
                }
            }
            if let Some(extra) = outlets
                .iter()
                .find(|o| !specs.iter().any(|s| s.name == o.name()))
            {
                return Err(err(
                    extra.name(),
                    "is in the model but not declared in the manifest".into(),
                ));
            }
        }
        Ok(())
    }

    /// The manifest entry the model was checked against.
    pub fn entry(&self) -> &ModelEntry {
        &self.entry
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The provider the session runs on.
    pub fn provider(&self) -> ExecutionProvider {
        self.provider
    }

    fn tensor_err(&self, message: String) -> NetError {
        NetError::Tensor {
            model: self.entry.name.clone(),
            message,
        }
    }

    fn check_input(
        &self,
        spec: &TensorSpec,
        input: &TensorInput<'_>,
        named: &mut BTreeMap<String, usize>,
    ) -> Result<(), NetError> {
        let shape = input.shape();
        let what = format!(
            "input `{}` of shape {shape:?}, expected {} {}",
            spec.name,
            spec.dtype.as_str(),
            spec.shape_string()
        );
        if input.dtype() != spec.dtype {
            return Err(self.tensor_err(format!("{what}, got {}", input.dtype().as_str())));
        }
        if shape.iter().product::<usize>() != input.len() {
            return Err(self.tensor_err(format!("{what}: it holds {} values", input.len())));
        }
        if shape.len() != spec.shape.len() {
            return Err(self.tensor_err(format!("{what}: wrong rank")));
        }
        for (d, &n) in spec.shape.iter().zip(shape) {
            match d {
                Dim::Fixed(f) if *f >= 0 && *f as usize != n => {
                    return Err(self.tensor_err(format!("{what}: {n} where {f} is fixed")));
                }
                Dim::Named(name) => {
                    let prev = *named.entry(name.clone()).or_insert(n);
                    if prev != n {
                        return Err(self.tensor_err(format!(
                            "{what}: `{name}` is {n} here but {prev} in an earlier input"
                        )));
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// Runs the model on `inputs` (one per declared input, in the manifest's order) and
    /// returns its outputs in the manifest's order.
    pub fn run(&mut self, inputs: &[TensorInput<'_>]) -> Result<Vec<Tensor>, NetError> {
        if inputs.len() != self.entry.inputs.len() {
            return Err(self.tensor_err(format!(
                "{} inputs given, the manifest declares {}",
                inputs.len(),
                self.entry.inputs.len()
            )));
        }
        let mut named = BTreeMap::new();
        for (spec, input) in self.entry.inputs.iter().zip(inputs) {
            self.check_input(spec, input, &mut named)?;
        }
        let model = self.entry.name.clone();
        let run_err = |e: ort::Error| NetError::Run {
            model: model.clone(),
            message: e.to_string(),
        };
        let mut values: Vec<(Cow<'_, str>, SessionInputValue<'_>)> = Vec::new();
        for (spec, input) in self.entry.inputs.iter().zip(inputs) {
            let value: SessionInputValue<'_> = match input {
                TensorInput::F32 { shape, data } => {
                    TensorRef::from_array_view((shape.to_vec(), *data))
                        .map_err(run_err)?
                        .into()
                }
                TensorInput::I64 { shape, data } => {
                    TensorRef::from_array_view((shape.to_vec(), *data))
                        .map_err(run_err)?
                        .into()
                }
            };
            values.push((Cow::Owned(spec.name.clone()), value));
        }
        let outputs = self.session.run(values).map_err(run_err)?;
        let mut result = Vec::with_capacity(self.entry.outputs.len());
        for spec in &self.entry.outputs {
            let Some(value) = outputs.get(&spec.name) else {
                return Err(NetError::Run {
                    model: model.clone(),
                    message: format!("output `{}` missing from the run", spec.name),
                });
            };
            let (shape, data) =
                value
                    .try_extract_tensor::<f32>()
                    .map_err(|e| NetError::Tensor {
                        model: model.clone(),
                        message: format!("output `{}`: expected f32: {e}", spec.name),
                    })?;
            let shape: Vec<usize> = shape.iter().map(|&d| d.max(0) as usize).collect();
            result.push(Tensor {
                shape,
                data: data.to_vec(),
            });
        }
        Ok(result)
    }
}
