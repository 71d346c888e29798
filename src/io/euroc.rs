//! EuRoC MAV (ASL format) stereo reader (Burri et al., IJRR 2016), rectified at load time.
//!
//! Layout (the folder given may be the sequence root or its `mav0/`):
//! - `mav0/cam{0,1}/data.csv`: `#timestamp [ns],filename`, then `ns,filename` rows;
//!   images in `mav0/cam{0,1}/data/` (8-bit grayscale, delivered as RGB). Timestamps are parsed
//!   as integer nanoseconds (no precision lost) and converted to seconds; left and right frames
//!   are paired by identical timestamps.
//! - `mav0/cam{0,1}/sensor.yaml` (OpenCV-style `%YAML:1.0` header, stripped before parsing):
//!   `T_BS` (4x4 row-major `body_from_cam`), `resolution: [w, h]`, `intrinsics: [fu, fv, cu, cv]`,
//!   `distortion_model: radial-tangential`, `distortion_coefficients: [k1, k2, p1, p2]`.
//!
//! **Rectification** (always): `cam1_from_cam0 = T_BS1⁻¹ · T_BS0`, then Bouguet rectification
//! ([`super::preprocess::stereo_rectify`]): both images are undistorted and rotated to a common
//! pinhole `K` with the baseline along +x, so the delivered rig is
//! `right_from_left = (−b, 0, 0)`. The delivered left camera ("rect") is rotated relative to
//! cam0: `rect_from_cam0 = R_rect`.
//!
//! **Ground truth**, expressed for the delivered camera:
//! `world_from_rect = world_from_cam0 · cam0_from_rect`, with `world_from_cam0` from
//! - `groundtruth/groundtruth_tum_format.txt` beside `mav0/` when present (TUM format, already
//!   `world_from_cam0`), else
//! - `mav0/state_groundtruth_estimate0/data.csv` (`ns, px, py, pz, qw, qx, qy, qz, …`: the body
//!   pose `world_from_body`, quaternion **w first**), with
//!   `world_from_cam0 = world_from_body · T_BS(cam0)`.
//!
//!   A ground-truth file that does not parse is logged and left out: the run goes on without
//!   scoring ([`super::Dataset::ground_truth_unusable`]). The intrinsics must fit the
//!   `resolution` ([`super::checks`]).

use super::checks::check_intrinsics;
use super::image_io::check_size;
use super::preprocess::{Calibration, CameraModel, RadTan, stereo_rectify};
use super::sequence::{SequenceDataset, SequenceParts, SourceFrame, SourceGeometry};
use super::{
    DatasetError, LoadOptions, dir_name, parse_f64_fields, read_ground_truth, read_text,
    require_dir,
};
use crate::Trajectory;
use crate::geometry::{Intrinsics, Se3, So3};
use glam::{DQuat, DVec3};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Nanoseconds per second.
pub const NANOS_PER_SEC: u64 = 1_000_000_000;
/// Tolerance on the last row `[0 0 0 1]` of `T_BS` and on its rotation's orthonormality.
pub const T_BS_TOLERANCE: f64 = 1e-6;
/// Relative path of the TUM-format ground truth beside `mav0/`.
pub const GT_TUM_PATH: &str = "groundtruth/groundtruth_tum_format.txt";
/// Relative path (inside `mav0/`) of the standard EuRoC ground-truth CSV.
pub const GT_STATE_PATH: &str = "state_groundtruth_estimate0/data.csv";
/// Number of leading columns of the state CSV used: `ns, p xyz, q wxyz`.
const GT_STATE_COLUMNS: usize = 8;

/// Converts integer nanoseconds to seconds.
pub fn ns_to_secs(ns: u64) -> f64 {
    (ns / NANOS_PER_SEC) as f64 + (ns % NANOS_PER_SEC) as f64 * 1e-9
}

/// A camera's `sensor.yaml`.
#[derive(Clone, Debug, PartialEq)]
pub struct EurocCamera {
    /// `body_from_cam` (`T_BS`).
    pub body_from_cam: Se3,
    /// Image size `(w, h)`.
    pub resolution: (u32, u32),
    /// Intrinsics and distortion.
    pub calibration: Calibration,
}

#[derive(serde::Deserialize)]
struct YamlMatrix {
    rows: usize,
    cols: usize,
    data: Vec<f64>,
}

#[derive(serde::Deserialize)]
struct SensorYaml {
    #[serde(rename = "T_BS")]
    t_bs: YamlMatrix,
    resolution: Vec<u32>,
    camera_model: Option<String>,
    intrinsics: Vec<f64>,
    distortion_model: Option<String>,
    distortion_coefficients: Vec<f64>,
}

fn calib_err(path: &Path, message: String) -> DatasetError {
    DatasetError::Calibration {
        path: path.to_path_buf(),
        message,
    }
}

/// Parses a camera `sensor.yaml`.
pub fn parse_sensor_yaml(path: &Path) -> Result<EurocCamera, DatasetError> {
    let text = read_text(path)?;
    // OpenCV writes `%YAML:1.0`, which is not a valid YAML directive; blank it (keeping the
    // line numbering for errors).
    let cleaned: String = text
        .lines()
        .map(|l| {
            if l.trim_start().starts_with("%YAML") {
                ""
            } else {
                l
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let y: SensorYaml = serde_yaml_ng::from_str(&cleaned).map_err(|e| DatasetError::Parse {
        path: path.to_path_buf(),
        line: e.location().map_or(0, |l| l.line()),
        message: e.to_string(),
    })?;
    let check_finite = |name: &str, v: &[f64]| -> Result<(), DatasetError> {
        match v.iter().position(|x| !x.is_finite()) {
            Some(i) => Err(DatasetError::NonFinite {
                path: path.to_path_buf(),
                line: 0,
                field: format!("{name}[{i}]"),
                token: v[i].to_string(),
            }),
            None => Ok(()),
        }
    };
    check_finite("T_BS.data", &y.t_bs.data)?;
    check_finite("intrinsics", &y.intrinsics)?;
    check_finite("distortion_coefficients", &y.distortion_coefficients)?;
    if y.t_bs.rows != 4 || y.t_bs.cols != 4 || y.t_bs.data.len() != 16 {
        return Err(calib_err(
            path,
            format!(
                "T_BS must be 4x4 with 16 values, found {}x{} with {}",
                y.t_bs.rows,
                y.t_bs.cols,
                y.t_bs.data.len()
            ),
        ));
    }
    let d = &y.t_bs.data;
    let last_row_ok = [d[12], d[13], d[14], d[15] - 1.0]
        .iter()
        .all(|v| v.abs() < T_BS_TOLERANCE);
    let rows = [
        [d[0], d[1], d[2], d[3]],
        [d[4], d[5], d[6], d[7]],
        [d[8], d[9], d[10], d[11]],
    ];
    let body_from_cam = Se3::from_rows_3x4(rows);
    let r = body_from_cam.rotation.matrix();
    let rot_err = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| (r.col(j)[i] - rows[i][j]).abs())
        .fold(0.0, f64::max);
    if !last_row_ok || rot_err > T_BS_TOLERANCE * 1e3 {
        return Err(calib_err(
            path,
            format!("T_BS is not a rigid transform (rotation error {rot_err:.2e})"),
        ));
    }
    if y.resolution.len() != 2 || y.resolution.contains(&0) {
        return Err(calib_err(
            path,
            format!(
                "resolution must be [width, height], found {:?}",
                y.resolution
            ),
        ));
    }
    if let Some(m) = &y.camera_model
        && m != "pinhole"
    {
        return Err(calib_err(
            path,
            format!("camera_model `{m}` is not supported (expected pinhole)"),
        ));
    }
    if let Some(m) = &y.distortion_model
        && m != "radial-tangential"
        && m != "radtan"
    {
        return Err(calib_err(
            path,
            format!("distortion_model `{m}` is not supported (expected radial-tangential)"),
        ));
    }
    if y.intrinsics.len() != 4 {
        return Err(calib_err(
            path,
            format!(
                "intrinsics must be [fu, fv, cu, cv], found {} values",
                y.intrinsics.len()
            ),
        ));
    }
    let intrinsics = Intrinsics::new(
        y.intrinsics[0],
        y.intrinsics[1],
        y.intrinsics[2],
        y.intrinsics[3],
    );
    if !intrinsics.is_valid() {
        return Err(calib_err(
            path,
            format!("invalid intrinsics {intrinsics:?}"),
        ));
    }
    check_intrinsics(
        path,
        "intrinsics [fu, fv, cu, cv]",
        &intrinsics,
        (y.resolution[0], y.resolution[1]),
    )?;
    let distortion = RadTan::from_slice(&y.distortion_coefficients).ok_or_else(|| {
        calib_err(
            path,
            format!(
                "distortion_coefficients must be [k1, k2, p1, p2(, k3)], found {} values",
                y.distortion_coefficients.len()
            ),
        )
    })?;
    Ok(EurocCamera {
        body_from_cam,
        resolution: (y.resolution[0], y.resolution[1]),
        calibration: Calibration {
            intrinsics,
            distortion,
        },
    })
}

/// One `data.csv` row.
#[derive(Clone, Debug, PartialEq)]
pub struct CsvImage {
    /// Timestamp, nanoseconds.
    pub stamp_ns: u64,
    /// Image file (joined to the camera's `data/` folder).
    pub path: PathBuf,
}

/// Parses a camera `data.csv` (`ns,filename`, `#` header).
pub fn parse_data_csv(path: &Path, image_dir: &Path) -> Result<Vec<CsvImage>, DatasetError> {
    let text = read_text(path)?;
    let mut out: Vec<CsvImage> = Vec::new();
    for (idx, raw) in text.lines().enumerate() {
        let line = idx + 1;
        let content = raw.trim();
        if content.is_empty() || content.starts_with('#') {
            continue;
        }
        let (ts, name) = content.split_once(',').ok_or_else(|| DatasetError::Parse {
            path: path.to_path_buf(),
            line,
            message: "expected `timestamp_ns,filename`".into(),
        })?;
        let ts = ts.trim();
        let stamp_ns: u64 = ts.parse().map_err(|_| DatasetError::Parse {
            path: path.to_path_buf(),
            line,
            message: format!("field 1: `{ts}` is not an integer nanosecond timestamp"),
        })?;
        if let Some(prev) = out.last()
            && stamp_ns <= prev.stamp_ns
        {
            return Err(DatasetError::NonMonotonic {
                path: path.to_path_buf(),
                line,
                previous: prev.stamp_ns.to_string(),
                found: ts.into(),
            });
        }
        out.push(CsvImage {
            stamp_ns,
            path: image_dir.join(name.trim()),
        });
    }
    Ok(out)
}

/// Parses `state_groundtruth_estimate0/data.csv` into `world_from_body`.
pub fn parse_state_groundtruth(path: &Path) -> Result<Trajectory, DatasetError> {
    let text = read_text(path)?;
    let mut traj = Trajectory::new();
    let mut last_ns: Option<u64> = None;
    for (idx, raw) in text.lines().enumerate() {
        let line = idx + 1;
        let content = raw.trim();
        if content.is_empty() || content.starts_with('#') {
            continue;
        }
        let (ts, rest) = content.split_once(',').unwrap_or((content, ""));
        let ts = ts.trim();
        let ns: u64 = ts.parse().map_err(|_| DatasetError::Parse {
            path: path.to_path_buf(),
            line,
            message: format!("field 1: `{ts}` is not an integer nanosecond timestamp"),
        })?;
        let v = parse_f64_fields(rest, path, line)?;
        if v.len() < GT_STATE_COLUMNS - 1 {
            return Err(DatasetError::Parse {
                path: path.to_path_buf(),
                line,
                message: format!(
                    "expected at least {GT_STATE_COLUMNS} fields `ns, px, py, pz, qw, qx, qy, qz`, found {}",
                    v.len() + 1
                ),
            });
        }
        if let Some(prev) = last_ns
            && ns <= prev
        {
            return Err(DatasetError::NonMonotonic {
                path: path.to_path_buf(),
                line,
                previous: prev.to_string(),
                found: ts.into(),
            });
        }
        last_ns = Some(ns);
        let q = DQuat::from_xyzw(v[4], v[5], v[6], v[3]);
        if q.length() < T_BS_TOLERANCE {
            return Err(DatasetError::Parse {
                path: path.to_path_buf(),
                line,
                message: "quaternion has zero norm".into(),
            });
        }
        traj.push(
            ns_to_secs(ns),
            Se3::new(So3::from_quat(q), DVec3::new(v[0], v[1], v[2])),
        );
    }
    Ok(traj)
}

/// Opens a EuRoC sequence (the root holding `mav0/`, or `mav0/` itself).
pub fn open(dir: &Path, options: &LoadOptions) -> Result<SequenceDataset, DatasetError> {
    require_dir(dir, "EuRoC directory")?;
    let (root, mav0) = if dir.join("mav0").is_dir() {
        (dir.to_path_buf(), dir.join("mav0"))
    } else if dir.join("cam0").is_dir() {
        (dir.parent().unwrap_or(dir).to_path_buf(), dir.to_path_buf())
    } else {
        return Err(DatasetError::Missing {
            path: dir.join("mav0"),
            what: "EuRoC mav0 directory".into(),
        });
    };
    let cam_dir = |k: u32| mav0.join(format!("cam{k}"));
    for k in 0..2 {
        require_dir(&cam_dir(k), "EuRoC camera directory")?;
    }
    let cam0_yaml = cam_dir(0).join("sensor.yaml");
    let cam1_yaml = cam_dir(1).join("sensor.yaml");
    let cam0 = parse_sensor_yaml(&cam0_yaml)?;
    let cam1 = parse_sensor_yaml(&cam1_yaml)?;
    if cam0.resolution != cam1.resolution {
        return Err(calib_err(
            &cam1_yaml,
            format!(
                "resolution {:?} differs from cam0's {:?}",
                cam1.resolution, cam0.resolution
            ),
        ));
    }
    let list0_path = cam_dir(0).join("data.csv");
    let list1_path = cam_dir(1).join("data.csv");
    let list0 = parse_data_csv(&list0_path, &cam_dir(0).join("data"))?;
    let list1 = parse_data_csv(&list1_path, &cam_dir(1).join("data"))?;
    let right_by_ns: HashMap<u64, &PathBuf> = list1.iter().map(|c| (c.stamp_ns, &c.path)).collect();
    let frames: Vec<SourceFrame> = list0
        .iter()
        .filter_map(|c| {
            right_by_ns.get(&c.stamp_ns).map(|r| SourceFrame {
                stamp_secs: ns_to_secs(c.stamp_ns),
                left: c.path.clone(),
                right: Some((*r).clone()),
                depth: None,
                depth_stamp_secs: None,
            })
        })
        .collect();
    if frames.is_empty() {
        return Err(DatasetError::Association {
            path: list1_path,
            message: format!(
                "none of the {} cam0 timestamps of {} appears in cam1",
                list0.len(),
                list0_path.display()
            ),
        });
    }

    let cam1_from_cam0 = cam1.body_from_cam.inverse() * cam0.body_from_cam;
    let model = |c: &EurocCamera| CameraModel {
        calibration: c.calibration,
        width: c.resolution.0,
        height: c.resolution.1,
    };
    // The first image's size against the calibration's, before the rectification sizes its
    // tables by the calibration (a resolution no image has must not allocate them).
    let first_dims = super::image_io::image_dimensions(&frames[0].left)?;
    check_size(&frames[0].left, first_dims, cam0.resolution)?;
    let rect = stereo_rectify(&model(&cam0), &model(&cam1), &cam1_from_cam0)
        .map_err(|m| calib_err(&cam1_yaml, format!("stereo rectification: {m}")))?;

    let cam0_from_rect = rect.left_from_rect_l();
    let gt_tum = root.join(GT_TUM_PATH);
    let gt_state = mav0.join(GT_STATE_PATH);
    let (world_from_cam0, ground_truth_unusable) = if gt_tum.exists() {
        read_ground_truth(&gt_tum, || Trajectory::read_tum(&gt_tum))
    } else {
        read_ground_truth(&gt_state, || {
            parse_state_groundtruth(&gt_state).map(|body| Trajectory {
                stamps_secs: body.stamps_secs,
                world_from_cam: body
                    .world_from_cam
                    .iter()
                    .map(|wb| *wb * cam0.body_from_cam)
                    .collect(),
            })
        })
    };
    let ground_truth = world_from_cam0.map(|t| Trajectory {
        stamps_secs: t.stamps_secs,
        world_from_cam: t
            .world_from_cam
            .iter()
            .map(|w| *w * cam0_from_rect)
            .collect(),
    });

    let parts = SequenceParts {
        name: format!("euroc:{}", dir_name(&root)),
        frames,
        source_size: cam0.resolution,
        geometry: SourceGeometry::Rectify(Box::new(rect)),
        depth_scale: None,
        ground_truth,
        ground_truth_unusable,
    };
    SequenceDataset::new(parts, options)
}
