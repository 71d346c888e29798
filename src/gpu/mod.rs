//! The GPU backend: WGSL compute shaders through wgpu (Vulkan / Metal / DX12; lavapipe in CI).
//!
//! ## Design
//! - **Two backends.** Every kernel has a CPU twin that is a production backend
//!   (`--backend cpu`, or no adapter), not only a test oracle. [`BackendRequest`]
//!   (`auto | gpu | cpu`) is resolved by [`resolve_backend`]; `auto` falls back to the CPU with
//!   a warning. Float kernels must agree with their twin within documented tolerances; integer
//!   and index kernels exactly.
//! - **Context.** [`GpuContext`] holds instance, adapter, device, queue, adapter info and the
//!   [`Kernels`] cache. The adapter comes from [`GpuOptions::adapter`] or `DENSA_ADAPTER`; the
//!   device gets the adapter's full limits and the optional features it has (timestamps, f16,
//!   subgroups). [`list_adapters`] feeds `densa info`.
//! - **Shaders.** One [`ShaderId`] per `shaders/*.wgsl`, composed after its `shaders/common/`
//!   preludes ([`compose_source`]) and validated by naga without an adapter ([`validate`]).
//!   The preludes `common/se3.wgsl` and `common/proj.wgsl` are f32 twins of
//!   [`crate::geometry`]: same storage (`Se3 { t, q }`, q = xyzw), tangent `[τ; φ]`, left
//!   retraction, intrinsics `vec4(fx, fy, cx, cy)`, `iproj → [x, y, 1, disp]`.
//! - **Pipelines.** One kernel per entry point with an explicit bind-group layout (group 0,
//!   bindings `0..n`, labelled `bgl:`/`cp:`), built once and cached by `(ShaderId, entry)`;
//!   its declared bindings are checked against naga's reflection ([`KernelSpec::check`]).
//!   Each binding is documented with its shape at the WGSL declaration (`// [N] records`).
//! - **No atomics and no f64 in shaders.** Validation rejects both. Sums over edges are
//!   reduced per workgroup, then gathered through CSR index lists (`ptrs`, `idxs`), the
//!   atomic-free pattern of DROID-SLAM's `accum_kernel`; heavy linear algebra (the reduced
//!   camera system) is solved on the host in f64.
//! - **Struct mirroring.** Every WGSL struct shared with the host has a `#[repr(C)] Pod` mirror
//!   in [`gpu_data`] with explicit `padK` fields; both sides say "Keep in sync", and
//!   `tests/struct_layout.rs` compares size, alignment and offsets with naga's layouter.
//! - **Errors.** All fallible calls return [`GpuError`]; wgpu validation errors are caught with
//!   error scopes ([`GpuContext::scoped`]) instead of wgpu's default panic.
//! - **Timing.** [`GpuTimer`] uses timestamp queries when the device has them.
//!
//! ## Tests
//! `tests/shader_validation.rs` and `tests/struct_layout.rs` need no adapter. GPU tests use
//! [`test_support::context_or_skip`]; run them on lavapipe with
//! `VK_DRIVER_FILES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json DENSA_REQUIRE_GPU=1
//! cargo test --test gpu_geometry`.

pub mod buffer;
pub mod context;
pub mod error;
pub mod geometry_check;
pub mod gpu_data;
pub mod pipeline;
pub mod shaders;
pub mod test_support;
pub mod timing;

pub use buffer::{GpuBuffer, UniformBuffer};
pub use context::{
    ADAPTER_ENV, AdapterReport, BackendRequest, GpuContext, GpuOptions, LimitsRequest,
    OPTIONAL_FEATURES, ResolvedBackend, list_adapters, resolve_backend,
};
pub use error::GpuError;
pub use pipeline::{BindingKind, ComputeKernel, dispatch_size, dispatch_size_2d};
pub use shaders::{
    KernelSpec, Kernels, Prelude, ShaderId, compose_source, validate, validate_with_info,
};
pub use timing::GpuTimer;
