//! ONNX depth models against the committed tiny networks (`tests/fixtures/prior/`, random
//! init, written by `tools/make_depth_models.py`) with the I/O contracts of Depth Anything,
//! MiDaS and ZoeDepth: densa's output vs PyTorch's reference (max abs ≤ 1e-4), contract
//! errors, and `densa run/demo --mode prior --depth-model FILE.onnx` from the CLI.
//!
//! Tests skip with "skipping: ..." only when the ONNX Runtime library is missing; with
//! `DENSA_REQUIRE_ORT=1` a missing library fails them instead.

mod common;

use densa::io::Frame;
use densa::prior::onnx::{OnnxDepthModel, resize_map};
use densa::prior::{DepthModel, PriorOutput};
use std::path::{Path, PathBuf};

/// densa vs PyTorch, max abs.
const TOLERANCE: f32 = 1e-4;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/prior")
        .join(name)
}

fn frame_from_u8(bytes: &[u8], w: u32, h: u32) -> Frame {
    Frame {
        index: 0,
        tstamp_secs: 0.0,
        image: image::RgbImage::from_raw(w, h, bytes.to_vec()).unwrap(),
        right: None,
        intrinsics: densa::geometry::Intrinsics::new(50.0, 50.0, w as f64 / 2.0, h as f64 / 2.0),
        depth_m: None,
        depth_tstamp_secs: None,
        rolling_shutter: None,
    }
}

#[test]
fn tiny_models_match_pytorch() {
    if !common::ort_available() {
        return;
    }
    for (name, output) in [
        ("tiny_depth_anything", PriorOutput::RelativeInverseDepth),
        ("tiny_midas", PriorOutput::RelativeInverseDepth),
        ("tiny_zoedepth", PriorOutput::MetricDepth),
    ] {
        let mut model = OnnxDepthModel::from_file(&fixture(&format!("{name}.onnx"))).unwrap();
        assert_eq!(model.output(), output, "{name}");
        let (h, w) = model.input_size();
        let bytes = std::fs::read(fixture(&format!("{name}.input_u8.bin"))).unwrap();
        assert_eq!(bytes.len(), h * w * 3, "{name}");
        let reference: Vec<f32> = std::fs::read(fixture(&format!("{name}.output.bin")))
            .unwrap()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let pred = model
            .predict(&frame_from_u8(&bytes, w as u32, h as u32))
            .unwrap();
        assert_eq!((pred.width as usize, pred.height as usize), (w, h));
        assert_eq!(pred.data.len(), reference.len(), "{name}");
        let max = pred
            .data
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        println!("{name}: max |densa - pytorch| = {max:.2e}");
        assert!(max <= TOLERANCE, "{name}: {max}");
        // At another frame size the output is resized back to the frame.
        let big = frame_from_u8(&vec![128u8; 50 * 40 * 3], 50, 40);
        let p = model.predict(&big).unwrap();
        assert_eq!((p.width, p.height, p.data.len()), (50, 40, 2000));
        assert!(p.data.iter().all(|v| v.is_finite() && *v > 0.0));
    }
}

#[test]
fn contract_errors_are_clear() {
    // No manifest entry for the file, and a missing file: errors naming the path.
    let dir = tempfile::tempdir().unwrap();
    let stray = dir.path().join("stray.onnx");
    std::fs::copy(fixture("tiny_midas.onnx"), &stray).unwrap();
    let err = OnnxDepthModel::from_file(&stray).unwrap_err().to_string();
    assert!(err.contains("manifest.toml"), "{err}");
    let err = OnnxDepthModel::from_file(&dir.path().join("missing.onnx"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("missing.onnx"), "{err}");
    // A manifest entry without meta.output.
    let text = std::fs::read_to_string(fixture("manifest.toml"))
        .unwrap()
        .replace(
            "output = \"relative_inverse_depth\"",
            "output = \"disparity\"",
        );
    std::fs::write(dir.path().join("manifest.toml"), text).unwrap();
    std::fs::copy(
        fixture("tiny_midas.onnx"),
        dir.path().join("tiny_midas.onnx"),
    )
    .unwrap();
    let err = OnnxDepthModel::from_file(&dir.path().join("tiny_midas.onnx"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("meta.output") && err.contains("disparity"),
        "{err}"
    );
}

#[test]
fn resize_map_keeps_holes_and_constants() {
    let src = vec![2.0f32; 12];
    assert_eq!(resize_map(&src, 4, 3, 4, 3), src);
    let up = resize_map(&src, 4, 3, 9, 7);
    assert!(up.iter().all(|v| (*v - 2.0).abs() < 1e-6));
    let mut holes = src.clone();
    holes[5] = 0.0;
    let up = resize_map(&holes, 4, 3, 8, 6);
    assert!(up.contains(&0.0));
    assert!(up.iter().all(|v| *v == 0.0 || (*v - 2.0).abs() < 1e-6));
}

fn densa() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_densa"))
}

#[test]
fn cli_demo_prior_with_tiny_onnx_models() {
    if !common::ort_available() {
        return;
    }
    let out = tempfile::tempdir().unwrap();
    let status = densa()
        .args(["-q", "demo", "--mode", "prior", "--frames", "8"])
        .args(["--width", "96", "--height", "72", "--depth-model"])
        .arg(fixture("tiny_depth_anything.onnx"))
        .arg("--metric-model")
        .arg(fixture("tiny_zoedepth.onnx"))
        .arg("--out")
        .arg(out.path())
        .output()
        .unwrap();
    // The tiny models' depths are untrained, so tracking may lose most frames: the run then
    // exits with status 3, its outputs written all the same.
    let code = status.status.code();
    assert!(
        code == Some(0) || code == Some(3),
        "{code:?}: {}",
        String::from_utf8_lossy(&status.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(
        code == Some(3),
        json["verdict"] == "mostly_lost",
        "{}",
        json["verdict"]
    );
    assert_eq!(json["mode"], "prior");
    assert_eq!(json["prior"]["depth_model"], "tiny_depth_anything");
    assert_eq!(json["prior"]["metric_model"], "tiny_zoedepth");
    assert_eq!(json["frames"], 8);
}

#[test]
fn cli_run_prior_on_tum_with_tiny_onnx_and_simulated() {
    let Some(root) = common::data_root("cli_run_prior_on_tum") else {
        return;
    };
    let dir = root.join("tum_rgbd_fr1_rpy");
    let mut models: Vec<Vec<std::ffi::OsString>> = vec![vec!["simulated".into()]];
    if common::ort_available() {
        models.push(vec![
            fixture("tiny_midas.onnx").into(),
            "--metric-model".into(),
            fixture("tiny_zoedepth.onnx").into(),
        ]);
    }
    for m in models {
        let out = tempfile::tempdir().unwrap();
        let o = densa()
            .arg("-q")
            .arg("run")
            .arg(&dir)
            .args(["--format", "tum", "--mode", "prior", "--max-frames", "6"])
            .arg("--depth-model")
            .args(&m)
            .arg("--out")
            .arg(out.path())
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{m:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let json: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.path().join("summary.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(json["frames"], 6, "{m:?}");
        assert!(!json["prior"]["fits"].as_array().unwrap().is_empty());
    }
    // A bad model name is a clear error.
    let out = tempfile::tempdir().unwrap();
    let o = densa()
        .arg("run")
        .arg(&dir)
        .args(["--format", "tum", "--mode", "prior", "--max-frames", "2"])
        .args(["--depth-model", "simulated:abc", "--out"])
        .arg(out.path())
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("simulated:"));
}
