//! GPU context: instance, adapter, device and queue; adapter listing; backend selection.
//!
//! - Adapter choice: [`GpuOptions::adapter`] (a case-insensitive substring of the adapter
//!   name), else the env var [`ADAPTER_ENV`] (`DENSA_ADAPTER`), else wgpu's choice for
//!   [`GpuOptions::power_preference`]. wgpu's own `WGPU_BACKEND` env var still restricts the
//!   backends searched.
//! - Features: [`GpuOptions::required_features`] must all be present (else
//!   [`GpuError::MissingFeatures`]); [`GpuOptions::optional_features`] (by default
//!   [`OPTIONAL_FEATURES`]: timestamps, f16, subgroups) are enabled when the adapter has them.
//! - Limits: the adapter's full limits by default ([`LimitsRequest::Adapter`]), so storage
//!   bindings may be as large as the hardware allows (lavapipe: 128 MiB).
//! - Backend selection: [`BackendRequest`] `auto | gpu | cpu` is resolved by
//!   [`resolve_backend`]; `auto` falls back to the CPU backend with a warning.
//!
//! Errors the device reports outside an error scope are logged with `tracing::error!` instead of
//! wgpu's default panic; kernel dispatch and buffer creation use error scopes
//! ([`GpuContext::scoped`]), so they come back as [`GpuError::Validation`].

use super::error::GpuError;
use super::shaders::Kernels;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

/// Env var naming the adapter (case-insensitive substring) when [`GpuOptions::adapter`] is None.
pub const ADAPTER_ENV: &str = "DENSA_ADAPTER";

/// Features enabled when the adapter has them: GPU timestamps (benches, [`super::GpuTimer`]),
/// f16 arithmetic and subgroup operations (reductions).
pub const OPTIONAL_FEATURES: wgpu::Features = wgpu::Features::TIMESTAMP_QUERY
    .union(wgpu::Features::SHADER_F16)
    .union(wgpu::Features::SUBGROUP);

/// Which device limits to request.
// Built once per context; boxing the large variant would only complicate construction.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, Default)]
pub enum LimitsRequest {
    /// The adapter's full limits (`adapter.limits()`).
    #[default]
    Adapter,
    /// `wgpu::Limits::downlevel_defaults()`: what every adapter offers.
    Downlevel,
    /// Explicit limits (must not exceed the adapter's).
    Custom(wgpu::Limits),
}

/// How to create a [`GpuContext`].
#[derive(Clone, Debug)]
pub struct GpuOptions {
    /// Case-insensitive substring of the adapter name; None: env [`ADAPTER_ENV`], else wgpu's
    /// default choice.
    pub adapter: Option<String>,
    /// Power preference when wgpu chooses.
    pub power_preference: wgpu::PowerPreference,
    /// Features the caller cannot do without.
    pub required_features: wgpu::Features,
    /// Features enabled when present (default [`OPTIONAL_FEATURES`]).
    pub optional_features: wgpu::Features,
    /// Device limits (default: the adapter's full limits).
    pub limits: LimitsRequest,
}

impl Default for GpuOptions {
    fn default() -> Self {
        Self {
            adapter: None,
            power_preference: wgpu::PowerPreference::HighPerformance,
            required_features: wgpu::Features::empty(),
            optional_features: OPTIONAL_FEATURES,
            limits: LimitsRequest::Adapter,
        }
    }
}

/// A description of one adapter, for `densa info` and logs.
#[derive(Clone, Debug, Serialize)]
pub struct AdapterReport {
    /// Adapter name, e.g. `llvmpipe (LLVM 15.0.7, 256 bits)`.
    pub name: String,
    /// `vulkan`, `metal`, `dx12`, `gl`, ...
    pub backend: String,
    /// `DiscreteGpu`, `IntegratedGpu`, `Cpu`, ...
    pub device_type: String,
    /// Driver name.
    pub driver: String,
    /// Driver version / details.
    pub driver_info: String,
    /// PCI vendor id.
    pub vendor_id: u32,
    /// PCI device id.
    pub device_id: u32,
    /// Every supported feature, as wgpu names them.
    pub features: Vec<String>,
    /// Largest storage buffer binding, bytes.
    pub max_storage_buffer_binding_size: u64,
    /// Largest buffer, bytes.
    pub max_buffer_size: u64,
    /// Workgroup shared memory, bytes.
    pub max_compute_workgroup_storage_size: u32,
    /// Invocations per workgroup.
    pub max_compute_invocations_per_workgroup: u32,
    /// Workgroup size limit along x.
    pub max_compute_workgroup_size_x: u32,
    /// Workgroup size limit along y.
    pub max_compute_workgroup_size_y: u32,
    /// Workgroup size limit along z.
    pub max_compute_workgroup_size_z: u32,
    /// Workgroups per dispatch dimension.
    pub max_compute_workgroups_per_dimension: u32,
    /// Storage buffers per shader stage.
    pub max_storage_buffers_per_shader_stage: u32,
    /// Smallest subgroup size (None without `SUBGROUP`).
    pub subgroup_min_size: Option<u32>,
    /// Largest subgroup size (None without `SUBGROUP`).
    pub subgroup_max_size: Option<u32>,
}

impl AdapterReport {
    /// Describes an adapter.
    pub fn from_adapter(adapter: &wgpu::Adapter) -> Self {
        let info = adapter.get_info();
        let features = adapter.features();
        let limits = adapter.limits();
        let has_subgroup = features.contains(wgpu::Features::SUBGROUP);
        Self {
            name: info.name.clone(),
            backend: info.backend.to_str().to_string(),
            device_type: format!("{:?}", info.device_type),
            driver: info.driver.clone(),
            driver_info: info.driver_info.clone(),
            vendor_id: info.vendor,
            device_id: info.device,
            features: features
                .iter_names()
                .map(|(name, _)| name.to_string())
                .collect(),
            max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
            max_buffer_size: limits.max_buffer_size,
            max_compute_workgroup_storage_size: limits.max_compute_workgroup_storage_size,
            max_compute_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
            max_compute_workgroup_size_x: limits.max_compute_workgroup_size_x,
            max_compute_workgroup_size_y: limits.max_compute_workgroup_size_y,
            max_compute_workgroup_size_z: limits.max_compute_workgroup_size_z,
            max_compute_workgroups_per_dimension: limits.max_compute_workgroups_per_dimension,
            max_storage_buffers_per_shader_stage: limits.max_storage_buffers_per_shader_stage,
            subgroup_min_size: has_subgroup.then_some(info.subgroup_min_size),
            subgroup_max_size: has_subgroup.then_some(info.subgroup_max_size),
        }
    }

    /// `name (backend, device type)`, one line.
    pub fn short(&self) -> String {
        format!("{} ({}, {})", self.name, self.backend, self.device_type)
    }
}

/// A wgpu instance, adapter, device and queue, plus the kernel cache.
pub struct GpuContext {
    /// The wgpu instance.
    pub instance: wgpu::Instance,
    /// The chosen adapter.
    pub adapter: wgpu::Adapter,
    /// The logical device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// Adapter information.
    pub info: wgpu::AdapterInfo,
    /// Compiled shader modules and compute pipelines, built once per context.
    pub kernels: Kernels,
}

impl fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.info.name)
            .field("backend", &self.info.backend)
            .field("device_type", &self.info.device_type)
            .finish_non_exhaustive()
    }
}

fn new_instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = wgpu::Backends::all();
    wgpu::Instance::new(desc.with_env())
}

fn adapter_line(adapter: &wgpu::Adapter) -> String {
    AdapterReport::from_adapter(adapter).short()
}

/// Every adapter the system offers (all backends compiled in), for `densa info`.
pub fn list_adapters() -> Vec<AdapterReport> {
    let instance = new_instance();
    let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
    adapters.iter().map(AdapterReport::from_adapter).collect()
}

impl GpuContext {
    /// Creates a context (blocking). See the module docs for how the adapter is chosen.
    pub fn new(options: &GpuOptions) -> Result<Self, GpuError> {
        let instance = new_instance();
        let requested = match &options.adapter {
            Some(name) => Some((name.clone(), "GpuOptions::adapter".to_string())),
            None => std::env::var(ADAPTER_ENV)
                .ok()
                .filter(|s| !s.trim().is_empty())
                .map(|s| (s, format!("env {ADAPTER_ENV}"))),
        };
        let adapter = match requested {
            Some((name, source_name)) => {
                let adapters =
                    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
                let needle = name.to_lowercase();
                let found = adapters
                    .iter()
                    .find(|a| a.get_info().name.to_lowercase().contains(&needle))
                    .cloned();
                match found {
                    Some(a) => a,
                    None if adapters.is_empty() => {
                        return Err(GpuError::NoAdapter {
                            reason: format!("no adapters to match `{name}` against"),
                        });
                    }
                    None => {
                        return Err(GpuError::AdapterNotFound {
                            requested: name,
                            source_name,
                            available: adapters.iter().map(adapter_line).collect(),
                        });
                    }
                }
            }
            None => pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: options.power_preference,
                force_fallback_adapter: false,
                compatible_surface: None,
                apply_limit_buckets: false,
            }))
            .map_err(|e| GpuError::NoAdapter {
                reason: e.to_string(),
            })?,
        };
        Self::from_adapter(instance, adapter, options)
    }

    /// Opens a device on an adapter already chosen.
    pub fn from_adapter(
        instance: wgpu::Instance,
        adapter: wgpu::Adapter,
        options: &GpuOptions,
    ) -> Result<Self, GpuError> {
        let info = adapter.get_info();
        let available = adapter.features();
        let missing = options.required_features - available;
        if !missing.is_empty() {
            return Err(GpuError::MissingFeatures {
                adapter: info.name.clone(),
                missing: format!("{missing:?}"),
            });
        }
        let features = options.required_features | (options.optional_features & available);
        let limits = match &options.limits {
            LimitsRequest::Adapter => adapter.limits(),
            LimitsRequest::Downlevel => wgpu::Limits::downlevel_defaults(),
            LimitsRequest::Custom(l) => l.clone(),
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("densa"),
            required_features: features,
            required_limits: limits,
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|source| GpuError::RequestDevice {
            adapter: info.name.clone(),
            source,
        })?;
        device.on_uncaptured_error(Arc::new(|e: wgpu::Error| {
            tracing::error!(error = %e, "uncaptured wgpu error");
        }));
        tracing::info!(
            adapter = %info.name,
            backend = info.backend.to_str(),
            features = ?features,
            "GPU context created"
        );
        Ok(Self {
            instance,
            adapter,
            device,
            queue,
            info,
            kernels: Kernels::new(),
        })
    }

    /// The device limits in force.
    pub fn limits(&self) -> wgpu::Limits {
        self.device.limits()
    }

    /// True when the device has all of `features` enabled.
    pub fn has_features(&self, features: wgpu::Features) -> bool {
        self.device.features().contains(features)
    }

    /// The adapter report (name, features, key limits).
    pub fn report(&self) -> AdapterReport {
        AdapterReport::from_adapter(&self.adapter)
    }

    /// Runs `f` inside validation and out-of-memory error scopes; an error wgpu reports inside
    /// comes back as [`GpuError::Validation`] labelled `label`.
    pub fn scoped<R>(&self, label: &str, f: impl FnOnce() -> R) -> Result<R, GpuError> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        let v = pollster::block_on(validation.pop());
        let o = pollster::block_on(oom.pop());
        match v.or(o) {
            None => Ok(out),
            Some(e) => Err(GpuError::Validation {
                label: label.to_string(),
                message: e.to_string(),
            }),
        }
    }

    /// Blocks until all submitted work is done.
    pub fn wait_idle(&self, label: &str) -> Result<(), GpuError> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| GpuError::Readback {
                label: label.to_string(),
                message: format!("device poll failed: {e}"),
            })
    }
}

/// The backend a caller asks for (`--backend`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendRequest {
    /// The GPU when an adapter works, else the CPU (with a warning).
    #[default]
    Auto,
    /// The GPU; an error when none works.
    Gpu,
    /// The CPU backend.
    Cpu,
}

impl BackendRequest {
    /// Every value, for help texts.
    pub const ALL: [BackendRequest; 3] = [Self::Auto, Self::Gpu, Self::Cpu];

    /// The lowercase name (`auto`, `gpu`, `cpu`).
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Gpu => "gpu",
            Self::Cpu => "cpu",
        }
    }
}

impl fmt::Display for BackendRequest {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for BackendRequest {
    type Err = GpuError;

    /// Parses `auto`, `gpu` (alias `wgpu`) or `cpu`, case-insensitively.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "gpu" | "wgpu" => Ok(Self::Gpu),
            "cpu" => Ok(Self::Cpu),
            _ => Err(GpuError::UnknownBackend {
                value: s.to_string(),
            }),
        }
    }
}

/// The backend actually in use.
// One value per process; boxing the context would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum ResolvedBackend {
    /// The CPU backend.
    Cpu,
    /// The GPU backend with its context.
    Gpu(GpuContext),
}

impl ResolvedBackend {
    /// True for the GPU backend.
    pub fn is_gpu(&self) -> bool {
        matches!(self, Self::Gpu(_))
    }

    /// The GPU context, if any.
    pub fn gpu(&self) -> Option<&GpuContext> {
        match self {
            Self::Gpu(ctx) => Some(ctx),
            Self::Cpu => None,
        }
    }
}

/// Resolves a backend request: `cpu` → CPU; `gpu` → a context or the error; `auto` → a context,
/// else CPU with a `tracing::warn!` giving the reason.
pub fn resolve_backend(
    request: BackendRequest,
    options: &GpuOptions,
) -> Result<ResolvedBackend, GpuError> {
    match request {
        BackendRequest::Cpu => Ok(ResolvedBackend::Cpu),
        BackendRequest::Gpu => GpuContext::new(options).map(ResolvedBackend::Gpu),
        BackendRequest::Auto => match GpuContext::new(options) {
            Ok(ctx) => Ok(ResolvedBackend::Gpu(ctx)),
            Err(e) => {
                tracing::warn!(reason = %e, "no usable GPU; falling back to the CPU backend");
                Ok(ResolvedBackend::Cpu)
            }
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backend_request_parses_case_insensitively() {
        assert_eq!(
            "auto".parse::<BackendRequest>().unwrap(),
            BackendRequest::Auto
        );
        assert_eq!(
            "GPU".parse::<BackendRequest>().unwrap(),
            BackendRequest::Gpu
        );
        assert_eq!(
            " wgpu ".parse::<BackendRequest>().unwrap(),
            BackendRequest::Gpu
        );
        assert_eq!(
            "Cpu".parse::<BackendRequest>().unwrap(),
            BackendRequest::Cpu
        );
        let err = "cuda".parse::<BackendRequest>().unwrap_err();
        assert!(err.to_string().contains("`cuda`"), "{err}");
        for b in BackendRequest::ALL {
            assert_eq!(b.to_string().parse::<BackendRequest>().unwrap(), b);
        }
    }

    #[test]
    fn cpu_request_resolves_without_touching_the_gpu() {
        let options = GpuOptions {
            adapter: Some("no such adapter, never looked up".to_string()),
            ..Default::default()
        };
        let resolved = resolve_backend(BackendRequest::Cpu, &options).unwrap();
        assert!(!resolved.is_gpu());
    }

    #[test]
    fn unknown_adapter_name_lists_what_exists() {
        let options = GpuOptions {
            adapter: Some("densa-test-no-such-adapter".to_string()),
            ..Default::default()
        };
        match GpuContext::new(&options) {
            Err(GpuError::AdapterNotFound {
                requested,
                available,
                ..
            }) => {
                assert_eq!(requested, "densa-test-no-such-adapter");
                assert!(!available.is_empty());
            }
            // A machine without any adapter reports that instead.
            Err(GpuError::NoAdapter { .. }) => {}
            other => panic!("expected AdapterNotFound or NoAdapter, got {other:?}"),
        }
        // `auto` falls back to the CPU on that error; `gpu` passes it on.
        assert!(
            !resolve_backend(BackendRequest::Auto, &options)
                .unwrap()
                .is_gpu()
        );
        assert!(resolve_backend(BackendRequest::Gpu, &options).is_err());
    }
}
