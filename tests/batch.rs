//! `densa batch` end to end: a tiny suite (6 frames of TUM fr1/rpy under `DENSA_DATA`, and a
//! job whose dataset folder exists but holds no dataset) through the `densa` binary on the
//! CPU backend; the reports, resuming, a failing job, `--emit-jobs`, `--collect` and
//! `--baseline`. The still-camera figure against a hand computation needs no data.

mod common;

use densa::Trajectory;
use densa::app::batch::report::{BatchReport, JobStatus, still_camera_ate};
use densa::geometry::Se3;
use glam::DVec3;
use std::path::Path;
use std::process::{Command, Output};

fn densa(args: &[&str], data: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_densa"))
        .args(["--backend", "cpu", "-q"])
        .args(args)
        .env("DENSA_DATA", data)
        .output()
        .expect("running densa")
}

fn text(o: &Output) -> String {
    format!(
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn results(dir: &Path) -> BatchReport {
    let t = std::fs::read_to_string(dir.join("results.json")).unwrap();
    serde_json::from_str(&t).unwrap()
}

const SUITE: &str = r#"
[[job]]
name = "rpy6"
path = "${DENSA_DATA}/tum_rgbd_fr1_rpy"
format = "tum"
mode = "rgbd"
stride = 1
max_frames = 6
config = { ba = { iterations = 3 } }

[[job]]
name = "broken"
path = "empty"
format = "tum"
mode = "rgbd"
"#;

#[test]
fn batch_runs_resumes_records_failures_emits_and_collects() {
    let Some(data) = common::data_root("batch_runs_resumes_records_failures_emits_and_collects")
    else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let suite = tmp.path().join("suite.toml");
    std::fs::write(&suite, SUITE).unwrap();
    // Exists, so the suite is valid; holds no dataset, so its run fails.
    std::fs::create_dir(tmp.path().join("empty")).unwrap();
    let out = tmp.path().join("out");
    let (suite_s, out_s) = (suite.to_str().unwrap(), out.to_str().unwrap());

    let o = densa(&["batch", suite_s, "--out", out_s, "--jobs", "2"], &data);
    assert!(
        !o.status.success(),
        "a failed job fails the batch\n{}",
        text(&o)
    );
    for f in ["results.csv", "results.json", "report.md"] {
        assert!(out.join(f).is_file(), "{f} missing\n{}", text(&o));
    }
    let r = results(&out);
    assert_eq!(r.jobs.len(), 2);
    let (ok, broken) = (&r.jobs[0], &r.jobs[1]);
    assert_eq!(
        (ok.name.as_str(), ok.status),
        ("rpy6", JobStatus::Ok),
        "{ok:?}"
    );
    assert_eq!((ok.frames, ok.tracked_frames), (Some(6), Some(6)));
    assert!(
        ok.ate_m.is_some_and(|a| a.is_finite() && a >= 0.0),
        "{ok:?}"
    );
    assert!(ok.still_ate_m.is_some_and(|a| a > 0.0), "{ok:?}");
    assert_eq!(ok.alignment.as_deref(), Some("se3"));
    assert_eq!(broken.status, JobStatus::Failed);
    let err = broken.error.as_deref().unwrap_or_default();
    assert!(err.contains("empty"), "the error names the folder: {err}");
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.lines().next().unwrap().contains("still_ate_m"));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("| rpy6 |") && md.contains("`broken` (failed)"),
        "{md}"
    );
    let job_json = std::fs::read_to_string(out.join("rpy6/job.json")).unwrap();
    assert!(job_json.contains("\"hash\""), "{job_json}");

    // The still-camera figure is the one of the run's own stamps.
    let ds = densa::io::open_dataset(
        &data.join("tum_rgbd_fr1_rpy"),
        densa::io::DatasetFormat::Tum,
        &Default::default(),
    )
    .unwrap();
    let est = Trajectory::read_tum(&out.join("rpy6/trajectory.tum")).unwrap();
    let still = still_camera_ate(ds.ground_truth().unwrap(), &est.stamps_secs);
    assert_eq!(still, ok.still_ate_m);

    // Resume: the complete job is skipped (its summary untouched), the failed one reruns.
    let summary = out.join("rpy6/summary.json");
    let before = std::fs::metadata(&summary).unwrap().modified().unwrap();
    let o = densa(&["batch", suite_s, "--out", out_s], &data);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("1 run, 1 skipped"), "{}", text(&o));
    assert_eq!(
        std::fs::metadata(&summary).unwrap().modified().unwrap(),
        before
    );
    assert_eq!(results(&out).jobs, r.jobs, "the reports of a resumed batch");

    // A changed job is no longer complete.
    let changed = tmp.path().join("changed.toml");
    std::fs::write(&changed, SUITE.replace("max_frames = 6", "max_frames = 5")).unwrap();
    let o = densa(&["batch", changed.to_str().unwrap(), "--out", out_s], &data);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("2 run, 0 skipped"),
        "{}",
        text(&o)
    );
    assert_eq!(results(&out).jobs[0].frames, Some(5));

    // --collect rebuilds the same reports from the folders.
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    let json = std::fs::read_to_string(out.join("results.json")).unwrap();
    for f in ["report.md", "results.json", "results.csv"] {
        std::fs::remove_file(out.join(f)).unwrap();
    }
    let o = densa(&["batch", "--collect", out_s], &data);
    assert!(
        !o.status.success(),
        "the failed job still counts\n{}",
        text(&o)
    );
    assert_eq!(std::fs::read_to_string(out.join("report.md")).unwrap(), md);
    assert_eq!(
        std::fs::read_to_string(out.join("results.json")).unwrap(),
        json
    );

    // --baseline: an earlier batch whose rpy6 had half the ATE marks it worse.
    let base = tmp.path().join("base");
    std::fs::create_dir(&base).unwrap();
    let mut earlier: serde_json::Value = serde_json::from_str(&json).unwrap();
    let ate = earlier["jobs"][0]["ate_m"].as_f64().unwrap();
    earlier["jobs"][0]["ate_m"] = serde_json::json!(ate / 2.0);
    std::fs::write(base.join("results.json"), earlier.to_string()).unwrap();
    densa(
        &[
            "batch",
            "--collect",
            out_s,
            "--baseline",
            base.to_str().unwrap(),
        ],
        &data,
    );
    let r = results(&out);
    assert_eq!(r.deltas.len(), 2);
    assert!(r.deltas[0].worse, "{:?}", r.deltas[0]);
    assert!((r.deltas[0].d_ate_m.unwrap() - ate / 2.0).abs() < 1e-12);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("**WORSE**"), "{md}");
    // Against itself nothing is worse.
    densa(&["batch", "--collect", out_s, "--baseline", out_s], &data);
    assert!(results(&out).deltas.iter().all(|d| !d.worse));

    // --emit-jobs: one line per job; the line runs the job as the batch does.
    let emitted = tmp.path().join("emitted");
    let o = densa(
        &[
            "batch",
            "--emit-jobs",
            suite_s,
            "--out",
            emitted.to_str().unwrap(),
        ],
        &data,
    );
    assert!(o.status.success(), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 2, "{stdout}");
    assert!(
        lines
            .iter()
            .all(|l| l.contains(" run ") && l.contains("--out "))
    );
    assert!(!emitted.exists(), "--emit-jobs writes nothing");
    let sh = Command::new("sh").arg("-c").arg(lines[0]).status().unwrap();
    assert!(sh.success());
    let cfg = std::fs::read_to_string(emitted.join("rpy6/config.toml")).unwrap();
    assert_eq!(
        cfg.trim(),
        std::fs::read_to_string(out.join("rpy6/config.toml"))
            .unwrap()
            .trim()
    );
    let o = densa(&["batch", "--collect", emitted.to_str().unwrap()], &data);
    assert!(o.status.success(), "{}", text(&o));
    let r = results(&emitted);
    assert_eq!(r.jobs.len(), 1);
    assert_eq!(
        (r.jobs[0].status, r.jobs[0].frames),
        (JobStatus::Ok, Some(6))
    );
    // The emitted job is complete for a batch over the same folder.
    let o = densa(
        &["batch", suite_s, "--out", emitted.to_str().unwrap()],
        &data,
    );
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("1 run, 1 skipped"),
        "{}",
        text(&o)
    );

    // A baseline folder without results.json is read from its job folders.
    std::fs::remove_file(emitted.join("results.json")).unwrap();
    densa(
        &[
            "batch",
            "--collect",
            out_s,
            "--baseline",
            emitted.to_str().unwrap(),
        ],
        &data,
    );
    let r = results(&out);
    assert_eq!(r.deltas.len(), 2);
    assert!(r.deltas.iter().all(|d| !d.new), "{:?}", r.deltas);
    assert!(r.deltas[0].base_ate_m.is_some());
}

#[test]
fn invalid_suite_runs_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let suite = tmp.path().join("bad.toml");
    std::fs::write(
        &suite,
        "[[job]]\nname = \"a\"\npath = \".\"\nformat = \"tum\"\nmode = \"rgbd\"\nmax_frame = 3\n",
    )
    .unwrap();
    let out = tmp.path().join("out");
    let o = densa(
        &[
            "batch",
            suite.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        tmp.path(),
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("job `a`") && err.contains("`max_frame`"),
        "{err}"
    );
    assert!(!out.exists(), "nothing runs before the suite is valid");
    let o = densa(
        &[
            "batch",
            tmp.path().join("none.toml").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        tmp.path(),
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("none.toml"));
}

fn gt(stamps: &[f64], positions: &[[f64; 3]]) -> Trajectory {
    Trajectory {
        stamps_secs: stamps.to_vec(),
        world_from_cam: positions
            .iter()
            .map(|p| Se3 {
                translation: DVec3::from_array(*p),
                ..Se3::IDENTITY
            })
            .collect(),
    }
}

#[test]
fn still_camera_ate_by_hand() {
    // Matched positions (0,0,0), (3,0,0), (0,3,0): centroid (1,1,0), squared distances 2, 5
    // and 5, mean 4: ATE 2. The pose at t = 9 has no frame and does not count.
    let truth = gt(
        &[0.0, 1.0, 2.0, 9.0],
        &[
            [0.0, 0.0, 0.0],
            [3.0, 0.0, 0.0],
            [0.0, 3.0, 0.0],
            [100.0, 0.0, 0.0],
        ],
    );
    let ate = still_camera_ate(&truth, &[0.004, 0.998, 2.0]).unwrap();
    assert!((ate - 2.0).abs() < 1e-12, "{ate}");
    // A frame 0.02 s from every pose is not matched (evo's 0.01 s).
    let ate = still_camera_ate(&truth, &[0.0, 1.0, 2.02]).unwrap();
    assert!((ate - 1.5).abs() < 1e-12, "{ate}");
    assert_eq!(still_camera_ate(&truth, &[5.0]), None);
}

/// `align` rescores a job with the named alignment (a Sim3 fit is never worse than the SE3
/// fit of the same trajectory), is recorded in the report, and is checked like every key.
#[test]
fn align_rescores_the_job() {
    let Some(data) = common::data_root("align_rescores_the_job") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let job = |name: &str, align: &str| {
        format!(
            "[[job]]\nname = \"{name}\"\npath = \"${{DENSA_DATA}}/tum_rgbd_fr1_rpy\"\n\
             format = \"tum\"\nmode = \"rgbd\"\nstride = 1\nmax_frames = 8\n{align}\n"
        )
    };
    let suite = tmp.path().join("suite.toml");
    std::fs::write(&suite, job("se3", "") + &job("sim3", "align = \"sim3\"")).unwrap();
    let out = tmp.path().join("out");
    let o = densa(
        &[
            "batch",
            suite.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        &data,
    );
    assert!(o.status.success(), "{}", text(&o));
    let r = results(&out);
    let (se3, sim3) = (&r.jobs[0], &r.jobs[1]);
    assert_eq!(se3.alignment.as_deref(), Some("se3"), "{se3:?}");
    assert_eq!(sim3.alignment.as_deref(), Some("sim3"), "{sim3:?}");
    let (a, b) = (se3.ate_m.unwrap(), sim3.ate_m.unwrap());
    assert!(b <= a + 1e-9 && b > 0.0, "sim3 {b} against se3 {a}");
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("(sim3)"), "{md}");

    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, job("x", "align = \"sim4\"")).unwrap();
    let o = densa(
        &[
            "batch",
            bad.to_str().unwrap(),
            "--out",
            tmp.path().join("o2").to_str().unwrap(),
        ],
        &data,
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("`align`") && err.contains("sim4"), "{err}");
}
