//! ONNX networks against the committed tiny DROID export (`tests/fixtures/net/`, random init,
//! written by `tools/droid_export/droid_export.py --widths tiny --reference`): load-time
//! checks, and densa's outputs against PyTorch's reference outputs (max abs ≤ 1e-4).
//!
//! Tests skip with "skipping: ..." only when the ONNX Runtime library is missing; with
//! `DENSA_REQUIRE_ORT=1` a missing library fails them instead.

mod common;

use densa::net::manifest::Manifest;
use densa::net::session::{NetSession, SessionOptions, TensorInput};
use densa::net::update::UpdateNetInput;
use densa::net::{ContextNet, DroidNetworks, FeatureNet, NetError, UpdateNet};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// densa vs PyTorch, max abs.
const TOLERANCE: f32 = 1e-4;

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net")
}

/// One reference tensor from `reference.json` (raw little-endian values).
struct Ref {
    shape: Vec<usize>,
    f32: Vec<f32>,
    i64: Vec<i64>,
    u8: Vec<u8>,
}

fn references() -> BTreeMap<String, Ref> {
    let dir = fixture_dir();
    let text = std::fs::read_to_string(dir.join("reference.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut out = BTreeMap::new();
    for (name, t) in json["tensors"].as_object().unwrap() {
        let bytes = std::fs::read(dir.join(t["file"].as_str().unwrap())).unwrap();
        let shape: Vec<usize> = t["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        let n: usize = shape.iter().product();
        let mut r = Ref {
            shape,
            f32: Vec::new(),
            i64: Vec::new(),
            u8: Vec::new(),
        };
        match t["dtype"].as_str().unwrap() {
            "f32" => {
                r.f32 = bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                    .collect()
            }
            "i64" => {
                r.i64 = bytes
                    .chunks_exact(8)
                    .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                    .collect()
            }
            "u8" => r.u8 = bytes,
            other => panic!("unknown dtype {other}"),
        }
        assert_eq!(r.f32.len() + r.i64.len() + r.u8.len(), n, "{name}");
        out.insert(name.clone(), r);
    }
    out
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn images(r: &Ref) -> Vec<image::RgbImage> {
    let (b, h, w) = (r.shape[0], r.shape[1], r.shape[2]);
    (0..b)
        .map(|k| {
            let px = r.u8[k * h * w * 3..(k + 1) * h * w * 3].to_vec();
            image::RgbImage::from_raw(w as u32, h as u32, px).unwrap()
        })
        .collect()
}

fn manifest() -> Manifest {
    Manifest::load(&fixture_dir()).unwrap()
}

#[test]
fn fnet_matches_pytorch() {
    if !common::ort_available() {
        return;
    }
    let refs = references();
    let imgs = images(&refs["fnet.image_u8"]);
    let views: Vec<&image::RgbImage> = imgs.iter().collect();
    let mut fnet = FeatureNet::open(&manifest(), &SessionOptions::default()).unwrap();
    let out = fnet.run(&views).unwrap();
    let expected = &refs["fnet.fmap"];
    assert_eq!(
        vec![out.batch, out.dim, out.height, out.width],
        expected.shape
    );
    let err = max_abs(&out.data, &expected.f32);
    println!("fnet max abs vs PyTorch: {err:.3e}");
    assert!(err <= TOLERANCE, "fnet differs by {err}");
    // The channel-last map of item 1 holds the same values.
    let map = out.feature_map(1).unwrap();
    let (d, h, w) = (out.dim, out.height, out.width);
    let chw = |c: usize, y: usize, x: usize| expected.f32[((d + c) * h + y) * w + x];
    assert!((map.cell(3, 2).unwrap()[5] - chw(5, 2, 3)).abs() <= TOLERANCE);
}

#[test]
fn cnet_matches_pytorch() {
    if !common::ort_available() {
        return;
    }
    let refs = references();
    let imgs = images(&refs["fnet.image_u8"]);
    let views: Vec<&image::RgbImage> = imgs.iter().collect();
    let mut cnet = ContextNet::open(&manifest(), &SessionOptions::default()).unwrap();
    let out = cnet.run(&views).unwrap();
    let (en, ei) = (&refs["cnet.net"], &refs["cnet.inp"]);
    assert_eq!(
        vec![out.batch, out.hidden_dim, out.height, out.width],
        en.shape
    );
    let (a, b) = (max_abs(&out.net, &en.f32), max_abs(&out.inp, &ei.f32));
    println!("cnet max abs vs PyTorch: net {a:.3e}, inp {b:.3e}");
    assert!(
        a <= TOLERANCE && b <= TOLERANCE,
        "cnet differs by {a} / {b}"
    );
    assert!(out.net.iter().all(|v| v.abs() <= 1.0), "net is tanh");
    assert!(out.inp.iter().all(|v| *v >= 0.0), "inp is relu");
}

fn update_input<'a>(refs: &'a BTreeMap<String, Ref>) -> UpdateNetInput<'a> {
    let net = &refs["update.net"];
    UpdateNetInput {
        edges: net.shape[0],
        height: net.shape[2],
        width: net.shape[3],
        net: &net.f32,
        inp: &refs["update.inp"].f32,
        corr: &refs["update.corr"].f32,
        flow: &refs["update.flow"].f32,
        ii: &refs["update.ii"].i64,
    }
}

#[test]
fn update_matches_pytorch() {
    if !common::ort_available() {
        return;
    }
    let refs = references();
    let mut upd = UpdateNet::open(&manifest(), &SessionOptions::default()).unwrap();
    let out = upd.run(&update_input(&refs)).unwrap();
    for (name, got) in [
        ("net_out", &out.net),
        ("delta", &out.delta),
        ("weight", &out.weight),
        ("eta", &out.eta),
        ("upmask", &out.upmask),
    ] {
        let err = max_abs(got, &refs[&format!("update.{name}")].f32);
        println!("update.{name} max abs vs PyTorch: {err:.3e}");
        assert!(err <= TOLERANCE, "update.{name} differs by {err}");
    }
    assert!(out.weight.iter().all(|w| *w > 0.0 && *w < 1.0));
    assert!(out.eta.iter().all(|e| *e > 0.0));
}

/// GraphAgg: edges sharing a source frame get identical eta / upmask, and a frame's value
/// depends only on its own edges (running the last edge alone gives the same numbers).
#[test]
fn update_pools_over_edges_with_the_same_source() {
    if !common::ort_available() {
        return;
    }
    let refs = references();
    let mut upd = UpdateNet::open(&manifest(), &SessionOptions::default()).unwrap();
    let x = update_input(&refs);
    assert_eq!(x.ii, &[0, 0, 1], "fixture layout");
    let all = upd.run(&x).unwrap();
    let hw = x.height * x.width;
    let (e0, e1, e2) = (&all.eta[..hw], &all.eta[hw..2 * hw], &all.eta[2 * hw..]);
    assert_eq!(e0, e1, "edges 0 and 1 share frame 0");
    assert!(max_abs(e0, e2) > 1e-6, "frame 1 differs");
    let m = all.upmask.len() / 3;
    assert_eq!(all.upmask[..m], all.upmask[m..2 * m]);
    // The last edge alone.
    fn slice_fn(v: &[f32], k: usize) -> &[f32] {
        let n = v.len() / 3;
        &v[k * n..(k + 1) * n]
    }
    let alone = upd
        .run(&UpdateNetInput {
            edges: 1,
            net: slice_fn(x.net, 2),
            inp: slice_fn(x.inp, 2),
            corr: slice_fn(x.corr, 2),
            flow: slice_fn(x.flow, 2),
            ii: &[7],
            ..x
        })
        .unwrap();
    assert!(max_abs(&alone.eta, e2) <= 1e-6);
    assert!(max_abs(&alone.delta, slice_fn(&all.delta, 2)) <= 1e-6);
    // Pooling edge 1 with frame 1 instead changes frame 0's value.
    let regrouped = upd
        .run(&UpdateNetInput {
            ii: &[0, 1, 1],
            ..x
        })
        .unwrap();
    assert!(max_abs(&regrouped.eta[..hw], e0) > 1e-6);
}

#[test]
fn the_three_models_open_together() {
    if !common::ort_available() {
        return;
    }
    let nets = DroidNetworks::open(&fixture_dir(), &SessionOptions::default()).unwrap();
    assert_eq!(nets.fnet.dim(), 16);
    assert_eq!(nets.cnet.hidden_dim(), nets.update.hidden_dim());
    assert_eq!(nets.update.corr_channels(), 4 * 49);
}

/// A temp folder with the fixture's fnet under a manifest edited by `edit`.
fn edited_manifest(edit: impl Fn(String) -> String) -> (tempfile::TempDir, Manifest) {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        fixture_dir().join("droid_fnet.onnx"),
        dir.path().join("droid_fnet.onnx"),
    )
    .unwrap();
    let text = std::fs::read_to_string(fixture_dir().join("manifest.toml")).unwrap();
    // Keep only the fnet entry.
    let fnet: String = text
        .split("[[model]]")
        .find(|s| s.contains("name = \"droid_fnet\""))
        .map(|s| format!("[[model]]{s}"))
        .unwrap();
    let path = dir.path().join("manifest.toml");
    std::fs::write(&path, edit(fnet)).unwrap();
    let m = Manifest::load(&path).unwrap();
    (dir, m)
}

fn open_fnet(m: &Manifest) -> Result<NetSession, NetError> {
    NetSession::open(m, "droid_fnet", &SessionOptions::default())
}

#[test]
fn load_time_errors_are_named() {
    if !common::ort_available() {
        return;
    }
    let (_d, m) = edited_manifest(|s| s);
    open_fnet(&m).unwrap();

    let (_d, m) =
        edited_manifest(|s| s.replace("file = \"droid_fnet.onnx\"", "file = \"no.onnx\""));
    let e = open_fnet(&m).unwrap_err();
    assert!(matches!(e, NetError::ModelFile { .. }), "{e}");
    assert!(e.to_string().contains("no.onnx"), "{e}");

    let (_d, m) = edited_manifest(|s| {
        let start = s.find("sha256 = \"").unwrap() + 10;
        format!("{}{}{}", &s[..start], "0".repeat(64), &s[start + 64..])
    });
    let e = open_fnet(&m).unwrap_err();
    assert!(matches!(e, NetError::Checksum { .. }), "{e}");

    let cases = [
        ("name = \"image\"", "name = \"rgb\"", "`rgb`", "input"),
        (
            "shape = [\"batch\", 3, \"height\", \"width\"]",
            "shape = [\"batch\", 3, \"height\"]",
            "rank",
            "input",
        ),
        (
            "name = \"image\"\ndtype = \"f32\"",
            "name = \"image\"\ndtype = \"i64\"",
            "dtype",
            "input",
        ),
        (
            "name = \"fmap\"",
            "name = \"features\"",
            "`features`",
            "output",
        ),
        (
            "shape = [\"batch\", 16, \"h8\", \"w8\"]",
            "shape = [\"batch\", 32, \"h8\", \"w8\"]",
            "fixes 32",
            "output",
        ),
    ];
    for (from, to, needle, side) in cases {
        let (_d, m) = edited_manifest(|s| {
            assert!(s.contains(from), "fixture manifest lacks `{from}`");
            // The digest covers the model file, not the manifest: it stays valid.
            s.replacen(from, to, 1)
        });
        let e = open_fnet(&m).unwrap_err();
        let text = e.to_string();
        assert!(matches!(e, NetError::Signature { .. }), "{text}");
        assert!(
            text.contains(needle) && text.contains(side),
            "`{needle}` not in: {text}"
        );
        assert!(text.contains("droid_fnet"), "{text}");
    }
}

#[test]
fn run_time_shape_errors_are_named() {
    if !common::ort_available() {
        return;
    }
    let mut s = open_fnet(&manifest()).unwrap();
    let data = vec![0.0f32; 2 * 16 * 16];
    let e = s
        .run(&[TensorInput::F32 {
            shape: &[1, 2, 16, 16],
            data: &data,
        }])
        .unwrap_err();
    assert!(e.to_string().contains("3 is fixed"), "{e}");
    let e = s
        .run(&[TensorInput::F32 {
            shape: &[1, 3, 16, 16],
            data: &data,
        }])
        .unwrap_err();
    assert!(e.to_string().contains("values"), "{e}");
}

#[test]
fn unavailable_provider_is_an_error_not_a_fallback() {
    if !common::ort_available() {
        return;
    }
    use densa::net::ExecutionProvider;
    for p in [ExecutionProvider::CoreMl, ExecutionProvider::DirectMl] {
        if p.is_available().unwrap() {
            continue;
        }
        let opts = SessionOptions {
            provider: p,
            intra_threads: None,
        };
        let e = NetSession::open(&manifest(), "droid_fnet", &opts).unwrap_err();
        assert!(matches!(e, NetError::Provider { .. }), "{e}");
        assert!(
            e.to_string().contains(p.as_str()) && e.to_string().contains("cpu"),
            "{e}"
        );
    }
    assert!("vulkan".parse::<ExecutionProvider>().is_err());
}

/// Env var that marks the child process of [`missing_library_is_an_error`].
const CHILD_ENV: &str = "DENSA_NET_FIXTURE_CHILD";

/// A missing ONNX Runtime library is an error naming the path (run in a child process, since
/// the library is loaded once per process).
#[test]
fn missing_library_is_an_error() {
    let exe = std::env::current_exe().unwrap();
    let out = std::process::Command::new(exe)
        .args([
            "--exact",
            "missing_library_child",
            "--include-ignored",
            "--nocapture",
        ])
        .env(CHILD_ENV, "1")
        .env(
            densa::net::runtime::ORT_DYLIB_ENV,
            "/nonexistent/libonnxruntime.so",
        )
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "child failed:\n{text}");
    assert!(text.contains("1 passed"), "{text}");
}

#[test]
#[ignore = "run by missing_library_is_an_error in a child process"]
fn missing_library_child() {
    if std::env::var(CHILD_ENV).is_err() {
        return;
    }
    let e = NetSession::open(&manifest(), "droid_fnet", &SessionOptions::default()).unwrap_err();
    assert!(matches!(e, NetError::RuntimeLoad { .. }), "{e}");
    assert!(
        e.to_string().contains("/nonexistent/libonnxruntime.so"),
        "{e}"
    );
}

/// A short `sim` run with the learned operator on the tiny random-init weights.
fn learned_sim_run(weights: &Path) -> Result<(Vec<[f64; 8]>, tempfile::TempDir), String> {
    use densa::app::run_dense;
    use densa::sim::SimConfig;
    use densa::slam::SlamMode;
    let dataset = common::sim_dataset(
        SimConfig {
            width: 128,
            height: 96,
            frames: 8,
            ..SimConfig::default()
        },
        false,
    );
    let mut config = common::sim_slam_config();
    config.update.operator = densa::update::OperatorKind::Learned;
    config.update.weights = Some(weights.to_path_buf());
    // One ORT thread: results must not depend on the machine's core count.
    config.update.threads = Some(1);
    let dir = tempfile::tempdir().unwrap();
    let options = common::run_options(SlamMode::Rgbd, config, dir.path(), "cpu");
    run_dense(&dataset, &options, |_| {}).map_err(|e| e.to_string())?;
    let traj = densa::Trajectory::read_tum(&dir.path().join("trajectory.tum")).unwrap();
    let text = std::fs::read_to_string(dir.path().join("trajectory.tum")).unwrap();
    let rows: Vec<[f64; 8]> = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            v.try_into().unwrap()
        })
        .collect();
    assert_eq!(traj.len(), rows.len());
    Ok((rows, dir))
}

/// Random weights give a poor trajectory: this checks that the learned path runs end to end,
/// is deterministic and gives finite poses, not its accuracy.
#[test]
fn learned_operator_runs_a_short_sim_sequence_deterministically() {
    if !common::ort_available() {
        return;
    }
    let (a, _da) = learned_sim_run(&fixture_dir()).unwrap();
    let (b, _db) = learned_sim_run(&fixture_dir()).unwrap();
    assert_eq!(a.len(), 8, "a pose for every frame");
    assert!(a.iter().flatten().all(|v| v.is_finite()));
    assert_eq!(a, b, "two runs give the same trajectory");
}

#[test]
fn learned_operator_with_a_missing_or_broken_folder_is_a_clear_error() {
    if !common::ort_available() {
        return;
    }
    let e = learned_sim_run(Path::new("/nonexistent/weights")).unwrap_err();
    assert!(
        e.contains("/nonexistent/weights") && e.contains("manifest"),
        "{e}"
    );
    // A folder whose manifest lacks the update model.
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(fixture_dir().join("manifest.toml")).unwrap();
    let cut = text.rfind("[[model]]").unwrap();
    std::fs::write(dir.path().join("manifest.toml"), &text[..cut]).unwrap();
    for f in ["droid_fnet.onnx", "droid_cnet.onnx"] {
        std::fs::copy(fixture_dir().join(f), dir.path().join(f)).unwrap();
    }
    let e = learned_sim_run(dir.path()).unwrap_err();
    assert!(e.contains("droid_update"), "{e}");
}

/// The learned operator carries a hidden state per edge: the same inputs twice give different
/// revisions (the state moved), a fresh operator reproduces the first call, and missing edge
/// frames are a named error.
#[test]
fn learned_operator_keeps_state_per_edge() {
    use densa::corr::CorrConfig;
    use densa::update::{EdgeFrames, LearnedOperator, UpdateInput, UpdateOperator};
    if !common::ort_available() {
        return;
    }
    let refs = references();
    let imgs = images(&refs["fnet.image_u8"]);
    let mut cnet = ContextNet::open(&manifest(), &SessionOptions::default()).unwrap();
    let ctx = cnet.run(&[&imgs[0]]).unwrap();
    let (h, w) = (ctx.height, ctx.width);
    let cc = CorrConfig {
        levels: 4,
        radius: 3,
    };
    let corr: Vec<f32> = (0..h * w * cc.channels())
        .map(|k| ((k * 37 % 101) as f32 / 101.0) - 0.5)
        .collect();
    let coords: Vec<f32> = (0..h * w)
        .flat_map(|p| [(p % w) as f32 + 0.3, (p / w) as f32 - 0.2])
        .collect();
    let valid = vec![true; h * w];
    let frames = [EdgeFrames {
        source_id: 3,
        target_id: 4,
        target_right: false,
        context: Some(&ctx),
    }];
    let input = UpdateInput {
        edges: 1,
        height: h,
        width: w,
        corr_config: cc,
        feature_dim: 16,
        corr: &corr,
        coords: &coords,
        valid: &valid,
        stride: 8,
        images: None,
        edge_frames: Some(&frames),
    };
    let open =
        || LearnedOperator::new(UpdateNet::open(&manifest(), &SessionOptions::default()).unwrap());
    let mut op = open();
    let first = op.update(&input).unwrap();
    let second = op.update(&input).unwrap();
    assert_eq!(op.live_edges(), 1);
    assert!(
        max_abs(&first.delta, &second.delta) > 1e-6,
        "the hidden state moved"
    );
    assert_eq!(
        open().update(&input).unwrap(),
        first,
        "a fresh operator repeats call 1"
    );
    let e = open()
        .update(&UpdateInput {
            edge_frames: None,
            ..input
        })
        .unwrap_err();
    assert!(e.to_string().contains("learned"), "{e}");
}
