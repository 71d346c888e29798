//! The `densa` binary as a new user runs it: demo, eval (against evo's numbers), info, and
//! clear errors for what is missing or not built yet.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn densa(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_densa"))
        .args(args)
        .env("RUST_LOG", "error")
        .output()
        .expect("running the densa binary")
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/evo")
}

#[test]
fn eval_json_matches_evo_sim3_case() {
    let cases: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("cases.json")).unwrap())
            .unwrap();
    let case = &cases["cases"][0];
    let gt = fixtures().join(case["gt"].as_str().unwrap());
    let est = fixtures().join(case["est"].as_str().unwrap());
    let run = case["runs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["name"] == "ape_trans_sim3")
        .expect("the fixture has a Sim3 APE run");
    let out = densa(&[
        "eval",
        gt.to_str().unwrap(),
        est.to_str().unwrap(),
        "--align",
        "sim3",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for stat in ["rmse", "mean", "median", "std", "min", "max"] {
        let ours = report["ate"][stat].as_f64().unwrap();
        let evo = run["stats"][stat].as_f64().unwrap();
        assert!(
            (ours - evo).abs() < 1e-6,
            "{stat}: densa {ours} vs evo {evo}"
        );
    }
    assert!(report["rotation_rmse_deg"].as_f64().is_some());
}

#[test]
fn eval_reports_a_missing_file_by_name() {
    let out = densa(&["eval", "/nonexistent/gt.tum", "/nonexistent/est.tum"]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/gt.tum"), "{err}");
}

#[test]
fn eval_rejects_an_unknown_alignment() {
    let gt = fixtures().join("tum_rgb_sim3_gt.txt");
    let out = densa(&[
        "eval",
        gt.to_str().unwrap(),
        gt.to_str().unwrap(),
        "--align",
        "affine",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("affine"));
}

#[test]
fn demo_writes_ground_truth_and_slam_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("demo");
    let out = densa(&[
        "demo",
        "--frames",
        "4",
        "--width",
        "64",
        "--height",
        "48",
        "--ply-stride",
        "2",
        "-q",
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let gt = densa::Trajectory::read_tum(&out_dir.join("groundtruth.tum")).unwrap();
    assert_eq!(gt.len(), 4);
    let cloud = densa::io::ply::read_ply(&out_dir.join("points_gt.ply")).unwrap();
    // Frames 0 and 2, every 2nd pixel in x and y, all with valid depth inside the room.
    assert_eq!(cloud.points.len(), 2 * 32 * 24);
    // The SLAM outputs of the run on the same sequence.
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(summary["frames"], 4);
    assert_eq!(summary["mode"], "rgbd");
    assert!(summary["ate_rmse_m"].as_f64().is_some());
    let est = densa::Trajectory::read_tum(&out_dir.join("trajectory.tum")).unwrap();
    assert_eq!(est.stamps_secs, gt.stamps_secs);
    assert!(out_dir.join("keyframes.tum").is_file());
    assert!(out_dir.join("points.ply").is_file());
}

#[test]
fn run_reports_a_missing_dataset_by_name() {
    let out = densa(&["run", "/nonexistent/seq", "--format", "tum"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/seq"));
}

#[test]
fn info_json_lists_adapters_and_onnxruntime() {
    let out = densa(&["info", "--json", "--backend", "cpu"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["backend"], "cpu");
    assert!(v["adapters"].is_array());
    let ort = &v["onnxruntime"];
    // Either a version or the reason it is missing, never neither.
    assert!(
        ort["version"].is_string() || ort["error"].is_string(),
        "{ort}"
    );
    if std::env::var_os("DENSA_REQUIRE_GPU").is_some_and(|v| v == "1") {
        assert!(
            !v["adapters"].as_array().unwrap().is_empty(),
            "DENSA_REQUIRE_GPU=1 but `densa info` lists no adapter"
        );
    }
}

#[test]
fn unknown_backend_is_rejected() {
    let out = densa(&["info", "--backend", "tpu"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("tpu"));
}

#[test]
fn missing_onnxruntime_is_a_clear_status_not_a_panic() {
    let out = Command::new(env!("CARGO_BIN_EXE_densa"))
        .args(["info", "--json", "--backend", "cpu"])
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let err = v["onnxruntime"]["error"]
        .as_str()
        .expect("an error is reported");
    assert!(err.contains("/nonexistent/libonnxruntime.so"), "{err}");
    assert!(v["onnxruntime"]["version"].is_null());
}

#[test]
fn eval_into_a_closed_pipe_exits_quietly() {
    // `densa eval … | head -1`: stdout closes early; the process must not panic.
    let dir = tempfile::tempdir().unwrap();
    let traj = dir.path().join("t.tum");
    let mut text = String::new();
    for k in 0..200 {
        let a = k as f64 * 0.05;
        text.push_str(&format!(
            "{} {} {} {} 0 0 0 1\n",
            k as f64 * 0.1,
            a.cos(),
            a.sin(),
            0.1 * a
        ));
    }
    std::fs::write(&traj, text).unwrap();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_densa"))
        .args(["eval", traj.to_str().unwrap(), traj.to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Close our end of stdout at once.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "stderr: {stderr}");
    assert!(
        out.status.success(),
        "status {:?}, stderr: {stderr}",
        out.status
    );
}

#[test]
fn demo_config_overlay_is_read_and_a_bad_key_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[ba]\nalpha_dpth = 3.0\n").unwrap();
    let out = densa(&[
        "demo",
        "--frames",
        "4",
        "--width",
        "64",
        "--height",
        "48",
        "-q",
        "--config",
        bad.to_str().unwrap(),
        "--out",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("bad.toml") && stderr.contains("alpha_dpth"),
        "stderr: {stderr}"
    );
}

#[test]
fn config_prints_every_preset_as_commented_toml_that_reads_back_the_same() {
    let dir = tempfile::tempdir().unwrap();
    for preset in ["droid", "tum", "euroc", "kitti"] {
        for mode in [None, Some("rgbd")] {
            let mut args = vec!["config", "--preset", preset];
            args.extend(mode.iter().flat_map(|m| ["--mode", *m]));
            let out = densa(&args);
            let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
            assert!(
                out.status.success(),
                "{args:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
            assert!(stdout.contains("\n[frontend]\n"), "{stdout}");
            assert!(
                stdout.contains("\n# Update rounds when tracking a frame."),
                "{stdout}"
            );
            let path = dir.path().join(format!("{preset}.toml"));
            std::fs::write(&path, &stdout).unwrap();
            // Read back over the same preset, the file prints the same configuration.
            let mut again = args.clone();
            again.extend(["--config", path.to_str().unwrap()]);
            let back = densa(&again);
            assert!(back.status.success(), "{again:?}");
            let back = String::from_utf8_lossy(&back.stdout).into_owned();
            let body = |s: &str| s.lines().skip(1).collect::<Vec<_>>().join("\n");
            assert_eq!(body(&back), body(&stdout), "{args:?}");
        }
    }
    // The mode's defaults are written out only with --mode.
    let plain = String::from_utf8_lossy(&densa(&["config"]).stdout).into_owned();
    assert!(plain.contains("\n# frontend_iters = "), "{plain}");
    let rgbd = String::from_utf8_lossy(&densa(&["config", "--mode", "rgbd"]).stdout).into_owned();
    assert!(rgbd.contains("\nfrontend_iters = 2\n"), "{rgbd}");
    let tum = String::from_utf8_lossy(&densa(&["config", "--format", "tum"]).stdout).into_owned();
    assert!(tum.contains("\nreadout_s = 0.03\n"), "{tum}");
}

#[test]
fn config_refuses_a_removed_key_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("old.toml");
    std::fs::write(&path, "[frontend]\niters1 = 4\n").unwrap();
    let out = densa(&["config", "--config", path.to_str().unwrap()]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("`frontend.iters1`")
            && stderr.contains("old.toml")
            && stderr.contains("system.frontend_iters"),
        "stderr: {stderr}"
    );
}

#[test]
fn vocab_train_writes_a_vocabulary_that_loads_and_names_bad_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("images");
    std::fs::create_dir(&images).unwrap();
    let scene = densa::sim::SimScene::new(&densa::sim::SimConfig {
        width: 320,
        height: 240,
        frames: 3,
        ..Default::default()
    })
    .unwrap();
    for i in 0..3 {
        scene
            .render(i)
            .unwrap()
            .rgb
            .save(images.join(format!("{i}.png")))
            .unwrap();
    }
    let out_path = dir.path().join("v.bin");
    let out = densa(&[
        "-q",
        "vocab",
        "train",
        images.to_str().unwrap(),
        "--out",
        out_path.to_str().unwrap(),
        "--k",
        "4",
        "--levels",
        "3",
        "--features",
        "300",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v = densa::place::Vocabulary::load(&out_path).unwrap();
    assert_eq!((v.k(), v.levels()), (4, 3));
    assert!(v.n_words() > 16, "{} words", v.n_words());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("from") && stdout.contains("3 images"),
        "{stdout}"
    );
    let missing = dir.path().join("nothing_here");
    let out = densa(&[
        "-q",
        "vocab",
        "train",
        missing.to_str().unwrap(),
        "--out",
        "x.bin",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nothing_here"));
}
