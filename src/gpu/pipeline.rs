//! Compute pipelines with explicit bind-group layouts, and dispatch-size math.
//!
//! - Every kernel binds group 0 only, bindings `0..n`, each a uniform, a read-only storage or a
//!   read-write storage buffer, or a sampled `texture_2d<f32>` read with `textureLoad`
//!   ([`BindingKind`]), visible to the compute stage. Kernels with buffers only are bound with
//!   [`ComputeKernel::bind_group`]; kernels with a texture with
//!   [`ComputeKernel::bind_group_resources`] ([`KernelResource`]: a buffer or a texture view
//!   per binding, checked against the declared kinds). Layouts are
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
    /// `texture_2d<f32>` (not multisampled) read with `textureLoad`: layout sample type
    /// `Float { filterable: false }` (so `Rgba32Float` views bind without the
    /// `FLOAT32_FILTERABLE` feature), view dimension `D2`.
    Texture2dFloat,
    /// Anything else (samplers, storage textures, other texture types, ...): not supported by
    /// [`ComputeKernel`]; only reported by reflection.
    Other,
}

impl BindingKind {
    /// True for the buffer kinds (uniform and storage).
    pub fn is_buffer(self) -> bool {
        matches!(
            self,
            Self::Uniform | Self::StorageRead | Self::StorageReadWrite
        )
    }
}

/// What one binding of a bind group receives (see [`ComputeKernel::bind_group_resources`]).
#[derive(Clone, Copy, Debug)]
pub enum KernelResource<'a> {
    /// A whole buffer, for [`BindingKind::Uniform`], [`BindingKind::StorageRead`] and
    /// [`BindingKind::StorageReadWrite`].
    Buffer(&'a wgpu::Buffer),
    /// A texture view, for [`BindingKind::Texture2dFloat`].
    Texture(&'a wgpu::TextureView),
}

impl KernelResource<'_> {
    /// True when this resource can be bound where `kind` is declared.
    pub fn fits(&self, kind: BindingKind) -> bool {
        match self {
            Self::Buffer(_) => kind.is_buffer(),
            Self::Texture(_) => kind == BindingKind::Texture2dFloat,
        }
    }
}

/// A compute-stage entry of a bind-group layout (a buffer, or a 2D float texture).
pub fn bgl_entry(binding: u32, kind: BindingKind) -> Result<wgpu::BindGroupLayoutEntry, GpuError> {
    let buffer = |ty| wgpu::BindingType::Buffer {
        ty,
        has_dynamic_offset: false,
        min_binding_size: None,
    };
    let ty = match kind {
        BindingKind::Uniform => buffer(wgpu::BufferBindingType::Uniform),
        BindingKind::StorageRead => buffer(wgpu::BufferBindingType::Storage { read_only: true }),
        BindingKind::StorageReadWrite => {
            buffer(wgpu::BufferBindingType::Storage { read_only: false })
        }
        BindingKind::Texture2dFloat => wgpu::BindingType::Texture {
            sample_type: wgpu::TextureSampleType::Float { filterable: false },
            view_dimension: wgpu::TextureViewDimension::D2,
            multisampled: false,
        },
        BindingKind::Other => {
            return Err(GpuError::Validation {
                label: format!("binding {binding}"),
                message: "only buffer and texture_2d<f32> bindings are supported".to_string(),
            });
        }
    };
    Ok(wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty,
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

    /// A bind group with `buffers[i]` (whole buffer) at binding `i` (kernels whose bindings
    /// are all buffers; see [`Self::bind_group_resources`] otherwise).
    pub fn bind_group(
        &self,
        ctx: &GpuContext,
        buffers: &[&wgpu::Buffer],
    ) -> Result<wgpu::BindGroup, GpuError> {
        let resources: Vec<KernelResource<'_>> =
            buffers.iter().map(|&b| KernelResource::Buffer(b)).collect();
        self.bind_group_resources(ctx, &resources)
    }

    /// A bind group with `resources[i]` at binding `i`; each must fit the declared kind
    /// (a buffer for a buffer binding, a texture view for [`BindingKind::Texture2dFloat`]).
    pub fn bind_group_resources(
        &self,
        ctx: &GpuContext,
        resources: &[KernelResource<'_>],
    ) -> Result<wgpu::BindGroup, GpuError> {
        if resources.len() != self.bindings.len() {
            return Err(GpuError::LengthMismatch {
                label: format!("bind group of {}", self.name),
                expected: self.bindings.len(),
                got: resources.len(),
            });
        }
        if let Some((i, (r, k))) = resources
            .iter()
            .zip(&self.bindings)
            .enumerate()
            .find(|(_, (r, k))| !r.fits(**k))
        {
            let got = match r {
                KernelResource::Buffer(_) => "a buffer",
                KernelResource::Texture(_) => "a texture view",
            };
            return Err(GpuError::Validation {
                label: format!("bind group of {}", self.name),
                message: format!("binding {i} is declared {k:?} but got {got}"),
            });
        }
        create_bind_group_resources(ctx, &self.name, &self.bgl, resources)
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

/// A `width x height` `rgba32float` 2D texture (one mip, `TEXTURE_BINDING | COPY_DST`) holding
/// `texels` (row-major, 4 floats per texel, exactly `width · height · 4` values), uploaded now.
/// Validation errors surface through the caller's [`GpuContext::scoped`].
pub fn rgba32f_texture(
    ctx: &GpuContext,
    label: &str,
    width: u32,
    height: u32,
    texels: &[f32],
) -> wgpu::Texture {
    debug_assert_eq!(texels.len(), width as usize * height as usize * 4);
    let size = wgpu::Extent3d {
        width,
        height,
        depth_or_array_layers: 1,
    };
    let texture = ctx.device.create_texture(&wgpu::TextureDescriptor {
        label: Some(label),
        size,
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba32Float,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    ctx.queue.write_texture(
        wgpu::TexelCopyTextureInfo {
            texture: &texture,
            mip_level: 0,
            origin: wgpu::Origin3d::ZERO,
            aspect: wgpu::TextureAspect::All,
        },
        bytemuck::cast_slice(texels),
        wgpu::TexelCopyBufferLayout {
            offset: 0,
            bytes_per_row: Some(width * RGBA32F_TEXEL_BYTES),
            rows_per_image: Some(height),
        },
        size,
    );
    texture
}

/// Bytes of one `rgba32float` texel.
pub const RGBA32F_TEXEL_BYTES: u32 = 16;

/// A bind group labelled `bg:<name>` that binds `buffers[i]` whole at binding `i` of `bgl`.
pub fn create_bind_group(
    ctx: &GpuContext,
    name: &str,
    bgl: &wgpu::BindGroupLayout,
    buffers: &[&wgpu::Buffer],
) -> Result<wgpu::BindGroup, GpuError> {
    let resources: Vec<KernelResource<'_>> =
        buffers.iter().map(|&b| KernelResource::Buffer(b)).collect();
    create_bind_group_resources(ctx, name, bgl, &resources)
}

/// A bind group labelled `bg:<name>` that binds `resources[i]` (a whole buffer or a texture
/// view) at binding `i` of `bgl`.
pub fn create_bind_group_resources(
    ctx: &GpuContext,
    name: &str,
    bgl: &wgpu::BindGroupLayout,
    resources: &[KernelResource<'_>],
) -> Result<wgpu::BindGroup, GpuError> {
    let entries: Vec<wgpu::BindGroupEntry<'_>> = resources
        .iter()
        .enumerate()
        .map(|(i, r)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: match r {
                KernelResource::Buffer(b) => b.as_entire_binding(),
                KernelResource::Texture(v) => wgpu::BindingResource::TextureView(v),
            },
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
    fn bgl_entries_map_each_kind() {
        let ty = |k| bgl_entry(3, k).map(|e| (e.binding, e.ty));
        assert!(matches!(
            ty(BindingKind::Uniform),
            Ok((
                3,
                wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    ..
                }
            ))
        ));
        assert!(matches!(
            ty(BindingKind::StorageRead),
            Ok((
                3,
                wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: true },
                    ..
                }
            ))
        ));
        assert!(matches!(
            ty(BindingKind::StorageReadWrite),
            Ok((
                3,
                wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: false },
                    ..
                }
            ))
        ));
        assert!(matches!(
            ty(BindingKind::Texture2dFloat),
            Ok((
                3,
                wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: false },
                    view_dimension: wgpu::TextureViewDimension::D2,
                    multisampled: false,
                }
            ))
        ));
        assert!(bgl_entry(3, BindingKind::Other).is_err());
        assert!(BindingKind::StorageRead.is_buffer());
        assert!(!BindingKind::Texture2dFloat.is_buffer());
        assert!(!BindingKind::Other.is_buffer());
    }

    /// A kernel with a texture binding: the resources are checked against the declared
    /// kinds, and a bound `rgba32float` texture reads back through `textureLoad`.
    #[test]
    fn texture_bindings_bind_and_read() {
        use crate::gpu::GpuBuffer;
        let Some(ctx) = crate::gpu::test_support::context_or_skip("texture_bindings_bind_and_read")
        else {
            return;
        };
        let src = "@group(0) @binding(0) var t: texture_2d<f32>;
            @group(0) @binding(1) var<storage, read_write> o: array<vec4<f32>>;
            @compute @workgroup_size(4)
            fn main(@builtin(global_invocation_id) g: vec3<u32>) {
                o[g.x] = textureLoad(t, vec2<u32>(g.x % 2u, g.x / 2u), 0);
            }";
        let module = ctx
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("texture test"),
                source: wgpu::ShaderSource::Wgsl(src.into()),
            });
        let kinds = [BindingKind::Texture2dFloat, BindingKind::StorageReadWrite];
        let kernel =
            ComputeKernel::new(&ctx, "texture test", &module, "main", &kinds, [4, 1, 1]).unwrap();
        let texels: Vec<f32> = (0..16).map(|v| v as f32 * 0.5 - 3.0).collect();
        let texture = rgba32f_texture(&ctx, "texture test", 2, 2, &texels);
        let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
        let out = GpuBuffer::<f32>::zeroed(&ctx, "texture test out", 16).unwrap();
        // Buffers only: binding 0 wants a texture view.
        let err = kernel
            .bind_group(&ctx, &[out.buffer(), out.buffer()])
            .unwrap_err();
        assert!(err.to_string().contains("binding 0"), "{err}");
        // Swapped kinds and a wrong count.
        let swapped = [
            KernelResource::Buffer(out.buffer()),
            KernelResource::Texture(&view),
        ];
        assert!(kernel.bind_group_resources(&ctx, &swapped).is_err());
        assert!(matches!(
            kernel.bind_group_resources(&ctx, &[KernelResource::Texture(&view)]),
            Err(GpuError::LengthMismatch { .. })
        ));
        let bg = kernel
            .bind_group_resources(
                &ctx,
                &[
                    KernelResource::Texture(&view),
                    KernelResource::Buffer(out.buffer()),
                ],
            )
            .unwrap();
        let mut encoder = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        kernel.encode(&mut encoder, &bg, [1, 1, 1], None);
        ctx.queue.submit([encoder.finish()]);
        // Texel (x, y) is texels[(2y + x) * 4..][..4]; invocation g reads (g % 2, g / 2).
        assert_eq!(out.read(&ctx).unwrap(), texels);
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
