//! The filter pipeline end to end: the depth modes on the synthetic sequence (exact ground
//! truth), and, under `DENSA_DATA`, a TUM RGB-D window and a KITTI stereo window with the
//! vehicle model, scored against trackers that never move or stop. Bounds are the accuracy
//! measured at these sizes with margin.

mod common;

use common::broken::broken_trackers;
use densa::app::{EkfStats, RunOptions, run_ekf};
use densa::config::{SlamConfig, SlamMode};
use densa::sim::SimConfig;

/// A run of the filter pipeline in `mode` on the 320 x 240 sim sequence of `frames` frames.
fn sim_run(
    mode: SlamMode,
    frames: usize,
    tweak: impl FnOnce(&mut SlamConfig),
) -> (densa::app::RunSummary<EkfStats>, tempfile::TempDir) {
    let dataset = common::sim_dataset(
        SimConfig {
            width: 320,
            height: 240,
            frames,
            ..SimConfig::default()
        },
        mode == SlamMode::Stereo,
    );
    let mut config = common::sim_slam_config().for_sparse_pipeline();
    tweak(&mut config);
    let dir = tempfile::tempdir().unwrap();
    let prior = (mode == SlamMode::Prior).then_some(densa::prior::PriorSpec {
        depth_model: densa::prior::ModelSpec::Simulated { seed: 0 },
        metric_model: None,
    });
    let options = RunOptions {
        prior,
        ..common::run_options(mode, config, dir.path(), "cpu")
    };
    let (summary, _) = run_ekf(&dataset, &options, |_| {}).unwrap();
    println!("{}", summary.to_table());
    (summary, dir)
}

fn check_outputs(dir: &std::path::Path, frames: usize) -> serde_json::Value {
    let traj = densa::Trajectory::read_tum(&dir.join("trajectory.tum")).unwrap();
    assert_eq!(traj.len(), frames, "a pose for every frame");
    let kf = densa::Trajectory::read_tum(&dir.join("keyframes.tum")).unwrap();
    assert!(!kf.is_empty());
    let cloud = densa::io::ply::read_ply(&dir.join("points.ply")).unwrap();
    assert!(cloud.points.len() > 20, "{} points", cloud.points.len());
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["pipeline"], "ekf");
    assert_eq!(summary["frames"], frames);
    assert_eq!(summary["partial"], false);
    for key in [
        "features",
        "landmarks",
        "searched",
        "matched",
        "mean_search_px",
    ] {
        assert_eq!(
            summary["per_frame"][key].as_array().unwrap().len(),
            frames,
            "{key}"
        );
    }
    assert!(summary["retention"]["landmarks"].as_u64().unwrap() > 10);
    summary
}

#[test]
fn sim_rgbd_ekf_end_to_end() {
    let (s, dir) = sim_run(SlamMode::Rgbd, 60, |_| {});
    check_outputs(dir.path(), 60);
    assert!(s.lost_frames.is_empty(), "lost {:?}", s.lost_frames);
    let a = s.accuracy.unwrap();
    assert!(a.ate_rmse_m < 0.02, "rgbd ATE {} m", a.ate_rmse_m);
    assert!(
        a.rotation_rmse_deg_orientation_aligned < 1.0,
        "rgbd rotation {} deg",
        a.rotation_rmse_deg_orientation_aligned
    );
    assert!(s.stats.mean_matched > 15.0, "{}", s.stats.mean_matched);
}

#[test]
fn sim_stereo_ekf_end_to_end() {
    let (s, dir) = sim_run(SlamMode::Stereo, 60, |_| {});
    check_outputs(dir.path(), 60);
    let a = s.accuracy.unwrap();
    assert!(a.ate_rmse_m < 0.03, "stereo ATE {} m", a.ate_rmse_m);
    assert!(
        a.rotation_rmse_deg_orientation_aligned < 1.5,
        "stereo rotation {} deg",
        a.rotation_rmse_deg_orientation_aligned
    );
}

#[test]
fn sim_prior_ekf_end_to_end() {
    let (s, dir) = sim_run(SlamMode::Prior, 60, |_| {});
    check_outputs(dir.path(), 60);
    let a = s.accuracy.unwrap();
    assert_eq!(a.alignment, densa::eval::Alignment::Se3);
    assert!(a.ate_rmse_m < 0.03, "prior ATE {} m", a.ate_rmse_m);
}

#[test]
fn ekf_runs_are_deterministic() {
    let (_, a) = sim_run(SlamMode::Rgbd, 20, |_| {});
    let (_, b) = sim_run(SlamMode::Rgbd, 20, |_| {});
    for f in ["trajectory.tum", "keyframes.tum", "points.ply"] {
        assert_eq!(
            std::fs::read(a.path().join(f)).unwrap(),
            std::fs::read(b.path().join(f)).unwrap(),
            "{f}"
        );
    }
}

#[test]
fn the_landmark_count_stays_bounded() {
    let (s, _) = sim_run(SlamMode::Rgbd, 40, |c| {
        c.ekf.max_landmarks = 30;
        c.ekf.target_visible = 25;
    });
    let most = s.stats.per_frame.landmarks.iter().copied().max().unwrap();
    assert!(most <= 30, "{most} landmarks in the state");
}

#[test]
fn the_ekf_pipeline_refuses_a_gpu_backend() {
    let dataset = common::small_sim(4);
    let dir = tempfile::tempdir().unwrap();
    let options = common::run_options(SlamMode::Rgbd, common::sim_slam_config(), dir.path(), "gpu");
    let err = run_ekf(&dataset, &options, |_| {}).expect_err("gpu refused");
    assert!(err.to_string().contains("CPU"), "{err}");
}

/// A CPU run of the filter pipeline on shared data, with its broken-tracker scores.
fn shared_run(
    test: &str,
    sub: &str,
    format: densa::io::DatasetFormat,
    mode: SlamMode,
    config: SlamConfig,
) -> Option<(
    densa::app::RunSummary<EkfStats>,
    common::broken::BrokenTrackers,
)> {
    let dir = common::data_root(test)?.join(sub);
    let probe = densa::io::open_dataset(&dir, format, &Default::default()).unwrap();
    let (w, h) = probe.image_size();
    let mut load = config.input.load_options(w, h);
    load.load_depth = matches!(mode, SlamMode::Rgbd | SlamMode::Prior);
    load.load_right = mode == SlamMode::Stereo;
    let ds = densa::io::open_dataset(&dir, format, &load).unwrap();
    let out = tempfile::tempdir().unwrap();
    let options = common::run_options(mode, config.clone(), out.path(), "cpu");
    let (s, _) = run_ekf(ds.as_ref(), &options, |_| {}).unwrap();
    println!("{}", s.to_table());
    let alignment = if mode == SlamMode::Mono {
        densa::eval::Alignment::Sim3
    } else {
        densa::eval::Alignment::Se3
    };
    let broken = broken_trackers(&dir, format, &config, out.path(), alignment);
    broken.print(test);
    Some((s, broken))
}

/// fr1/xyz at full resolution, the first 150 frames (5 s of a camera sliding over a desk).
#[test]
fn tum_xyz_rgbd_ekf_window() {
    let mut config = SlamConfig::tum().for_sparse_pipeline();
    config.input.stride = 1;
    config.input.max_frames = Some(150);
    let Some((s, broken)) = shared_run(
        "tum_xyz_rgbd_ekf_window",
        "tum_rgbd_fr1_xyz",
        densa::io::DatasetFormat::Tum,
        SlamMode::Rgbd,
        config,
    ) else {
        return;
    };
    let a = s.accuracy.unwrap();
    assert!(a.ate_rmse_m < 0.03, "ATE {} m", a.ate_rmse_m);
    broken.assert_ate_beats(0.3);
    broken.assert_rotation_beats(0.5);
    broken.assert_final_beats(0.3);
}

/// KITTI 00's first 40 frames (about 35 m forward) in stereo with the vehicle model: far
/// from the sparse pipeline's accuracy (see docs/ekf.md), but it must follow the car.
#[test]
fn kitti_stereo_cvtr_ekf_window() {
    let mut config = SlamConfig::kitti().for_sparse_pipeline();
    config.input.max_frames = Some(40);
    config.ekf.motion_model = densa::ekf::MotionKind::Cvtr;
    let Some((s, broken)) = shared_run(
        "kitti_stereo_cvtr_ekf_window",
        "kitti_odometry_00_first100",
        densa::io::DatasetFormat::Kitti,
        SlamMode::Stereo,
        config,
    ) else {
        return;
    };
    let a = s.accuracy.unwrap();
    assert!(a.ate_rmse_m < 3.5, "ATE {} m", a.ate_rmse_m);
    broken.assert_ate_beats(0.35);
    broken.assert_final_beats(0.5);
}
