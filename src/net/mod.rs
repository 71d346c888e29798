//! Networks through ONNX Runtime (`ort`, loaded dynamically at run time).
//!
//! densa never links ONNX Runtime at build time: the shared library is found at run time
//! ([`runtime::locate`]) from `ORT_DYLIB_PATH` or from an installed `onnxruntime` Python wheel,
//! so a machine without it still builds, runs every non-network path, and gets a clear error
//! (never a panic) when a network is asked for.
//!
//! - [`manifest`]: `manifest.toml`, one `[[model]]` per model (file, I/O contract,
//!   normalisation, licence, sha256); [`session`]: sessions checked against it, with a choice
//!   of execution provider; [`tensor`]: HWC u8 → normalised NCHW and grid layouts.
//! - DROID-SLAM's networks (DROID-SLAM §3.1–3.2): [`fnet`] (features for correlation),
//!   [`cnet`] (hidden-state init and context), [`update`] (ConvGRU step with the pooling
//!   across edges that share a source frame inside the model); [`droid`] opens all three from
//!   a weights folder written by `tools/droid_export/droid_export.py`. The engine's learned
//!   operator is [`crate::update::learned`]; `densa bench net` is [`crate::app::bench::net`].

pub mod cnet;
pub mod droid;
pub mod fnet;
pub mod manifest;
pub mod runtime;
pub mod session;
pub mod tensor;
pub mod update;

pub use cnet::{ContextMaps, ContextNet};
pub use droid::DroidNetworks;
pub use fnet::{FeatureMaps, FeatureNet};
pub use manifest::{DType, Dim, Manifest, ModelEntry, Normalization, TensorSpec};
pub use runtime::{NetError, RuntimeStatus};
pub use session::{ExecutionProvider, NetSession, SessionOptions, Tensor, TensorInput};
pub use update::{UpdateNet, UpdateNetInput};
