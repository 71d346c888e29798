//! The error type of the `gpu` module.

/// How to get a GPU adapter when none is found; part of [`GpuError::NoAdapter`]'s message.
pub const NO_ADAPTER_HINT: &str = "install a Vulkan driver (e.g. `apt install \
mesa-vulkan-drivers` for the lavapipe software adapter, then \
`export VK_DRIVER_FILES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json`), or run with \
`--backend cpu`";

/// Anything that goes wrong in the GPU backend.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter at all (no driver, or the instance found nothing).
    #[error("no GPU adapter found ({reason}); {hint}", hint = NO_ADAPTER_HINT)]
    NoAdapter {
        /// What wgpu reported.
        reason: String,
    },
    /// An adapter was requested by name but none matches.
    #[error(
        "no GPU adapter matches `{requested}` (from {source_name}); available: [{}]",
        available.join(", ")
    )]
    AdapterNotFound {
        /// The requested case-insensitive substring of the adapter name.
        requested: String,
        /// Where the request came from (`GpuOptions::adapter` or the `DENSA_ADAPTER` env var).
        source_name: String,
        /// `name (backend, device type)` of every adapter that exists.
        available: Vec<String>,
    },
    /// The adapter lacks features the caller requires.
    #[error("GPU adapter `{adapter}` lacks required features: {missing}")]
    MissingFeatures {
        /// Adapter name.
        adapter: String,
        /// The missing features, as wgpu names them.
        missing: String,
    },
    /// `request_device` failed.
    #[error("could not open a device on GPU adapter `{adapter}`: {source}")]
    RequestDevice {
        /// Adapter name.
        adapter: String,
        /// wgpu's error.
        source: wgpu::RequestDeviceError,
    },
    /// A shader failed to parse or validate (naga), or the device rejected it.
    #[error("shader `{file}`: {message}")]
    Shader {
        /// The shader file, relative to `shaders/`.
        file: String,
        /// The parse / validation report (with source location when naga gives one).
        message: String,
    },
    /// A kernel's declared bindings do not match what its entry point uses.
    #[error("kernel `{kernel}`: declared bindings do not match shader `{file}`: {message}")]
    BindingMismatch {
        /// `file:entry` of the kernel.
        kernel: String,
        /// The shader file.
        file: String,
        /// What differs.
        message: String,
    },
    /// wgpu reported a validation or out-of-memory error for an operation.
    #[error("GPU operation `{label}` failed: {message}")]
    Validation {
        /// The label of the object or operation.
        label: String,
        /// wgpu's report.
        message: String,
    },
    /// Mapping a buffer for readback failed, or waiting for the device failed.
    #[error("reading back GPU buffer `{label}` failed: {message}")]
    Readback {
        /// The buffer label.
        label: String,
        /// What failed.
        message: String,
    },
    /// A buffer is larger than the device allows for one binding or one buffer.
    #[error(
        "GPU buffer `{label}` needs {size_bytes} bytes, over the device's {limit_name} of \
         {limit_bytes} bytes; use smaller chunks or `--backend cpu`"
    )]
    BufferTooLarge {
        /// The buffer label.
        label: String,
        /// Requested size.
        size_bytes: u64,
        /// Which limit (`max_storage_buffer_binding_size`, ...).
        limit_name: &'static str,
        /// The limit's value.
        limit_bytes: u64,
    },
    /// A write or bind did not match the buffer's length.
    #[error("GPU buffer `{label}`: expected {expected} elements, got {got}")]
    LengthMismatch {
        /// The buffer label.
        label: String,
        /// The buffer length.
        expected: usize,
        /// The given length.
        got: usize,
    },
    /// A dispatch needs more workgroups than the device allows.
    #[error(
        "dispatch of {items} items in workgroups of {workgroup_size} needs {workgroups} \
         workgroups, over max_compute_workgroups_per_dimension = {limit}{extra}"
    )]
    DispatchTooLarge {
        /// Work items requested.
        items: u64,
        /// Items per workgroup.
        workgroup_size: u32,
        /// Workgroups needed (per dimension, after any 2D split).
        workgroups: u64,
        /// The device limit.
        limit: u32,
        /// Extra context (e.g. "even split over x and y").
        extra: &'static str,
    },
    /// An unknown `--backend` value.
    #[error("unknown backend `{value}`: expected one of auto, gpu, cpu")]
    UnknownBackend {
        /// The value given.
        value: String,
    },
}
