//! Compute pipelines with explicit bind-group layouts, and dispatch-size math.
//!
//! - Every kernel binds group 0 only, bindings `0..n`, each a uniform, a read-only storage or a
//!   read-write storage buffer ([`BindingKind`]), visible to the compute stage. Layouts are
//!   explicit (never `layout: None` auto layouts), labelled `bgl:<name>`; pipeline layouts
//!   `pl:<name>`; pipelines `cp:<name>`, where `<name>` is `file.wgsl:entry`.
//! - 1D work of `n` items in workgroups of `wg` needs `ceil(n / wg)` workgroups
//!   ([`dispatch_size`]). When that exceeds `max_compute_workgroups_per_dimension` (65535 on
//!   most devices), [`dispatch_size_2d`] splits it as `x = min(total, max)`,
//!   `y = ceil(total / x)`; the shader recovers the item index as
//!   `i = gid.x + gid.y * num_workgroups.x * wg` and must skip `i >= n`.

use super::context::GpuContext;
use super::error::GpuError;
use super::timing::GpuTimer;

/// The kind of one buffer binding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BindingKind {
    /// `var<uniform>`.
    Uniform,
    /// `var<storage, read>`.
    StorageRead,
    /// `var<storage, read_write>`.
    StorageReadWrite,
    /// Anything else (textures, samplers, ...): not supported by [`ComputeKernel`]; only
    /// reported by reflection.
    Other,
}

/// A compute-stage buffer entry of a bind-group layout.
pub fn bgl_entry(binding: u32, kind: BindingKind) -> Result<wgpu::BindGroupLayoutEntry, GpuError> {
    let ty = match kind {
        BindingKind::Uniform => wgpu::BufferBindingType::Uniform,
        BindingKind::StorageRead => wgpu::BufferBindingType::Storage { read_only: true },
        BindingKind::StorageReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
        BindingKind::Other => {
            return Err(GpuError::Validation {
                label: format!("binding {binding}"),
                message: "only buffer bindings are supported".to_string(),
            });
        }
    };
    Ok(wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    })
}

/// An explicit bind-group layout labelled `bgl:<name>`, binding `i` of kind `kinds[i]`.
pub fn create_bind_group_layout(
    ctx: &GpuContext,
    name: &str,
    kinds: &[BindingKind],
) -> Result<wgpu::BindGroupLayout, GpuError> {
    let entries = kinds
        .iter()
        .enumerate()
        .map(|(i, &k)| bgl_entry(i as u32, k))
        .collect::<Result<Vec<_>, _>>()?;
    let label = format!("bgl:{name}");
    ctx.scoped(&label, || {
        ctx.device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(&label),
                entries: &entries,
            })
    })
}

/// Workgroups for `n` items in groups of `workgroup_size`: `ceil(n / workgroup_size)`, or an
/// error when that exceeds `max_per_dimension`.
pub fn dispatch_size(n: u64, workgroup_size: u32, max_per_dimension: u32) -> Result<u32, GpuError> {
    let workgroups = n.div_ceil(u64::from(workgroup_size.max(1)));
    if workgroups > u64::from(max_per_dimension) {
        return Err(GpuError::DispatchTooLarge {
            items: n,
            workgroup_size,
            workgroups,
            limit: max_per_dimension,
            extra: "",
        });
    }
    // Fits: workgroups <= max_per_dimension <= u32::MAX.
    Ok(workgroups as u32)
}

/// Workgroups `[x, y, 1]` for `n` items in 1D groups of `workgroup_size`, split over x and y
/// when x alone would exceed `max_per_dimension` (see the module docs for the index formula).
pub fn dispatch_size_2d(
    n: u64,
    workgroup_size: u32,
    max_per_dimension: u32,
) -> Result<[u32; 3], GpuError> {
    let total = n.div_ceil(u64::from(workgroup_size.max(1)));
    let max = u64::from(max_per_dimension.max(1));
    if total <= max {
        return Ok([total as u32, 1, 1]);
    }
    let x = max;
    let y = total.div_ceil(x);
    if y > max {
        return Err(GpuError::DispatchTooLarge {
            items: n,
            workgroup_size,
            workgroups: y,
            limit: max_per_dimension,
            extra: " (after splitting over x and y)",
        });
    }
    Ok([x as u32, y as u32, 1])
}

/// One compute entry point: its explicit bind-group layout and pipeline.
#[derive(Debug)]
pub struct ComputeKernel {
    name: String,
    bindings: Vec<BindingKind>,
    workgroup_size: [u32; 3],
    /// Layout of group 0 (`bgl:<name>`).
    pub bgl: wgpu::BindGroupLayout,
    /// The pipeline (`cp:<name>`).
    pub pipeline: wgpu::ComputePipeline,
}

impl ComputeKernel {
    /// Builds the layout and pipeline for `entry` of `module`.
    pub fn new(
        ctx: &GpuContext,
        name: &str,
        module: &wgpu::ShaderModule,
        entry: &str,
        bindings: &[BindingKind],
        workgroup_size: [u32; 3],
    ) -> Result<Self, GpuError> {
        Self::with_constants(ctx, name, module, entry, bindings, workgroup_size, &[])
    }

    /// Like [`ComputeKernel::new`], with values for the shader's `override` constants
    /// (`workgroup_size` must be the size those constants give).
    pub fn with_constants(
        ctx: &GpuContext,
        name: &str,
        module: &wgpu::ShaderModule,
        entry: &str,
        bindings: &[BindingKind],
        workgroup_size: [u32; 3],
        constants: &[(&str, f64)],
    ) -> Result<Self, GpuError> {
        let bgl = create_bind_group_layout(ctx, name, bindings)?;
        let label = format!("cp:{name}");
        let pipeline = ctx.scoped(&label, || {
            let layout = ctx
                .device
                .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                    label: Some(&format!("pl:{name}")),
                    bind_group_layouts: &[Some(&bgl)],
                    immediate_size: 0,
                });
            ctx.device
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(&label),
                    layout: Some(&layout),
                    module,
                    entry_point: Some(entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants,
                        zero_initialize_workgroup_memory: true,
                    },
                    cache: None,
                })
        })?;
        Ok(Self {
            name: name.to_string(),
            bindings: bindings.to_vec(),
            workgroup_size,
            bgl,
            pipeline,
        })
    }

    /// `file.wgsl:entry`.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The entry point's `@workgroup_size`.
    pub fn workgroup_size(&self) -> [u32; 3] {
        self.workgroup_size
    }

    /// The declared binding kinds (binding `i` of group 0).
    pub fn bindings(&self) -> &[BindingKind] {
        &self.bindings
    }

    /// A bind group with `buffers[i]` (whole buffer) at binding `i`.
    pub fn bind_group(
        &self,
        ctx: &GpuContext,
        buffers: &[&wgpu::Buffer],
    ) -> Result<wgpu::BindGroup, GpuError> {
        if buffers.len() != self.bindings.len() {
            return Err(GpuError::LengthMismatch {
                label: format!("bind group of {}", self.name),
                expected: self.bindings.len(),
                got: buffers.len(),
            });
        }
        create_bind_group(ctx, &self.name, &self.bgl, buffers)
    }

    /// Records one compute pass dispatching `workgroups` into `encoder`.
    pub fn encode(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        bind_group: &wgpu::BindGroup,
        workgroups: [u32; 3],
        timestamp_writes: Option<wgpu::ComputePassTimestampWrites<'_>>,
    ) {
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(&self.name),
            timestamp_writes,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, bind_group, &[]);
        pass.dispatch_workgroups(workgroups[0], workgroups[1], workgroups[2]);
    }

    /// Binds `buffers`, dispatches `workgroups` and submits. With a `timer`, the pass writes
    /// timestamps into its pass 0 and the queries are resolved; read them with
    /// [`GpuTimer::read_secs`].
    pub fn dispatch(
        &self,
        ctx: &GpuContext,
        buffers: &[&wgpu::Buffer],
        workgroups: [u32; 3],
        timer: Option<&GpuTimer>,
    ) -> Result<(), GpuError> {
        let bind_group = self.bind_group(ctx, buffers)?;
        ctx.scoped(&format!("cp:{}", self.name), || {
            let mut encoder = ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some(&self.name),
                });
            self.encode(
                &mut encoder,
                &bind_group,
                workgroups,
                timer.and_then(|t| t.pass_writes(0)),
            );
            if let Some(t) = timer {
                t.resolve(&mut encoder);
            }
            ctx.queue.submit([encoder.finish()]);
        })
    }

    /// Dispatches `n` items along x (1D, split over x and y when needed).
    pub fn dispatch_linear(
        &self,
        ctx: &GpuContext,
        buffers: &[&wgpu::Buffer],
        n: u64,
        timer: Option<&GpuTimer>,
    ) -> Result<(), GpuError> {
        let workgroups = dispatch_size_2d(
            n,
            self.workgroup_size[0],
            ctx.limits().max_compute_workgroups_per_dimension,
        )?;
        self.dispatch(ctx, buffers, workgroups, timer)
    }
}

/// A bind group labelled `bg:<name>` that binds `buffers[i]` whole at binding `i` of `bgl`.
pub fn create_bind_group(
    ctx: &GpuContext,
    name: &str,
    bgl: &wgpu::BindGroupLayout,
    buffers: &[&wgpu::Buffer],
) -> Result<wgpu::BindGroup, GpuError> {
    let entries: Vec<wgpu::BindGroupEntry<'_>> = buffers
        .iter()
        .enumerate()
        .map(|(i, b)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: b.as_entire_binding(),
        })
        .collect();
    let label = format!("bg:{name}");
    ctx.scoped(&label, || {
        ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&label),
            layout: bgl,
            entries: &entries,
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dispatch_size_is_ceil_div_and_checks_the_limit() {
        assert_eq!(dispatch_size(0, 64, 65535).unwrap(), 0);
        assert_eq!(dispatch_size(1, 64, 65535).unwrap(), 1);
        assert_eq!(dispatch_size(64, 64, 65535).unwrap(), 1);
        assert_eq!(dispatch_size(65, 64, 65535).unwrap(), 2);
        assert_eq!(dispatch_size(64 * 65535, 64, 65535).unwrap(), 65535);
        assert!(matches!(
            dispatch_size(64 * 65535 + 1, 64, 65535),
            Err(GpuError::DispatchTooLarge {
                workgroups: 65536,
                ..
            })
        ));
    }

    #[test]
    fn dispatch_2d_covers_all_items_within_limits() {
        for &(n, wg, max) in &[
            (0u64, 64u32, 65535u32),
            (203, 64, 3),
            (1_000_000_000, 256, 65535),
            (64 * 65535 + 1, 64, 65535),
        ] {
            let [x, y, z] = dispatch_size_2d(n, wg, max).unwrap();
            assert_eq!(z, 1);
            assert!(x <= max && y <= max, "{n}: [{x}, {y}] over {max}");
            let threads = u64::from(x) * u64::from(y) * u64::from(wg);
            assert!(threads >= n, "{n}: only {threads} threads");
            // No whole row of workgroups is wasted.
            assert!(
                n == 0 || threads < n + u64::from(x) * u64::from(wg),
                "{n}: [{x}, {y}] too many"
            );
        }
        assert_eq!(dispatch_size_2d(203, 64, 3).unwrap(), [3, 2, 1]);
        assert!(dispatch_size_2d(64 * 10 * 10 + 1, 64, 10).is_err());
    }
}
