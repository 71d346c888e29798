//! `#[repr(C)]` Pod mirrors of WGSL structs.
//!
//! WGSL layout rules (host-shareable, std430-like): `vec3<f32>` has size 12 and alignment 16,
//! `vec4<f32>` size 16 alignment 16, `vec2<f32>` size 8 alignment 8; a struct's alignment is
//! its largest member alignment and its size is rounded up to it. Rust mirrors use plain
//! `[f32; N]` arrays, spell every padding word out as a `padK` field (the WGSL struct has the
//! same `padK` members), and carry `align(16)` so that `size_of`, `align_of` and every field
//! offset equal naga's layout. `tests/struct_layout.rs` checks this for every struct here.
//!
//! Each struct is marked "Keep in sync" with the WGSL file that declares it, and that file is
//! marked back.

use bytemuck::{Pod, Zeroable};

/// An SE(3) pose `p ↦ R(q) p + t`, f32. Quaternion `q = [x, y, z, w]`.
///
/// Keep in sync with `shaders/common/se3.wgsl` (`struct Se3`).
#[repr(C, align(16))]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct Se3Gpu {
    /// Translation.
    pub t: [f32; 3],
    /// Padding (vec3 → vec4 alignment).
    pub pad0: f32,
    /// Unit quaternion, xyzw.
    pub q: [f32; 4],
}

impl Se3Gpu {
    /// The identity pose.
    pub const IDENTITY: Self = Self {
        t: [0.0; 3],
        pad0: 0.0,
        q: [0.0, 0.0, 0.0, 1.0],
    };

    /// From host storage order `[tx, ty, tz, qx, qy, qz, qw]` (rounded to f32).
    pub fn from_storage(s: [f64; 7]) -> Self {
        Self {
            t: [s[0] as f32, s[1] as f32, s[2] as f32],
            pad0: 0.0,
            q: [s[3] as f32, s[4] as f32, s[5] as f32, s[6] as f32],
        }
    }

    /// From a host pose (rounded to f32).
    pub fn from_se3(pose: &crate::geometry::Se3) -> Self {
        Self::from_storage(pose.to_storage())
    }

    /// Host storage order `[tx, ty, tz, qx, qy, qz, qw]`.
    pub fn to_storage(&self) -> [f64; 7] {
        let (t, q) = (self.t, self.q);
        [
            f64::from(t[0]),
            f64::from(t[1]),
            f64::from(t[2]),
            f64::from(q[0]),
            f64::from(q[1]),
            f64::from(q[2]),
            f64::from(q[3]),
        ]
    }
}

/// Uniform params of `shaders/geometry_check.wgsl`.
///
/// Keep in sync with `shaders/geometry_check.wgsl` (`struct GeometryCheckParams`).
#[repr(C, align(16))]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GeometryCheckParams {
    /// Number of valid records N.
    pub count: u32,
    /// Padding.
    pub pad0: u32,
    /// Padding.
    pub pad1: u32,
    /// Padding.
    pub pad2: u32,
    /// Pinhole intrinsics `[fx, fy, cx, cy]`, pixels.
    pub intrinsics: [f32; 4],
}

/// One input record of `shaders/geometry_check.wgsl`.
///
/// Keep in sync with `shaders/geometry_check.wgsl` (`struct GeometryCheckInput`).
#[repr(C, align(16))]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GeometryCheckInput {
    /// The pose T under test.
    pub pose: Se3Gpu,
    /// A second pose U, for T · U.
    pub other: Se3Gpu,
    /// Tangent translation part τ.
    pub tau: [f32; 3],
    /// Padding.
    pub pad0: f32,
    /// Tangent rotation part φ.
    pub phi: [f32; 3],
    /// Padding.
    pub pad1: f32,
    /// Homogeneous point `[X, Y, Z, W]`, `W ≠ 0` (the Euclidean point is `xyz / W`).
    pub point: [f32; 4],
    /// Pixel `(u, v)` for iproj.
    pub pixel: [f32; 2],
    /// Inverse depth for iproj.
    pub disp: f32,
    /// Padding.
    pub pad2: f32,
}

/// One output record of `shaders/geometry_check.wgsl` (see the WGSL comments per field).
///
/// Keep in sync with `shaders/geometry_check.wgsl` (`struct GeometryCheckOutput`).
#[repr(C, align(16))]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GeometryCheckOutput {
    /// Exp(ξ).
    pub exp: Se3Gpu,
    /// Log(T), translation part.
    pub log_tau: [f32; 3],
    /// Padding.
    pub pad0: f32,
    /// Log(T), rotation part.
    pub log_phi: [f32; 3],
    /// Padding.
    pub pad1: f32,
    /// T · U.
    pub compose: Se3Gpu,
    /// T⁻¹.
    pub inverse: Se3Gpu,
    /// Exp(ξ) · T.
    pub retract: Se3Gpu,
    /// T · (point.xyz / point.w).
    pub act: [f32; 3],
    /// Padding.
    pub pad2: f32,
    /// T · point (homogeneous).
    pub act_h: [f32; 4],
    /// Ad_T ξ, translation part.
    pub adj_tau: [f32; 3],
    /// Padding.
    pub pad3: f32,
    /// Ad_T ξ, rotation part.
    pub adj_phi: [f32; 3],
    /// Padding.
    pub pad4: f32,
    /// Log(Exp(ξ)), translation part.
    pub log_exp_tau: [f32; 3],
    /// Padding.
    pub pad5: f32,
    /// Log(Exp(ξ)), rotation part.
    pub log_exp_phi: [f32; 3],
    /// Padding.
    pub pad6: f32,
    /// proj(act), pixels.
    pub proj_uv: [f32; 2],
    /// proj_h(act_h), pixels (equals `proj_uv` up to rounding).
    pub proj_h_uv: [f32; 2],
    /// Row u of ∂proj/∂P at P = act.
    pub jac_u: [f32; 3],
    /// Padding.
    pub pad7: f32,
    /// Row v of ∂proj/∂P at P = act.
    pub jac_v: [f32; 3],
    /// Padding.
    pub pad8: f32,
    /// iproj(pixel, disp).
    pub iproj: [f32; 4],
}

/// `(field name, byte offset)` of a mirror struct, in declaration order; the struct layout test
/// compares them with naga's member offsets.
pub type FieldOffsets = Vec<(&'static str, usize)>;

macro_rules! field_offsets {
    ($ty:ty { $($field:ident),* $(,)? }) => {
        vec![$((stringify!($field), std::mem::offset_of!($ty, $field))),*]
    };
}

/// Every mirror struct: `(WGSL struct name, shader file, size, align, fields)`.
pub fn layouts() -> Vec<MirrorLayout> {
    vec![
        MirrorLayout {
            wgsl_name: "Se3",
            file: "common/se3.wgsl",
            size: std::mem::size_of::<Se3Gpu>(),
            align: std::mem::align_of::<Se3Gpu>(),
            fields: field_offsets!(Se3Gpu { t, pad0, q }),
        },
        MirrorLayout {
            wgsl_name: "GeometryCheckParams",
            file: "geometry_check.wgsl",
            size: std::mem::size_of::<GeometryCheckParams>(),
            align: std::mem::align_of::<GeometryCheckParams>(),
            fields: field_offsets!(GeometryCheckParams {
                count,
                pad0,
                pad1,
                pad2,
                intrinsics
            }),
        },
        MirrorLayout {
            wgsl_name: "GeometryCheckInput",
            file: "geometry_check.wgsl",
            size: std::mem::size_of::<GeometryCheckInput>(),
            align: std::mem::align_of::<GeometryCheckInput>(),
            fields: field_offsets!(GeometryCheckInput {
                pose,
                other,
                tau,
                pad0,
                phi,
                pad1,
                point,
                pixel,
                disp,
                pad2
            }),
        },
        MirrorLayout {
            wgsl_name: "GeometryCheckOutput",
            file: "geometry_check.wgsl",
            size: std::mem::size_of::<GeometryCheckOutput>(),
            align: std::mem::align_of::<GeometryCheckOutput>(),
            fields: field_offsets!(GeometryCheckOutput {
                exp,
                log_tau,
                pad0,
                log_phi,
                pad1,
                compose,
                inverse,
                retract,
                act,
                pad2,
                act_h,
                adj_tau,
                pad3,
                adj_phi,
                pad4,
                log_exp_tau,
                pad5,
                log_exp_phi,
                pad6,
                proj_uv,
                proj_h_uv,
                jac_u,
                pad7,
                jac_v,
                pad8,
                iproj
            }),
        },
        MirrorLayout {
            wgsl_name: "CorrVolumeParams",
            file: "common/corr_volume_params.wgsl",
            size: std::mem::size_of::<CorrVolumeParams>(),
            align: std::mem::align_of::<CorrVolumeParams>(),
            fields: field_offsets!(CorrVolumeParams {
                edges,
                pixels,
                dim4,
                row_words,
                scale,
                pad0,
                pad1,
                pad2
            }),
        },
        MirrorLayout {
            wgsl_name: "CorrPoolParams",
            file: "corr_pool.wgsl",
            size: std::mem::size_of::<CorrPoolParams>(),
            align: std::mem::align_of::<CorrPoolParams>(),
            fields: field_offsets!(CorrPoolParams {
                items,
                src_w,
                src_row_words,
                dst_h,
                dst_w,
                dst_row_words,
                pad0,
                pad1
            }),
        },
        MirrorLayout {
            wgsl_name: "CorrSampleParams",
            file: "corr_sample.wgsl",
            size: std::mem::size_of::<CorrSampleParams>(),
            align: std::mem::align_of::<CorrSampleParams>(),
            fields: field_offsets!(CorrSampleParams {
                items,
                h2,
                w2,
                row_words,
                radius,
                channels,
                chan_offset,
                inv_scale
            }),
        },
        MirrorLayout {
            wgsl_name: "CorrAltParams",
            file: "corr_alt.wgsl",
            size: std::mem::size_of::<CorrAltParams>(),
            align: std::mem::align_of::<CorrAltParams>(),
            fields: field_offsets!(CorrAltParams {
                items,
                pixels,
                dim4,
                frame_stride,
                src_offset,
                src_w,
                dst_offset,
                h2,
                w2,
                radius,
                channels,
                chan_offset,
                scale,
                inv_scale,
                pad0,
                pad1
            }),
        },
        MirrorLayout {
            wgsl_name: "BaParams",
            file: "common/ba_params.wgsl",
            size: std::mem::size_of::<BaParams>(),
            align: std::mem::align_of::<BaParams>(),
            fields: field_offsets!(BaParams {
                edges,
                pixels,
                width,
                frames,
                groups,
                pairs,
                huber,
                min_depth_ratio,
                intrinsics,
                min_disp,
                alpha,
                pad0,
                pad1
            }),
        },
    ]
}

/// The host layout of one mirror struct, as [`layouts`] reports it.
#[derive(Clone, Debug)]
pub struct MirrorLayout {
    /// The WGSL struct name.
    pub wgsl_name: &'static str,
    /// The shader file (relative to `shaders/`) declaring it.
    pub file: &'static str,
    /// `size_of` in bytes.
    pub size: usize,
    /// `align_of` in bytes.
    pub align: usize,
    /// Field names and offsets in declaration order.
    pub fields: FieldOffsets,
}

/// Uniform params of the volume kernels (`corr_volume*.wgsl`, every entry point). Scalars only, so the
/// WGSL alignment is 4; the size is a multiple of 16 for the uniform binding.
///
/// Keep in sync with `shaders/common/corr_volume_params.wgsl` (`struct CorrVolumeParams`, the
/// prelude of `corr_volume.wgsl` and `corr_volume_tex.wgsl`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct CorrVolumeParams {
    /// Edges in this chunk.
    pub edges: u32,
    /// Pixels per frame P = H·W.
    pub pixels: u32,
    /// D / 4.
    pub dim4: u32,
    /// Output words per volume row (P for f32, ceil(P / 2) for packed f16).
    pub row_words: u32,
    /// The correlation scale s (1 / sqrt(D) by default).
    pub scale: f32,
    /// Padding.
    pub pad0: u32,
    /// Padding.
    pub pad1: u32,
    /// Padding.
    pub pad2: u32,
}

/// Uniform params of `shaders/corr_pool.wgsl`.
///
/// Keep in sync with `shaders/corr_pool.wgsl` (`struct CorrPoolParams`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct CorrPoolParams {
    /// Work items (output cells for f32, output words for f16).
    pub items: u32,
    /// Width of the source level.
    pub src_w: u32,
    /// Words per source row.
    pub src_row_words: u32,
    /// Output cell rows.
    pub dst_h: u32,
    /// Output cell columns.
    pub dst_w: u32,
    /// Words per output row.
    pub dst_row_words: u32,
    /// Padding.
    pub pad0: u32,
    /// Padding.
    pub pad1: u32,
}

/// Uniform params of `shaders/corr_sample.wgsl` (one pyramid level).
///
/// Keep in sync with `shaders/corr_sample.wgsl` (`struct CorrSampleParams`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct CorrSampleParams {
    /// Source pixels in this chunk.
    pub items: u32,
    /// Cell rows of the level.
    pub h2: u32,
    /// Cell columns of the level.
    pub w2: u32,
    /// Words per volume row of the level.
    pub row_words: u32,
    /// Lookup radius r.
    pub radius: u32,
    /// Output channels per pixel C.
    pub channels: u32,
    /// First output channel of the level.
    pub chan_offset: u32,
    /// 1 / 2^k.
    pub inv_scale: f32,
}

/// Uniform params of `shaders/corr_alt.wgsl` (both entry points).
///
/// Keep in sync with `shaders/corr_alt.wgsl` (`struct CorrAltParams`).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct CorrAltParams {
    /// Work items of the dispatch.
    pub items: u32,
    /// Pixels per frame P.
    pub pixels: u32,
    /// D / 4.
    pub dim4: u32,
    /// vec4 words per frame of the feature pyramid.
    pub frame_stride: u32,
    /// Offset (vec4 words within a frame) of the level read.
    pub src_offset: u32,
    /// Width of the level read.
    pub src_w: u32,
    /// Offset of the level written (feature pooling).
    pub dst_offset: u32,
    /// Cell rows of level k.
    pub h2: u32,
    /// Cell columns of level k.
    pub w2: u32,
    /// Lookup radius r.
    pub radius: u32,
    /// Output channels per pixel C.
    pub channels: u32,
    /// First output channel of level k.
    pub chan_offset: u32,
    /// The correlation scale s (1 / sqrt(D) by default).
    pub scale: f32,
    /// 1 / 2^k.
    pub inv_scale: f32,
    /// Padding.
    pub pad0: u32,
    /// Padding.
    pub pad1: u32,
}

/// Uniform parameters of the dense-BA kernels (`shaders/ba_*.wgsl`).
///
/// Keep in sync with `struct BaParams` in `shaders/common/ba_params.wgsl`, the prelude of
/// every `ba_*.wgsl` kernel.
#[repr(C, align(16))]
#[derive(Clone, Copy, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct BaParams {
    /// Number of edges E.
    pub edges: u32,
    /// Pixels per frame H·W.
    pub pixels: u32,
    /// Grid width W.
    pub width: u32,
    /// Number of frames N.
    pub frames: u32,
    /// Partial sums per edge, `ceil(H·W / 64)`.
    pub groups: u32,
    /// Number of Schur edge pairs P.
    pub pairs: u32,
    /// Huber threshold (whitened pixels); `<= 0` disables it.
    pub huber: f32,
    /// Validity threshold on `Z_target / Z_source`.
    pub min_depth_ratio: f32,
    /// `(fx, fy, cx, cy)` at grid resolution.
    pub intrinsics: [f32; 4],
    /// Smallest inverse depth after retraction.
    pub min_disp: f32,
    /// Weight α of the sensor-depth term.
    pub alpha: f32,
    /// Padding.
    pub pad0: u32,
    /// Padding.
    pub pad1: u32,
}
