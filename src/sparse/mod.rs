//! The sparse pipeline: ORB-SLAM2-style feature SLAM ([`system::SparseSlam`]).
//!
//! - Features: oriented FAST keypoints with steered BRIEF descriptors ([`orb`]), Hamming
//!   matching ([`matching`]), a motion-driven feature budget ([`adaptive`]), per-keypoint
//!   depth and a search grid ([`frame`]), stereo depth ([`stereo`]).
//! - Geometry: monocular two-view initialisation ([`two_view`]), motion-only and local bundle
//!   adjustment over 3-D points ([`ba`]).
//! - SLAM: the map ([`map`]), guided matching ([`search`]), local mapping ([`mapping`]),
//!   tracking and the system ([`system`]), settings ([`config`]); loop closing on the place
//!   recognition of [`crate::place`] ([`loop_closing`]) with a Sim(3) pose graph
//!   ([`pose_graph`]).
//!
//! # Conventions
//! - Images are 8-bit grey ([`image::GrayImage`]); colour input is converted by the caller
//!   (`DynamicImage::to_luma8`).
//! - Pixel coordinates put the centre of the top-left pixel at (0, 0), x right, y down. A
//!   keypoint's position is given at level-0 (input) resolution whatever its pyramid level.
//! - Level `l` of the pyramid is the input scaled by `1 / s^l` (`s` = scale factor, 1.2 by
//!   default), so its *octave scale* is `s^l`: one level-`l` pixel spans `s^l` input pixels.
//! - Angles are radians in `(−π, π]`, measured from +x towards +y (clockwise on screen).
//! - A descriptor is 256 bits in 32 bytes; distances are Hamming distances (0..=256).
//! - Every output is a deterministic function of the input: the same image gives the same
//!   keypoints and descriptors, bit for bit, whatever the number of threads.
//!
//! # References
//! - E. Rublee, V. Rabaud, K. Konolige, G. Bradski, "ORB: an efficient alternative to SIFT or
//!   SURF", ICCV 2011 (oFAST §3, rBRIEF §4).
//! - R. Mur-Artal, J. D. Tardós, "ORB-SLAM2", IEEE T-RO 2017, and its `ORBextractor.cc`
//!   (pyramid, per-cell FAST thresholds, quadtree distribution, descriptor blur).

pub mod adaptive;
pub mod ba;
pub mod config;
mod fast;
pub mod frame;
pub mod loop_closing;
pub mod map;
pub mod mapping;
pub mod matching;
pub mod orb;
pub mod pattern;
pub mod pose_graph;
mod pyramid;
pub mod search;
pub mod stereo;
pub mod system;
pub mod two_view;

pub use adaptive::{AdaptiveFeatureConfig, AdaptiveFeatureCount};
pub use config::SparseConfig;
pub use matching::{DescriptorMatch, MatcherConfig, WindowMatch, WindowQuery, hamming_distance};
pub use orb::{Descriptor, KeyPoint, OrbConfig, OrbExtractor, OrbFeatures};
pub use system::{SparseResult, SparseSlam, SparseSlamError};
pub use two_view::{TwoViewConfig, TwoViewFailure, TwoViewInit, TwoViewModel};

/// Errors of the sparse feature layer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SparseError {
    /// The image has no pixels.
    #[error("empty image ({width}x{height})")]
    EmptyImage {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// The image is smaller than the extractor's border on some side.
    #[error("image {width}x{height} too small: each side needs at least {min_side_px} pixels")]
    ImageTooSmall {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Smallest accepted side, pixels.
        min_side_px: u32,
    },
    /// A feature count of zero was asked for.
    #[error("the number of features must be at least 1")]
    ZeroFeatures,
    /// A configuration value is out of range.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
    /// Keypoints and descriptors of one set differ in number.
    #[error("{keypoints} keypoints but {descriptors} descriptors")]
    LengthMismatch {
        /// Number of keypoints.
        keypoints: usize,
        /// Number of descriptors.
        descriptors: usize,
    },
}
