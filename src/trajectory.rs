//! Camera trajectories: timestamps and `world_from_cam` poses, with TUM and KITTI files.
//!
//! - **TUM** (`timestamp tx ty tz qx qy qz qw`, one pose per line, `#` starts a comment): the
//!   pose maps camera points to world points (`world_from_cam`), quaternion in xyzw order,
//!   which is also densa's storage order. Timestamps are seconds.
//! - **KITTI** (`r00 r01 r02 tx r10 r11 r12 ty r20 r21 r22 tz`): the upper 3x4 block of
//!   `world_from_cam`, row-major, one pose per line, no timestamps (they come from `times.txt`
//!   or from the frame index at 10 Hz, see [`KITTI_FRAME_PERIOD_SECS`]).
//!
//! Readers check every line and report the file and line number on error; timestamps must be
//! strictly increasing, every value finite, quaternions of non-zero norm and KITTI rotations
//! orthonormal ([`crate::io::checks::rotation_defect`]). Writers print the shortest decimal form that
//! reads back to the same `f64`, and write atomically ([`crate::fsutil::write_atomic`]).

use crate::geometry::Se3;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// KITTI odometry frame period when `times.txt` is absent: frame `k` is at `k × 0.1` s.
pub const KITTI_FRAME_PERIOD_SECS: f64 = 0.1;

/// Errors reading or writing trajectory files.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A line could not be parsed.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was expected and what was found.
        message: String,
    },
    /// The trajectory is not usable as a whole (e.g. mismatched lengths, empty).
    #[error("{context}: {message}")]
    Invalid {
        /// The file or operation.
        context: String,
        /// What is wrong.
        message: String,
    },
}

/// A camera trajectory: `world_from_cam[k]` at `stamps_secs[k]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    /// Timestamps in seconds, strictly increasing.
    pub stamps_secs: Vec<f64>,
    /// Camera-to-world poses, one per timestamp.
    pub world_from_cam: Vec<Se3>,
}

impl Trajectory {
    /// An empty trajectory.
    pub fn new() -> Self {
        Self::default()
    }

    /// From parallel vectors; they must have the same length.
    pub fn from_parts(
        stamps_secs: Vec<f64>,
        world_from_cam: Vec<Se3>,
    ) -> Result<Self, TrajectoryError> {
        if stamps_secs.len() != world_from_cam.len() {
            return Err(TrajectoryError::Invalid {
                context: "Trajectory::from_parts".into(),
                message: format!(
                    "{} timestamps but {} poses",
                    stamps_secs.len(),
                    world_from_cam.len()
                ),
            });
        }
        Ok(Self {
            stamps_secs,
            world_from_cam,
        })
    }

    /// Appends a pose.
    pub fn push(&mut self, stamp_secs: f64, world_from_cam: Se3) {
        self.stamps_secs.push(stamp_secs);
        self.world_from_cam.push(world_from_cam);
    }

    /// Number of poses.
    pub fn len(&self) -> usize {
        self.stamps_secs.len()
    }

    /// True when there are no poses.
    pub fn is_empty(&self) -> bool {
        self.stamps_secs.is_empty()
    }

    /// `(stamp, world_from_cam)` pairs.
    pub fn iter(&self) -> impl Iterator<Item = (f64, &Se3)> {
        self.stamps_secs.iter().copied().zip(&self.world_from_cam)
    }

    /// Parses TUM text; `source` names the file in errors.
    pub fn parse_tum(text: &str, source: &Path) -> Result<Self, TrajectoryError> {
        let mut traj = Trajectory::new();
        for (idx, raw) in text.lines().enumerate() {
            let line = idx + 1;
            let content = raw.split('#').next().unwrap_or("").trim();
            if content.is_empty() {
                continue;
            }
            let values = parse_numbers(content, source, line)?;
            if values.len() != 8 {
                return Err(parse_error(
                    source,
                    line,
                    format!(
                        "expected 8 values `timestamp tx ty tz qx qy qz qw`, found {}",
                        values.len()
                    ),
                ));
            }
            let q_norm = values[4..8].iter().map(|v| v * v).sum::<f64>().sqrt();
            if q_norm < 1e-6 {
                return Err(parse_error(source, line, "quaternion has zero norm".into()));
            }
            check_increasing(&traj, values[0], source, line)?;
            let s = [
                values[1], values[2], values[3], values[4], values[5], values[6], values[7],
            ];
            traj.push(values[0], Se3::from_storage(s));
        }
        Ok(traj)
    }

    /// Reads a TUM trajectory file.
    pub fn read_tum(path: &Path) -> Result<Self, TrajectoryError> {
        Self::parse_tum(&read_text(path)?, path)
    }

    /// Formats as TUM text (header comment, then one line per pose).
    pub fn to_tum_string(&self) -> String {
        let mut out = String::from("# timestamp tx ty tz qx qy qz qw (world_from_cam)\n");
        for (stamp, pose) in self.iter() {
            let s = pose.to_storage();
            let _ = writeln!(
                out,
                "{} {} {} {} {} {} {} {}",
                stamp, s[0], s[1], s[2], s[3], s[4], s[5], s[6]
            );
        }
        out
    }

    /// Writes a TUM trajectory file atomically.
    pub fn write_tum(&self, path: &Path) -> Result<(), TrajectoryError> {
        write_text(path, &self.to_tum_string())
    }

    /// Parses KITTI pose text. `stamps_secs` gives the timestamps (e.g. from `times.txt`);
    /// when `None`, pose `k` is at `k ×` [`KITTI_FRAME_PERIOD_SECS`].
    pub fn parse_kitti(
        text: &str,
        source: &Path,
        stamps_secs: Option<&[f64]>,
    ) -> Result<Self, TrajectoryError> {
        let mut traj = Trajectory::new();
        for (idx, raw) in text.lines().enumerate() {
            let line = idx + 1;
            let content = raw.trim();
            if content.is_empty() {
                continue;
            }
            let v = parse_numbers(content, source, line)?;
            if v.len() != 12 {
                return Err(parse_error(
                    source,
                    line,
                    format!("expected 12 values (3x4 row-major pose), found {}", v.len()),
                ));
            }
            let k = traj.len();
            let stamp = match stamps_secs {
                Some(s) => *s.get(k).ok_or_else(|| TrajectoryError::Invalid {
                    context: source.display().to_string(),
                    message: format!("more poses than the {} timestamps given", s.len()),
                })?,
                None => k as f64 * KITTI_FRAME_PERIOD_SECS,
            };
            check_increasing(&traj, stamp, source, line)?;
            let rows = [
                [v[0], v[1], v[2], v[3]],
                [v[4], v[5], v[6], v[7]],
                [v[8], v[9], v[10], v[11]],
            ];
            let rotation = [[v[0], v[1], v[2]], [v[4], v[5], v[6]], [v[8], v[9], v[10]]];
            if let Some(defect) = crate::io::checks::rotation_defect(rotation) {
                return Err(parse_error(source, line, defect));
            }
            traj.push(stamp, Se3::from_rows_3x4(rows));
        }
        if let Some(s) = stamps_secs
            && s.len() != traj.len()
        {
            return Err(TrajectoryError::Invalid {
                context: source.display().to_string(),
                message: format!("{} poses but {} timestamps", traj.len(), s.len()),
            });
        }
        Ok(traj)
    }

    /// Reads a KITTI pose file (see [`Trajectory::parse_kitti`]).
    pub fn read_kitti(path: &Path, stamps_secs: Option<&[f64]>) -> Result<Self, TrajectoryError> {
        Self::parse_kitti(&read_text(path)?, path, stamps_secs)
    }

    /// Formats as KITTI text (timestamps are dropped).
    pub fn to_kitti_string(&self) -> String {
        let mut out = String::new();
        for pose in &self.world_from_cam {
            let r = pose.to_rows_3x4();
            let vals: Vec<String> = r.iter().flatten().map(|v| v.to_string()).collect();
            let _ = writeln!(out, "{}", vals.join(" "));
        }
        out
    }

    /// Writes a KITTI pose file atomically.
    pub fn write_kitti(&self, path: &Path) -> Result<(), TrajectoryError> {
        write_text(path, &self.to_kitti_string())
    }
}

fn parse_error(path: &Path, line: usize, message: String) -> TrajectoryError {
    TrajectoryError::Parse {
        path: path.to_path_buf(),
        line,
        message,
    }
}

fn parse_numbers(content: &str, path: &Path, line: usize) -> Result<Vec<f64>, TrajectoryError> {
    content
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .enumerate()
        .map(|(col, tok)| {
            let v: f64 = tok.parse().map_err(|_| {
                parse_error(
                    path,
                    line,
                    format!("field {}: `{tok}` is not a number", col + 1),
                )
            })?;
            if !v.is_finite() {
                return Err(parse_error(
                    path,
                    line,
                    format!("field {}: `{tok}` is not finite", col + 1),
                ));
            }
            Ok(v)
        })
        .collect()
}

fn check_increasing(
    traj: &Trajectory,
    stamp: f64,
    path: &Path,
    line: usize,
) -> Result<(), TrajectoryError> {
    if let Some(&last) = traj.stamps_secs.last()
        && stamp <= last
    {
        return Err(parse_error(
            path,
            line,
            format!("timestamp {stamp} is not after the previous one ({last})"),
        ));
    }
    Ok(())
}

fn read_text(path: &Path) -> Result<String, TrajectoryError> {
    crate::fsutil::read_regular_to_string(path).map_err(|source| TrajectoryError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn write_text(path: &Path, text: &str) -> Result<(), TrajectoryError> {
    crate::fsutil::write_atomic(path, |w| w.write_all(text.as_bytes())).map_err(|source| {
        TrajectoryError::Io {
            path: path.to_path_buf(),
            source,
        }
    })
}
