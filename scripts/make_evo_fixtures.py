#!/usr/bin/env python3
"""Builds the evo reference fixtures for densa's `eval` module (tests/eval_metrics.rs).

For each case this script
  1. takes a small ground-truth subset from the shared datasets (TUM fr1/rpy, EuRoC V1_01,
     KITTI odometry snippet converted to TUM with t = k * 0.1 s),
  2. writes a perturbed estimate: noise + drift + a random SE(3) or Sim(3) change of world
     frame, optionally with timestamp jitter (< max_diff), dropped frames or a time offset,
  3. runs the evo command-line tools (evo_ape / evo_rpe, `--save_results` zips) with several
     alignment / pose-relation flags and reads the statistics back from the zips,
  4. writes everything to tests/fixtures/evo/ (trajectories + cases.json).

Deterministic: every case has its own seeded numpy Generator. Re-running gives identical
files (given the same evo version, recorded in cases.json).

Usage: python3 scripts/make_evo_fixtures.py [--data /work/shared/data] [--out tests/fixtures/evo]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import zipfile
from importlib.metadata import version
from io import BytesIO

import numpy as np
from scipy.spatial.transform import Rotation

# Period of KITTI odometry frames when times.txt is absent (s), as densa's KITTI reader.
KITTI_FRAME_PERIOD_SECS = 0.1
# evo's default association window (s).
EVO_DEFAULT_MAX_DIFF_SECS = 0.01
# Largest number of poses in any fixture file (keeps fixtures commit-sized).
MAX_POSES_PER_FILE = 150


def read_tum(path):
    """Returns (lines, array[n, 8]) of the data lines of a TUM file."""
    lines = []
    with open(path) as f:
        for raw in f:
            s = raw.strip()
            if not s or s.startswith("#"):
                continue
            lines.append(" ".join(s.split()))
    data = np.array([[float(v) for v in l.split(" ")] for l in lines])
    return lines, data


def write_tum_lines(path, header, lines):
    assert len(lines) <= MAX_POSES_PER_FILE, (path, len(lines))
    with open(path, "w") as f:
        f.write(f"# {header}\n")
        for l in lines:
            f.write(l + "\n")


def fmt(v):
    return repr(float(v))


def array_to_lines(stamps, xyz, quat_xyzw):
    out = []
    for t, p, q in zip(stamps, xyz, quat_xyzw):
        out.append(" ".join(fmt(v) for v in [t, *p, *q]))
    return out


def kitti_to_tum(path):
    rows = np.loadtxt(path)
    stamps = np.arange(len(rows)) * KITTI_FRAME_PERIOD_SECS
    mats = rows.reshape(-1, 3, 4)
    xyz = mats[:, :, 3]
    quat = Rotation.from_matrix(mats[:, :, :3]).as_quat()  # xyzw
    return array_to_lines(stamps, xyz, quat)


def perturb(rng, gt, *, scale, rot_angle_rad, pos_noise_m, rot_noise_rad, drift_m,
            yaw_drift_rad, jitter_secs, time_offset_secs, keep_mask=None):
    """Estimate lines from GT data rows: est = T (drifted, noisy GT), T a Sim(3)."""
    n = len(gt)
    stamps = gt[:, 0].copy()
    xyz = gt[:, 1:4]
    rots = Rotation.from_quat(gt[:, 4:8])  # xyzw

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    r_world = Rotation.from_rotvec(axis * rot_angle_rad)
    t_world = rng.uniform(-3.0, 3.0, size=3)

    drift = np.cumsum(rng.normal(scale=drift_m, size=(n, 3)), axis=0)
    noise = rng.normal(scale=pos_noise_m, size=(n, 3))
    p = xyz + drift + noise
    est_xyz = scale * r_world.apply(p) + t_world

    yaw = Rotation.from_rotvec(np.outer(np.arange(n) * yaw_drift_rad, [0.0, 0.0, 1.0]))
    rnoise = Rotation.from_rotvec(rng.normal(scale=rot_noise_rad, size=(n, 3)))
    est_rot = r_world * yaw * rnoise * rots
    est_quat = est_rot.as_quat()

    if jitter_secs > 0.0:
        stamps = stamps + rng.uniform(-jitter_secs, jitter_secs, size=n)
    stamps = stamps + time_offset_secs
    assert np.all(np.diff(stamps) > 0.0)

    lines = array_to_lines(stamps, est_xyz, est_quat)
    if keep_mask is not None:
        lines = [l for l, k in zip(lines, keep_mask) if k]
    return lines


def drop_mask(rng, n, fraction):
    keep = rng.uniform(size=n) >= fraction
    keep[0] = True
    keep[-1] = True
    return keep


# One evo run: (name, tool, extra flags, metric kind, alignment)
RUNS = [
    ("ape_trans_none", "evo_ape", [], "ape_trans", "none"),
    ("ape_trans_se3", "evo_ape", ["-a"], "ape_trans", "se3"),
    ("ape_trans_sim3", "evo_ape", ["-as"], "ape_trans", "sim3"),
    ("ape_rot_none", "evo_ape", ["-r", "angle_deg"], "ape_rot_deg", "none"),
    ("ape_rot_se3", "evo_ape", ["-a", "-r", "angle_deg"], "ape_rot_deg", "se3"),
    ("ape_rot_sim3", "evo_ape", ["-as", "-r", "angle_deg"], "ape_rot_deg", "sim3"),
    ("rpe_trans_none", "evo_rpe", [], "rpe_trans", "none"),
    ("rpe_trans_se3", "evo_rpe", ["-a"], "rpe_trans", "se3"),
    ("rpe_trans_sim3", "evo_rpe", ["-as"], "rpe_trans", "sim3"),
    ("rpe_rot_none", "evo_rpe", ["-r", "angle_deg"], "rpe_rot_deg", "none"),
    ("rpe_rot_sim3", "evo_rpe", ["-as", "-r", "angle_deg"], "rpe_rot_deg", "sim3"),
]


def run_evo(tool, gt, est, flags, opts, tmpdir):
    res = os.path.join(tmpdir, "res.zip")
    options = [*flags, "--t_max_diff", repr(opts["max_diff_secs"]),
               "--t_offset", repr(opts["offset_secs"])]
    if tool == "evo_rpe":
        options += ["--delta", str(opts["rpe_delta_frames"]), "--delta_unit", "f"]
    cmd = [tool, "tum", gt, est, *options, "--save_results", res, "--no_warnings", "--silent"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    with zipfile.ZipFile(res) as z:
        stats = json.loads(z.read("stats.json"))
        errors = np.load(BytesIO(z.read("error_array.npy")))
        sim3 = None
        if "alignment_transformation_sim3.npy" in z.namelist():
            sim3 = np.load(BytesIO(z.read("alignment_transformation_sim3.npy"))).tolist()
    os.remove(res)
    out = {k: float(stats[k]) for k in ["rmse", "mean", "median", "std", "min", "max", "sse"]}
    out["count"] = int(len(errors))
    return out, sim3, " ".join([tool, "tum", "GT", "EST", *options])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    here = os.path.dirname(os.path.abspath(__file__))
    crate = os.path.dirname(here)
    ap.add_argument("--data", default=os.environ.get("DENSA_DATA",
                                                     os.path.join(crate, "..", "shared", "data")))
    ap.add_argument("--out", default=os.path.join(crate, "tests", "fixtures", "evo"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    tum_rgb_lines, tum_rgb = read_tum(os.path.join(args.data, "tum_rgbd_fr1_rpy", "groundtruth_at_rgb.txt"))
    tum_full_lines, tum_full = read_tum(os.path.join(args.data, "tum_rgbd_fr1_rpy", "groundtruth.txt"))
    euroc_lines, euroc = read_tum(os.path.join(args.data, "euroc_v1_01_easy_micro", "groundtruth",
                                               "groundtruth_tum_format.txt"))
    kitti_lines = kitti_to_tum(os.path.join(args.data, "kitti_odometry_snippet", "KITTI_sequence_2",
                                            "poses.txt"))
    kitti = np.array([[float(v) for v in l.split(" ")] for l in kitti_lines])

    sub = slice(0, None, 4)  # 100 Hz -> 25 Hz, 0.04 s spacing
    tum_sub_lines = tum_full_lines[sub][:MAX_POSES_PER_FILE]
    tum_sub = tum_full[sub][:MAX_POSES_PER_FILE]

    default_opts = {"max_diff_secs": EVO_DEFAULT_MAX_DIFF_SECS, "offset_secs": 0.0,
                    "rpe_delta_frames": 1}
    cases = []

    def add(name, description, gt_lines, est_lines, gt_header, **opts):
        o = dict(default_opts)
        o.update(opts)
        gt_file = f"{name}_gt.txt"
        est_file = f"{name}_est.txt"
        write_tum_lines(os.path.join(args.out, gt_file), gt_header, gt_lines)
        write_tum_lines(os.path.join(args.out, est_file),
                        f"estimate for case {name} (make_evo_fixtures.py)", est_lines)
        cases.append({"name": name, "description": description, "gt": gt_file,
                      "est": est_file, "options": o})

    # A: TUM at RGB times, monocular-like Sim(3) estimate, jitter, no drops.
    rng = np.random.default_rng(1001)
    add("tum_rgb_sim3", "TUM fr1/rpy at RGB stamps; Sim3 world change (s=0.6), drift, jitter 5 ms",
        tum_rgb_lines,
        perturb(rng, tum_rgb, scale=0.6, rot_angle_rad=1.1, pos_noise_m=0.01, rot_noise_rad=0.005,
                drift_m=0.002, yaw_drift_rad=0.0005, jitter_secs=0.005, time_offset_secs=0.0),
        "TUM fr1/rpy groundtruth_at_rgb.txt (copy)")

    # B: TUM GT at 25 Hz, SE(3) estimate with dropped frames and jitter close to max_diff.
    rng = np.random.default_rng(1002)
    add("tum_gt25hz_drop", "TUM fr1/rpy GT every 4th sample; SE3 change, 20% dropped, jitter 9 ms",
        tum_sub_lines,
        perturb(rng, tum_sub, scale=1.0, rot_angle_rad=0.4, pos_noise_m=0.02, rot_noise_rad=0.01,
                drift_m=0.001, yaw_drift_rad=0.0002, jitter_secs=0.009, time_offset_secs=0.0,
                keep_mask=drop_mask(rng, len(tum_sub), 0.2)),
        "TUM fr1/rpy groundtruth.txt, every 4th pose")

    # C: GT at 25 Hz vs an estimate at the (unrelated) RGB stamps: many poses stay unmatched.
    rng = np.random.default_rng(1003)
    add("tum_rgb_vs_gt25hz", "estimate at RGB stamps vs GT every 4th sample, max_diff 15 ms",
        tum_sub_lines,
        perturb(rng, tum_rgb, scale=1.3, rot_angle_rad=2.0, pos_noise_m=0.005, rot_noise_rad=0.003,
                drift_m=0.001, yaw_drift_rad=0.0, jitter_secs=0.0, time_offset_secs=0.0),
        "TUM fr1/rpy groundtruth.txt, every 4th pose", max_diff_secs=0.015)

    # D: EuRoC, GT shorter than the estimate (GT frames dropped), Sim(3), small jitter.
    rng = np.random.default_rng(1004)
    keep = drop_mask(rng, len(euroc), 0.3)
    add("euroc_gt_dropped", "EuRoC V1_01 cam0; 30% GT poses dropped (estimate longer), Sim3 s=2.5",
        [l for l, k in zip(euroc_lines, keep) if k],
        perturb(rng, euroc, scale=2.5, rot_angle_rad=0.8, pos_noise_m=0.01, rot_noise_rad=0.004,
                drift_m=0.003, yaw_drift_rad=0.001, jitter_secs=0.003, time_offset_secs=0.0),
        "EuRoC V1_01 groundtruth_tum_format.txt, 30% of poses dropped")

    # E: KITTI, monocular scale, time offset, RPE delta 2.
    rng = np.random.default_rng(1005)
    add("kitti_offset_delta2", "KITTI snippet (t = 0.1 k); Sim3 s=0.25, stamps +1000 s (offset -1000), RPE delta 2",
        kitti_lines,
        perturb(rng, kitti, scale=0.25, rot_angle_rad=0.3, pos_noise_m=0.05, rot_noise_rad=0.002,
                drift_m=0.02, yaw_drift_rad=0.0008, jitter_secs=0.002, time_offset_secs=1000.0),
        "KITTI odometry snippet poses.txt as TUM, t = 0.1 k", offset_secs=-1000.0, rpe_delta_frames=2)

    # F: a world change of nearly 180 degrees and large rotation noise.
    rng = np.random.default_rng(1006)
    add("tum_rgb_near180", "TUM fr1/rpy at RGB stamps; SE3 change of 179.9 deg, rotation noise 3 deg",
        tum_rgb_lines,
        perturb(rng, tum_rgb, scale=1.0, rot_angle_rad=np.pi - 0.0017, pos_noise_m=0.01,
                rot_noise_rad=0.05, drift_m=0.0, yaw_drift_rad=0.0, jitter_secs=0.0,
                time_offset_secs=0.0),
        "TUM fr1/rpy groundtruth_at_rgb.txt (copy)")

    # G: two estimated poses around the same GT stamp (6 ms before, 7 ms after): evo matches
    # both to that GT pose (no one-to-one constraint on the longer trajectory).
    rng = np.random.default_rng(1007)
    picked = np.sort(rng.choice(len(tum_sub), size=60, replace=False))
    dup = np.repeat(tum_sub[picked], 2, axis=0)
    dup[0::2, 0] -= 0.006
    dup[1::2, 0] += 0.007
    add("tum_duplicate_matches", "estimate pairs 6 ms before / 7 ms after 60 GT stamps (25 Hz GT)",
        tum_sub_lines,
        perturb(rng, dup, scale=1.0, rot_angle_rad=0.9, pos_noise_m=0.01, rot_noise_rad=0.01,
                drift_m=0.001, yaw_drift_rad=0.0, jitter_secs=0.0, time_offset_secs=0.0),
        "TUM fr1/rpy groundtruth.txt, every 4th pose")

    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            gt = os.path.join(args.out, case["gt"])
            est = os.path.join(args.out, case["est"])
            case["runs"] = []
            for name, tool, flags, metric, alignment in RUNS:
                stats, sim3, cmdline = run_evo(tool, gt, est, flags, case["options"], tmp)
                run = {"name": name, "command": cmdline, "metric": metric,
                       "alignment": alignment, "stats": stats}
                if sim3 is not None:
                    run["alignment_sim3_matrix"] = sim3
                case["runs"].append(run)
            print(f"{case['name']}: {len(case['runs'])} evo runs", file=sys.stderr)

    doc = {"evo_version": version("evo"), "numpy_version": np.__version__,
           "generator": "scripts/make_evo_fixtures.py", "cases": cases}
    with open(os.path.join(args.out, "cases.json"), "w") as f:
        json.dump(doc, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
