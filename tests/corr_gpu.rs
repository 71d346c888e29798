//! wgpu correlation backend against the f64 reference and the CPU backend: shapes that are not
//! multiples of the workgroup tile, borders, sub-pixel and far-outside coordinates, chunked
//! batches, workgroup shapes, f16 storage.
//!
//! Run on lavapipe: `VK_DRIVER_FILES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
//! DENSA_REQUIRE_GPU=1 cargo test --test corr_gpu`. Without an adapter the tests print
//! "skipping" and pass.

use densa::corr::reference::{self, BackendErrors};
use densa::corr::{
    CorrBackend, CorrConfig, CorrError, CpuCorr, Edge, FeatureMaps, GpuCorr, GpuCorrOptions,
    VolumeKernelKind, VolumeStorage,
};
use densa::gpu::test_support::context_or_skip;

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
    for (n, &(h, w, d)) in SHAPES.iter().enumerate() {
        for config in [
            CorrConfig::default(),
            CorrConfig {
                levels: 2,
                radius: 1,
            },
        ] {
            let feats = reference::random_features(n as u64, 3, h, w, d);
            let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
            let coords = reference::stress_coords(10 + n as u64, 3, h, w);
            let gpu = GpuCorr::new(&ctx, config, GpuCorrOptions::default()).unwrap();
            let e = reference::backend_errors(&gpu, &fmaps, &edges(), &coords).unwrap();
            check(
                &format!("{} {h}x{w}x{d} {config:?}", gpu.name()),
                &e,
                F32_TOL,
            );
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
    ];
    for (kind, wg) in shapes {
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
    let err = GpuCorr::new(
        &ctx,
        config,
        GpuCorrOptions {
            volume_workgroup: Some([0, 8]),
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
        "{err}"
    );
}
