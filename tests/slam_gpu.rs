//! The SLAM system on the GPU backend (`--backend gpu`): every bundle adjustment
//! (`ba::gpu`, f32 kernels) and every on-the-fly correlation lookup (`corr::GpuCorr`) run on
//! the adapter, the update operator on the CPU. A short synthetic RGB-D run must track every
//! frame, land within [`ATE_TOL_M`] of the CPU backend's ATE (f32 kernels against f64, so
//! not bit-equal), follow the CPU trajectory pose by pose within [`POSE_TOL_M`], and repeat
//! bit for bit. Skips without an adapter unless `DENSA_REQUIRE_GPU=1`; on lavapipe:
//! `VK_DRIVER_FILES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json DENSA_REQUIRE_GPU=1
//! cargo test --test slam_gpu`.

mod common;

use densa::app::{DenseRunSummary, resolve_run_backend, run_dense};
use densa::sim::SimConfig;
use densa::slam::SlamMode;

/// Frames of the short run (lavapipe runs the correlation lookups about 25x slower than the
/// CPU backend, so the run stays short).
const FRAMES: usize = 16;
/// Frame rate of the synthetic camera: a third of the default 30 fps, so that 16 frames move
/// far enough for several keyframes (the frontend's window BA and the backend's global BA
/// run on the GPU too).
const FPS: f64 = 10.0;
/// Largest allowed |ATE(gpu) − ATE(cpu)|, metres. f32 kernels against f64 change the BA
/// steps by rounding only: on lavapipe the two ATEs (about 4.3 mm) agree to 1e-6 m. 0.1 mm
/// leaves room for adapters that round differently (fused multiply-add) and still catches a
/// GPU path that solves a different problem.
const ATE_TOL_M: f64 = 1e-4;
/// Largest allowed distance between the GPU and CPU camera centres of the same frame,
/// metres: 1.1e-7 m measured on lavapipe, the same margin as [`ATE_TOL_M`].
const POSE_TOL_M: f64 = 1e-4;
/// The ATE both backends must reach on this sequence (the sim rgbd bound of
/// `tests/slam_e2e.rs`).
const ATE_MAX_M: f64 = 0.01;

fn sim_rgbd(backend: &str) -> (DenseRunSummary, densa::Trajectory) {
    let dataset = common::sim_dataset(
        SimConfig {
            width: 160,
            height: 120,
            frames: FRAMES,
            fps: FPS,
            ..SimConfig::default()
        },
        false,
    );
    let dir = tempfile::tempdir().unwrap();
    let options = common::run_options(
        SlamMode::Rgbd,
        common::sim_slam_config(),
        dir.path(),
        backend,
    );
    let (summary, _) = run_dense(&dataset, &options, |_| {}).unwrap();
    let traj = densa::Trajectory::read_tum(&dir.path().join("trajectory.tum")).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(json["backend"], summary.backend.as_str());
    (summary, traj)
}

#[test]
fn gpu_backend_tracks_like_the_cpu_and_repeats() {
    let Some(ctx) = densa::gpu::test_support::context_or_skip("slam_gpu") else {
        return;
    };
    let adapter = ctx.info.name.clone();
    drop(ctx);
    let cpu = sim_rgbd("cpu");
    let gpu = sim_rgbd("gpu");
    let again = sim_rgbd("gpu");
    for (name, (s, _)) in [("cpu", &cpu), ("gpu", &gpu)] {
        println!("{name}: {}", s.to_table());
    }
    let (c, g) = (&cpu.0, &gpu.0);
    assert_eq!(c.backend, "cpu");
    assert_eq!(c.adapter, None);
    assert_eq!(g.backend, "wgpu");
    assert_eq!(g.adapter.as_deref(), Some(adapter.as_str()));
    assert_eq!(g.tracked_frames, FRAMES, "gpu: every frame tracked");
    assert_eq!(c.tracked_frames, FRAMES, "cpu: every frame tracked");
    assert!(!g.partial);
    assert!(
        g.keyframes >= 3,
        "the run must exercise the frontend and backend BA ({} keyframes)",
        g.keyframes
    );
    assert!(g.stats.stages.frontend > 0.0 && g.stats.stages.backend > 0.0);
    let ate = |s: &DenseRunSummary| s.ate_rmse_m.expect("sim has ground truth");
    let (ate_c, ate_g) = (ate(c), ate(g));
    println!("ATE cpu {ate_c:.6} m, gpu {ate_g:.6} m");
    assert!(ate_g < ATE_MAX_M, "gpu ATE {ate_g} m");
    assert!(
        (ate_g - ate_c).abs() <= ATE_TOL_M,
        "gpu ATE {ate_g} m vs cpu {ate_c} m"
    );
    assert_eq!(gpu.1.len(), FRAMES);
    assert_eq!(cpu.1.len(), FRAMES);
    let mut worst = 0.0f64;
    for k in 0..FRAMES {
        let (pc, pg) = (cpu.1.world_from_cam[k], gpu.1.world_from_cam[k]);
        worst = worst.max((pc.translation - pg.translation).length());
    }
    println!("largest gpu-cpu camera centre distance {worst:.2e} m");
    assert!(
        worst <= POSE_TOL_M,
        "gpu pose differs from cpu by {worst} m"
    );
    // The trajectory file keeps more digits than the f32 rounding moves the poses, so a
    // run that matches the CPU exactly did not use the GPU kernels.
    assert!(
        worst > 0.0,
        "f32 kernels cannot match f64 exactly: was the GPU used?"
    );
    // Deterministic: no atomics, fixed-order reductions.
    assert_eq!(
        gpu.1.world_from_cam, again.1.world_from_cam,
        "two gpu runs differ"
    );
    assert_eq!(gpu.0.ate_rmse_m, again.0.ate_rmse_m);
    assert_eq!(gpu.0.keyframes, again.0.keyframes);
}

#[test]
fn the_engine_stays_send_with_a_gpu_context() {
    fn assert_send<T: Send>() {}
    assert_send::<densa::slam::Slam>();
    assert_send::<std::sync::Arc<densa::gpu::GpuContext>>();
}

#[test]
fn cpu_request_never_opens_a_device_and_bad_requests_are_errors() {
    // `cpu` never touches wgpu, even with an adapter name that matches nothing.
    assert!(
        resolve_run_backend("cpu", Some("densa-test-no-such-adapter"))
            .unwrap()
            .is_none()
    );
    let err = resolve_run_backend("cuda", None).unwrap_err().to_string();
    assert!(
        err.contains("`cuda`") && err.contains("auto, gpu or cpu"),
        "{err}"
    );
    // `gpu` with an adapter that does not exist is an error (no silent CPU fallback) ...
    let err = resolve_run_backend("gpu", Some("densa-test-no-such-adapter")).unwrap_err();
    assert!(err.to_string().contains("adapter"), "{err}");
    // ... while `auto` falls back to the CPU.
    assert!(
        resolve_run_backend("auto", Some("densa-test-no-such-adapter"))
            .unwrap()
            .is_none()
    );
}
