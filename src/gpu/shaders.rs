//! Shader sources, composition, naga validation and the kernel cache.
//!
//! - Every top-level `shaders/*.wgsl` file has one [`ShaderId`]; every include-only prelude in
//!   `shaders/common/` has one [`Prelude`]. Sources are embedded with `include_str!`, so the
//!   binary needs no shader files at run time. `tests/shader_validation.rs` checks that no file
//!   on disk lacks its id.
//! - [`compose_source`] concatenates the shader's preludes (in the listed order) before the
//!   shader, each preceded by a `// --- <file> ---` banner; WGSL has no `#include`.
//! - [`validate`] parses with naga's WGSL front-end and runs the validator with
//!   [`VALIDATION_CAPABILITIES`] (no `FLOAT64`, so f64 in a shader is an error); it also
//!   rejects atomics (densa reduces through CSR gathers, see [`super`]). No adapter is needed.
//! - [`Kernels`] caches compiled shader modules per [`ShaderId`] and compute pipelines per
//!   `(ShaderId, entry point)` (candle-style); each is built once per [`GpuContext`].
//!   Building a kernel checks its declared [`KernelSpec::bindings`] against the bindings the
//!   entry point really uses (naga reflection), so host and shader cannot drift apart silently.

use super::context::GpuContext;
use super::error::GpuError;
use super::pipeline::{BindingKind, ComputeKernel};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, PoisonError};

/// naga capabilities shaders may use: subgroup operations and f16 (both optional device
/// features, see [`super::context::OPTIONAL_FEATURES`]). `FLOAT64` is deliberately absent.
pub const VALIDATION_CAPABILITIES: naga::valid::Capabilities = naga::valid::Capabilities::SUBGROUP
    .union(naga::valid::Capabilities::SUBGROUP_BARRIER)
    .union(naga::valid::Capabilities::SHADER_FLOAT16);

/// An include-only prelude in `shaders/common/`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Prelude {
    /// `common/se3.wgsl`: quaternions, SO(3)/SE(3) exp, log, compose, inverse, act, adjoint.
    Se3,
    /// `common/proj.wgsl`: pinhole proj, iproj and the proj Jacobian.
    Proj,
    /// `common/f16.wgsl`: binary16 packing of two values per u32 word (f16 volume storage).
    F16,
    /// `common/ba_params.wgsl`: the BA kernels' uniform parameters and layout constants.
    BaParams,
    /// `common/reduce_tree.wgsl`: workgroup sums through a tree in workgroup memory.
    ReduceTree,
    /// `common/reduce_subgroup.wgsl`: the same sums through `subgroupAdd` (needs
    /// `wgpu::Features::SUBGROUP`).
    ReduceSubgroup,
    /// `common/corr_volume_params.wgsl`: the volume kernels' uniform parameters.
    CorrVolumeParams,
}

impl Prelude {
    /// Every prelude.
    pub const ALL: [Prelude; 7] = [
        Self::Se3,
        Self::Proj,
        Self::F16,
        Self::BaParams,
        Self::ReduceTree,
        Self::ReduceSubgroup,
        Self::CorrVolumeParams,
    ];

    /// File name relative to `shaders/`.
    pub fn file_name(&self) -> &'static str {
        match self {
            Self::Se3 => "common/se3.wgsl",
            Self::Proj => "common/proj.wgsl",
            Self::F16 => "common/f16.wgsl",
            Self::BaParams => "common/ba_params.wgsl",
            Self::ReduceTree => "common/reduce_tree.wgsl",
            Self::ReduceSubgroup => "common/reduce_subgroup.wgsl",
            Self::CorrVolumeParams => "common/corr_volume_params.wgsl",
        }
    }

    /// The WGSL source.
    pub fn source(&self) -> &'static str {
        match self {
            Self::Se3 => include_str!("../../shaders/common/se3.wgsl"),
            Self::Proj => include_str!("../../shaders/common/proj.wgsl"),
            Self::F16 => include_str!("../../shaders/common/f16.wgsl"),
            Self::BaParams => include_str!("../../shaders/common/ba_params.wgsl"),
            Self::ReduceTree => include_str!("../../shaders/common/reduce_tree.wgsl"),
            Self::ReduceSubgroup => include_str!("../../shaders/common/reduce_subgroup.wgsl"),
            Self::CorrVolumeParams => {
                include_str!("../../shaders/common/corr_volume_params.wgsl")
            }
        }
    }
}

/// A top-level shader file in `shaders/`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ShaderId {
    /// `geometry_check.wgsl`: evaluates the se3/proj preludes for the GPU-vs-CPU test.
    GeometryCheck,
    /// `corr_volume.wgsl`: register-blocked all-pairs correlation volume (f32 / packed f16).
    CorrVolume,
    /// `corr_volume_tex.wgsl`: the volume for CPU adapters, features read through a texture
    /// and shared across a subgroup (needs `wgpu::Features::SUBGROUP`).
    CorrVolumeTex,
    /// `corr_pool.wgsl`: 2×2 average pooling of a correlation pyramid level.
    CorrPool,
    /// `corr_sample.wgsl`: bilinear window lookup of one pyramid level.
    CorrSample,
    /// `corr_alt.wgsl`: feature-map pooling and the on-the-fly correlation lookup.
    CorrAlt,
    /// `ba_linearize.wgsl`: dense-BA residuals, Jacobians and per-workgroup block sums
    /// (tree reduction).
    BaLinearize,
    /// `ba_linearize.wgsl` with the subgroup reduction prelude.
    BaLinearizeSubgroup,
    /// `ba_accum.wgsl`: dense-BA per-edge blocks from the partial sums.
    BaAccum,
    /// `ba_depth.wgsl`: dense-BA depth terms `C`, `w` per source pixel (CSR gather).
    BaDepth,
    /// `ba_schur.wgsl`: dense-BA Schur-complement pixel sums per edge pair (tree reduction).
    BaSchur,
    /// `ba_schur.wgsl` with the subgroup reduction prelude.
    BaSchurSubgroup,
    /// `ba_backsub.wgsl`: dense-BA depth back-substitution.
    BaBacksub,
    /// `ba_retract.wgsl`: dense-BA inverse-depth retraction.
    BaRetract,
}

impl ShaderId {
    /// Every shader.
    pub const ALL: [ShaderId; 14] = [
        Self::GeometryCheck,
        Self::CorrVolume,
        Self::CorrVolumeTex,
        Self::CorrPool,
        Self::CorrSample,
        Self::CorrAlt,
        Self::BaLinearize,
        Self::BaLinearizeSubgroup,
        Self::BaAccum,
        Self::BaDepth,
        Self::BaSchur,
        Self::BaSchurSubgroup,
        Self::BaBacksub,
        Self::BaRetract,
    ];

    /// File name relative to `shaders/`.
    pub fn file_name(&self) -> &'static str {
        match self {
            Self::GeometryCheck => "geometry_check.wgsl",
            Self::CorrVolume => "corr_volume.wgsl",
            Self::CorrVolumeTex => "corr_volume_tex.wgsl",
            Self::CorrPool => "corr_pool.wgsl",
            Self::CorrSample => "corr_sample.wgsl",
            Self::CorrAlt => "corr_alt.wgsl",
            Self::BaLinearize | Self::BaLinearizeSubgroup => "ba_linearize.wgsl",
            Self::BaAccum => "ba_accum.wgsl",
            Self::BaDepth => "ba_depth.wgsl",
            Self::BaSchur | Self::BaSchurSubgroup => "ba_schur.wgsl",
            Self::BaBacksub => "ba_backsub.wgsl",
            Self::BaRetract => "ba_retract.wgsl",
        }
    }

    /// The shader's own WGSL source (without preludes).
    pub fn source(&self) -> &'static str {
        match self {
            Self::GeometryCheck => include_str!("../../shaders/geometry_check.wgsl"),
            Self::CorrVolume => include_str!("../../shaders/corr_volume.wgsl"),
            Self::CorrVolumeTex => include_str!("../../shaders/corr_volume_tex.wgsl"),
            Self::CorrPool => include_str!("../../shaders/corr_pool.wgsl"),
            Self::CorrSample => include_str!("../../shaders/corr_sample.wgsl"),
            Self::CorrAlt => include_str!("../../shaders/corr_alt.wgsl"),
            Self::BaLinearize | Self::BaLinearizeSubgroup => {
                include_str!("../../shaders/ba_linearize.wgsl")
            }
            Self::BaAccum => include_str!("../../shaders/ba_accum.wgsl"),
            Self::BaDepth => include_str!("../../shaders/ba_depth.wgsl"),
            Self::BaSchur | Self::BaSchurSubgroup => include_str!("../../shaders/ba_schur.wgsl"),
            Self::BaBacksub => include_str!("../../shaders/ba_backsub.wgsl"),
            Self::BaRetract => include_str!("../../shaders/ba_retract.wgsl"),
        }
    }

    /// The preludes composed before the shader, in order.
    pub fn preludes(&self) -> &'static [Prelude] {
        match self {
            Self::GeometryCheck => &[Prelude::Se3, Prelude::Proj],
            Self::CorrVolume | Self::CorrVolumeTex => &[Prelude::F16, Prelude::CorrVolumeParams],
            Self::CorrPool | Self::CorrSample => &[Prelude::F16],
            Self::CorrAlt => &[],
            Self::BaLinearize | Self::BaSchur => &[Prelude::BaParams, Prelude::ReduceTree],
            Self::BaLinearizeSubgroup | Self::BaSchurSubgroup => {
                &[Prelude::BaParams, Prelude::ReduceSubgroup]
            }
            Self::BaAccum | Self::BaDepth | Self::BaBacksub | Self::BaRetract => {
                &[Prelude::BaParams]
            }
        }
    }
}

/// The banner put before each composed file.
pub fn banner(file_name: &str) -> String {
    format!("// --- {file_name} ---\n")
}

/// The shader's preludes followed by the shader, each after a [`banner`].
pub fn compose_source(id: ShaderId) -> String {
    let mut out = String::new();
    for prelude in id.preludes() {
        out.push_str(&banner(prelude.file_name()));
        out.push_str(prelude.source());
        if !out.ends_with('\n') {
            out.push('\n');
        }
    }
    out.push_str(&banner(id.file_name()));
    out.push_str(id.source());
    out
}

/// Maps a byte offset in the composed source to `file:line` of the original file, using the
/// banners.
fn locate(source: &str, offset: usize) -> Option<String> {
    let mut file = None;
    let mut line_in_file = 0usize;
    let mut pos = 0usize;
    for line in source.split_inclusive('\n') {
        if let Some(name) = line
            .strip_prefix("// --- ")
            .and_then(|s| s.trim_end().strip_suffix(" ---"))
        {
            file = Some(name.to_string());
            line_in_file = 0;
        } else {
            line_in_file += 1;
        }
        if offset < pos + line.len() {
            return file.map(|f| format!("{f}:{line_in_file}"));
        }
        pos += line.len();
    }
    None
}

/// Parses and validates WGSL `source`, reporting errors against `file`.
pub fn validate_source(
    file: &str,
    source: &str,
) -> Result<(naga::Module, naga::valid::ModuleInfo), GpuError> {
    let shader_err = |message: String| GpuError::Shader {
        file: file.to_string(),
        message,
    };
    let module = naga::front::wgsl::parse_str(source).map_err(|e| {
        let at = e
            .location(source)
            .and_then(|loc| locate(source, loc.offset as usize))
            .map(|l| format!(" (at {l})"))
            .unwrap_or_default();
        shader_err(format!(
            "WGSL parse error{at}: {}",
            e.emit_to_string_with_path(source, file)
        ))
    })?;
    for (_, ty) in module.types.iter() {
        if let naga::TypeInner::Atomic(_) = ty.inner {
            return Err(shader_err(
                "atomics are not allowed in densa shaders (reduce per workgroup, then gather \
                 through CSR)"
                    .to_string(),
            ));
        }
    }
    let mut validator =
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), VALIDATION_CAPABILITIES);
    let info = validator.validate(&module).map_err(|e| {
        shader_err(format!(
            "validation error: {}",
            e.emit_to_string_with_path(source, file)
        ))
    })?;
    Ok((module, info))
}

/// Composes and validates a shader with naga (no adapter needed).
pub fn validate(id: ShaderId) -> Result<naga::Module, GpuError> {
    validate_with_info(id).map(|(m, _)| m)
}

/// Like [`validate`], also returning naga's module info (per-entry-point global usage).
pub fn validate_with_info(
    id: ShaderId,
) -> Result<(naga::Module, naga::valid::ModuleInfo), GpuError> {
    validate_source(id.file_name(), &compose_source(id))
}

/// The bindings (group 0) an entry point uses, by binding index, from naga's reflection.
pub fn entry_bindings(
    module: &naga::Module,
    info: &naga::valid::ModuleInfo,
    entry: &str,
) -> Option<Vec<(u32, u32, BindingKind)>> {
    let index = module.entry_points.iter().position(|ep| ep.name == entry)?;
    let fn_info = info.get_entry_point(index);
    let mut out = Vec::new();
    for (handle, var) in module.global_variables.iter() {
        let Some(binding) = &var.binding else {
            continue;
        };
        if fn_info[handle].is_empty() {
            continue;
        }
        let kind = match var.space {
            naga::AddressSpace::Uniform => BindingKind::Uniform,
            naga::AddressSpace::Storage { access } => {
                if access.contains(naga::StorageAccess::STORE) {
                    BindingKind::StorageReadWrite
                } else {
                    BindingKind::StorageRead
                }
            }
            naga::AddressSpace::Handle => match module.types[var.ty].inner {
                naga::TypeInner::Image {
                    dim: naga::ImageDimension::D2,
                    arrayed: false,
                    class:
                        naga::ImageClass::Sampled {
                            kind: naga::ScalarKind::Float,
                            multi: false,
                        },
                } => BindingKind::Texture2dFloat,
                _ => BindingKind::Other,
            },
            _ => BindingKind::Other,
        };
        out.push((binding.group, binding.binding, kind));
    }
    out.sort_by_key(|&(g, b, _)| (g, b));
    Some(out)
}

/// The workgroup size of an entry point.
pub fn entry_workgroup_size(module: &naga::Module, entry: &str) -> Option<[u32; 3]> {
    module
        .entry_points
        .iter()
        .find(|ep| ep.name == entry)
        .map(|ep| ep.workgroup_size)
}

/// One compute entry point and the bindings it takes (group 0, bindings `0..n` in order).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelSpec {
    /// The shader file.
    pub shader: ShaderId,
    /// The `@compute` entry point.
    pub entry: &'static str,
    /// Binding `i` of group 0 has kind `bindings[i]`.
    pub bindings: &'static [BindingKind],
}

impl KernelSpec {
    /// `file:entry`, used in labels and errors.
    pub fn name(&self) -> String {
        format!("{}:{}", self.shader.file_name(), self.entry)
    }

    /// Checks the declared bindings against the shader's reflection.
    pub fn check(
        &self,
        module: &naga::Module,
        info: &naga::valid::ModuleInfo,
    ) -> Result<[u32; 3], GpuError> {
        let mismatch = |message: String| GpuError::BindingMismatch {
            kernel: self.name(),
            file: self.shader.file_name().to_string(),
            message,
        };
        let used = entry_bindings(module, info, self.entry)
            .ok_or_else(|| mismatch(format!("no entry point `{}`", self.entry)))?;
        let declared: Vec<(u32, u32, BindingKind)> = self
            .bindings
            .iter()
            .enumerate()
            .map(|(i, &k)| (0, i as u32, k))
            .collect();
        if used != declared {
            return Err(mismatch(format!(
                "declared (group, binding, kind) {declared:?}, shader uses {used:?}"
            )));
        }
        entry_workgroup_size(module, self.entry)
            .ok_or_else(|| mismatch(format!("no entry point `{}`", self.entry)))
    }
}

/// A shader compiled for one device.
#[derive(Debug)]
pub struct CompiledShader {
    /// The device module.
    pub module: wgpu::ShaderModule,
    /// naga's IR (for reflection).
    pub naga: naga::Module,
    /// naga's validation info.
    pub info: naga::valid::ModuleInfo,
}

/// Cache of compiled shaders and compute kernels (built once, shared through `Arc`).
#[derive(Debug, Default)]
pub struct Kernels {
    shaders: Mutex<HashMap<ShaderId, Arc<CompiledShader>>>,
    kernels: Mutex<HashMap<(ShaderId, &'static str), Arc<ComputeKernel>>>,
}

impl Kernels {
    /// An empty cache.
    pub fn new() -> Self {
        Self::default()
    }

    /// The compiled shader, built on first use.
    pub fn shader(&self, ctx: &GpuContext, id: ShaderId) -> Result<Arc<CompiledShader>, GpuError> {
        let mut shaders = self.shaders.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(s) = shaders.get(&id) {
            return Ok(Arc::clone(s));
        }
        let source = compose_source(id);
        let (naga_module, info) = validate_source(id.file_name(), &source)?;
        let module = ctx
            .scoped(id.file_name(), || {
                ctx.device
                    .create_shader_module(wgpu::ShaderModuleDescriptor {
                        label: Some(id.file_name()),
                        source: wgpu::ShaderSource::Wgsl(source.into()),
                    })
            })
            .map_err(|e| GpuError::Shader {
                file: id.file_name().to_string(),
                message: format!("device rejected the shader: {e}"),
            })?;
        let compiled = Arc::new(CompiledShader {
            module,
            naga: naga_module,
            info,
        });
        shaders.insert(id, Arc::clone(&compiled));
        Ok(compiled)
    }

    /// The kernel for `spec`, built on first use (bindings checked against the shader).
    pub fn kernel(
        &self,
        ctx: &GpuContext,
        spec: &KernelSpec,
    ) -> Result<Arc<ComputeKernel>, GpuError> {
        let key = (spec.shader, spec.entry);
        if let Some(k) = self
            .kernels
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .get(&key)
        {
            return Ok(Arc::clone(k));
        }
        let shader = self.shader(ctx, spec.shader)?;
        let workgroup_size = spec.check(&shader.naga, &shader.info)?;
        let kernel = Arc::new(ComputeKernel::new(
            ctx,
            &spec.name(),
            &shader.module,
            spec.entry,
            spec.bindings,
            workgroup_size,
        )?);
        let mut kernels = self.kernels.lock().unwrap_or_else(PoisonError::into_inner);
        // Another thread may have built it meanwhile; keep the first one.
        let k = kernels.entry(key).or_insert(kernel);
        Ok(Arc::clone(k))
    }

    /// Number of cached kernels.
    pub fn len(&self) -> usize {
        self.kernels
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .len()
    }

    /// True when no kernel is cached.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locate_maps_offsets_to_file_lines() {
        let src = format!("{}a\nb\n{}c\nd\n", banner("one.wgsl"), banner("two.wgsl"));
        let offset_of = |needle: &str| src.find(needle).unwrap();
        assert_eq!(locate(&src, offset_of("b")).as_deref(), Some("one.wgsl:2"));
        assert_eq!(locate(&src, offset_of("d")).as_deref(), Some("two.wgsl:2"));
        assert_eq!(locate(&src, src.len() + 5), None);
    }

    #[test]
    fn reflection_reports_texture_bindings() {
        let src = "@group(0) @binding(0) var t: texture_2d<f32>;
            @group(0) @binding(1) var u: texture_2d<u32>;
            @group(0) @binding(2) var<storage, read_write> o: array<vec4<f32>>;
            @compute @workgroup_size(1)
            fn main() {
                o[0] = textureLoad(t, vec2<u32>(0u, 0u), 0)
                    + vec4<f32>(textureLoad(u, vec2<u32>(0u, 0u), 0));
            }";
        let (module, info) = validate_source("inline.wgsl", src).unwrap();
        assert_eq!(
            entry_bindings(&module, &info, "main").unwrap(),
            vec![
                (0, 0, BindingKind::Texture2dFloat),
                (0, 1, BindingKind::Other),
                (0, 2, BindingKind::StorageReadWrite),
            ]
        );
    }

    #[test]
    fn kernel_spec_check_catches_wrong_bindings() {
        let (module, info) = validate_with_info(ShaderId::GeometryCheck).unwrap();
        let good = crate::gpu::geometry_check::GEOMETRY_CHECK;
        assert_eq!(good.check(&module, &info).unwrap(), [64, 1, 1]);
        let swapped = KernelSpec {
            bindings: &[
                BindingKind::Uniform,
                BindingKind::StorageReadWrite,
                BindingKind::StorageRead,
            ],
            ..good
        };
        assert!(matches!(
            swapped.check(&module, &info),
            Err(GpuError::BindingMismatch { .. })
        ));
        let missing_entry = KernelSpec {
            entry: "nope",
            ..good
        };
        assert!(missing_entry.check(&module, &info).is_err());
    }
}
