//! Host side of `shaders/geometry_check.wgsl`: evaluates the se3/proj preludes on N records.
//!
//! Used by `tests/gpu_geometry.rs` to compare the f32 shader twins with `densa::geometry` (f64).
//! Bindings (group 0):
//! - 0: `params` uniform [`GeometryCheckParams`] (N, intrinsics);
//! - 1: `inputs` `[N]` [`GeometryCheckInput`], read;
//! - 2: `outputs` `[N]` [`GeometryCheckOutput`], read_write.

use super::buffer::{GpuBuffer, UniformBuffer};
use super::context::GpuContext;
use super::error::GpuError;
use super::gpu_data::{GeometryCheckInput, GeometryCheckOutput, GeometryCheckParams};
use super::pipeline::{BindingKind, ComputeKernel};
use super::shaders::{KernelSpec, ShaderId};
use super::timing::GpuTimer;
use std::sync::Arc;

/// The geometry-check kernel and its bindings.
pub const GEOMETRY_CHECK: KernelSpec = KernelSpec {
    shader: ShaderId::GeometryCheck,
    entry: "geometry_check",
    bindings: &[
        BindingKind::Uniform,
        BindingKind::StorageRead,
        BindingKind::StorageReadWrite,
    ],
};

/// The geometry-check pipeline.
#[derive(Debug)]
pub struct GeometryCheck {
    kernel: Arc<ComputeKernel>,
}

impl GeometryCheck {
    /// Workgroup size along x. Keep in sync with `GEOMETRY_CHECK_WG_SIZE` in
    /// `shaders/geometry_check.wgsl`.
    pub const WORKGROUP_SIZE: u32 = 64;

    /// Builds (or fetches from the context's cache) the pipeline.
    pub fn new(ctx: &GpuContext) -> Result<Self, GpuError> {
        let kernel = ctx.kernels.kernel(ctx, &GEOMETRY_CHECK)?;
        Ok(Self { kernel })
    }

    /// The underlying kernel.
    pub fn kernel(&self) -> &ComputeKernel {
        &self.kernel
    }

    /// Runs the kernel on `inputs` with intrinsics `[fx, fy, cx, cy]`; one output per input.
    /// With a `timer`, the pass is timed (pass 0).
    pub fn run(
        &self,
        ctx: &GpuContext,
        intrinsics: [f32; 4],
        inputs: &[GeometryCheckInput],
        timer: Option<&GpuTimer>,
    ) -> Result<Vec<GeometryCheckOutput>, GpuError> {
        let count = u32::try_from(inputs.len()).map_err(|_| GpuError::LengthMismatch {
            label: "geometry_check inputs".to_string(),
            expected: u32::MAX as usize,
            got: inputs.len(),
        })?;
        let params = UniformBuffer::new(
            ctx,
            "geometry_check params",
            &GeometryCheckParams {
                count,
                intrinsics,
                ..Default::default()
            },
        )?;
        let input_buf = GpuBuffer::from_slice(
            ctx,
            "geometry_check inputs",
            inputs,
            wgpu::BufferUsages::empty(),
        )?;
        let output_buf =
            GpuBuffer::<GeometryCheckOutput>::zeroed(ctx, "geometry_check outputs", inputs.len())?;
        self.kernel.dispatch_linear(
            ctx,
            &[params.buffer(), input_buf.buffer(), output_buf.buffer()],
            u64::from(count),
            timer,
        )?;
        output_buf.read(ctx)
    }
}
