//! Dataset readers, preprocessing and file formats: round trips, quaternion order, the shared
//! datasets (skipped when absent, unless `DENSA_DATA` or `DENSA_REQUIRE_DATA=1` asks for them)
//! and error reporting on bad input.
//!
//! Shared datasets live under `$DENSA_DATA` (default `../shared/data` from the crate root).

mod common;

use densa::Trajectory;
use densa::geometry::{Intrinsics, Se3, So3};
use densa::io::ply::{PointCloud, read_ply, write_ply};
use densa::io::preprocess::{
    CameraModel, RemapTable, ResizeCrop, crop_depth, crop_rgb, remap_bilinear, remap_bilinear_rect,
    remap_depth_nearest, resize_depth, resize_rgb,
};
use densa::io::{
    CropRect, Dataset, DatasetError, DatasetFormat, DepthMap, LoadOptions, Resize, euroc, kitti,
    open_dataset, tum,
};
use glam::DVec3;
use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

const SEED: u64 = 0x00de_05a0;

/// The shared dataset folder, or `None` (skipped, with a message) when it is absent and
/// neither `DENSA_DATA` nor `DENSA_REQUIRE_DATA=1` asks for it ([`common::shared_dataset`]).
fn shared(name: &str) -> Option<PathBuf> {
    common::shared_dataset(name, name)
}

fn random_pose(rng: &mut ChaCha8Rng) -> Se3 {
    let phi = DVec3::new(
        rng.random_range(-2.0..2.0),
        rng.random_range(-2.0..2.0),
        rng.random_range(-2.0..2.0),
    );
    let t = DVec3::new(
        rng.random_range(-50.0..50.0),
        rng.random_range(-50.0..50.0),
        rng.random_range(-50.0..50.0),
    );
    Se3::new(So3::exp(phi), t)
}

fn random_trajectory(n: usize) -> Trajectory {
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let mut traj = Trajectory::new();
    let mut t = 1_305_031_232.193_716;
    for _ in 0..n {
        t += rng.random_range(0.01..0.05);
        traj.push(t, random_pose(&mut rng));
    }
    traj
}

// ---------------------------------------------------------------- round trips

#[test]
fn tum_trajectory_round_trip_is_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("traj.txt");
    let traj = random_trajectory(20);
    traj.write_tum(&path).unwrap();
    // The text holds every value bit-exactly.
    let text = std::fs::read_to_string(&path).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().map(|t| t.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), traj.len());
    let back = Trajectory::read_tum(&path).unwrap();
    assert_eq!(back.len(), traj.len());
    for (k, row) in rows.iter().enumerate() {
        assert_eq!(row[0].to_bits(), traj.stamps_secs[k].to_bits());
        assert_eq!(back.stamps_secs[k].to_bits(), traj.stamps_secs[k].to_bits());
        let a = traj.world_from_cam[k].to_storage();
        for i in 0..7 {
            assert_eq!(row[i + 1].to_bits(), a[i].to_bits(), "pose {k} value {i}");
        }
        // The reader keeps unit quaternions as given, so the round trip is bit-exact.
        let b = back.world_from_cam[k].to_storage();
        assert_eq!(b, a, "pose {k}");
        assert_eq!(&b[..3], &a[..3], "translation of pose {k} is bit-exact");
    }
}

#[test]
fn kitti_trajectory_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("poses.txt");
    let traj = random_trajectory(15);
    traj.write_kitti(&path).unwrap();
    let back = Trajectory::read_kitti(&path, Some(&traj.stamps_secs)).unwrap();
    assert_eq!(back.len(), traj.len());
    for (a, b) in traj.world_from_cam.iter().zip(&back.world_from_cam) {
        let (ma, mb) = (a.matrix(), b.matrix());
        for c in 0..4 {
            assert!(
                (ma.col(c) - mb.col(c)).abs().max_element() < 1e-12,
                "{ma} vs {mb}"
            );
        }
    }
}

#[test]
fn ply_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cloud.ply");
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let n = 100;
    let cloud = PointCloud {
        points: (0..n)
            .map(|_| {
                [
                    rng.random(),
                    rng.random::<f32>() - 0.5,
                    rng.random::<f32>() * 10.0,
                ]
            })
            .collect(),
        colors: (0..n)
            .map(|_| [rng.random(), rng.random(), rng.random()])
            .collect(),
    };
    write_ply(&path, &cloud).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let text_end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11;
    assert_eq!(bytes.len() - text_end, n * 15, "binary body size");
    let header = std::str::from_utf8(&bytes[..text_end]).unwrap();
    assert!(header.contains("format binary_little_endian 1.0"));
    assert!(header.contains("element vertex 100"));
    let back = read_ply(&path).unwrap();
    assert_eq!(back, cloud);
    // A truncated file is an error naming it.
    std::fs::write(&path, &bytes[..bytes.len() - 7]).unwrap();
    let err = read_ply(&path).unwrap_err().to_string();
    assert!(
        err.contains("cloud.ply") && err.contains("truncated"),
        "{err}"
    );
}

/// Rotation matrix of an xyzw quaternion by the textbook formula (independent of glam).
fn matrix_from_xyzw(q: [f64; 4]) -> [[f64; 3]; 3] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let [x, y, z, w] = q.map(|v| v / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

#[test]
fn quaternion_order_is_xyzw_in_tum_files() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rot.txt");
    let pose = Se3::new(
        So3::exp(DVec3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2)),
        DVec3::new(1.0, 2.0, 3.0),
    );
    // The rotation really is +90° about z: x goes to y.
    assert!((pose.rotation.act(DVec3::X) - DVec3::Y).length() < 1e-12);
    let mut traj = Trajectory::new();
    traj.push(10.0, pose);
    traj.write_tum(&path).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    let line = text.lines().find(|l| !l.starts_with('#')).unwrap();
    assert!(line.starts_with("10 1 2 3 0 0 0.7071"), "line: {line}");
    let q: Vec<f64> = line
        .split_whitespace()
        .skip(4)
        .map(|t| t.parse().unwrap())
        .collect();
    assert_eq!(q.len(), 4);
    assert!((q[2] - 0.5f64.sqrt()).abs() < 1e-12 && (q[3] - 0.5f64.sqrt()).abs() < 1e-12);

    // The shared TUM GT: the first line's quaternion read in xyzw order.
    let Some(tum_dir) = shared("tum_rgbd_fr1_rpy") else {
        return;
    };
    let gt_path = tum_dir.join("groundtruth_at_rgb.txt");
    let gt = Trajectory::read_tum(&gt_path).unwrap();
    let first = std::fs::read_to_string(&gt_path)
        .unwrap()
        .lines()
        .find(|l| !l.starts_with('#'))
        .unwrap()
        .to_string();
    let v: Vec<f64> = first
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    let expected = matrix_from_xyzw([v[4], v[5], v[6], v[7]]);
    let got = gt.world_from_cam[0].rotation.matrix();
    for (r, row) in expected.iter().enumerate() {
        for (c, e) in row.iter().enumerate() {
            assert!(
                (got.col(c)[r] - e).abs() < 1e-9,
                "R[{r}][{c}] {} vs {e}",
                got.col(c)[r]
            );
        }
    }
    let t = gt.world_from_cam[0].translation;
    assert_eq!([t.x, t.y, t.z], [v[1], v[2], v[3]]);
}

// ---------------------------------------------------------------- shared datasets

#[test]
fn tum_shared_dataset() {
    let Some(dir) = shared("tum_rgbd_fr1_rpy") else {
        return;
    };
    let ds = tum::open(&dir, &LoadOptions::default()).unwrap();
    assert_eq!(ds.len(), 120);
    assert!(ds.has_depth());
    assert_eq!(ds.intrinsics(), Intrinsics::new(517.3, 516.5, 318.6, 255.3));
    assert_eq!(ds.image_size(), (640, 480));
    assert!(ds.stereo().is_none());

    // Association equals the provided associations.txt.
    let text = std::fs::read_to_string(dir.join("associations.txt")).unwrap();
    let rows: Vec<Vec<&str>> = text
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| l.split_whitespace().collect())
        .collect();
    assert_eq!(rows.len(), ds.len());
    for (i, row) in rows.iter().enumerate() {
        let src = ds.source_frame(i).unwrap();
        assert_eq!(src.left, dir.join(row[1]), "frame {i} rgb");
        assert_eq!(
            src.depth.as_ref().unwrap(),
            &dir.join(row[3]),
            "frame {i} depth"
        );
        assert_eq!(
            ds.timestamp_secs(i).unwrap(),
            row[0].parse::<f64>().unwrap()
        );
        assert_eq!(
            src.depth_stamp_secs,
            Some(row[2].parse::<f64>().unwrap()),
            "frame {i}"
        );
    }

    // Depth scale: median depth ≈ 0.93 m (PROVENANCE), 78 % valid.
    let f = ds.frame(0).unwrap();
    assert_eq!(
        f.depth_tstamp_secs,
        ds.source_frame(0).unwrap().depth_stamp_secs
    );
    assert_eq!(f.image.dimensions(), (640, 480));
    let depth = f.depth_m.as_ref().unwrap();
    let median = depth.median_valid().unwrap();
    println!(
        "TUM frame 0: median depth {median} m, {:.1} % valid",
        100.0 * depth.valid_fraction()
    );
    assert!((0.75..1.15).contains(&median), "median depth {median} m");
    assert!(
        depth.valid_fraction() > 0.5,
        "valid {}",
        depth.valid_fraction()
    );
    assert!(depth.data.iter().all(|d| d.is_finite() && *d >= 0.0));

    // Ground truth covers the frames.
    let gt = ds.ground_truth().unwrap();
    assert!(gt.len() > 120);
    assert!(gt.stamps_secs[0] < ds.timestamp_secs(0).unwrap());
    assert!(*gt.stamps_secs.last().unwrap() > ds.timestamp_secs(119).unwrap());

    // Stride and max_frames through open_dataset.
    let opts = LoadOptions {
        stride: 5,
        max_frames: Some(3),
        ..LoadOptions::default()
    };
    let ds2 = open_dataset(&dir, DatasetFormat::Tum, &opts).unwrap();
    assert_eq!(ds2.len(), 3);
    assert_eq!(
        ds2.timestamp_secs(1).unwrap(),
        ds.timestamp_secs(5).unwrap()
    );
}

#[test]
fn tum_without_depth_or_right_loads_only_the_images() {
    // What `densa run` asks for in mono mode: the same images, no depth maps.
    let Some(dir) = shared("tum_rgbd_fr1_rpy") else {
        return;
    };
    let all = LoadOptions {
        max_frames: Some(2),
        ..LoadOptions::default()
    };
    let images_only = LoadOptions {
        load_depth: false,
        load_right: false,
        ..all.clone()
    };
    let (a, b) = (
        tum::open(&dir, &all).unwrap(),
        tum::open(&dir, &images_only).unwrap(),
    );
    assert!(a.has_depth() && !b.has_depth());
    let (fa, fb) = (a.frame(1).unwrap(), b.frame(1).unwrap());
    assert!(fa.depth_m.is_some() && fb.depth_m.is_none());
    assert_eq!(fa.image, fb.image);
    assert_eq!(fa.tstamp_secs, fb.tstamp_secs);
}

#[test]
fn tum_undistort_changes_pixels_but_not_intrinsics() {
    let Some(dir) = shared("tum_rgbd_fr1_rpy") else {
        return;
    };
    let opts = LoadOptions {
        undistort: true,
        max_frames: Some(1),
        ..LoadOptions::default()
    };
    let und = tum::open(&dir, &opts).unwrap();
    let raw = tum::open(
        &dir,
        &LoadOptions {
            max_frames: Some(1),
            ..LoadOptions::default()
        },
    )
    .unwrap();
    assert_eq!(und.intrinsics(), raw.intrinsics());
    let (a, b) = (und.frame(0).unwrap(), raw.frame(0).unwrap());
    // Near the principal point the images agree; near the corners they differ.
    let close = |x: u32, y: u32| {
        let (p, q) = (a.image.get_pixel(x, y), b.image.get_pixel(x, y));
        (0..3).all(|c| (i32::from(p[c]) - i32::from(q[c])).abs() <= 3)
    };
    assert!(close(318, 255));
    let corner_diff: u64 = (0..40)
        .flat_map(|y| (0..40).map(move |x| (x, y)))
        .map(|(x, y)| {
            let (p, q) = (a.image.get_pixel(x, y), b.image.get_pixel(x, y));
            u64::from(p[0].abs_diff(q[0]))
        })
        .sum();
    assert!(corner_diff > 40 * 40, "corner difference {corner_diff}");
    assert!(a.depth_m.unwrap().valid_fraction() > 0.4);
}

/// Normalised cross-correlation of the left image with the right one shifted by `(dx, dy)`
/// (right pixel `(x − dx, y + dy)`), on a subsampled central window.
fn ncc(left: &RgbImage, right: &RgbImage, dx: i32, dy: i32) -> f64 {
    let (w, h) = left.dimensions();
    let (mut sa, mut sb, mut saa, mut sbb, mut sab, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for y in (60..h as i32 - 60).step_by(2) {
        for x in (100..w as i32 - 100).step_by(2) {
            let a = f64::from(left.get_pixel(x as u32, y as u32)[0]);
            let b = f64::from(right.get_pixel((x - dx) as u32, (y + dy) as u32)[0]);
            sa += a;
            sb += b;
            saa += a * a;
            sbb += b * b;
            sab += a * b;
            n += 1.0;
        }
    }
    let cov = sab / n - sa / n * sb / n;
    cov / ((saa / n - (sa / n).powi(2)) * (sbb / n - (sb / n).powi(2))).sqrt()
}

fn best_vertical_shift(left: &RgbImage, right: &RgbImage) -> i32 {
    let mut best = (f64::MIN, 0);
    for dy in -10..=10 {
        for dx in (0..=48).step_by(2) {
            let c = ncc(left, right, dx, dy);
            if c > best.0 {
                best = (c, dy);
            }
        }
    }
    best.1
}

#[test]
fn euroc_shared_dataset_is_rectified() {
    let Some(dir) = shared("euroc_v1_01_easy_micro") else {
        return;
    };
    let ds = euroc::open(&dir, &LoadOptions::default()).unwrap();
    assert_eq!(ds.len(), 74);
    let rig = ds.stereo().unwrap();
    assert!(
        (rig.baseline_m - 0.1101).abs() < 5e-4,
        "baseline {}",
        rig.baseline_m
    );
    let t = rig.right_from_left.translation;
    assert_eq!([t.x, t.y, t.z], [-rig.baseline_m, 0.0, 0.0]);
    assert_eq!(ds.image_size(), (752, 480));
    let rect = ds.rectification().unwrap();
    println!(
        "EuRoC rectified intrinsics {:?}, baseline {} m",
        rect.intrinsics, rig.baseline_m
    );
    assert_eq!(rect.intrinsics, ds.intrinsics());
    // alpha = 0: every output pixel samples inside both source images.
    assert_eq!(rect.left_map.valid_fraction(), 1.0);
    assert_eq!(rect.right_map.valid_fraction(), 1.0);

    // The rectified right camera sits at +x of the rectified left one.
    let cam0 = euroc::parse_sensor_yaml(&dir.join("mav0/cam0/sensor.yaml")).unwrap();
    let cam1 = euroc::parse_sensor_yaml(&dir.join("mav0/cam1/sensor.yaml")).unwrap();
    let cam1_from_cam0 = cam1.body_from_cam.inverse() * cam0.body_from_cam;
    let right_centre_in_cam0 = cam1_from_cam0.inverse().translation;
    let c = rect.rect_l_from_left.act(right_centre_in_cam0);
    assert!(
        (c - DVec3::new(rig.baseline_m, 0.0, 0.0)).length() < 1e-9,
        "{c:?}"
    );

    // Remap tables against the original distorted models: a point seen at rectified left
    // pixel (u, v) with disparity d appears at (u − d, v) in the rectified right image, and
    // the tables sample where the distorted cameras see it.
    let model = |c: &euroc::EurocCamera| CameraModel {
        calibration: c.calibration,
        width: c.resolution.0,
        height: c.resolution.1,
    };
    let (m0, m1) = (model(&cam0), model(&cam1));
    let k = rect.intrinsics;
    for &(u, v, disp_px) in &[
        (100u32, 50u32, 20u32),
        (376, 240, 8),
        (700, 430, 30),
        (400, 20, 12),
    ] {
        let z = k.fx * rig.baseline_m / f64::from(disp_px);
        let p_rect = DVec3::new(
            (f64::from(u) - k.cx) / k.fx * z,
            (f64::from(v) - k.cy) / k.fy * z,
            z,
        );
        let p_cam0 = rect.rect_l_from_left.inverse().act(p_rect);
        let p_cam1 = cam1_from_cam0.act(p_cam0);
        // Same row in the rectified right camera.
        let p_rect_r = rect.rect_r_from_right.act(p_cam1);
        let uv_r = k.proj(p_rect_r, None);
        assert!(
            (uv_r.y - f64::from(v)).abs() < 1e-6,
            "row {v} vs {}",
            uv_r.y
        );
        assert!((uv_r.x - f64::from(u - disp_px)).abs() < 1e-6);
        let src0 = m0.project(p_cam0).unwrap();
        let src1 = m1.project(p_cam1).unwrap();
        let t0 = rect.left_map.get(u, v).unwrap();
        let t1 = rect.right_map.get(u - disp_px, v).unwrap();
        for (t, s) in [(t0, src0), (t1, src1)] {
            assert!(
                (f64::from(t[0]) - s[0]).abs() < 1e-3 && (f64::from(t[1]) - s[1]).abs() < 1e-3,
                "table {t:?} vs projection {s:?}"
            );
        }
    }

    // On the real pair, the best vertical alignment is 0 after rectification.
    let f = ds.frame(0).unwrap();
    let right = f.right.as_ref().unwrap();
    assert_eq!(f.image.dimensions(), (752, 480));
    assert_eq!(right.dimensions(), (752, 480));
    assert_eq!(best_vertical_shift(&f.image, right), 0);

    // Ground truth: the rectified camera, static drone.
    let gt = ds.ground_truth().unwrap();
    assert_eq!(gt.len(), 74);
    let raw = Trajectory::read_tum(&dir.join("groundtruth/groundtruth_tum_format.txt")).unwrap();
    let expected = raw.world_from_cam[0] * rect.left_from_rect_l();
    let diff = expected.inverse() * gt.world_from_cam[0];
    assert!(diff.translation.length() < 1e-12 && diff.rotation.angle() < 1e-12);
    let p0 = gt.world_from_cam[0].translation;
    let max_move = gt
        .world_from_cam
        .iter()
        .map(|p| (p.translation - p0).length())
        .fold(0.0, f64::max);
    assert!(max_move < 0.03, "static drone moved {max_move} m");
    assert!((ds.timestamp_secs(0).unwrap() - 1_403_715_274.312_143).abs() < 1e-5);
}

#[test]
fn euroc_unrectified_pair_is_vertically_offset() {
    // Guards the rectification test above: without rectification the same search finds a
    // non-zero vertical shift (cy differs by about 7 px between cam0 and cam1).
    let Some(dir) = shared("euroc_v1_01_easy_micro") else {
        return;
    };
    let name = std::fs::read_to_string(dir.join("mav0/cam0/data.csv"))
        .unwrap()
        .lines()
        .find(|l| !l.starts_with('#'))
        .unwrap()
        .split(',')
        .nth(1)
        .unwrap()
        .trim()
        .to_string();
    let l = densa::io::image_io::load_rgb(&dir.join("mav0/cam0/data").join(&name)).unwrap();
    let r = densa::io::image_io::load_rgb(&dir.join("mav0/cam1/data").join(&name)).unwrap();
    assert_ne!(best_vertical_shift(&l, &r), 0);
}

#[test]
fn kitti_shared_dataset() {
    let Some(dir) = shared("kitti_odometry_snippet/KITTI_sequence_2") else {
        return;
    };
    let ds = open_dataset(&dir, DatasetFormat::Kitti, &LoadOptions::default()).unwrap();
    assert_eq!(ds.len(), 51);
    let k = ds.intrinsics();
    assert_eq!(k, Intrinsics::new(718.856, 718.856, 607.1928, 185.2157));
    let rig = ds.stereo().unwrap();
    assert!(
        (rig.baseline_m - 0.5372).abs() < 1e-4,
        "baseline {}",
        rig.baseline_m
    );
    for i in [0, 1, 7, 50] {
        assert!((ds.timestamp_secs(i).unwrap() - i as f64 * 0.1).abs() < 1e-12);
    }
    let gt = ds.ground_truth().unwrap();
    assert_eq!(gt.len(), 51);
    assert!(gt.world_from_cam[0].translation.length() < 1e-9);
    assert!((gt.stamps_secs[10] - 1.0).abs() < 1e-12);
    let f = ds.frame(0).unwrap();
    assert_eq!(f.image.dimensions(), (1241, 376));
    assert_eq!(f.right.as_ref().unwrap().dimensions(), (1241, 376));

    // Resize keeps intrinsics consistent: a 3D point projects to the same place.
    let opts = LoadOptions {
        resize: Some(Resize::Scale(0.5)),
        max_frames: Some(2),
        ..LoadOptions::default()
    };
    let half = open_dataset(&dir, DatasetFormat::Kitti, &opts).unwrap();
    assert_eq!(half.len(), 2);
    let (w, h) = half.image_size();
    assert_eq!((w, h), (621, 188));
    let fh = half.frame(1).unwrap();
    assert_eq!(fh.image.dimensions(), (621, 188));
    assert_eq!(fh.intrinsics, half.intrinsics());
    let (sx, sy) = (621.0 / 1241.0, 188.0 / 376.0);
    let p = DVec3::new(3.0, -1.0, 20.0);
    let full_uv = k.proj(p, None);
    let half_uv = half.intrinsics().proj(p, None);
    assert!((half_uv.x - ((full_uv.x + 0.5) * sx - 0.5)).abs() < 1e-9);
    assert!((half_uv.y - ((full_uv.y + 0.5) * sy - 0.5)).abs() < 1e-9);
    assert!((half.stereo().unwrap().baseline_m - rig.baseline_m).abs() < 1e-15);
}

// ---------------------------------------------------------------- synthetic folders

/// A black `w × h` image with a white block `[x0, x0 + s) × [y0, y0 + s)`.
fn block_image(w: u32, h: u32, x0: u32, y0: u32, s: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        if (x0..x0 + s).contains(&x) && (y0..y0 + s).contains(&y) {
            Rgb([255, 255, 255])
        } else {
            Rgb([0, 0, 0])
        }
    })
}

fn centroid(img: &RgbImage) -> (f64, f64) {
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    for (x, y, p) in img.enumerate_pixels() {
        let w = f64::from(p[0]);
        sx += w * f64::from(x);
        sy += w * f64::from(y);
        sw += w;
    }
    (sx / sw, sy / sw)
}

#[test]
fn folder_resize_and_crop_keep_projection_consistent() {
    let dir = tempfile::tempdir().unwrap();
    // Block covering pixels 20..28 × 12..20: centroid at (23.5, 15.5).
    block_image(64, 48, 20, 12, 8)
        .save(dir.path().join("000.png"))
        .unwrap();
    block_image(64, 48, 20, 12, 8)
        .save(dir.path().join("001.png"))
        .unwrap();
    std::fs::write(dir.path().join("calib.txt"), "50 55 31.5 23.5\n").unwrap();
    let k_full = Intrinsics::new(50.0, 55.0, 31.5, 23.5);
    let p = k_full.backproject(glam::DVec2::new(23.5, 15.5), 0.5, None, None);

    let cases = [
        (
            Some(Resize::To {
                width: 32,
                height: 24,
            }),
            None,
            None,
        ),
        (
            Some(Resize::To {
                width: 40,
                height: 30,
            }),
            None,
            None,
        ),
        (
            Some(Resize::Scale(0.75)),
            Some(CropRect {
                x0: 3,
                y0: 2,
                width: 40,
                height: 30,
            }),
            None,
        ),
        (
            Some(Resize::To {
                width: 96,
                height: 72,
            }),
            None,
            Some(8),
        ),
        (
            None,
            Some(CropRect {
                x0: 5,
                y0: 4,
                width: 50,
                height: 30,
            }),
            Some(16),
        ),
    ];
    for (resize, crop, multiple) in cases {
        let opts = LoadOptions {
            resize,
            crop,
            crop_to_multiple_of: multiple,
            ..LoadOptions::default()
        };
        let ds = open_dataset(dir.path(), DatasetFormat::Folder, &opts).unwrap();
        assert_eq!(ds.len(), 2);
        let indices: Vec<usize> = ds.frames().map(|f| f.unwrap().index).collect();
        assert_eq!(indices, vec![0, 1]);
        let f = ds.frame(1).unwrap();
        assert_eq!(f.image.dimensions(), ds.image_size());
        if let Some(m) = multiple {
            assert_eq!(f.image.width() % m, 0);
            assert_eq!(f.image.height() % m, 0);
        }
        let (cx, cy) = centroid(&f.image);
        let uv = f.intrinsics.proj(p, None);
        assert!(
            (uv.x - cx).abs() < 0.05 && (uv.y - cy).abs() < 0.05,
            "{resize:?} {crop:?}: projection {uv:?} vs centroid ({cx}, {cy})"
        );
        assert!((ds.timestamp_secs(1).unwrap() - 1.0 / 30.0).abs() < 1e-12);
    }
}

// ---------------------------------------------------------------- bad inputs

fn tiny_png_bytes() -> Vec<u8> {
    let mut bytes = Vec::new();
    let img = RgbImage::from_fn(64, 48, |x, y| Rgb([(x * 4) as u8, (y * 5) as u8, 7]));
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .unwrap();
    bytes
}

#[test]
fn missing_directory_is_an_error_naming_it() {
    for format in [
        DatasetFormat::Tum,
        DatasetFormat::Euroc,
        DatasetFormat::Kitti,
        DatasetFormat::Folder,
    ] {
        let err = open_dataset(
            Path::new("/nonexistent/densa_xyz"),
            format,
            &LoadOptions::default(),
        )
        .err()
        .unwrap();
        assert!(
            matches!(err, DatasetError::Missing { .. }),
            "{format}: {err:?}"
        );
        assert!(err.to_string().contains("/nonexistent/densa_xyz"), "{err}");
    }
    assert!("nope".parse::<DatasetFormat>().is_err());
    assert_eq!(
        "EuRoC".parse::<DatasetFormat>().unwrap(),
        DatasetFormat::Euroc
    );
}

#[test]
fn truncated_png_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = tiny_png_bytes();
    std::fs::write(dir.path().join("a.png"), &bytes).unwrap();
    std::fs::write(dir.path().join("b.png"), &bytes[..bytes.len() / 2]).unwrap();
    std::fs::write(dir.path().join("calib.txt"), "50 50 31.5 23.5").unwrap();
    let ds = open_dataset(dir.path(), DatasetFormat::Folder, &LoadOptions::default()).unwrap();
    assert!(ds.frame(0).is_ok());
    let err = ds.frame(1).unwrap_err();
    assert!(matches!(err, DatasetError::Image { .. }), "{err:?}");
    assert!(err.to_string().contains("b.png"), "{err}");
    let err = ds.frame(2).unwrap_err();
    assert!(
        matches!(
            err,
            DatasetError::FrameIndex {
                index: 2,
                len: 2,
                ..
            }
        ),
        "{err:?}"
    );
}

#[test]
fn wrong_image_size_is_an_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("a.png"), tiny_png_bytes()).unwrap();
    RgbImage::new(32, 48)
        .save(dir.path().join("b.png"))
        .unwrap();
    std::fs::write(dir.path().join("calib.txt"), "50 50 31.5 23.5").unwrap();
    let ds = open_dataset(dir.path(), DatasetFormat::Folder, &LoadOptions::default()).unwrap();
    let err = ds.frame(1).unwrap_err().to_string();
    assert!(
        err.contains("b.png") && err.contains("32x48") && err.contains("expected 64x48"),
        "{err}"
    );

    // TUM: the fr1 calibration implies 640x480.
    let tum_dir = dir.path().join("rgbd_dataset_freiburg1_small");
    std::fs::create_dir_all(tum_dir.join("rgb")).unwrap();
    std::fs::write(tum_dir.join("rgb/1.0.png"), tiny_png_bytes()).unwrap();
    std::fs::write(tum_dir.join("rgb.txt"), "# rgb\n1.0 rgb/1.0.png\n").unwrap();
    let ds = open_dataset(&tum_dir, DatasetFormat::Tum, &LoadOptions::default()).unwrap();
    let err = ds.frame(0).unwrap_err().to_string();
    assert!(
        err.contains("1.0.png") && err.contains("expected 640x480"),
        "{err}"
    );
}

fn tum_dir_with_rgb_list(root: &Path, list: &str) -> PathBuf {
    let d = root.join("fr1_test");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("rgb.txt"), list).unwrap();
    d
}

#[test]
fn unparsable_and_non_monotonic_lists_name_file_and_line() {
    let root = tempfile::tempdir().unwrap();
    let d = tum_dir_with_rgb_list(root.path(), "# c\n1.0 rgb/a.png\nabc rgb/b.png\n");
    let err = open_dataset(&d, DatasetFormat::Tum, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(
        matches!(err, DatasetError::Parse { line: 3, .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("rgb.txt:3"), "{err}");

    let d = tum_dir_with_rgb_list(root.path(), "1.0 rgb/a.png\n2.0 rgb/b.png extra\n");
    let err = open_dataset(&d, DatasetFormat::Tum, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(err.to_string().contains("rgb.txt:2"), "{err}");

    let d = tum_dir_with_rgb_list(
        root.path(),
        "# c\n1.0 rgb/a.png\n2.0 rgb/b.png\n1.5 rgb/c.png\n",
    );
    let err = open_dataset(&d, DatasetFormat::Tum, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(
        matches!(err, DatasetError::NonMonotonic { line: 4, .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("rgb.txt:4"), "{err}");

    // EuRoC-style CSV with nanosecond stamps.
    let csv = root.path().join("data.csv");
    std::fs::write(&csv, "#timestamp [ns],filename\n20,a.png\n10,b.png\n").unwrap();
    let err = euroc::parse_data_csv(&csv, root.path())
        .unwrap_err()
        .to_string();
    assert!(err.contains("data.csv:3"), "{err}");

    // Folder timestamps.
    let dir = root.path().join("imgs");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("a.png"), tiny_png_bytes()).unwrap();
    std::fs::write(dir.join("b.png"), tiny_png_bytes()).unwrap();
    std::fs::write(dir.join("calib.txt"), "50 50 31.5 23.5").unwrap();
    std::fs::write(dir.join("timestamps.txt"), "5.0\n4.0\n").unwrap();
    let err = open_dataset(&dir, DatasetFormat::Folder, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(err.to_string().contains("timestamps.txt:2"), "{err}");
}

#[test]
fn nan_in_calibration_names_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("a.png"), tiny_png_bytes()).unwrap();
    std::fs::write(
        dir.path().join("calib.txt"),
        "# fx fy cx cy\n50 NaN 31.5 23.5\n",
    )
    .unwrap();
    let err = open_dataset(dir.path(), DatasetFormat::Folder, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(
        matches!(err, DatasetError::NonFinite { line: 2, .. }),
        "{err:?}"
    );
    let msg = err.to_string();
    assert!(msg.contains("calib.txt:2") && msg.contains("NaN"), "{msg}");

    // KITTI calib.txt without a trailing newline and with a NaN in P1.
    let kdir = dir.path().join("kitti");
    std::fs::create_dir_all(kdir.join("image_0")).unwrap();
    let p0 = "7.1e2 0 6.0e2 0 0 7.1e2 1.8e2 0 0 0 1 0";
    std::fs::write(
        kdir.join("calib.txt"),
        format!("P0: {p0}\nP1: 7.1e2 0 6.0e2 nan 0 7.1e2 1.8e2 0 0 0 1 0"),
    )
    .unwrap();
    let err = kitti::parse_calib(&kdir.join("calib.txt"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("calib.txt:2"), "{err}");
    std::fs::write(
        kdir.join("calib.txt"),
        format!("P0: {p0}\nP1: 7.1e2 0 6.0e2 -355 0 7.1e2 1.8e2 0 0 0 1 0"),
    )
    .unwrap();
    let c = kitti::parse_calib(&kdir.join("calib.txt")).unwrap();
    assert!((c.baseline_m().unwrap() - 0.5).abs() < 1e-12);
    assert_eq!(c.intrinsics, Intrinsics::new(710.0, 710.0, 600.0, 180.0));
}

#[test]
fn tum_without_matching_depth_is_an_association_error() {
    let root = tempfile::tempdir().unwrap();
    let d = tum_dir_with_rgb_list(root.path(), "1.0 rgb/a.png\n2.0 rgb/b.png\n");
    std::fs::write(d.join("depth.txt"), "1.5 depth/a.png\n").unwrap();
    let err = open_dataset(&d, DatasetFormat::Tum, &LoadOptions::default())
        .err()
        .unwrap();
    assert!(matches!(err, DatasetError::Association { .. }), "{err:?}");
    assert!(err.to_string().contains("depth.txt"), "{err}");
    // Nearest association with the tolerance.
    let a = tum::associate_nearest(
        &[1.0, 2.0, 3.0],
        &[0.99, 1.015, 2.5, 3.019],
        tum::TUM_MAX_ASSOC_DT_SECS,
    );
    assert_eq!(a, vec![Some(0), None, Some(3)]);
}

#[test]
fn euroc_state_groundtruth_reads_w_first_quaternions() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("data.csv");
    let h = 0.5f64.sqrt();
    std::fs::write(
        &path,
        format!(
            "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], v...\n\
             1403715274312143104,1,2,3,{h},0,0,{h},0.1,0.2,0.3\n\
             1403715274317143040,1,2,3,1,0,0,0,0.1,0.2,0.3\n"
        ),
    )
    .unwrap();
    let t = euroc::parse_state_groundtruth(&path).unwrap();
    assert_eq!(t.len(), 2);
    // w first: (w, x, y, z) = (h, 0, 0, h) is +90° about z, so x maps to y.
    assert!((t.world_from_cam[0].rotation.act(DVec3::X) - DVec3::Y).length() < 1e-12);
    assert_eq!(t.world_from_cam[0].translation, DVec3::new(1.0, 2.0, 3.0));
    assert!((t.stamps_secs[1] - t.stamps_secs[0] - 0.004_999_936).abs() < 1e-6);
    assert_eq!(euroc::ns_to_secs(1_500_000_000), 1.5);
}

/// A plain per-pixel, per-channel bilinear remap: the oracle for the bits of
/// [`remap_bilinear_rect`]'s blocks.
fn remap_reference(img: &RgbImage, table: &RemapTable) -> RgbImage {
    let (w, h) = img.dimensions();
    let mut out = RgbImage::new(table.width, table.height);
    let (max_x, max_y) = ((w - 1) as f32, (h - 1) as f32);
    for y in 0..table.height {
        for x in 0..table.width {
            let [u, v] = table.src_px[(y * table.width + x) as usize];
            if !(u >= -0.5 && v >= -0.5 && u <= w as f32 - 0.5 && v <= h as f32 - 0.5) {
                continue;
            }
            let (u, v) = (u.clamp(0.0, max_x), v.clamp(0.0, max_y));
            let (x0, y0) = (u as u32, v as u32);
            let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
            let (fx, fy) = (u - x0 as f32, v - y0 as f32);
            let at = |xx: u32, yy: u32, c: usize| f32::from(img.get_pixel(xx, yy)[c]);
            let mut px = [0u8; 3];
            for (c, o) in px.iter_mut().enumerate() {
                let top = at(x0, y0, c) * (1.0 - fx) + at(x1, y0, c) * fx;
                let bot = at(x0, y1, c) * (1.0 - fx) + at(x1, y1, c) * fx;
                *o = (top * (1.0 - fy) + bot * fy + 0.5) as u8;
            }
            out.put_pixel(x, y, Rgb(px));
        }
    }
    out
}

fn random_rgb(rng: &mut ChaCha8Rng, w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |_, _| Rgb([rng.random(), rng.random(), rng.random()]))
}

/// A table of `w × h` samples into a `sw × sh` source: inside, on and beyond the borders,
/// exact pixel centres and halves, and NaN.
fn random_table(rng: &mut ChaCha8Rng, w: u32, h: u32, sw: u32, sh: u32) -> RemapTable {
    let src_px = (0..w * h)
        .map(|_| {
            let mut coord = |n: u32| match rng.random_range(0..8) {
                0 => f32::NAN,
                1 => -0.5,
                2 => n as f32 - 0.5,
                3 => rng.random_range(0..n) as f32,
                4 => rng.random_range(0..n) as f32 + 0.5,
                5 => rng.random_range(-2.0..n as f32 + 1.0),
                _ => rng.random_range(-0.5..n as f32 - 0.5),
            };
            [coord(sw), coord(sh)]
        })
        .collect();
    RemapTable {
        width: w,
        height: h,
        src_width: sw,
        src_height: sh,
        src_px,
    }
}

#[test]
fn blocked_remap_is_bit_identical_to_the_per_channel_remap() {
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    for (sw, sh, w, h) in [
        (1, 1, 5, 3),
        (2, 3, 9, 4),
        (37, 23, 29, 17),
        (64, 48, 64, 48),
    ] {
        let img = random_rgb(&mut rng, sw, sh);
        let table = random_table(&mut rng, w, h, sw, sh);
        let reference = remap_reference(&img, &table);
        assert_eq!(
            remap_bilinear(&img, &table),
            reference,
            "{sw}x{sh} -> {w}x{h}"
        );
        // A sub-rectangle: its pixels as the whole remap's, black elsewhere.
        let (cols, rows) = (w / 3..w - w / 4, h / 4..h);
        let part = remap_bilinear_rect(&img, &table, cols.clone(), rows.clone());
        for (x, y, p) in part.enumerate_pixels() {
            let want = if cols.contains(&x) && rows.contains(&y) {
                *reference.get_pixel(x, y)
            } else {
                Rgb([0, 0, 0])
            };
            assert_eq!(*p, want, "{sw}x{sh} -> {w}x{h} at ({x}, {y})");
        }
    }
}

/// Every source size, resize and crop the plan has to get right: shrinking by fractions and
/// by exactly 2, enlarging (bilinear, clamped at the border), one axis each way, no resize.
type PlanCase = ((u32, u32), Option<(u32, u32)>, Option<CropRect>);

const PLAN_CASES: [PlanCase; 7] = [
    (
        (64, 48),
        Some((35, 25)),
        Some(CropRect {
            x0: 2,
            y0: 1,
            width: 31,
            height: 23,
        }),
    ),
    ((64, 48), Some((32, 24)), None),
    (
        (20, 15),
        Some((47, 33)),
        Some(CropRect {
            x0: 5,
            y0: 0,
            width: 40,
            height: 33,
        }),
    ),
    (
        (40, 30),
        Some((17, 61)),
        Some(CropRect {
            x0: 0,
            y0: 9,
            width: 17,
            height: 40,
        }),
    ),
    (
        (40, 30),
        None,
        Some(CropRect {
            x0: 3,
            y0: 4,
            width: 30,
            height: 20,
        }),
    ),
    ((40, 30), None, None),
    ((1, 1), Some((3, 2)), None),
];

#[test]
fn resize_crop_plan_is_bit_identical_to_resizing_and_cropping() {
    let mut rng = ChaCha8Rng::seed_from_u64(SEED + 1);
    for ((sw, sh), resize, crop) in PLAN_CASES {
        let plan = ResizeCrop::new(sw, sh, resize, crop).expect("valid plan");
        let (rw, rh) = resize.unwrap_or((sw, sh));
        let full_crop = crop.unwrap_or(CropRect {
            x0: 0,
            y0: 0,
            width: rw,
            height: rh,
        });
        let img = random_rgb(&mut rng, sw, sh);
        let want = crop_rgb(&resize_rgb(&img, rw, rh), &full_crop);
        assert_eq!(plan.rgb(&img), want, "{sw}x{sh} {resize:?} {crop:?}");
        assert_eq!(plan.out_size(), want.dimensions());
        // Pixels outside the source span the plan reports are never read.
        let (cols, rows) = (plan.source_cols(), plan.source_rows());
        let mut scrambled = img.clone();
        for (x, y, p) in scrambled.enumerate_pixels_mut() {
            if !(cols.contains(&x) && rows.contains(&y)) {
                *p = Rgb([rng.random(), rng.random(), rng.random()]);
            }
        }
        assert_eq!(
            plan.rgb(&scrambled),
            want,
            "span of {sw}x{sh} {resize:?} {crop:?}"
        );
        // Depth: the nearest resize and the crop; through an undistortion-like table, the
        // remap as well.
        let depth = DepthMap {
            width: sw,
            height: sh,
            data: (0..sw * sh)
                .map(|_| rng.random_range(0.0..5.0f32))
                .collect(),
        };
        let want = crop_depth(&resize_depth(&depth, rw, rh), &full_crop);
        assert_eq!(plan.depth(&depth).data, want.data);
        let table = random_table(&mut rng, sw, sh, sw, sh);
        let want = crop_depth(
            &resize_depth(&remap_depth_nearest(&depth, &table), rw, rh),
            &full_crop,
        );
        let got = plan
            .depth_gather(&table)
            .apply(&depth)
            .expect("source size");
        assert_eq!((got.width, got.height), (want.width, want.height));
        assert!(
            got.data
                .iter()
                .zip(&want.data)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "gathered depth of {sw}x{sh} {resize:?} {crop:?}"
        );
    }
    // A crop that does not fit is an error, not a panic.
    assert!(
        ResizeCrop::new(
            40,
            30,
            Some((20, 15)),
            Some(CropRect {
                x0: 5,
                y0: 0,
                width: 16,
                height: 15
            })
        )
        .is_err()
    );
}
