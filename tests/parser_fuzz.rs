//! Every text parser against random bytes and against mutations of the real files of the
//! shared datasets (byte flips, truncation, lines duplicated or deleted, numbers replaced by
//! huge, tiny, negative, NaN or infinite values, inserted bytes): none may panic or hang. A
//! parser that refuses its input names the file. Under each case the dataset opener runs on
//! the mutated folder too, and what opens is scored against itself (`densa eval`'s code).
//!
//! Files: TUM `rgb.txt`, `depth.txt`, `groundtruth.txt`, `calibration.txt`; KITTI `calib.txt`,
//! `times.txt`, `poses.txt`; EuRoC `sensor.yaml`, `data.csv`, the ground truth (TUM format and
//! `state_groundtruth_estimate0/data.csv`); a folder's `calib.txt` and `timestamps.txt`; the
//! TOML configuration overlay; weights manifests; PLY point clouds; trajectories for
//! `densa eval`. Densa reads no `associations.txt` (TUM frames are associated from `rgb.txt`
//! and `depth.txt`).
//!
//! The datasets come from `DENSA_DATA` ([`common::shared_dataset`]; missing data skips, or
//! fails under `DENSA_REQUIRE_DATA=1`). Cases are seeded and bounded ([`CASES`] per file).
//!
//! A FIFO or a directory where a file is expected is an error naming the path, never a hang
//! (unix; each open runs under a watchdog).

mod common;

use densa::Trajectory;
use densa::config::{Preset, SlamConfig};
use densa::eval::{Alignment, EvalOptions, evaluate};
use densa::io::{DatasetFormat, LoadOptions, euroc, folder, kitti, open_dataset, ply};
use densa::net::Manifest;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Cases per fuzzed file (each case writes the file and runs its parsers once).
const CASES: u32 = 200;
/// Longest time one parse may take before it counts as a hang.
const WATCHDOG: Duration = Duration::from_secs(20);

/// Numbers a mutation puts in place of a number of the file.
const ODD_NUMBERS: &[&str] = &[
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-inf",
    "infinity",
    "1e308",
    "-1e308",
    "1e309",
    "1e-320",
    "-1",
    "-0",
    "0",
    "1",
    "4294967296",
    "18446744073709551615",
    "18446744073709551616",
    "99999999999999999999999999",
    "-9223372036854775809",
    "1e19",
    "1e30",
    "0.5",
    "",
    "-",
    ".",
    "1e",
    "0x10",
];

/// One edit of a file's bytes; positions are taken modulo the current length.
#[derive(Clone, Debug)]
enum Edit {
    Flip { at: usize, mask: u8 },
    Truncate { at: usize },
    DuplicateLine { line: usize },
    DeleteLine { line: usize },
    SwapLines { a: usize, b: usize },
    Number { nth: usize, with: usize },
    Insert { at: usize, bytes: Vec<u8> },
}

#[derive(Clone, Debug)]
enum Input {
    Random(Vec<u8>),
    Mutated(Vec<Edit>),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        2 => (any::<usize>(), 1u8..=255).prop_map(|(at, mask)| Edit::Flip { at, mask }),
        1 => any::<usize>().prop_map(|at| Edit::Truncate { at }),
        1 => any::<usize>().prop_map(|line| Edit::DuplicateLine { line }),
        1 => any::<usize>().prop_map(|line| Edit::DeleteLine { line }),
        1 => (any::<usize>(), any::<usize>()).prop_map(|(a, b)| Edit::SwapLines { a, b }),
        4 => (any::<usize>(), 0..ODD_NUMBERS.len()).prop_map(|(nth, with)| Edit::Number { nth, with }),
        1 => (any::<usize>(), prop::collection::vec(any::<u8>(), 1..12))
            .prop_map(|(at, bytes)| Edit::Insert { at, bytes }),
    ]
}

fn input() -> impl Strategy<Value = Input> {
    prop_oneof![
        1 => prop::collection::vec(any::<u8>(), 0..300).prop_map(Input::Random),
        5 => prop::collection::vec(edit(), 1..5).prop_map(Input::Mutated),
    ]
}

/// Byte ranges of the lines of `b` (without their `\n`).
fn line_ranges(b: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = 0;
    for (i, &c) in b.iter().enumerate() {
        if c == b'\n' {
            out.push((start, i));
            start = i + 1;
        }
    }
    if start < b.len() {
        out.push((start, b.len()));
    }
    out
}

/// Byte ranges of the numbers of `b`: runs of `[0-9.eE+-]` holding a digit.
fn number_ranges(b: &[u8]) -> Vec<(usize, usize)> {
    let num = |c: u8| c.is_ascii_digit() || matches!(c, b'.' | b'e' | b'E' | b'+' | b'-');
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        if num(b[i]) && (i == 0 || !b[i - 1].is_ascii_alphanumeric()) {
            let s = i;
            while i < b.len() && num(b[i]) {
                i += 1;
            }
            if b[s..i].iter().any(u8::is_ascii_digit) {
                out.push((s, i));
            }
        } else {
            i += 1;
        }
    }
    out
}

fn apply(seed: &[u8], input: &Input) -> Vec<u8> {
    let edits = match input {
        Input::Random(bytes) => return bytes.clone(),
        Input::Mutated(edits) => edits,
    };
    let mut b = seed.to_vec();
    for e in edits {
        match e {
            Edit::Flip { at, mask } if !b.is_empty() => {
                let n = b.len();
                b[at % n] ^= mask;
            }
            Edit::Truncate { at } => b.truncate(at % (b.len() + 1)),
            Edit::Insert { at, bytes } => {
                let at = at % (b.len() + 1);
                b.splice(at..at, bytes.iter().copied());
            }
            Edit::DuplicateLine { line } | Edit::DeleteLine { line } => {
                let lines = line_ranges(&b);
                if lines.is_empty() {
                    continue;
                }
                let (s, t) = lines[line % lines.len()];
                let end = (t + 1).min(b.len());
                if matches!(e, Edit::DeleteLine { .. }) {
                    b.drain(s..end);
                } else {
                    let mut copy = b[s..t].to_vec();
                    copy.push(b'\n');
                    b.splice(s..s, copy);
                }
            }
            Edit::SwapLines { a, b: other } => {
                let lines = line_ranges(&b);
                if lines.len() < 2 {
                    continue;
                }
                let (x, y) = (lines[a % lines.len()], lines[other % lines.len()]);
                let (first, second) = if x.0 <= y.0 { (x, y) } else { (y, x) };
                if first == second {
                    continue;
                }
                let mut out = b[..first.0].to_vec();
                out.extend_from_slice(&b[second.0..second.1]);
                out.extend_from_slice(&b[first.1..second.0]);
                out.extend_from_slice(&b[first.0..first.1]);
                out.extend_from_slice(&b[second.1..]);
                b = out;
            }
            Edit::Number { nth, with } => {
                let nums = number_ranges(&b);
                if nums.is_empty() {
                    continue;
                }
                let (s, t) = nums[nth % nums.len()];
                b.splice(s..t, ODD_NUMBERS[*with].bytes());
            }
            Edit::Flip { .. } => {}
        }
    }
    b
}

/// Runs `f` on a thread and fails the test when it does not finish within [`WATCHDOG`] (a
/// hang) or panics (reported with `what`).
fn guarded<T: Send + 'static>(what: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    let handle = std::thread::spawn(move || {
        let out = f();
        let _ = tx.send(());
        out
    });
    match rx.recv_timeout(WATCHDOG) {
        Ok(()) => handle
            .join()
            .unwrap_or_else(|_| panic!("{what}: the parser panicked")),
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => match handle.join() {
            Err(panic) => std::panic::resume_unwind(panic),
            Ok(_) => unreachable!("the thread sends before it returns"),
        },
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
            panic!("{what}: no answer after {WATCHDOG:?} (a hang)")
        }
    }
}

/// Scores `t` against itself (what `densa eval GT GT` does) with every alignment; errors
/// are fine, panics are not.
fn score_against_itself(t: &Trajectory) {
    for alignment in [Alignment::None, Alignment::Se3, Alignment::Sim3] {
        let options = EvalOptions {
            alignment,
            ..EvalOptions::default()
        };
        let _ = evaluate(t, t, &options);
    }
}

/// Opens the dataset folder `dir` and touches what a run reads before the images.
fn open_and_touch(dir: &Path, format: DatasetFormat) {
    for options in [
        LoadOptions::default(),
        LoadOptions {
            load_right: false,
            load_depth: false,
            stride: 3,
            ..LoadOptions::default()
        },
    ] {
        if let Ok(ds) = open_dataset(dir, format, &options) {
            for i in 0..ds.len() {
                let _ = ds.timestamp_secs(i);
            }
            let _ = (ds.intrinsics(), ds.image_size(), ds.stereo());
            if let Some(gt) = ds.ground_truth() {
                score_against_itself(gt);
            }
        }
    }
}

/// A file to fuzz: `seed` is written to `file` (in a scratch folder) mutated, then `check`
/// parses it; `check` returns the refusal's message when the file itself was parsed (it must
/// name the file) or None.
struct Target {
    name: &'static str,
    file: PathBuf,
    seed: Vec<u8>,
    check: Check,
}

/// A target's parse: the refusal's message when it must name the file.
type Check = Box<dyn Fn(&Path) -> Option<String> + Send + Sync>;

fn fuzz(targets: Vec<Target>) {
    for (k, t) in targets.into_iter().enumerate() {
        let mut rng_seed = [0u8; 32];
        rng_seed[..8].copy_from_slice(&(0x5eed_0000 + k as u64).to_le_bytes());
        let mut runner = TestRunner::new_with_rng(
            Config {
                cases: CASES,
                failure_persistence: None,
                max_shrink_iters: 64,
                ..Config::default()
            },
            TestRng::from_seed(RngAlgorithm::ChaCha, &rng_seed),
        );
        let Target {
            name,
            file,
            seed,
            check,
        } = t;
        let check = std::sync::Arc::new(check);
        let file = std::sync::Arc::new(file);
        let result = runner.run(&input(), |inp| {
            let bytes = apply(&seed, &inp);
            std::fs::write(&*file, &bytes).unwrap();
            let (check, path) = (check.clone(), file.clone());
            let refusal = guarded(name, move || check(&path));
            if let Some(msg) = refusal {
                let file_name = file.file_name().unwrap().to_string_lossy().into_owned();
                prop_assert!(
                    msg.contains(&file_name),
                    "{name}: the error does not name {file_name}: {msg}"
                );
            }
            Ok(())
        });
        std::fs::write(&*file, &seed).unwrap();
        if let Err(e) = result {
            panic!("{name}: {e}");
        }
    }
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[cfg(unix)]
fn link(from: &Path, to: &Path) {
    std::os::unix::fs::symlink(from, to).unwrap();
}

/// A scratch copy of the shared TUM sequence: its lists and ground truth copied, the image
/// folders linked; named like it (the folder name gives the calibration).
#[cfg(unix)]
fn tum_copy(src: &Path, root: &Path) -> PathBuf {
    let dst = root.join(src.file_name().unwrap());
    std::fs::create_dir_all(&dst).unwrap();
    for f in ["rgb.txt", "depth.txt", "groundtruth.txt"] {
        std::fs::copy(src.join(f), dst.join(f)).unwrap();
    }
    for sub in ["rgb", "depth"] {
        link(&src.join(sub), &dst.join(sub));
    }
    dst
}

/// A scratch copy of a shared KITTI sequence (text files copied, image folders linked).
#[cfg(unix)]
fn kitti_copy(src: &Path, root: &Path) -> PathBuf {
    let dst = root.join("kitti");
    std::fs::create_dir_all(&dst).unwrap();
    for f in ["calib.txt", "times.txt", "poses.txt"] {
        if src.join(f).is_file() {
            std::fs::copy(src.join(f), dst.join(f)).unwrap();
        }
    }
    for sub in ["image_l", "image_r", "image_0", "image_1"] {
        if src.join(sub).is_dir() {
            link(&src.join(sub), &dst.join(sub));
        }
    }
    dst
}

/// A scratch copy of the shared EuRoC folder (lists, calibration and ground truth copied,
/// images linked).
#[cfg(unix)]
fn euroc_copy(src: &Path, root: &Path) -> PathBuf {
    let dst = root.join("euroc");
    for cam in ["cam0", "cam1"] {
        let from = src.join("mav0").join(cam);
        let to = dst.join("mav0").join(cam);
        std::fs::create_dir_all(&to).unwrap();
        std::fs::copy(from.join("data.csv"), to.join("data.csv")).unwrap();
        std::fs::copy(from.join("sensor.yaml"), to.join("sensor.yaml")).unwrap();
        link(&from.join("data"), &to.join("data"));
    }
    let gt = "groundtruth/groundtruth_tum_format.txt";
    std::fs::create_dir_all(dst.join("groundtruth")).unwrap();
    std::fs::copy(src.join(gt), dst.join(gt)).unwrap();
    dst
}

/// A folder dataset of the first `n` TUM images (linked), with `calib.txt` and
/// `timestamps.txt` from the TUM fr1 calibration and `rgb.txt`.
#[cfg(unix)]
fn folder_copy(tum: &Path, root: &Path, n: usize) -> PathBuf {
    let dst = root.join("folder");
    std::fs::create_dir_all(&dst).unwrap();
    let list = String::from_utf8(read(&tum.join("rgb.txt"))).unwrap();
    let mut stamps = String::new();
    for (k, l) in list
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .take(n)
        .enumerate()
    {
        let mut it = l.split_whitespace();
        let (stamp, file) = (it.next().unwrap(), it.next().unwrap());
        link(&tum.join(file), &dst.join(format!("{k:06}.png")));
        stamps.push_str(stamp);
        stamps.push('\n');
    }
    std::fs::write(dst.join("timestamps.txt"), stamps).unwrap();
    std::fs::write(dst.join("calib.txt"), TUM_FR1_CALIB).unwrap();
    dst
}

/// TUM's published fr1 calibration, `fx fy cx cy k1 k2 p1 p2 k3`.
const TUM_FR1_CALIB: &str = "517.3 516.5 318.6 255.3 0.2624 -0.9531 -0.0054 0.0026 1.1633\n";

fn refusal<T, E: std::fmt::Display>(r: Result<T, E>) -> Option<String> {
    r.err().map(|e| e.to_string())
}

/// EuRoC's `state_groundtruth_estimate0/data.csv` rows made from a TUM-format trajectory:
/// `ns, p (3), q_wxyz (4), v (3), b_w (3), b_a (3)`.
fn state_csv_from_tum(tum: &str) -> String {
    let mut out = String::from(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], \
         q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x \
         [rad s^-1], b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], \
         b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n",
    );
    for l in tum.lines().filter(|l| !l.starts_with('#')) {
        let v: Vec<f64> = l.split_whitespace().map(|t| t.parse().unwrap()).collect();
        if v.len() != 8 {
            continue;
        }
        let ns = (v[0] * 1e9).round() as u64;
        out.push_str(&format!(
            "{ns},{},{},{},{},{},{},{},0,0,0,0,0,0,0,0,0\n",
            v[1], v[2], v[3], v[7], v[4], v[5], v[6]
        ));
    }
    out
}

#[cfg(unix)]
#[test]
fn tum_files_survive_random_and_mutated_input() {
    let Some(src) = common::shared_dataset("tum fuzz", "tum_rgbd_fr1_rpy") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tum_copy(&src, tmp.path());
    let open = |dir: PathBuf| {
        move |_: &Path| -> Option<String> {
            open_and_touch(&dir, DatasetFormat::Tum);
            None
        }
    };
    let calib = dir.join("calibration.txt");
    let mut targets = vec![
        Target {
            name: "tum rgb.txt",
            file: dir.join("rgb.txt"),
            seed: read(&src.join("rgb.txt")),
            check: Box::new(open(dir.clone())),
        },
        Target {
            name: "tum depth.txt",
            file: dir.join("depth.txt"),
            seed: read(&src.join("depth.txt")),
            check: Box::new(open(dir.clone())),
        },
    ];
    let d = dir.clone();
    targets.push(Target {
        name: "tum groundtruth.txt",
        file: dir.join("groundtruth.txt"),
        seed: read(&src.join("groundtruth.txt")),
        check: Box::new(move |p| {
            let parsed = Trajectory::read_tum(p);
            if let Ok(t) = &parsed {
                score_against_itself(t);
            }
            let ds = open_dataset(&d, DatasetFormat::Tum, &LoadOptions::default()).unwrap();
            if let Some(why) = ds.ground_truth_unusable() {
                assert!(why.contains("groundtruth.txt"), "{why}");
            }
            refusal(parsed)
        }),
    });
    fuzz(targets);
    // With calibration.txt, which replaces the folder name's calibration.
    let d = dir.clone();
    fuzz(vec![Target {
        name: "tum calibration.txt",
        file: calib,
        seed: TUM_FR1_CALIB.as_bytes().to_vec(),
        check: Box::new(move |p| {
            let r = open_dataset(&d, DatasetFormat::Tum, &LoadOptions::default());
            // Only errors about the calibration name it; others (an image) name their file.
            r.err()
                .map(|e| e.to_string())
                .filter(|m| !m.contains(".png"))
                .map(|m| format!("{m} [{}]", p.display()))
        }),
    }]);
}

#[cfg(unix)]
#[test]
fn kitti_files_survive_random_and_mutated_input() {
    let Some(src) = common::shared_dataset("kitti fuzz", "kitti_odometry_00_first100") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = kitti_copy(&src, tmp.path());
    let times = read(&src.join("times.txt"));
    let (d1, d2, d3) = (dir.clone(), dir.clone(), dir.clone());
    fuzz(vec![
        Target {
            name: "kitti calib.txt",
            file: dir.join("calib.txt"),
            seed: read(&src.join("calib.txt")),
            check: Box::new(move |p| {
                open_and_touch(&d1, DatasetFormat::Kitti);
                refusal(kitti::parse_calib(p))
            }),
        },
        Target {
            name: "kitti times.txt",
            file: dir.join("times.txt"),
            seed: times.clone(),
            check: Box::new(move |p| {
                open_and_touch(&d2, DatasetFormat::Kitti);
                refusal(folder::parse_timestamps(p))
            }),
        },
        Target {
            name: "kitti poses.txt",
            file: dir.join("poses.txt"),
            seed: read(&src.join("poses.txt")),
            check: Box::new(move |p| {
                open_and_touch(&d3, DatasetFormat::Kitti);
                let stamps: Vec<f64> = (0..100).map(|k| k as f64 * 0.1).collect();
                let _ = Trajectory::read_kitti(p, Some(&stamps));
                let parsed = Trajectory::read_kitti(p, None);
                if let Ok(t) = &parsed {
                    score_against_itself(t);
                }
                refusal(parsed)
            }),
        },
    ]);
}

#[cfg(unix)]
#[test]
fn euroc_files_survive_random_and_mutated_input() {
    let Some(src) = common::shared_dataset("euroc fuzz", "euroc_v1_01_easy_micro") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = euroc_copy(&src, tmp.path());
    let cam0 = dir.join("mav0/cam0");
    let gt_tum = "groundtruth/groundtruth_tum_format.txt";
    let (d1, d2, d3, d4) = (dir.clone(), dir.clone(), dir.clone(), dir.clone());
    let images = cam0.join("data");
    fuzz(vec![
        Target {
            name: "euroc cam0/sensor.yaml",
            file: cam0.join("sensor.yaml"),
            seed: read(&src.join("mav0/cam0/sensor.yaml")),
            check: Box::new(move |p| {
                open_and_touch(&d1, DatasetFormat::Euroc);
                refusal(euroc::parse_sensor_yaml(p))
            }),
        },
        Target {
            name: "euroc cam1/sensor.yaml",
            file: dir.join("mav0/cam1/sensor.yaml"),
            seed: read(&src.join("mav0/cam1/sensor.yaml")),
            check: Box::new(move |_| {
                open_and_touch(&d2, DatasetFormat::Euroc);
                None
            }),
        },
        Target {
            name: "euroc cam0/data.csv",
            file: cam0.join("data.csv"),
            seed: read(&src.join("mav0/cam0/data.csv")),
            check: Box::new(move |p| {
                open_and_touch(&d3, DatasetFormat::Euroc);
                refusal(euroc::parse_data_csv(p, &images))
            }),
        },
        Target {
            name: "euroc groundtruth_tum_format.txt",
            file: dir.join(gt_tum),
            seed: read(&src.join(gt_tum)),
            check: Box::new(move |p| {
                open_and_touch(&d4, DatasetFormat::Euroc);
                refusal(Trajectory::read_tum(p))
            }),
        },
    ]);
    // The state ground truth is read when there is no TUM-format file.
    std::fs::remove_file(dir.join(gt_tum)).unwrap();
    let state = dir.join("mav0/state_groundtruth_estimate0");
    std::fs::create_dir_all(&state).unwrap();
    let seed = state_csv_from_tum(&String::from_utf8(read(&src.join(gt_tum))).unwrap());
    let d = dir.clone();
    fuzz(vec![Target {
        name: "euroc state_groundtruth_estimate0/data.csv",
        file: state.join("data.csv"),
        seed: seed.into_bytes(),
        check: Box::new(move |p| {
            open_and_touch(&d, DatasetFormat::Euroc);
            let parsed = euroc::parse_state_groundtruth(p);
            if let Ok(t) = &parsed {
                score_against_itself(t);
            }
            refusal(parsed)
        }),
    }]);
}

#[cfg(unix)]
#[test]
fn folder_files_survive_random_and_mutated_input() {
    let Some(tum) = common::shared_dataset("folder fuzz", "tum_rgbd_fr1_rpy") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = folder_copy(&tum, tmp.path(), 6);
    let stamps = read(&dir.join("timestamps.txt"));
    let (d1, d2) = (dir.clone(), dir.clone());
    fuzz(vec![
        Target {
            name: "folder calib.txt",
            file: dir.join("calib.txt"),
            seed: TUM_FR1_CALIB.as_bytes().to_vec(),
            check: Box::new(move |p| {
                open_and_touch(&d1, DatasetFormat::Folder);
                refusal(folder::parse_calib(p))
            }),
        },
        Target {
            name: "folder timestamps.txt",
            file: dir.join("timestamps.txt"),
            seed: stamps,
            check: Box::new(move |p| {
                open_and_touch(&d2, DatasetFormat::Folder);
                refusal(folder::parse_timestamps(p))
            }),
        },
    ]);
}

#[test]
fn config_overlays_survive_random_and_mutated_input() {
    let tmp = tempfile::tempdir().unwrap();
    let full = SlamConfig::default().to_commented_toml().unwrap();
    let readme = "[input]\nreadout_s = 0.0\n[video]\nbuffer = 256\n";
    let mut targets = Vec::new();
    for (k, (name, seed)) in [
        ("config (densa config)", full),
        ("config (README)", readme.into()),
    ]
    .into_iter()
    .enumerate()
    {
        targets.push(Target {
            name,
            file: tmp.path().join(format!("overlay{k}.toml")),
            seed: seed.into_bytes(),
            check: Box::new(|p| {
                let r = SlamConfig::from_toml_file(p, Preset::Tum);
                if let Ok(c) = &r {
                    // What parses and validates is finite, and prints and parses again.
                    let text = c.to_toml_string().unwrap();
                    let odd = text.lines().find(|l| {
                        let v = l.split('=').nth(1).unwrap_or("").trim();
                        v.contains("nan") || v.contains("inf")
                    });
                    assert!(odd.is_none(), "a non-finite value passed: {odd:?}");
                    let again = SlamConfig::from_toml_str(&text, Preset::Tum);
                    assert!(again.is_ok(), "{again:?}");
                }
                refusal(r)
            }),
        });
    }
    fuzz(targets);
}

#[test]
fn weights_manifests_survive_random_and_mutated_input() {
    let tmp = tempfile::tempdir().unwrap();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let mut targets = Vec::new();
    for (k, src) in ["models/manifest.toml", "tests/fixtures/net/manifest.toml"]
        .into_iter()
        .enumerate()
    {
        let dir = tmp.path().join(format!("m{k}"));
        std::fs::create_dir_all(&dir).unwrap();
        targets.push(Target {
            name: if k == 0 {
                "models/manifest.toml"
            } else {
                "fixture manifest.toml"
            },
            file: dir.join("manifest.toml"),
            seed: read(&root.join(src)),
            check: Box::new(move |p| {
                let r = Manifest::load(p.parent().unwrap());
                if let Ok(m) = &r {
                    for entry in &m.models {
                        let _ = m.model(&entry.name);
                        let _ = m.model_path(entry);
                        for spec in entry.inputs.iter().chain(&entry.outputs) {
                            let _ = spec.shape_string();
                        }
                    }
                }
                refusal(r)
            }),
        });
    }
    fuzz(targets);
}

#[test]
fn point_clouds_survive_random_and_mutated_input() {
    let tmp = tempfile::tempdir().unwrap();
    let cloud = ply::PointCloud {
        points: (0..40)
            .map(|k| [k as f32 * 0.1, -(k as f32), 1.0e3 / (k as f32 + 1.0)])
            .collect(),
        colors: (0..40u8).map(|k| [k, 255 - k, k.wrapping_mul(7)]).collect(),
    };
    let doubles = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty double x\n\
property double y\nproperty double z\nproperty int confidence\nelement face 0\n\
property list uchar int vertex_indices\nend_header\n"
        .iter()
        .copied()
        .chain((0..2).flat_map(|k| {
            [k as f64, 2.0, 3.0]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .chain(7i32.to_le_bytes())
                .collect::<Vec<u8>>()
        }))
        .collect::<Vec<u8>>();
    let targets = [
        ("points.ply (densa)", ply::encode_ply(&cloud).unwrap()),
        ("points.ply (doubles)", doubles),
    ]
    .into_iter()
    .enumerate()
    .map(|(k, (name, seed))| Target {
        name,
        file: tmp.path().join(format!("points{k}.ply")),
        seed,
        check: Box::new(|p: &Path| refusal(ply::read_ply(p))),
    })
    .collect();
    fuzz(targets);
}

#[test]
fn eval_trajectories_survive_random_and_mutated_input() {
    let Some(src) = common::shared_dataset("eval fuzz", "tum_rgbd_fr1_rpy") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let gt_path = src.join("groundtruth.txt");
    let est_seed = read(&src.join("groundtruth_at_rgb.txt"));
    let gt = Trajectory::read_tum(&gt_path).unwrap();
    let est = Trajectory::read_tum(&src.join("groundtruth_at_rgb.txt")).unwrap();
    let targets = vec![
        Target {
            name: "eval estimate",
            file: tmp.path().join("est.tum"),
            seed: est_seed.clone(),
            check: Box::new(move |p| {
                let r = Trajectory::read_tum(p);
                if let Ok(e) = &r {
                    for alignment in [Alignment::None, Alignment::Se3, Alignment::Sim3] {
                        let o = EvalOptions {
                            alignment,
                            ..EvalOptions::default()
                        };
                        let _ = evaluate(&gt, e, &o);
                    }
                }
                refusal(r)
            }),
        },
        Target {
            name: "eval reference",
            file: tmp.path().join("gt.tum"),
            seed: est_seed,
            check: Box::new(move |p| {
                let r = Trajectory::read_tum(p);
                if let Ok(g) = &r {
                    let o = EvalOptions {
                        alignment: Alignment::Sim3,
                        rpe_delta_frames: 3,
                        ..EvalOptions::default()
                    };
                    let _ = evaluate(g, &est, &o);
                }
                refusal(r)
            }),
        },
    ];
    fuzz(targets);
}

/// Puts a FIFO (no writer ever comes) at `path`.
#[cfg(unix)]
fn mkfifo(path: &Path) {
    let status = std::process::Command::new("mkfifo")
        .arg(path)
        .status()
        .unwrap();
    assert!(status.success(), "mkfifo {}", path.display());
}

#[cfg(unix)]
#[derive(Clone, Copy, Debug)]
enum Stand {
    Fifo,
    Dir,
}

/// Replaces `path` by a FIFO or a directory (removing what is there), runs `open` under the
/// watchdog, and puts `restore` back. `open` returns the message that must name the file.
#[cfg(unix)]
fn with_stand_in(
    path: &Path,
    restore: Option<&[u8]>,
    open: impl Fn() -> Option<String> + Send + Sync + Clone + 'static,
) {
    for stand in [Stand::Fifo, Stand::Dir] {
        if path.is_dir() {
            std::fs::remove_dir_all(path).unwrap();
        } else if std::fs::symlink_metadata(path).is_ok() {
            std::fs::remove_file(path).unwrap();
        }
        match stand {
            Stand::Fifo => mkfifo(path),
            Stand::Dir => std::fs::create_dir(path).unwrap(),
        }
        let what = format!("{} as {stand:?}", path.display());
        let msg = guarded(&what, open.clone());
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        match msg {
            Some(m) => assert!(m.contains(&name), "{what}: the error does not name it: {m}"),
            None => panic!("{what}: accepted"),
        }
        if let Stand::Dir = stand {
            std::fs::remove_dir(path).unwrap();
        } else {
            std::fs::remove_file(path).unwrap();
        }
    }
    if let Some(bytes) = restore {
        std::fs::write(path, bytes).unwrap();
    }
}

/// The error of opening `dir`, or its note on an unusable ground truth when it opens.
#[cfg(unix)]
fn open_message(dir: &Path, format: DatasetFormat) -> Option<String> {
    match open_dataset(dir, format, &LoadOptions::default()) {
        Err(e) => Some(e.to_string()),
        Ok(ds) => ds.ground_truth_unusable().map(str::to_string),
    }
}

#[cfg(unix)]
#[test]
fn a_fifo_or_a_directory_in_place_of_a_file_is_an_error_naming_it() {
    let (Some(tum), Some(kitti), Some(euroc)) = (
        common::shared_dataset("fifo", "tum_rgbd_fr1_rpy"),
        common::shared_dataset("fifo", "kitti_odometry_00_first100"),
        common::shared_dataset("fifo", "euroc_v1_01_easy_micro"),
    ) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let sets = [
        (
            tum_copy(&tum, tmp.path()),
            DatasetFormat::Tum,
            &["rgb.txt", "depth.txt", "groundtruth.txt", "calibration.txt"][..],
        ),
        (
            kitti_copy(&kitti, tmp.path()),
            DatasetFormat::Kitti,
            &["calib.txt", "times.txt", "poses.txt"][..],
        ),
        (
            euroc_copy(&euroc, tmp.path()),
            DatasetFormat::Euroc,
            &[
                "mav0/cam0/data.csv",
                "mav0/cam0/sensor.yaml",
                "mav0/cam1/data.csv",
                "mav0/cam1/sensor.yaml",
                "groundtruth/groundtruth_tum_format.txt",
            ][..],
        ),
        (
            folder_copy(&tum, tmp.path(), 4),
            DatasetFormat::Folder,
            &["calib.txt", "timestamps.txt", "000000.png"][..],
        ),
    ];
    for (dir, format, files) in sets {
        assert!(open_message(&dir, format).is_none(), "{}", dir.display());
        for f in files {
            let path = dir.join(f);
            let original = std::fs::read(&path).ok();
            let link_target = std::fs::read_link(&path).ok();
            let d = dir.clone();
            with_stand_in(
                &path,
                original.as_deref().filter(|_| link_target.is_none()),
                move || open_message(&d, format),
            );
            if let Some(target) = link_target {
                link(&target, &path);
            }
        }
        assert!(open_message(&dir, format).is_none(), "{}", dir.display());
    }

    // The other readers: trajectories, configuration, manifests, point clouds.
    let p = tmp.path().join("est.tum");
    with_stand_in(&p, None, {
        let p = p.clone();
        move || refusal(Trajectory::read_tum(&p))
    });
    with_stand_in(&p, None, {
        let p = p.clone();
        move || refusal(Trajectory::read_kitti(&p, None))
    });
    let p = tmp.path().join("overlay.toml");
    with_stand_in(&p, None, {
        let p = p.clone();
        move || refusal(SlamConfig::from_toml_file(&p, Preset::Droid))
    });
    let weights = tmp.path().join("weights");
    std::fs::create_dir_all(&weights).unwrap();
    let p = weights.join("manifest.toml");
    with_stand_in(&p, None, {
        let w = weights.clone();
        move || refusal(Manifest::load(&w))
    });
    with_stand_in(&p, None, {
        let p = p.clone();
        move || refusal(Manifest::load(&p))
    });
    let p = tmp.path().join("points.ply");
    with_stand_in(&p, None, {
        let p = p.clone();
        move || refusal(ply::read_ply(&p))
    });
}

/// `densa eval` with a FIFO or a directory for the ground truth exits with an error naming
/// it (the process is killed, and the test fails, when it hangs).
#[cfg(unix)]
#[test]
fn densa_eval_refuses_a_fifo_or_a_directory_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let est = tmp.path().join("est.tum");
    std::fs::write(&est, "0 0 0 0 0 0 0 1\n1 1 0 0 0 0 0 1\n2 2 0 0 0 0 0 1\n").unwrap();
    let gt = tmp.path().join("gt.tum");
    for stand in [Stand::Fifo, Stand::Dir] {
        match stand {
            Stand::Fifo => mkfifo(&gt),
            Stand::Dir => std::fs::create_dir(&gt).unwrap(),
        }
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_densa"))
            .args(["eval".as_ref(), gt.as_os_str(), est.as_os_str()])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let start = std::time::Instant::now();
        while child.try_wait().unwrap().is_none() {
            if start.elapsed() > WATCHDOG {
                let _ = child.kill();
                panic!("densa eval with a {stand:?} ground truth hangs");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{stand:?}: {err}");
        assert!(err.contains("gt.tum"), "{stand:?}: {err}");
        match stand {
            Stand::Fifo => std::fs::remove_file(&gt).unwrap(),
            Stand::Dir => std::fs::remove_dir(&gt).unwrap(),
        }
    }
}

/// A model file that is a FIFO is refused, naming it, before ONNX Runtime sees it.
#[cfg(unix)]
#[test]
fn a_fifo_model_file_is_an_error_naming_it() {
    if !common::ort_available() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net");
    std::fs::copy(
        fixture.join("manifest.toml"),
        tmp.path().join("manifest.toml"),
    )
    .unwrap();
    let model = tmp.path().join("droid_fnet.onnx");
    let dir = tmp.path().to_path_buf();
    with_stand_in(&model, None, move || {
        let m = Manifest::load(&dir).unwrap();
        refusal(densa::net::session::NetSession::open(
            &m,
            "droid_fnet",
            &densa::net::session::SessionOptions::default(),
        ))
    });
}

/// A `sensor.yaml` resolution that no image has (with intrinsics that fit it) is refused by
/// the first image's size at once, before the stereo rectification sizes its tables by it
/// (60160 x 38400 asked for 18 GB and ran on for minutes).
#[cfg(unix)]
#[test]
fn euroc_resolution_beyond_the_images_is_refused_before_rectification() {
    let Some(src) = common::shared_dataset("euroc resolution", "euroc_v1_01_easy_micro") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = euroc_copy(&src, tmp.path());
    for cam in ["cam0", "cam1"] {
        let path = dir.join("mav0").join(cam).join("sensor.yaml");
        let text = String::from_utf8(read(&path)).unwrap();
        let text: String = text
            .lines()
            .map(|l| {
                if l.starts_with("resolution:") {
                    "resolution: [60160, 38400]".to_string()
                } else if l.starts_with("intrinsics:") {
                    "intrinsics: [36692, 36583, 29377, 19870]".to_string()
                } else {
                    l.to_string()
                }
            })
            .collect::<Vec<_>>()
            .join("\n");
        std::fs::write(&path, text).unwrap();
    }
    let d = dir.clone();
    let msg = guarded("euroc with a 60160x38400 calibration", move || {
        refusal(open_dataset(
            &d,
            DatasetFormat::Euroc,
            &LoadOptions::default(),
        ))
    })
    .expect("refused");
    assert!(msg.contains(".png") && msg.contains("60160x38400"), "{msg}");
}
