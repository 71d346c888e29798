//! Dataset input: frames from TUM RGB-D, EuRoC ASL, KITTI odometry and plain image folders,
//! preprocessing (undistortion, stereo rectification, resize, crop) and PLY point clouds.
//!
//! ## What a [`Frame`] carries
//! Every reader delivers the same [`Frame`]: an RGB image (grayscale sources are replicated to
//! three channels), the optional rectified right image, the optional metric depth (`0.0` =
//! invalid) and the [`Intrinsics`] **of the image as delivered**, i.e. after
//! undistortion / rectification / resize / crop. Pixel centres follow the crate convention (the
//! centre of the top-left pixel is (0, 0)).
//!
//! ## Preprocessing order (see [`LoadOptions`])
//! 1. undistort (TUM and folders, only with [`LoadOptions::undistort`]) or stereo-rectify
//!    (EuRoC, always): inverse remap with bilinear sampling, same output size as the source;
//! 2. resize ([`LoadOptions::resize`]): area average when shrinking, bilinear when enlarging,
//!    intrinsics through [`Intrinsics::scaled`] with the exact integer size ratio;
//! 3. crop ([`LoadOptions::crop`]), intrinsics through [`Intrinsics::cropped`];
//! 4. trim the right/bottom edge to a multiple of [`LoadOptions::crop_to_multiple_of`]
//!    (DROID-SLAM trims to a multiple of 8).
//!
//! Frame selection: source frame `start + k · stride` for `k = 0, 1, …`, at most
//! [`LoadOptions::max_frames`] frames. Ground truth is never subsampled: it is the whole
//! trajectory of the delivered (left, rectified) camera, `world_from_cam`, to be associated by
//! timestamp.
//!
//! Frames are loaded lazily by [`Dataset::frame`]; a dataset only keeps file lists,
//! calibration and remap tables in memory.

pub mod checks;
pub mod euroc;
pub mod folder;
pub mod frame;
pub mod image_io;
pub mod kitti;
pub mod ply;
pub mod preprocess;
pub mod sequence;
pub mod tum;

pub use frame::{DepthMap, Frame, RowTiming, StereoRig};
pub use preprocess::{Calibration, CropRect, RadTan, Resize};
pub use sequence::SequenceDataset;

use crate::Trajectory;
use crate::geometry::Intrinsics;
use crate::trajectory::TrajectoryError;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Errors reading datasets, images, calibration and point clouds. Each names the file and,
/// where it applies, the 1-based line number.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A required file or directory does not exist.
    #[error("{path}: missing {what}")]
    Missing {
        /// The missing path.
        path: PathBuf,
        /// What was expected there (e.g. "directory", "rgb.txt").
        what: String,
    },
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// An image could not be decoded (unreadable, truncated, unsupported).
    #[error("{path}: cannot decode image: {source}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The decoder's error.
        #[source]
        source: image::ImageError,
    },
    /// An image has a different size from the one the calibration (or the first frame) implies.
    #[error("{path}: image is {found_w}x{found_h}, expected {expected_w}x{expected_h}")]
    ImageSize {
        /// The image file.
        path: PathBuf,
        /// Expected width, pixels.
        expected_w: u32,
        /// Expected height, pixels.
        expected_h: u32,
        /// Found width, pixels.
        found_w: u32,
        /// Found height, pixels.
        found_h: u32,
    },
    /// An image decoded but has the wrong pixel format (e.g. a depth map that is not 16-bit).
    #[error("{path}: {message}")]
    ImageFormat {
        /// The image file.
        path: PathBuf,
        /// What was expected and what was found.
        message: String,
    },
    /// A text line could not be parsed.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was expected and what was found.
        message: String,
    },
    /// Timestamps are not strictly increasing.
    #[error("{path}:{line}: timestamp {found} is not after the previous one ({previous})")]
    NonMonotonic {
        /// The file.
        path: PathBuf,
        /// 1-based line number of the offending timestamp.
        line: usize,
        /// The previous timestamp (as written, seconds or nanoseconds).
        previous: String,
        /// The offending timestamp.
        found: String,
    },
    /// A number is NaN or infinite.
    #[error("{path}:{line}: field {field} (`{token}`) is not finite")]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// 1-based field (column) number, or a field name.
        field: String,
        /// The token as written.
        token: String,
    },
    /// Calibration is missing or unusable.
    #[error("{path}: calibration: {message}")]
    Calibration {
        /// The calibration file (or dataset directory when none was found).
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Frames could not be associated (e.g. no depth map near any RGB timestamp).
    #[error("{path}: association: {message}")]
    Association {
        /// The list file whose entries could not be matched.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A frame index past the end of the dataset.
    #[error("{dataset}: frame {index} out of range (dataset has {len} frames)")]
    FrameIndex {
        /// Dataset name.
        dataset: String,
        /// The requested index.
        index: usize,
        /// Number of frames.
        len: usize,
    },
    /// Load options that cannot be applied (e.g. a crop outside the image).
    #[error("invalid load options: {message}")]
    Options {
        /// What is wrong.
        message: String,
    },
    /// An unknown dataset format name.
    #[error("unknown dataset format `{name}` (expected one of tum, euroc, kitti, folder)")]
    UnknownFormat {
        /// The name given.
        name: String,
    },
    /// A ground-truth trajectory file is malformed.
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
}

/// The dataset layouts densa reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DatasetFormat {
    /// TUM RGB-D (`rgb.txt`, `depth.txt`, `groundtruth.txt`), see [`tum`].
    Tum,
    /// EuRoC ASL stereo (`mav0/cam0`, `mav0/cam1`), see [`euroc`].
    Euroc,
    /// KITTI odometry stereo (`calib.txt`, `image_0`/`image_1`), see [`kitti`].
    Kitti,
    /// A directory of images plus `calib.txt`, see [`folder`].
    Folder,
}

impl FromStr for DatasetFormat {
    type Err = DatasetError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "tum" | "tum-rgbd" | "tum_rgbd" => Ok(Self::Tum),
            "euroc" | "asl" => Ok(Self::Euroc),
            "kitti" => Ok(Self::Kitti),
            "folder" | "images" | "dir" => Ok(Self::Folder),
            _ => Err(DatasetError::UnknownFormat { name: s.into() }),
        }
    }
}

impl std::fmt::Display for DatasetFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Tum => "tum",
            Self::Euroc => "euroc",
            Self::Kitti => "kitti",
            Self::Folder => "folder",
        })
    }
}

impl DatasetFormat {
    /// Whether a folder `dir` of this layout lists depth maps (TUM: `dir/depth.txt`; the
    /// other layouts carry none), whether or not they are loaded.
    pub fn lists_depth(self, dir: &Path) -> bool {
        self == Self::Tum && dir.join("depth.txt").is_file()
    }

    /// Why a folder `dir` of this layout gives no depth maps, naming the file the reader looks
    /// for (TUM: `dir/depth.txt`); the other layouts carry no depth.
    pub fn missing_depth(self, dir: &Path) -> String {
        match self {
            Self::Tum => {
                let list = dir.join("depth.txt");
                if list.is_file() {
                    format!("{} lists no depth maps for the frames", list.display())
                } else {
                    format!("{} not found", list.display())
                }
            }
            Self::Euroc => format!("{} is an EuRoC folder (no depth maps)", dir.display()),
            Self::Kitti => format!("{} is a KITTI folder (no depth maps)", dir.display()),
            Self::Folder => format!("{} is an image folder (no depth maps)", dir.display()),
        }
    }

    /// Why a folder `dir` of this layout gives no stereo pair, naming the folder the reader
    /// looks for (KITTI: `dir/image_1`, EuRoC: `dir/mav0/cam1`); TUM and image folders have one
    /// camera.
    pub fn missing_stereo(self, dir: &Path) -> String {
        match self {
            Self::Tum => format!("{} is a TUM RGB-D folder (one camera)", dir.display()),
            Self::Euroc => format!("{} not found", dir.join("mav0/cam1").display()),
            Self::Kitti => {
                let has_right = kitti::KITTI_IMAGE_DIRS
                    .iter()
                    .any(|(_, r)| dir.join(r).is_dir());
                if has_right {
                    format!(
                        "{} has no P1 row (the right camera)",
                        dir.join("calib.txt").display()
                    )
                } else {
                    format!(
                        "{} (or image_r) not found",
                        dir.join(kitti::KITTI_IMAGE_DIRS[0].1).display()
                    )
                }
            }
            Self::Folder => format!("{} is an image folder (one camera)", dir.display()),
        }
    }
}

/// Default frame rate for image folders without `timestamps.txt`: frame `k` is at `k / 30` s.
pub const DEFAULT_FOLDER_FPS: f64 = 30.0;

/// How frames are selected and preprocessed; see the module docs for the order of steps.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadOptions {
    /// Resize after undistortion/rectification. Default: none.
    pub resize: Option<Resize>,
    /// Crop after resizing, in pixels of the resized image. Default: none.
    pub crop: Option<CropRect>,
    /// Trim the right and bottom edges so both sizes are multiples of this (after the crop).
    /// Default: none (DROID-SLAM uses 8).
    pub crop_to_multiple_of: Option<u32>,
    /// First source frame. Default 0.
    pub start: usize,
    /// Take every `stride`-th source frame. Default 1; 0 is an error.
    pub stride: usize,
    /// At most this many frames. Default: all.
    pub max_frames: Option<usize>,
    /// Undistort TUM / folder images with their radial-tangential coefficients, keeping the
    /// same pinhole `K`. Default **off**, like DROID-SLAM's TUM setup (which ignores the small
    /// fr1 distortion). EuRoC is always rectified and KITTI is already rectified.
    pub undistort: bool,
    /// Replaces the dataset's calibration (TUM defaults, `calib.txt`). Default: none.
    pub calibration: Option<Calibration>,
    /// Load the right image of stereo datasets. Default true.
    pub load_right: bool,
    /// Load the depth maps of RGB-D datasets. Default true; without them the dataset has no
    /// depth ([`Dataset::has_depth`]).
    pub load_depth: bool,
    /// Frame rate for folders without `timestamps.txt`. Default [`DEFAULT_FOLDER_FPS`].
    pub folder_fps: f64,
    /// Rolling-shutter readout time of the source camera (first to last row, top to bottom),
    /// seconds; frames then carry their [`RowTiming`]. Default 0: a global shutter. Must be in
    /// `[0, 1)`; not allowed with stereo rectification (its rows are not the sensor's rows).
    pub readout_s: f64,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            resize: None,
            crop: None,
            crop_to_multiple_of: None,
            start: 0,
            stride: 1,
            max_frames: None,
            undistort: false,
            calibration: None,
            load_right: true,
            load_depth: true,
            folder_fps: DEFAULT_FOLDER_FPS,
            readout_s: 0.0,
        }
    }
}

impl LoadOptions {
    /// Checks the options that do not depend on the dataset.
    pub fn validate(&self) -> Result<(), DatasetError> {
        let bad = |message: String| Err(DatasetError::Options { message });
        if self.stride == 0 {
            return bad("stride must be at least 1".into());
        }
        if self.max_frames == Some(0) {
            return bad("max_frames must be at least 1".into());
        }
        if self.crop_to_multiple_of == Some(0) {
            return bad("crop_to_multiple_of must be at least 1".into());
        }
        if !(self.folder_fps.is_finite() && self.folder_fps > 0.0) {
            return bad(format!(
                "folder_fps must be positive, got {}",
                self.folder_fps
            ));
        }
        if let Some(c) = &self.calibration
            && !c.intrinsics.is_valid()
        {
            return bad(format!(
                "calibration override is invalid: {:?}",
                c.intrinsics
            ));
        }
        Ok(())
    }

    /// The source indices selected from `n` source frames.
    pub fn select(&self, n: usize) -> Vec<usize> {
        let stride = self.stride.max(1);
        let picked = (self.start..n).step_by(stride);
        match self.max_frames {
            Some(m) => picked.take(m).collect(),
            None => picked.collect(),
        }
    }
}

/// A sequence of frames with calibration and optional ground truth.
pub trait Dataset: Send + Sync {
    /// A short name (directory name and format).
    fn name(&self) -> &str;
    /// Number of frames delivered (after stride / max_frames).
    fn len(&self) -> usize;
    /// True when there are no frames.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Intrinsics of the delivered images (left camera for stereo).
    fn intrinsics(&self) -> Intrinsics;
    /// Size `(width, height)` of the delivered images.
    fn image_size(&self) -> (u32, u32);
    /// The rectified stereo rig, for stereo datasets.
    fn stereo(&self) -> Option<StereoRig>;
    /// True when frames carry metric depth.
    fn has_depth(&self) -> bool;
    /// Timestamp of frame `i` in seconds, without loading it.
    fn timestamp_secs(&self, i: usize) -> Result<f64, DatasetError>;
    /// Loads frame `i` from disk.
    fn frame(&self, i: usize) -> Result<Frame, DatasetError>;
    /// Ground truth `world_from_cam` of the delivered (left, rectified) camera, if any.
    fn ground_truth(&self) -> Option<&Trajectory>;
    /// Why the dataset's ground-truth file could not be used (it names the file and the
    /// line), when it has one that does not parse: the run goes on and is not scored.
    fn ground_truth_unusable(&self) -> Option<&str> {
        None
    }
    /// The first delivered frame's (left) image file and its size before preprocessing,
    /// for datasets read from files.
    fn source_image(&self) -> Option<(&Path, (u32, u32))> {
        None
    }
}

/// Frames [`for_each_prefetched`] decodes ahead of the consumer: the slack that lets the
/// loader, at [`LOADER_NICE`], do its work in the consumer's idle moments (a few MB at most).
pub const PREFETCH_FRAMES: usize = 4;

/// Nice value of the loader thread on Linux (19, the lowest priority). The consumer's
/// parallel loops split their work evenly between the cores, so a worker that the loader
/// preempts holds up the whole loop while the other core waits; at the lowest priority the
/// loader runs in the gaps between the loops instead (and at full speed whenever the consumer
/// waits for a frame). The effect on the run time is in `docs/experiments.md`.
pub const LOADER_NICE: i32 = 19;

/// Lowers the calling thread's scheduling priority to [`LOADER_NICE`] (Linux only, where the
/// nice value is per thread; elsewhere a no-op: on other Unixes it would apply to the whole
/// process). A failure only costs speed, so it is logged, not returned.
fn lower_loader_priority() {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: `setpriority` takes plain integers and touches no memory of ours; with
        // `PRIO_PROCESS` and `who = 0` Linux applies it to the calling thread alone.
        let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, LOADER_NICE) };
        if rc != 0 {
            tracing::debug!(
                error = %std::io::Error::last_os_error(),
                "could not lower the loader thread's priority"
            );
        }
    }
}

/// Calls `consume(i, frame)` for every frame of `dataset` in order, while a loader thread
/// reads and decodes up to [`PREFETCH_FRAMES`] frames ahead (decoding is single-threaded and
/// would otherwise leave a core idle), at the lowest priority ([`LOADER_NICE`]). `consume`
/// returns false to stop early; the loader then stops after the frame it is decoding. Returns
/// the seconds `consume`'s caller spent waiting for frames. The frames arrive in order and are
/// the same as [`Dataset::frame`]'s, so the run stays deterministic.
pub fn for_each_prefetched(
    dataset: &dyn Dataset,
    mut consume: impl FnMut(usize, Result<Frame, DatasetError>) -> bool,
) -> f64 {
    let mut wait_s = 0.0;
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel(PREFETCH_FRAMES);
        scope.spawn(move || {
            lower_loader_priority();
            for i in 0..dataset.len() {
                let frame = dataset.frame(i);
                let failed = frame.is_err();
                // The consumer stopped: nothing more to load.
                if tx.send((i, frame)).is_err() || failed {
                    break;
                }
            }
        });
        loop {
            let t = std::time::Instant::now();
            let Some((i, frame)) = receive_helping(&rx) else {
                break;
            };
            wait_s += t.elapsed().as_secs_f64();
            if !consume(i, frame) {
                break;
            }
        }
        // Dropping the receiver ends the loader at its next send.
        drop(rx);
    });
    wait_s
}

/// Longest wait for a frame between two looks for rayon work (see [`receive_helping`]).
const HELP_POLL: std::time::Duration = std::time::Duration::from_micros(200);

/// The next message of `rx`, `None` once the sender is gone. On a rayon worker (a run inside
/// the pool) the wait runs the pool's pending jobs, which may be the loader's own parallel
/// loops (the synthetic scene's renderer): blocking would take a worker away from them.
fn receive_helping<T>(rx: &std::sync::mpsc::Receiver<T>) -> Option<T> {
    use std::sync::mpsc::{RecvTimeoutError, TryRecvError};
    if rayon::current_thread_index().is_none() {
        return rx.recv().ok();
    }
    loop {
        match rx.try_recv() {
            Ok(v) => return Some(v),
            Err(TryRecvError::Disconnected) => return None,
            Err(TryRecvError::Empty) => {}
        }
        if rayon::yield_now() == Some(rayon::Yield::Executed) {
            continue;
        }
        match rx.recv_timeout(HELP_POLL) {
            Ok(v) => return Some(v),
            Err(RecvTimeoutError::Disconnected) => return None,
            Err(RecvTimeoutError::Timeout) => {}
        }
    }
}

/// Iterates over the frames of a dataset, loading each on demand.
pub struct FrameIter<'a> {
    dataset: &'a dyn Dataset,
    next: usize,
}

impl Iterator for FrameIter<'_> {
    type Item = Result<Frame, DatasetError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.next >= self.dataset.len() {
            return None;
        }
        let i = self.next;
        self.next += 1;
        Some(self.dataset.frame(i))
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.dataset.len().saturating_sub(self.next);
        (left, Some(left))
    }
}

impl<'d> dyn Dataset + 'd {
    /// Iterates over all frames in order.
    pub fn frames(&self) -> FrameIter<'_> {
        FrameIter {
            dataset: self,
            next: 0,
        }
    }
}

/// Opens a dataset directory in the given format.
pub fn open_dataset(
    path: &Path,
    format: DatasetFormat,
    options: &LoadOptions,
) -> Result<Box<dyn Dataset>, DatasetError> {
    options.validate()?;
    let ds = match format {
        DatasetFormat::Tum => tum::open(path, options)?,
        DatasetFormat::Euroc => euroc::open(path, options)?,
        DatasetFormat::Kitti => kitti::open(path, options)?,
        DatasetFormat::Folder => folder::open(path, options)?,
    };
    Ok(Box::new(ds))
}

/// Reads the ground-truth file `path` with `read` when it exists. A file that cannot be
/// read gives no ground truth and the reason (which the run reports): the run goes on
/// without scoring instead of failing on a file it does not need.
pub(crate) fn read_ground_truth<E: std::fmt::Display>(
    path: &Path,
    read: impl FnOnce() -> Result<Trajectory, E>,
) -> (Option<Trajectory>, Option<String>) {
    // Only an absent file means "no ground truth"; a directory or FIFO in its place is read,
    // and refused, like any other file that cannot be used.
    if matches!(std::fs::metadata(path), Err(e) if e.kind() == std::io::ErrorKind::NotFound) {
        return (None, None);
    }
    match read() {
        Ok(t) => (Some(t), None),
        Err(e) => (None, Some(e.to_string())),
    }
}

/// Errors with [`DatasetError::Missing`] unless `path` is a directory.
pub(crate) fn require_dir(path: &Path, what: &str) -> Result<(), DatasetError> {
    if path.is_dir() {
        Ok(())
    } else {
        Err(DatasetError::Missing {
            path: path.to_path_buf(),
            what: what.into(),
        })
    }
}

/// Whether the optional file `path` is there: false when nothing is at the path, true for a
/// regular file (or a link to one), and an error naming it for anything else (a directory, a
/// FIFO), which would otherwise pass silently for a missing file.
pub(crate) fn optional_file(path: &Path) -> Result<bool, DatasetError> {
    let io_err = |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    };
    match std::fs::metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
        Err(e) => Err(io_err(e)),
        Ok(meta) => match crate::fsutil::non_regular_kind(&meta.file_type()) {
            None => Ok(true),
            Some(kind) => Err(io_err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("expected a regular file, found {kind}"),
            ))),
        },
    }
}

/// Reads a whole text file (a regular one: see [`crate::fsutil::open_regular`]).
pub(crate) fn read_text(path: &Path) -> Result<String, DatasetError> {
    if !path.exists() {
        return Err(DatasetError::Missing {
            path: path.to_path_buf(),
            what: "file".into(),
        });
    }
    crate::fsutil::read_regular_to_string(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Parses whitespace/comma separated finite numbers of one line; errors name the file, line
/// and 1-based field.
pub(crate) fn parse_f64_fields(
    content: &str,
    path: &Path,
    line: usize,
) -> Result<Vec<f64>, DatasetError> {
    content
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .enumerate()
        .map(|(col, tok)| parse_f64_token(tok, path, line, col + 1))
        .collect()
}

/// Parses one finite number.
pub(crate) fn parse_f64_token(
    tok: &str,
    path: &Path,
    line: usize,
    field: usize,
) -> Result<f64, DatasetError> {
    let v: f64 = tok.parse().map_err(|_| DatasetError::Parse {
        path: path.to_path_buf(),
        line,
        message: format!("field {field}: `{tok}` is not a number"),
    })?;
    if !v.is_finite() {
        return Err(DatasetError::NonFinite {
            path: path.to_path_buf(),
            line,
            field: field.to_string(),
            token: tok.into(),
        });
    }
    Ok(v)
}

/// The last component of a path, for dataset names.
pub(crate) fn dir_name(path: &Path) -> String {
    let canon = path.canonicalize().unwrap_or_else(|_| path.to_path_buf());
    canon
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| canon.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    /// A dataset of tiny frames that records, per load, the frame and the loading thread's
    /// id and nice value.
    struct Recording {
        frames: usize,
        loads: Mutex<Vec<(usize, std::thread::ThreadId, i32)>>,
    }

    fn nice() -> i32 {
        #[cfg(target_os = "linux")]
        // SAFETY: plain integers in and out.
        return unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) };
        #[cfg(not(target_os = "linux"))]
        0
    }

    impl Dataset for Recording {
        fn name(&self) -> &str {
            "recording"
        }
        fn len(&self) -> usize {
            self.frames
        }
        fn intrinsics(&self) -> Intrinsics {
            Intrinsics::new(4.0, 4.0, 2.0, 2.0)
        }
        fn image_size(&self) -> (u32, u32) {
            (4, 4)
        }
        fn stereo(&self) -> Option<StereoRig> {
            None
        }
        fn has_depth(&self) -> bool {
            false
        }
        fn timestamp_secs(&self, i: usize) -> Result<f64, DatasetError> {
            Ok(i as f64)
        }
        fn frame(&self, i: usize) -> Result<Frame, DatasetError> {
            let me = (i, std::thread::current().id(), nice());
            self.loads.lock().unwrap().push(me);
            Ok(Frame {
                index: i,
                tstamp_secs: i as f64,
                image: image::RgbImage::new(4, 4),
                right: None,
                intrinsics: self.intrinsics(),
                depth_m: None,
                depth_tstamp_secs: None,
                rolling_shutter: None,
            })
        }
        fn ground_truth(&self) -> Option<&Trajectory> {
            None
        }
    }

    /// Frames arrive in order, loaded on another thread at the loader's low priority (Linux);
    /// stopping early stops the loader within the prefetch depth.
    #[test]
    fn prefetch_loads_in_order_on_a_low_priority_thread_and_stops_early() {
        let dataset = Recording {
            frames: 40,
            loads: Mutex::new(Vec::new()),
        };
        let consumer_nice = nice();
        let mut seen = Vec::new();
        for_each_prefetched(&dataset, |i, frame| {
            assert_eq!(frame.unwrap().index, i);
            seen.push(i);
            i < 5
        });
        assert_eq!(seen, (0..=5).collect::<Vec<_>>());
        let loads = dataset.loads.into_inner().unwrap();
        assert!(
            loads.len() <= 6 + PREFETCH_FRAMES + 1,
            "{} loads",
            loads.len()
        );
        let consumer = std::thread::current().id();
        for (n, (i, thread, nice)) in loads.iter().enumerate() {
            assert_eq!(*i, n);
            assert_ne!(
                *thread, consumer,
                "frame {i} loaded on the consumer's thread"
            );
            if cfg!(target_os = "linux") {
                assert_eq!(*nice, LOADER_NICE, "frame {i}");
            }
        }
        assert_eq!(
            nice(),
            consumer_nice,
            "the consumer's priority is left alone"
        );
    }
}
