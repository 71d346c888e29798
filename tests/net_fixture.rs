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

/// DROID-SLAM's correlation features, written out here from its source rather than through
/// densa's correlation: `droid_slam/modules/corr.py` (`CorrBlock`: `corr()` divides both maps
/// by 4.0 before the all-pairs product, the pyramid average-pools the target dimensions 2×2
/// (floor sizes) `num_levels = 4` times, the lookup samples level `k` at `coords / 2^k`) and
/// `src/correlation_kernels.cu` (`corr_index_forward_kernel`: for `i, j` in `0..=2r+1` the cell
/// `(floor(x) − r + i, floor(y) − r + j)`, 0 outside the map, spreads into the four outputs
/// `[i−1 | i][j−1 | j]` with the bilinear weights; output channel `i·(2r+1) + j`, `i` the x
/// offset). `f1`, `f2`: fnet's `[D, h, w]` maps; `coords`: `[h, w, 2]`; returns `[h, w, C]`.
fn droid_corr_features(
    f1: &[f32],
    f2: &[f32],
    (d, h, w): (usize, usize, usize),
    coords: &[f32],
    (levels, r): (usize, usize),
) -> Vec<f64> {
    let hw = h * w;
    // corr[p][q] = <fmap1[:, p] / 4, fmap2[:, q] / 4>
    let mut level: Vec<f64> = vec![0.0; hw * hw];
    for p in 0..hw {
        for q in 0..hw {
            level[p * hw + q] = (0..d)
                .map(|c| (f64::from(f1[c * hw + p]) / 4.0) * (f64::from(f2[c * hw + q]) / 4.0))
                .sum();
        }
    }
    let rd = 2 * r + 1;
    let mut out = vec![0.0f64; hw * levels * rd * rd];
    let (mut h2, mut w2) = (h, w);
    for k in 0..levels {
        for p in 0..hw {
            let x = f64::from(coords[2 * p]) / f64::from(1u32 << k);
            let y = f64::from(coords[2 * p + 1]) / f64::from(1u32 << k);
            let (dx, dy) = (x - x.floor(), y - y.floor());
            let o = &mut out[(p * levels + k) * rd * rd..(p * levels + k + 1) * rd * rd];
            for i in 0..=rd {
                for j in 0..=rd {
                    let x1 = x.floor() as i64 - r as i64 + i as i64;
                    let y1 = y.floor() as i64 - r as i64 + j as i64;
                    if x1 < 0 || y1 < 0 || x1 >= w2 as i64 || y1 >= h2 as i64 {
                        continue;
                    }
                    let s = level[p * h2 * w2 + y1 as usize * w2 + x1 as usize];
                    if i > 0 && j > 0 {
                        o[(i - 1) * rd + j - 1] += s * dx * dy;
                    }
                    if i > 0 && j < rd {
                        o[(i - 1) * rd + j] += s * dx * (1.0 - dy);
                    }
                    if i < rd && j > 0 {
                        o[i * rd + j - 1] += s * (1.0 - dx) * dy;
                    }
                    if i < rd && j < rd {
                        o[i * rd + j] += s * (1.0 - dx) * (1.0 - dy);
                    }
                }
            }
        }
        // F.avg_pool2d(corr, 2, stride=2) over the target dimensions.
        let (nh, nw) = (h2 / 2, w2 / 2);
        let mut next = vec![0.0f64; hw * nh * nw];
        for p in 0..hw {
            for y in 0..nh {
                for x in 0..nw {
                    let at = |yy: usize, xx: usize| level[p * h2 * w2 + yy * w2 + xx];
                    next[p * nh * nw + y * nw + x] = (at(2 * y, 2 * x)
                        + at(2 * y, 2 * x + 1)
                        + at(2 * y + 1, 2 * x)
                        + at(2 * y + 1, 2 * x + 1))
                        / 4.0;
                }
            }
        }
        (level, h2, w2) = (next, nh, nw);
    }
    // [h, w, levels, rd, rd] is densa's channel order [h, w, C].
    out
}

/// A textured test image of `w x h`, its texture shifted by `(sx, sy)` pixels.
fn textured(w: u32, h: u32, sx: i32, sy: i32) -> image::RgbImage {
    image::RgbImage::from_fn(w, h, |x, y| {
        let (u, v) = (x as i32 + sx, y as i32 + sy);
        let a = ((u * 7 + v * 13) as f32 * 0.21).sin() * 0.5 + 0.5;
        let b = ((u * u + 3 * v) % 29) as f32 / 29.0;
        image::Rgb([
            (a * 255.0) as u8,
            (b * 255.0) as u8,
            ((a * b * 255.0) as u8).wrapping_add((u ^ v) as u8),
        ])
    })
}

/// The learned path correlates fnet's features at DROID-SLAM's scale: densa's correlation of
/// the exported fnet's maps (the operator's [`densa::corr::CorrScale`], stored volume and
/// on-the-fly lookup) equals DROID's formula computed here from the same maps, on the fixture
/// images and on a larger pair (four non-empty levels), at coordinates with fractional parts,
/// at the borders and outside the map. The weight-free operator keeps `1/√D`.
#[test]
fn learned_correlation_matches_droid_corr_on_fnet_features() {
    use densa::corr::{CorrBackend, CorrConfig, CorrScale, CpuCorr, Edge, FeatureMaps};
    use densa::update::{ClassicalConfig, ClassicalOperator, LearnedOperator, UpdateOperator};
    if !common::ort_available() {
        return;
    }
    let refs = references();
    let mut fnet = FeatureNet::open(&manifest(), &SessionOptions::default()).unwrap();
    let op =
        LearnedOperator::new(UpdateNet::open(&manifest(), &SessionOptions::default()).unwrap());
    assert_eq!(op.corr_scale(), CorrScale::Droid);
    let classical = ClassicalOperator::new(ClassicalConfig::default()).unwrap();
    assert_eq!(classical.corr_scale(), CorrScale::InverseSqrtDim);
    let config = CorrConfig::default();
    assert_eq!(
        (config.levels, config.radius),
        (4, 3),
        "DROID's CorrBlock defaults"
    );
    let cpu = CpuCorr::new(config).unwrap();
    let fixture = images(&refs["fnet.image_u8"]);
    let pairs = [
        (fixture[0].clone(), fixture[1].clone()),
        (textured(128, 96, 0, 0), textured(128, 96, 5, -3)),
    ];
    for (a, b) in &pairs {
        let out = fnet.run(&[a, b]).unwrap();
        let (d, h, w) = (out.dim, out.height, out.width);
        let hw = h * w;
        let coords: Vec<f32> = (0..hw)
            .flat_map(|p| {
                let (x, y) = ((p % w) as f32, (p / w) as f32);
                match p % 5 {
                    0 => [x, y],
                    1 => [x + 0.37, y - 0.81],
                    2 => [x - 2.6, y + 1.25],
                    3 => [-1.5 - x, y * 0.5],
                    _ => [w as f32 + 0.75, h as f32 - 0.1 - y],
                }
            })
            .collect();
        let expected = droid_corr_features(
            &out.data[..d * hw],
            &out.data[d * hw..],
            (d, h, w),
            &coords,
            (config.levels, config.radius),
        );
        let (m0, m1) = (out.feature_map(0).unwrap(), out.feature_map(1).unwrap());
        let maps = FeatureMaps::from_frames(vec![&m0.data[..], &m1.data[..]], h, w, d)
            .unwrap()
            .with_scale(op.corr_scale());
        let edges = [Edge::new(0, 1)];
        let stored = cpu
            .lookup(&cpu.build(&maps, &edges).unwrap(), &coords)
            .unwrap();
        let alt = cpu.lookup_alt(&maps, &edges, &coords).unwrap();
        let peak = expected.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(peak > 0.1, "the features correlate ({peak})");
        for (name, got) in [("volume", &stored), ("on the fly", &alt)] {
            let err = got
                .iter()
                .zip(&expected)
                .map(|(g, e)| (f64::from(*g) - e).abs())
                .fold(0.0f64, f64::max);
            println!("{w}x{h} {name}: max abs {err:.2e} (peak {peak:.3})");
            assert!(
                err <= 1e-5 * peak.max(1.0),
                "{name}: {err} vs DROID's formula"
            );
        }
        // The default scale would differ by √D / 16.
        let default = cpu
            .lookup_alt(
                &FeatureMaps::from_frames(vec![&m0.data[..], &m1.data[..]], h, w, d).unwrap(),
                &edges,
                &coords,
            )
            .unwrap();
        let ratio = (d as f64).sqrt() / 16.0;
        for (g, e) in default
            .iter()
            .zip(&expected)
            .filter(|(_, e)| e.abs() > 0.1 * peak)
        {
            assert!(
                (f64::from(*g) * ratio - e).abs() <= 1e-4 * peak,
                "{g} vs {e}"
            );
        }
    }
}

/// The learned operator hands the update model DROID's inputs, built here independently:
/// the source frame's cnet `net`/`inp`, the correlation channel-first, the motion features
/// `[coords − grid; target − coords]` clamped to ±64 (a fresh edge's target is its
/// reprojection), `ii`; and returns DROID's BA damping `0.2 · eta + 1e-7` and the weight
/// zeroed where the reprojection is invalid.
#[test]
fn learned_operator_feeds_the_model_droids_inputs() {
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
    let hw = h * w;
    let cc = CorrConfig::default();
    let c = cc.channels();
    let corr: Vec<f32> = (0..hw * c)
        .map(|k| ((k * 53 % 97) as f32 / 97.0) - 0.4)
        .collect();
    // Flows beyond ±64 cells are clamped.
    let coords: Vec<f32> = (0..hw)
        .flat_map(|p| {
            let (x, y) = ((p % w) as f32, (p / w) as f32);
            if p % 7 == 3 {
                [x + 100.0, y - 80.5]
            } else {
                [x + 0.3 * (p % 3) as f32, y - 0.45]
            }
        })
        .collect();
    let valid: Vec<bool> = (0..hw).map(|p| p % 11 != 4).collect();
    let frames = [EdgeFrames {
        source_id: 7,
        target_id: 2,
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
    let mut net = UpdateNet::open(&manifest(), &SessionOptions::default()).unwrap();
    let mut op =
        LearnedOperator::new(UpdateNet::open(&manifest(), &SessionOptions::default()).unwrap());
    let got = op.update(&input).unwrap();

    let mut corr_chw = vec![0.0f32; c * hw];
    for p in 0..hw {
        for ch in 0..c {
            corr_chw[ch * hw + p] = corr[p * c + ch];
        }
    }
    let mut flow = vec![0.0f32; 4 * hw];
    for p in 0..hw {
        let (x, y) = ((p % w) as f32, (p / w) as f32);
        flow[p] = (coords[2 * p] - x).clamp(-64.0, 64.0);
        flow[hw + p] = (coords[2 * p + 1] - y).clamp(-64.0, 64.0);
        // target − coords = 0 for a fresh edge (flow[2 hw..] stays 0).
    }
    let want = net
        .run(&UpdateNetInput {
            edges: 1,
            height: h,
            width: w,
            net: ctx.net_of(0).unwrap(),
            inp: ctx.inp_of(0).unwrap(),
            corr: &corr_chw,
            flow: &flow,
            ii: &[7],
        })
        .unwrap();
    assert_eq!(got.delta, want.delta);
    for (p, ok) in valid.iter().enumerate() {
        for k in 0..2 {
            let expect = if *ok { want.weight[2 * p + k] } else { 0.0 };
            assert_eq!(got.weight[2 * p + k], expect, "weight at {p}");
        }
        let eta = 0.2 * want.eta[p] + 1e-7;
        assert!(
            (got.eta[p] - eta).abs() <= 1e-7 * eta.max(1.0),
            "eta at {p}"
        );
    }
}
