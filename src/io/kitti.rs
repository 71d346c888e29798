//! KITTI odometry reader (Geiger et al., CVPR 2012): rectified grayscale stereo.
//!
//! Layout: `calib.txt`, left images in `image_0/` (or `image_l/`), right images with the same
//! file names in `image_1/` (or `image_r/`), optional `times.txt` (one timestamp in seconds
//! per frame) and optional `poses.txt` (KITTI poses, `world_from_cam0`, read with
//! [`Trajectory::read_kitti`]).
//!
//! - `calib.txt` rows are row-major 3x4 projection matrices, either labelled (`P0: …`,
//!   `P1: …`, `Tr: …`) or, as in some snippets, unlabelled (then row `k` is `Pk`). The last
//!   line may lack a newline. From them: `fx = P0[0][0]`, `fy = P0[1][1]`, `cx = P0[0][2]`,
//!   `cy = P0[1][2]` and `baseline_m = −P1[0][3] / P1[0][0]`, checked against the image size
//!   ([`super::checks`]). `P1` and the right images are needed only for stereo: without
//!   either the folder is monocular, and the right images are looked for only when they are
//!   loaded, and only for the frames delivered.
//! - A `poses.txt` that cannot be read (a malformed line, a rotation that is not one) is
//!   logged and left out: the run goes on without scoring ([`Dataset::ground_truth_unusable`](super::Dataset::ground_truth_unusable)).
//! - Without `times.txt` frame `k` is at `k ×` [`crate::trajectory::KITTI_FRAME_PERIOD_SECS`]
//!   (10 Hz).
//! - The images are already rectified: the delivered rig is `right_from_left = (−b, 0, 0)`.

use super::checks::{check_baseline, check_intrinsics};
use super::folder::{list_images, parse_timestamps};
use super::image_io::image_dimensions;
use super::sequence::{SequenceDataset, SequenceParts, SourceFrame, SourceGeometry};
use super::{
    DatasetError, LoadOptions, dir_name, optional_file, parse_f64_fields, read_ground_truth,
    read_text, require_dir,
};
use crate::Trajectory;
use crate::geometry::Intrinsics;
use crate::trajectory::KITTI_FRAME_PERIOD_SECS;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Number of values in a 3x4 projection matrix row of `calib.txt`.
pub const KITTI_PROJECTION_VALUES: usize = 12;
/// Folder name pairs (left, right) tried in order.
pub const KITTI_IMAGE_DIRS: [(&str, &str); 2] = [("image_0", "image_1"), ("image_l", "image_r")];

/// The calibration read from `calib.txt`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KittiCalibration {
    /// Intrinsics of the rectified left camera (`P0`).
    pub intrinsics: Intrinsics,
    /// The line of the `P0` row.
    pub p0_line: usize,
    /// The right camera (`P1`), `None` without a `P1` row: such a folder serves monocular
    /// runs only.
    pub right: Option<KittiRightCamera>,
}

/// The right camera of `calib.txt` (`P1`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KittiRightCamera {
    /// Intrinsics of the rectified right camera.
    pub intrinsics: Intrinsics,
    /// Stereo baseline `−P1[0][3] / P1[0][0]`, metres.
    pub baseline_m: f64,
    /// The line of the `P1` row.
    pub line: usize,
}

/// The intrinsics `fx = P[0][0]`, `fy = P[1][1]`, `cx = P[0][2]`, `cy = P[1][2]` of a
/// projection row.
fn row_intrinsics(p: &[f64]) -> Intrinsics {
    Intrinsics::new(p[0], p[5], p[2], p[6])
}

impl KittiCalibration {
    /// Stereo baseline, metres, when `calib.txt` has a `P1` row.
    pub fn baseline_m(&self) -> Option<f64> {
        self.right.map(|r| r.baseline_m)
    }

    /// Checks the calibration against the images' `size` ([`super::checks`]): `P0`, and
    /// with `stereo` also `P1` and the baseline.
    pub fn check(&self, path: &Path, size: (u32, u32), stereo: bool) -> Result<(), DatasetError> {
        let field = format!("line {} (P0)", self.p0_line);
        check_intrinsics(path, &field, &self.intrinsics, size)?;
        if let (true, Some(r)) = (stereo, &self.right) {
            let field = format!("line {} (P1)", r.line);
            check_intrinsics(path, &field, &r.intrinsics, size)?;
            check_baseline(path, &format!("{field}: −P1[0][3]/P1[0][0]"), r.baseline_m)?;
        }
        Ok(())
    }
}

/// Parses KITTI `calib.txt` (see the module docs). `P0` is required, `P1` optional (see
/// [`KittiCalibration::right`]); the values are checked against the image size by
/// [`KittiCalibration::check`].
pub fn parse_calib(path: &Path) -> Result<KittiCalibration, DatasetError> {
    let text = read_text(path)?;
    let mut rows: BTreeMap<String, (usize, Vec<f64>)> = BTreeMap::new();
    let mut unlabelled = 0usize;
    for (idx, raw) in text.lines().enumerate() {
        let line = idx + 1;
        let content = raw.trim();
        if content.is_empty() {
            continue;
        }
        let (label, numbers) = match content.split_once(':') {
            Some((l, rest)) => (l.trim().to_string(), rest),
            None => {
                let l = format!("P{unlabelled}");
                unlabelled += 1;
                (l, content)
            }
        };
        let v = parse_f64_fields(numbers, path, line)?;
        if label.starts_with('P') && v.len() != KITTI_PROJECTION_VALUES {
            return Err(DatasetError::Parse {
                path: path.to_path_buf(),
                line,
                message: format!(
                    "{label}: expected {KITTI_PROJECTION_VALUES} values (3x4 row-major), found {}",
                    v.len()
                ),
            });
        }
        rows.insert(label, (line, v));
    }
    let (p0_line, p0) = rows.get("P0").ok_or_else(|| DatasetError::Calibration {
        path: path.to_path_buf(),
        message: "no P0 row".into(),
    })?;
    let intrinsics = row_intrinsics(p0);
    if !intrinsics.is_valid() {
        return Err(DatasetError::Calibration {
            path: path.to_path_buf(),
            message: format!("line {p0_line}: P0 gives invalid intrinsics {intrinsics:?}"),
        });
    }
    let right = match rows.get("P1") {
        None => None,
        Some((line1, p1)) => {
            if p1[0] == 0.0 {
                return Err(DatasetError::Calibration {
                    path: path.to_path_buf(),
                    message: format!("line {line1}: P1[0][0] is zero"),
                });
            }
            let baseline_m = -p1[3] / p1[0];
            if baseline_m <= 0.0 {
                return Err(DatasetError::Calibration {
                    path: path.to_path_buf(),
                    message: format!(
                        "line {line1}: baseline −P1[0][3]/P1[0][0] = {baseline_m} must be positive"
                    ),
                });
            }
            Some(KittiRightCamera {
                intrinsics: row_intrinsics(p1),
                baseline_m,
                line: *line1,
            })
        }
    };
    Ok(KittiCalibration {
        intrinsics,
        p0_line: *p0_line,
        right,
    })
}

fn image_dirs(dir: &Path) -> Result<(PathBuf, Option<PathBuf>), DatasetError> {
    for (l, r) in KITTI_IMAGE_DIRS {
        let left = dir.join(l);
        if left.is_dir() {
            let right = dir.join(r);
            return Ok((left, right.is_dir().then_some(right)));
        }
    }
    Err(DatasetError::Missing {
        path: dir.join(KITTI_IMAGE_DIRS[0].0),
        what: "left image directory (image_0 or image_l)".into(),
    })
}

/// Opens a KITTI odometry sequence folder.
pub fn open(dir: &Path, options: &LoadOptions) -> Result<SequenceDataset, DatasetError> {
    require_dir(dir, "KITTI sequence directory")?;
    let calib_path = dir.join("calib.txt");
    let calib = parse_calib(&calib_path)?;
    let (left_dir, right_dir) = image_dirs(dir)?;
    let left = list_images(&left_dir)?;
    if left.is_empty() {
        return Err(DatasetError::Missing {
            path: left_dir,
            what: "images".into(),
        });
    }
    let times_path = dir.join("times.txt");
    let stamps = if optional_file(&times_path)? {
        let s = parse_timestamps(&times_path)?;
        if s.len() != left.len() {
            return Err(DatasetError::Association {
                path: times_path,
                message: format!("{} timestamps for {} images", s.len(), left.len()),
            });
        }
        Some(s)
    } else {
        None
    };
    // A stereo pair needs both the right images and P1; without P1 the folder is monocular.
    let right_dir = right_dir.filter(|_| calib.right.is_some());
    // The right images are checked only for the frames delivered, and only when they are
    // loaded ([`SequenceDataset::new`]).
    let mut frames = Vec::with_capacity(left.len());
    for (k, l) in left.iter().enumerate() {
        let right = right_dir
            .as_ref()
            .map(|rd| rd.join(l.file_name().unwrap_or_default()));
        frames.push(SourceFrame {
            stamp_secs: stamps
                .as_ref()
                .map_or(k as f64 * KITTI_FRAME_PERIOD_SECS, |s| s[k]),
            left: l.clone(),
            right,
            depth: None,
            depth_stamp_secs: None,
        });
    }
    let poses_path = dir.join("poses.txt");
    let (ground_truth, ground_truth_unusable) = read_ground_truth(&poses_path, || {
        Trajectory::read_kitti(&poses_path, stamps.as_deref())
    });
    let size = image_dimensions(&left[0])?;
    calib.check(&calib_path, size, options.load_right)?;
    let geometry = match (&right_dir, calib.right) {
        (Some(_), Some(r)) => SourceGeometry::RectifiedStereo {
            intrinsics: calib.intrinsics,
            baseline_m: r.baseline_m,
        },
        _ => SourceGeometry::Pinhole(calib.intrinsics),
    };
    let parts = SequenceParts {
        name: format!("kitti:{}", dir_name(dir)),
        frames,
        source_size: size,
        geometry,
        depth_scale: None,
        ground_truth,
        ground_truth_unusable,
    };
    SequenceDataset::new(parts, options)
}
