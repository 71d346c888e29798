//! Image-folder reader (DROID-SLAM's `demo.py` input).
//!
//! Layout: a directory of images (`.png`, `.jpg`, `.jpeg`, sorted by file name), `calib.txt`
//! with one line `fx fy cx cy [k1 k2 p1 p2 [k3]]` (DROID-SLAM's format; radial-tangential
//! distortion, applied only with [`LoadOptions::undistort`]) and optionally `timestamps.txt`
//! with one timestamp in seconds per image (strictly increasing). Without it frame `k` is at
//! `k /` [`LoadOptions::folder_fps`]. All images must have the size of the first one, and the
//! intrinsics must fit it ([`super::checks`]).

use super::checks::check_intrinsics;
use super::image_io::image_dimensions;
use super::preprocess::{Calibration, RadTan};
use super::sequence::{SequenceDataset, SequenceParts, SourceFrame, SourceGeometry};
use super::{
    DatasetError, LoadOptions, dir_name, optional_file, parse_f64_fields, parse_f64_token,
    read_text, require_dir,
};
use crate::geometry::Intrinsics;
use std::path::{Path, PathBuf};

/// Image file extensions the folder reader picks up (lower case).
pub const IMAGE_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

/// Parses a DROID-style `calib.txt`: `fx fy cx cy [k1 k2 p1 p2 [k3]]` on the first non-empty,
/// non-comment line.
pub fn parse_calib(path: &Path) -> Result<Calibration, DatasetError> {
    let text = read_text(path)?;
    for (idx, raw) in text.lines().enumerate() {
        let line = idx + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let v = parse_f64_fields(content, path, line)?;
        let distortion = match v.len() {
            4 => RadTan::default(),
            8 | 9 => RadTan::from_slice(&v[4..]).unwrap_or_default(),
            n => {
                return Err(DatasetError::Parse {
                    path: path.to_path_buf(),
                    line,
                    message: format!(
                        "expected `fx fy cx cy [k1 k2 p1 p2 [k3]]` (4, 8 or 9 numbers), found {n}"
                    ),
                });
            }
        };
        let intrinsics = Intrinsics::new(v[0], v[1], v[2], v[3]);
        if !intrinsics.is_valid() {
            return Err(DatasetError::Calibration {
                path: path.to_path_buf(),
                message: format!("line {line}: focal lengths must be positive, got {intrinsics:?}"),
            });
        }
        return Ok(Calibration {
            intrinsics,
            distortion,
        });
    }
    Err(DatasetError::Calibration {
        path: path.to_path_buf(),
        message: "no `fx fy cx cy` line".into(),
    })
}

/// Image files of a directory, sorted by name: every entry with an image extension, so that
/// one that is not a regular file (a FIFO, a directory, a dangling link) is refused, naming
/// it, when it is read, instead of being skipped in silence.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let entries = std::fs::read_dir(dir).map_err(|source| DatasetError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut out = Vec::new();
    for e in entries {
        let e = e.map_err(|source| DatasetError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let p = e.path();
        let is_image = p
            .extension()
            .map(|x| x.to_string_lossy().to_ascii_lowercase())
            .is_some_and(|x| IMAGE_EXTENSIONS.contains(&x.as_str()));
        if is_image {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

/// Parses `timestamps.txt`: one strictly increasing timestamp (seconds) per non-empty line.
pub fn parse_timestamps(path: &Path) -> Result<Vec<f64>, DatasetError> {
    let text = read_text(path)?;
    let mut out: Vec<f64> = Vec::new();
    for (idx, raw) in text.lines().enumerate() {
        let line = idx + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let t = parse_f64_token(content, path, line, 1)?;
        if let Some(&prev) = out.last()
            && t <= prev
        {
            return Err(DatasetError::NonMonotonic {
                path: path.to_path_buf(),
                line,
                previous: prev.to_string(),
                found: content.into(),
            });
        }
        out.push(t);
    }
    Ok(out)
}

/// Opens an image folder.
pub fn open(dir: &Path, options: &LoadOptions) -> Result<SequenceDataset, DatasetError> {
    require_dir(dir, "image directory")?;
    let images = list_images(dir)?;
    if images.is_empty() {
        return Err(DatasetError::Missing {
            path: dir.to_path_buf(),
            what: format!("images ({})", IMAGE_EXTENSIONS.join(", ")),
        });
    }
    let calib_path = dir.join("calib.txt");
    let (calib, calib_source, field) = match options.calibration {
        Some(c) => (c, dir, "the calibration given (LoadOptions::calibration)"),
        None => (
            parse_calib(&calib_path)?,
            calib_path.as_path(),
            "fx fy cx cy",
        ),
    };
    let ts_path = dir.join("timestamps.txt");
    let stamps = if optional_file(&ts_path)? {
        let s = parse_timestamps(&ts_path)?;
        if s.len() != images.len() {
            return Err(DatasetError::Association {
                path: ts_path,
                message: format!("{} timestamps for {} images", s.len(), images.len()),
            });
        }
        s
    } else {
        (0..images.len())
            .map(|k| k as f64 / options.folder_fps)
            .collect()
    };
    let size = image_dimensions(&images[0])?;
    check_intrinsics(calib_source, field, &calib.intrinsics, size)?;
    let frames = images
        .into_iter()
        .zip(stamps)
        .map(|(left, stamp_secs)| SourceFrame {
            stamp_secs,
            left,
            right: None,
            depth: None,
            depth_stamp_secs: None,
        })
        .collect();
    let parts = SequenceParts {
        name: format!("folder:{}", dir_name(dir)),
        frames,
        source_size: size,
        geometry: SourceGeometry::for_monocular(&calib, size, options.undistort),
        depth_scale: None,
        ground_truth: None,
        ground_truth_unusable: None,
    };
    SequenceDataset::new(parts, options)
}
