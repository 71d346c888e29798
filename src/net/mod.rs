//! Networks through ONNX Runtime (`ort`, loaded dynamically at run time).
//!
//! densa never links ONNX Runtime at build time: the shared library is found at run time
//! ([`runtime::locate`]) from `ORT_DYLIB_PATH` or from an installed `onnxruntime` Python wheel,
//! so a machine without it still builds, runs every non-network path, and gets a clear error
//! (never a panic) when a network is asked for.

pub mod runtime;

pub use runtime::{NetError, RuntimeStatus};
