//! TUM RGB-D reader (Sturm et al., IROS 2012).
//!
//! Layout: `rgb.txt` and `depth.txt` (lines `timestamp filename`, `#` starts a comment,
//! timestamps in seconds, strictly increasing), `rgb/*.png` (8-bit colour), `depth/*.png`
//! (16-bit, `depth_m = value /` [`TUM_DEPTH_SCALE`], `0` = invalid, registered to rgb) and
//! optionally `groundtruth.txt` (TUM trajectory, `world_from_cam` of the colour camera, read with
//! [`Trajectory::read_tum`]).
//!
//! - **Association**: each rgb frame takes the depth map with the nearest timestamp if
//!   `|Δt| <` [`TUM_MAX_ASSOC_DT_SECS`] (a depth map may serve two rgb frames); rgb frames
//!   without one are dropped, as TUM's `associate.py` does. Without `depth.txt` the dataset is
//!   monocular.
//! - **Calibration**, first match wins: [`LoadOptions::calibration`]; `calibration.txt` in the
//!   dataset folder (`fx fy cx cy [k1 k2 p1 p2 [k3]]`, see [`super::folder::parse_calib`]);
//!   the TUM-published colour camera of the sequence, chosen by the folder name containing
//!   `freiburg1`/`fr1`, `freiburg2`/`fr2` or `freiburg3`/`fr3` (640x480).
//!   The intrinsics must fit the image size ([`super::checks`]).
//! - A `groundtruth.txt` that does not parse is logged and left out: the run goes on without
//!   scoring ([`super::Dataset::ground_truth_unusable`]).
//! - **Distortion** (`d0..d4 = k1 k2 p1 p2 k3`) is ignored unless [`LoadOptions::undistort`] is
//!   set (default off, like DROID-SLAM's TUM evaluation).

use super::checks::check_intrinsics;
use super::folder::parse_calib;
use super::image_io::image_dimensions;
use super::preprocess::{Calibration, RadTan};
use super::sequence::{SequenceDataset, SequenceParts, SourceFrame, SourceGeometry};
use super::{
    DatasetError, LoadOptions, dir_name, optional_file, parse_f64_token, read_ground_truth,
    read_text, require_dir,
};
use crate::Trajectory;
use crate::geometry::Intrinsics;
use std::path::{Path, PathBuf};

/// TUM depth PNG scale: `depth_m = value / 5000`.
pub const TUM_DEPTH_SCALE: f64 = 5000.0;
/// Largest rgb–depth timestamp difference accepted by the association, seconds (TUM's
/// `associate.py` default).
pub const TUM_MAX_ASSOC_DT_SECS: f64 = 0.02;
/// Image size of the TUM Kinect cameras, pixels.
pub const TUM_IMAGE_SIZE: (u32, u32) = (640, 480);

/// TUM fr1 colour camera (TUM-published calibration).
pub const TUM_FR1: Calibration = Calibration {
    intrinsics: Intrinsics::new(517.3, 516.5, 318.6, 255.3),
    distortion: RadTan {
        k1: 0.2624,
        k2: -0.9531,
        p1: -0.0054,
        p2: 0.0026,
        k3: 1.1633,
    },
};
/// TUM fr2 colour camera (TUM-published calibration).
pub const TUM_FR2: Calibration = Calibration {
    intrinsics: Intrinsics::new(520.9, 521.0, 325.1, 249.7),
    distortion: RadTan {
        k1: 0.2312,
        k2: -0.7849,
        p1: -0.0033,
        p2: -0.0001,
        k3: 0.9172,
    },
};
/// TUM fr3 colour camera (TUM-published calibration; the images are already undistorted).
pub const TUM_FR3: Calibration = Calibration {
    intrinsics: Intrinsics::new(535.4, 539.2, 320.1, 247.6),
    distortion: RadTan {
        k1: 0.0,
        k2: 0.0,
        p1: 0.0,
        p2: 0.0,
        k3: 0.0,
    },
};

/// One `timestamp filename` entry of a TUM list file.
#[derive(Clone, Debug, PartialEq)]
pub struct TimedFile {
    /// Timestamp, seconds.
    pub stamp_secs: f64,
    /// The file, joined to the dataset folder.
    pub path: PathBuf,
    /// 1-based line in the list file.
    pub line: usize,
}

/// Parses a TUM list (`rgb.txt`, `depth.txt`); `source` names the file in errors and `base` is
/// the folder file names are relative to.
pub fn parse_file_list(
    text: &str,
    source: &Path,
    base: &Path,
) -> Result<Vec<TimedFile>, DatasetError> {
    let mut out: Vec<TimedFile> = Vec::new();
    for (idx, raw) in text.lines().enumerate() {
        let line = idx + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let tokens: Vec<&str> = content.split_whitespace().collect();
        if tokens.len() != 2 {
            return Err(DatasetError::Parse {
                path: source.to_path_buf(),
                line,
                message: format!(
                    "expected `timestamp filename`, found {} fields",
                    tokens.len()
                ),
            });
        }
        let stamp = parse_f64_token(tokens[0], source, line, 1)?;
        if let Some(prev) = out.last()
            && stamp <= prev.stamp_secs
        {
            return Err(DatasetError::NonMonotonic {
                path: source.to_path_buf(),
                line,
                previous: prev.stamp_secs.to_string(),
                found: tokens[0].into(),
            });
        }
        out.push(TimedFile {
            stamp_secs: stamp,
            path: base.join(tokens[1]),
            line,
        });
    }
    Ok(out)
}

/// For each query timestamp, the index of the nearest target timestamp if `|Δt| < max_dt_secs`.
/// `targets` must be sorted ascending.
pub fn associate_nearest(queries: &[f64], targets: &[f64], max_dt_secs: f64) -> Vec<Option<usize>> {
    queries
        .iter()
        .map(|&q| {
            let pos = targets.partition_point(|&t| t < q);
            let mut best: Option<(usize, f64)> = None;
            for j in [pos.checked_sub(1), Some(pos)].into_iter().flatten() {
                if let Some(&t) = targets.get(j) {
                    let dt = (t - q).abs();
                    if best.is_none_or(|(_, b)| dt < b) {
                        best = Some((j, dt));
                    }
                }
            }
            best.filter(|&(_, dt)| dt < max_dt_secs).map(|(j, _)| j)
        })
        .collect()
}

/// The TUM-published colour calibration for a sequence folder name, if recognised.
pub fn calibration_for_name(name: &str) -> Option<Calibration> {
    let n = name.to_ascii_lowercase();
    if n.contains("freiburg1") || n.contains("fr1") {
        Some(TUM_FR1)
    } else if n.contains("freiburg2") || n.contains("fr2") {
        Some(TUM_FR2)
    } else if n.contains("freiburg3") || n.contains("fr3") {
        Some(TUM_FR3)
    } else {
        None
    }
}

/// Opens a TUM RGB-D sequence folder.
pub fn open(dir: &Path, options: &LoadOptions) -> Result<SequenceDataset, DatasetError> {
    require_dir(dir, "TUM RGB-D directory")?;
    let rgb_list = dir.join("rgb.txt");
    let rgb = parse_file_list(&read_text(&rgb_list)?, &rgb_list, dir)?;
    if rgb.is_empty() {
        return Err(DatasetError::Parse {
            path: rgb_list,
            line: 0,
            message: "no `timestamp filename` entries".into(),
        });
    }
    let depth_list = dir.join("depth.txt");
    let depth = if optional_file(&depth_list)? {
        Some(parse_file_list(&read_text(&depth_list)?, &depth_list, dir)?)
    } else {
        None
    };

    let frames: Vec<SourceFrame> = match &depth {
        None => rgb
            .iter()
            .map(|r| SourceFrame {
                stamp_secs: r.stamp_secs,
                left: r.path.clone(),
                right: None,
                depth: None,
                depth_stamp_secs: None,
            })
            .collect(),
        Some(depth) => {
            let q: Vec<f64> = rgb.iter().map(|r| r.stamp_secs).collect();
            let t: Vec<f64> = depth.iter().map(|d| d.stamp_secs).collect();
            let assoc = associate_nearest(&q, &t, TUM_MAX_ASSOC_DT_SECS);
            let frames: Vec<SourceFrame> = rgb
                .iter()
                .zip(assoc)
                .filter_map(|(r, a)| {
                    a.map(|j| SourceFrame {
                        stamp_secs: r.stamp_secs,
                        left: r.path.clone(),
                        right: None,
                        depth: Some(depth[j].path.clone()),
                        depth_stamp_secs: Some(depth[j].stamp_secs),
                    })
                })
                .collect();
            if frames.is_empty() {
                return Err(DatasetError::Association {
                    path: depth_list,
                    message: format!(
                        "no depth map within {TUM_MAX_ASSOC_DT_SECS} s of any of the {} rgb frames",
                        rgb.len()
                    ),
                });
            }
            frames
        }
    };

    let calib_file = dir.join("calibration.txt");
    let (calib, size) = if let Some(c) = options.calibration {
        let size = image_dimensions(&frames[0].left)?;
        check_intrinsics(
            dir,
            "the calibration given (LoadOptions::calibration)",
            &c.intrinsics,
            size,
        )?;
        (c, size)
    } else if optional_file(&calib_file)? {
        let c = parse_calib(&calib_file)?;
        let size = image_dimensions(&frames[0].left)?;
        check_intrinsics(&calib_file, "fx fy cx cy", &c.intrinsics, size)?;
        (c, size)
    } else {
        let name = dir_name(dir);
        let c = calibration_for_name(&name).ok_or_else(|| DatasetError::Calibration {
            path: dir.to_path_buf(),
            message: format!(
                "folder name `{name}` names no TUM camera (freiburg1/fr1, freiburg2/fr2, \
                 freiburg3/fr3) and there is no calibration.txt"
            ),
        })?;
        (c, TUM_IMAGE_SIZE)
    };

    let gt_path = dir.join("groundtruth.txt");
    let (ground_truth, ground_truth_unusable) =
        read_ground_truth(&gt_path, || Trajectory::read_tum(&gt_path));

    let parts = SequenceParts {
        name: format!("tum:{}", dir_name(dir)),
        frames,
        source_size: size,
        geometry: SourceGeometry::for_monocular(&calib, size, options.undistort),
        depth_scale: depth.as_ref().map(|_| TUM_DEPTH_SCALE),
        ground_truth,
        ground_truth_unusable,
    };
    SequenceDataset::new(parts, options)
}
