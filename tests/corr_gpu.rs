//! wgpu correlation backend against the f64 reference and the CPU backend: shapes that are not
//! multiples of the workgroup tile, borders, sub-pixel and far-outside coordinates, chunked
//! batches, every volume kernel and workgroup shape, f16 storage, the texture layout of the
//! `TexRows32x8` kernel under small texture limits, and adapters without subgroups.
//!
//! Run on lavapipe: `VK_DRIVER_FILES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
//! DENSA_REQUIRE_GPU=1 cargo test --test corr_gpu`. Without an adapter the tests print
//! "skipping" and pass.

use densa::corr::gpu::tex_kernel_supported;
use densa::corr::reference::{self, BackendErrors};
use densa::corr::{
    CorrBackend, CorrConfig, CorrError, CpuCorr, Edge, FeatureMaps, GpuCorr, GpuCorrOptions,
    VolumeKernelKind, VolumeStorage,
};
use densa::gpu::test_support::{context_or_skip, context_with_options_or_skip};
use densa::gpu::{GpuContext, GpuOptions, LimitsRequest};

/// f32 (GPU) vs f64 tolerance, `|a − b| / (1 + |b|)`.
const F32_TOL: f64 = 1e-5;
/// f16 storage vs f64: binary16 has a relative spacing of 2^-10, so one rounding is at most
/// 2^-11 ≈ 4.9e-4 relative; the pooled levels and the bilinear mix add a few of those.
const F16_TOL: f64 = 2e-3;

/// (h, w, d): P = 63, 143, 20 are not multiples of the 32×32 tile or of 64.
const SHAPES: [(usize, usize, usize); 3] = [(7, 9, 8), (13, 11, 12), (4, 5, 4)];

fn edges() -> Vec<Edge> {
    vec![Edge::new(0, 1), Edge::new(2, 0), Edge::new(1, 1)]
}

/// The adapter's default and every explicit volume kernel it can run.
fn kernels(ctx: &GpuContext) -> Vec<VolumeKernelKind> {
    let mut out = vec![
        VolumeKernelKind::Auto,
        VolumeKernelKind::Block4x4,
        VolumeKernelKind::Rows8x4,
    ];
    if tex_kernel_supported(ctx) {
        out.push(VolumeKernelKind::TexRows32x8);
    }
    out
}

fn check(label: &str, e: &BackendErrors, tol: f64) {
    assert!(
        e.lookup_max_abs > 0.1,
        "{label}: reference lookup is ~0: {e:?}"
    );
    assert!(e.pyramid < tol, "{label}: pyramid {e:?}");
    assert!(e.lookup < tol, "{label}: lookup {e:?}");
    assert!(e.alt < F32_TOL, "{label}: alt (always f32) {e:?}");
    assert!(e.alt_vs_stored < tol, "{label}: alt vs stored {e:?}");
}

#[test]
fn gpu_matches_f64_reference_and_cpu() {
    let Some(ctx) = context_or_skip("gpu_matches_f64_reference_and_cpu") else {
        return;
    };
    for config in [
        CorrConfig::default(),
        CorrConfig {
            levels: 2,
            radius: 1,
        },
    ] {
        // One backend per kernel (the volume pipeline is built per backend).
        let gpus: Vec<GpuCorr<'_>> = kernels(&ctx)
            .into_iter()
            .map(|volume_kernel| {
                let options = GpuCorrOptions {
                    volume_kernel,
                    ..Default::default()
                };
                GpuCorr::new(&ctx, config, options).unwrap()
            })
            .collect();
        for (n, &(h, w, d)) in SHAPES.iter().enumerate() {
            let feats = reference::random_features(n as u64, 3, h, w, d);
            let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
            let coords = reference::stress_coords(10 + n as u64, 3, h, w);
            for gpu in &gpus {
                let label = format!(
                    "{} {:?} {h}x{w}x{d} {config:?}",
                    gpu.name(),
                    gpu.volume_kernel()
                );
                let e = reference::backend_errors(gpu, &fmaps, &edges(), &coords).unwrap();
                check(&label, &e, F32_TOL);
            }
            let gpu = &gpus[0];
            // And against the CPU backend directly.
            let cpu = CpuCorr::new(config).unwrap();
            let a = cpu
                .lookup(&cpu.build(&fmaps, &edges()).unwrap(), &coords)
                .unwrap();
            let b = gpu
                .lookup(&gpu.build(&fmaps, &edges()).unwrap(), &coords)
                .unwrap();
            let a64: Vec<f64> = a.iter().map(|&v| f64::from(v)).collect();
            let err = reference::max_mixed_error(&b, &a64);
            assert!(err < F32_TOL, "{h}x{w}x{d}: GPU vs CPU {err}");
        }
    }
}

/// The maps' scale reaches the kernels: with DROID-SLAM's `1/16` (the learned operator's) the
/// GPU matches the f64 reference and the CPU, and the default `1/√D` result times `√D / 16`.
#[test]
fn gpu_honours_the_droid_correlation_scale() {
    use densa::corr::CorrScale;
    let Some(ctx) = context_or_skip("gpu_honours_the_droid_correlation_scale") else {
        return;
    };
    let config = CorrConfig::default();
    let gpu = GpuCorr::new(&ctx, config, GpuCorrOptions::default()).unwrap();
    let cpu = CpuCorr::new(config).unwrap();
    let (h, w, d) = SHAPES[1];
    let feats = reference::random_features(7, 3, h, w, d);
    let plain = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
    let droid = plain.clone().with_scale(CorrScale::Droid);
    let coords = reference::stress_coords(17, 3, h, w);
    let e = reference::backend_errors(&gpu, &droid, &edges(), &coords).unwrap();
    assert!(
        e.lookup < F32_TOL && e.alt < F32_TOL && e.pyramid < F32_TOL,
        "{e:?}"
    );
    let lookup = |maps: &FeatureMaps<'_>| {
        gpu.lookup(&gpu.build(maps, &edges()).unwrap(), &coords)
            .unwrap()
    };
    let (a, b) = (lookup(&droid), lookup(&plain));
    let on_cpu = cpu
        .lookup(&cpu.build(&droid, &edges()).unwrap(), &coords)
        .unwrap();
    let ratio = (d as f32).sqrt() / 16.0;
    let peak = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(peak > 0.1, "{peak}");
    for ((x, y), z) in a.iter().zip(&b).zip(&on_cpu) {
        assert!((x - y * ratio).abs() <= 1e-5 * peak, "{x} vs {y} · {ratio}");
        assert!((x - z).abs() <= 1e-5 * peak, "GPU {x} vs CPU {z}");
    }
}

#[test]
fn cpu_adapters_default_to_the_texture_kernel() {
    let Some(ctx) = context_or_skip("cpu_adapters_default_to_the_texture_kernel") else {
        return;
    };
    let gpu = GpuCorr::new(&ctx, CorrConfig::default(), GpuCorrOptions::default()).unwrap();
    let want = match (ctx.info.device_type, tex_kernel_supported(&ctx)) {
        (wgpu::DeviceType::Cpu, true) => (VolumeKernelKind::TexRows32x8, [16, 1]),
        (wgpu::DeviceType::Cpu, false) => (VolumeKernelKind::Rows8x4, [64, 1]),
        _ => (VolumeKernelKind::Block4x4, [8, 8]),
    };
    assert_eq!(gpu.volume_kernel(), want, "{}", ctx.report().short());
}

#[test]
fn f16_storage_error_is_bounded() {
    let Some(ctx) = context_or_skip("f16_storage_error_is_bounded") else {
        return;
    };
    for (n, &(h, w, d)) in SHAPES.iter().enumerate() {
        let config = CorrConfig::default();
        let feats = reference::random_features(30 + n as u64, 3, h, w, d);
        let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
        let coords = reference::stress_coords(40 + n as u64, 3, h, w);
        let options = GpuCorrOptions {
            storage: VolumeStorage::F16,
            ..Default::default()
        };
        let gpu = GpuCorr::new(&ctx, config, options).unwrap();
        let e = reference::backend_errors(&gpu, &fmaps, &edges(), &coords).unwrap();
        eprintln!("f16 {h}x{w}x{d}: {e:?}");
        check(&format!("f16 {h}x{w}x{d}"), &e, F16_TOL);
        // f16 really rounds: exact f32 agreement would mean the f16 path is not taken.
        assert!(e.pyramid > 1e-5, "f16 pyramid suspiciously exact: {e:?}");
        let pyr = gpu.build(&fmaps, &edges()).unwrap();
        let f32_gpu = GpuCorr::new(&ctx, config, GpuCorrOptions::default()).unwrap();
        let full = f32_gpu.build(&fmaps, &edges()).unwrap();
        assert!(pyr.size_bytes() * 2 <= full.size_bytes() + 2 * 3 * 4 * (h * w) as u64);
    }
}

#[test]
fn chunked_batches_equal_one_batch() {
    let Some(ctx) = context_or_skip("chunked_batches_equal_one_batch") else {
        return;
    };
    let (h, w, d) = (9, 7, 8);
    let frames = 5;
    let edges: Vec<Edge> = (0..7)
        .map(|n| Edge::new(n % frames, (n * 3 + 1) % frames))
        .collect();
    let feats = reference::random_features(7, frames, h, w, d);
    let fmaps = FeatureMaps::new(&feats, frames, h, w, d).unwrap();
    let coords = reference::stress_coords(8, edges.len(), h, w);
    let config = CorrConfig::default();
    for storage in [VolumeStorage::F32, VolumeStorage::F16] {
        let whole = GpuCorr::new(
            &ctx,
            config,
            GpuCorrOptions {
                storage,
                ..Default::default()
            },
        )
        .unwrap();
        let p = (h * w) as u64;
        let split_at = |cap: u64| {
            GpuCorr::new(
                &ctx,
                config,
                GpuCorrOptions {
                    storage,
                    max_binding_bytes: Some(cap),
                    ..Default::default()
                },
            )
            .unwrap()
        };
        // Two edges' f32 volume per binding (room for 3 frames' features).
        let split = split_at((2 * p * p * 4).max(3 * p * d as u64 * 4));
        let a = whole.build(&fmaps, &edges).unwrap();
        let b = split.build(&fmaps, &edges).unwrap();
        assert_eq!(a.chunks(), 1);
        assert!(b.chunks() >= 3, "{storage:?}: {} chunks", b.chunks());
        let (la, lb) = (
            whole.lookup(&a, &coords).unwrap(),
            split.lookup(&b, &coords).unwrap(),
        );
        assert_eq!(la, lb, "{storage:?}: stored lookup differs when chunked");
        // Two edges' alt output per binding.
        let alt_split = split_at(2 * p * config.channels() as u64 * 4);
        let alt_a = whole.lookup_alt(&fmaps, &edges, &coords).unwrap();
        let alt_b = alt_split.lookup_alt(&fmaps, &edges, &coords).unwrap();
        assert_eq!(alt_a, alt_b, "{storage:?}: alt lookup differs when chunked");
        assert_eq!(whole.to_host(&a).unwrap(), split.to_host(&b).unwrap());
    }
    // A cap below one edge's volume is an error naming the limit.
    let tiny = GpuCorr::new(
        &ctx,
        config,
        GpuCorrOptions {
            max_binding_bytes: Some(64),
            ..Default::default()
        },
    )
    .unwrap();
    let err = tiny.build(&fmaps, &edges).unwrap_err();
    assert!(err.to_string().contains("max binding size"), "{err}");
}

#[test]
fn workgroup_shapes_agree() {
    let Some(ctx) = context_or_skip("workgroup_shapes_agree") else {
        return;
    };
    let (h, w, d) = (13, 11, 12);
    let feats = reference::random_features(11, 3, h, w, d);
    let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
    let config = CorrConfig::default();
    let shapes = [
        (VolumeKernelKind::Block4x4, [4, 4]),
        (VolumeKernelKind::Block4x4, [16, 8]),
        (VolumeKernelKind::Block4x4, [3, 5]),
        (VolumeKernelKind::Block4x4, [1, 1]),
        (VolumeKernelKind::Rows8x4, [64, 1]),
        (VolumeKernelKind::Rows8x4, [32, 1]),
        (VolumeKernelKind::Rows8x4, [8, 8]),
        (VolumeKernelKind::Rows8x4, [3, 5]),
        (VolumeKernelKind::TexRows32x8, [16, 1]),
        (VolumeKernelKind::TexRows32x8, [8, 1]),
        (VolumeKernelKind::TexRows32x8, [24, 1]),
        (VolumeKernelKind::TexRows32x8, [64, 1]),
    ];
    let tex = tex_kernel_supported(&ctx);
    for (kind, wg) in shapes {
        if kind == VolumeKernelKind::TexRows32x8 && !tex {
            eprintln!("skipping {kind:?} {wg:?}: no subgroups of 8+ lanes");
            continue;
        }
        for storage in [VolumeStorage::F32, VolumeStorage::F16] {
            let options = |volume_kernel, volume_workgroup| GpuCorrOptions {
                storage,
                volume_kernel,
                volume_workgroup,
                ..Default::default()
            };
            let base =
                GpuCorr::new(&ctx, config, options(VolumeKernelKind::Block4x4, None)).unwrap();
            let want = base
                .to_host(&base.build(&fmaps, &edges()).unwrap())
                .unwrap();
            let gpu = GpuCorr::new(&ctx, config, options(kind, Some(wg))).unwrap();
            assert_eq!(gpu.volume_kernel(), (kind, wg));
            let got = gpu.to_host(&gpu.build(&fmaps, &edges()).unwrap()).unwrap();
            // Same sums in the same order: identical bits.
            assert_eq!(got, want, "{kind:?} workgroup {wg:?} {storage:?}");
        }
    }
    let mut bad = vec![(VolumeKernelKind::Auto, [0, 8])];
    if tex {
        // Rows are shared per subgroup: WG_Y must be 1 and WG_X a multiple of 8.
        bad.extend([
            (VolumeKernelKind::TexRows32x8, [12, 1]),
            (VolumeKernelKind::TexRows32x8, [16, 2]),
        ]);
    }
    for (volume_kernel, wg) in bad {
        let err = GpuCorr::new(
            &ctx,
            config,
            GpuCorrOptions {
                volume_kernel,
                volume_workgroup: Some(wg),
                ..Default::default()
            },
        )
        .unwrap_err();
        assert!(
            matches!(
                err,
                CorrError::Config {
                    field: "volume_workgroup",
                    ..
                }
            ),
            "{volume_kernel:?} {wg:?}: {err}"
        );
    }
}

/// Small texture limits: the feature rows wrap over many texel lines and the texture capacity
/// splits the edges into chunks; the volume must not change (bits).
#[test]
fn texture_kernel_wraps_rows_and_splits_chunks() {
    let name = "texture_kernel_wraps_rows_and_splits_chunks";
    let Some(full) = context_or_skip(name) else {
        return;
    };
    if !tex_kernel_supported(&full) {
        eprintln!("skipping {name}: no subgroups of 8+ lanes");
        return;
    }
    // D / 4 = 3 texels per row, 16 texels per line: 5 rows per line, 80 rows per texture,
    // so at most 4 frames of P = 20 per chunk.
    let mut limits = full.limits();
    limits.max_texture_dimension_2d = 16;
    let options = GpuOptions {
        limits: LimitsRequest::Custom(limits),
        ..Default::default()
    };
    let Some(small) = context_with_options_or_skip(name, &options) else {
        return;
    };
    let (h, w, d) = (4, 5, 12);
    let frames = 6;
    let edges: Vec<Edge> = (0..9)
        .map(|n| Edge::new(n % frames, (n * 5 + 2) % frames))
        .collect();
    let feats = reference::random_features(21, frames, h, w, d);
    let fmaps = FeatureMaps::new(&feats, frames, h, w, d).unwrap();
    let coords = reference::stress_coords(22, edges.len(), h, w);
    let config = CorrConfig::default();
    for storage in [VolumeStorage::F32, VolumeStorage::F16] {
        let options = GpuCorrOptions {
            storage,
            volume_kernel: VolumeKernelKind::TexRows32x8,
            ..Default::default()
        };
        let a = GpuCorr::new(&full, config, options.clone()).unwrap();
        let b = GpuCorr::new(&small, config, options).unwrap();
        let pa = a.build(&fmaps, &edges).unwrap();
        let pb = b.build(&fmaps, &edges).unwrap();
        assert_eq!(pa.chunks(), 1, "{storage:?}");
        assert!(pb.chunks() >= 3, "{storage:?}: {} chunks", pb.chunks());
        assert_eq!(
            a.to_host(&pa).unwrap(),
            b.to_host(&pb).unwrap(),
            "{storage:?}"
        );
        if storage == VolumeStorage::F32 {
            let e = reference::backend_errors(&b, &fmaps, &edges, &coords).unwrap();
            check("small texture limits", &e, F32_TOL);
        }
    }
}

/// Without subgroups the texture kernel is refused with a clear error and CPU adapters fall
/// back to `Rows8x4`.
#[test]
fn texture_kernel_needs_subgroups() {
    let name = "texture_kernel_needs_subgroups";
    let options = GpuOptions {
        optional_features: densa::gpu::OPTIONAL_FEATURES - wgpu::Features::SUBGROUP,
        ..Default::default()
    };
    let Some(ctx) = context_with_options_or_skip(name, &options) else {
        return;
    };
    assert!(!tex_kernel_supported(&ctx));
    let config = CorrConfig::default();
    let err = GpuCorr::new(
        &ctx,
        config,
        GpuCorrOptions {
            volume_kernel: VolumeKernelKind::TexRows32x8,
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            CorrError::Config {
                field: "volume_kernel",
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("SUBGROUP"), "{err}");
    let gpu = GpuCorr::new(&ctx, config, GpuCorrOptions::default()).unwrap();
    if ctx.info.device_type == wgpu::DeviceType::Cpu {
        assert_eq!(gpu.volume_kernel().0, VolumeKernelKind::Rows8x4);
    }
    let (h, w, d) = SHAPES[1];
    let feats = reference::random_features(5, 3, h, w, d);
    let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
    let coords = reference::stress_coords(6, 3, h, w);
    let e = reference::backend_errors(&gpu, &fmaps, &edges(), &coords).unwrap();
    check("no subgroups", &e, F32_TOL);
}

/// `densa bench corr` on a tiny shape: GPU figures present, the sweep times every kernel the
/// adapter runs and names the ones it skips.
#[test]
fn bench_report_sweeps_kernels() {
    use densa::app::bench::corr::{BenchOptions, BenchShape, run};
    let Some(ctx) = context_or_skip("bench_report_sweeps_kernels") else {
        return;
    };
    let shape = BenchShape {
        edges: 2,
        h: 5,
        w: 7,
        d: 8,
    };
    let sweep = vec![
        (VolumeKernelKind::Rows8x4, [8, 1]),
        (VolumeKernelKind::TexRows32x8, [16, 1]),
    ];
    let options = BenchOptions {
        shapes: vec![shape],
        repeats: 1,
        volume_sweep: sweep.clone(),
        sweep_shape: shape,
        ..Default::default()
    };
    let report = run(&options).unwrap();
    let s = &report.shapes[0];
    assert!(s.gpu_gflops.is_some_and(|g| g > 0.0), "{s:?}");
    assert!(s.f16_lookup_max_abs_err.is_some_and(|e| e < 1e-2), "{s:?}");
    let timed: Vec<_> = report
        .volume_sweep
        .iter()
        .map(|r| (r.kernel, r.workgroup))
        .collect();
    if tex_kernel_supported(&ctx) {
        assert_eq!(timed, sweep);
        assert!(report.sweep_skipped.is_empty());
    } else {
        assert_eq!(timed, sweep[..1]);
        assert_eq!(report.sweep_skipped.len(), 1, "{:?}", report.sweep_skipped);
    }
    assert!(report.volume_sweep.iter().all(|r| r.gflops > 0.0));
    let json = serde_json::to_string(&report).unwrap();
    assert!(json.contains("\"sweep_skipped\""), "{json}");
}
