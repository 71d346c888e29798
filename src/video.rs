//! The keyframe buffer (DROID-SLAM's "depth video", §3.3–3.4): the state that bundle
//! adjustment optimises and the frame graph indexes.
//!
//! # Per keyframe `k`
//! - `tstamp_secs`, `frame_index` (index of the input frame it came from): strictly increasing
//!   with `k`.
//! - `cam_from_world` ([`Se3`], DROID's `poses`).
//! - `disp`: inverse depth on the feature grid, row-major `[H/s, W/s]` (`s` = grid stride).
//! - `disp_sensor`: optional sensor inverse depth (RGB-D, stereo or a depth prior) on the same
//!   grid, `0` where unknown.
//! - `intrinsics` **of the grid** (the input intrinsics scaled by `1/s` with
//!   [`Intrinsics::scaled`]).
//! - `image`: a downsampled RGB image, row-major `[image_height, image_width, 3]` u8, for point
//!   colours.
//! - `features`: opaque descriptors, channel-last `[H/s, W/s, D]` f32 (the weight-free
//!   [`crate::features`] map or a network's `fmap`).
//!
//! Every keyframe has the shapes of the buffer's [`KeyframeShape`]; [`KeyframeBuffer::push`]
//! checks them and errors when the buffer is full ([`VideoError::Full`]).
//! [`KeyframeBuffer::remove`] shifts later keyframes down by one, matching
//! [`crate::graph::FactorGraph::rm_keyframe`].

use crate::geometry::{Intrinsics, Se3};

/// Errors of the keyframe buffer.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    /// The buffer holds `capacity` keyframes already.
    #[error("keyframe buffer full: capacity {capacity} keyframes")]
    Full {
        /// The capacity.
        capacity: usize,
    },
    /// A keyframe array with the wrong length.
    #[error("keyframe field {field}: expected {expected} values, got {got}")]
    Shape {
        /// The field name.
        field: &'static str,
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// A keyframe value out of range.
    #[error("keyframe field {field}: expected {expected}, got {got}")]
    Invalid {
        /// The field name.
        field: &'static str,
        /// What was expected.
        expected: &'static str,
        /// The value given.
        got: String,
    },
    /// A keyframe index past the end.
    #[error("keyframe index {index} out of range: the buffer holds {len}")]
    OutOfRange {
        /// The index asked for.
        index: usize,
        /// Number of keyframes.
        len: usize,
    },
}

/// The shapes every keyframe of a buffer shares.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KeyframeShape {
    /// Grid rows `H/s`.
    pub grid_height: usize,
    /// Grid columns `W/s`.
    pub grid_width: usize,
    /// Descriptor channels `D` (0 when features are not stored).
    pub feature_dim: usize,
    /// Rows of the stored colour image.
    pub image_height: usize,
    /// Columns of the stored colour image.
    pub image_width: usize,
}

/// Channels of the stored colour image.
pub const IMAGE_CHANNELS: usize = 3;

impl KeyframeShape {
    /// Cells of the grid.
    pub fn cells(&self) -> usize {
        self.grid_height * self.grid_width
    }
}

/// One keyframe (see the module docs for the layouts).
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    /// Timestamp, seconds.
    pub tstamp_secs: f64,
    /// Index of the input frame.
    pub frame_index: usize,
    /// Pose.
    pub cam_from_world: Se3,
    /// Inverse depth on the grid.
    pub disp: Vec<f32>,
    /// Sensor inverse depth on the grid (`0` = unknown).
    pub disp_sensor: Option<Vec<f32>>,
    /// Intrinsics of the grid.
    pub intrinsics: Intrinsics,
    /// Downsampled RGB, `[image_height, image_width, 3]`.
    pub image: Vec<u8>,
    /// Descriptors, `[H/s, W/s, D]`.
    pub features: Vec<f32>,
}

impl Keyframe {
    /// Bytes held by the keyframe (struct plus heap arrays, by length).
    pub fn memory_bytes(&self) -> usize {
        std::mem::size_of::<Self>()
            + self.disp.len() * std::mem::size_of::<f32>()
            + self
                .disp_sensor
                .as_ref()
                .map_or(0, |d| d.len() * std::mem::size_of::<f32>())
            + self.image.len()
            + self.features.len() * std::mem::size_of::<f32>()
    }
}

/// A bounded, ordered buffer of keyframes.
#[derive(Clone, Debug)]
pub struct KeyframeBuffer {
    capacity: usize,
    shape: KeyframeShape,
    keyframes: Vec<Keyframe>,
}

impl KeyframeBuffer {
    /// An empty buffer of `capacity` keyframes of `shape` (capacity 0 or an empty grid is an
    /// error).
    pub fn new(capacity: usize, shape: KeyframeShape) -> Result<Self, VideoError> {
        if capacity == 0 {
            return Err(VideoError::Invalid {
                field: "capacity",
                expected: "at least 1",
                got: "0".into(),
            });
        }
        if shape.cells() == 0 {
            return Err(VideoError::Invalid {
                field: "shape",
                expected: "a non-empty grid",
                got: format!("{}x{}", shape.grid_width, shape.grid_height),
            });
        }
        Ok(Self {
            capacity,
            shape,
            keyframes: Vec::new(),
        })
    }

    /// The capacity.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The shared shapes.
    pub fn shape(&self) -> KeyframeShape {
        self.shape
    }

    /// Number of keyframes.
    pub fn len(&self) -> usize {
        self.keyframes.len()
    }

    /// True without keyframes.
    pub fn is_empty(&self) -> bool {
        self.keyframes.is_empty()
    }

    /// True when no more keyframes fit.
    pub fn is_full(&self) -> bool {
        self.keyframes.len() >= self.capacity
    }

    /// Keyframe `k`.
    pub fn get(&self, k: usize) -> Option<&Keyframe> {
        self.keyframes.get(k)
    }

    /// Keyframe `k`, mutable (for BA updates of `cam_from_world` and `disp`; lengths must be
    /// kept).
    pub fn get_mut(&mut self, k: usize) -> Option<&mut Keyframe> {
        self.keyframes.get_mut(k)
    }

    /// The last keyframe.
    pub fn last(&self) -> Option<&Keyframe> {
        self.keyframes.last()
    }

    /// All keyframes in order.
    pub fn keyframes(&self) -> &[Keyframe] {
        &self.keyframes
    }

    /// Every pose, in order.
    pub fn poses(&self) -> Vec<Se3> {
        self.keyframes.iter().map(|k| k.cam_from_world).collect()
    }

    /// Appends a keyframe after checking its shapes, values and ordering; returns its index.
    pub fn push(&mut self, kf: Keyframe) -> Result<usize, VideoError> {
        if self.is_full() {
            return Err(VideoError::Full {
                capacity: self.capacity,
            });
        }
        let s = self.shape;
        let shape = |field, expected, got| {
            if expected == got {
                Ok(())
            } else {
                Err(VideoError::Shape {
                    field,
                    expected,
                    got,
                })
            }
        };
        shape("disp", s.cells(), kf.disp.len())?;
        if let Some(d) = &kf.disp_sensor {
            shape("disp_sensor", s.cells(), d.len())?;
        }
        shape(
            "image",
            s.image_height * s.image_width * IMAGE_CHANNELS,
            kf.image.len(),
        )?;
        shape("features", s.cells() * s.feature_dim, kf.features.len())?;
        if !kf.intrinsics.is_valid() {
            return Err(VideoError::Invalid {
                field: "intrinsics",
                expected: "finite values with fx, fy > 0",
                got: format!("{:?}", kf.intrinsics.to_array()),
            });
        }
        if !kf.tstamp_secs.is_finite() {
            return Err(VideoError::Invalid {
                field: "tstamp_secs",
                expected: "a finite value",
                got: kf.tstamp_secs.to_string(),
            });
        }
        if let Some(last) = self.keyframes.last() {
            if kf.tstamp_secs <= last.tstamp_secs {
                return Err(VideoError::Invalid {
                    field: "tstamp_secs",
                    expected: "greater than the last keyframe's",
                    got: format!("{} after {}", kf.tstamp_secs, last.tstamp_secs),
                });
            }
            if kf.frame_index <= last.frame_index {
                return Err(VideoError::Invalid {
                    field: "frame_index",
                    expected: "greater than the last keyframe's",
                    got: format!("{} after {}", kf.frame_index, last.frame_index),
                });
            }
        }
        let bad_disp = |d: &[f32]| d.iter().any(|v| !v.is_finite() || *v < 0.0);
        if bad_disp(&kf.disp) {
            return Err(VideoError::Invalid {
                field: "disp",
                expected: "finite values >= 0",
                got: "a negative or non-finite value".into(),
            });
        }
        if kf.disp_sensor.as_deref().is_some_and(bad_disp) {
            return Err(VideoError::Invalid {
                field: "disp_sensor",
                expected: "finite values >= 0",
                got: "a negative or non-finite value".into(),
            });
        }
        self.keyframes.push(kf);
        Ok(self.keyframes.len() - 1)
    }

    /// Removes keyframe `k`; later keyframes shift down by one.
    pub fn remove(&mut self, k: usize) -> Result<Keyframe, VideoError> {
        if k >= self.keyframes.len() {
            return Err(VideoError::OutOfRange {
                index: k,
                len: self.keyframes.len(),
            });
        }
        Ok(self.keyframes.remove(k))
    }

    /// Bytes held by the keyframes (by length; the vector's spare capacity excluded).
    pub fn memory_bytes(&self) -> usize {
        std::mem::size_of::<Self>()
            + self
                .keyframes
                .iter()
                .map(Keyframe::memory_bytes)
                .sum::<usize>()
    }

    /// Bytes a full buffer would hold with sensor depth on every keyframe (for budgeting).
    pub fn full_memory_bytes(&self) -> usize {
        let s = self.shape;
        let per = std::mem::size_of::<Keyframe>()
            + 2 * s.cells() * std::mem::size_of::<f32>()
            + s.image_height * s.image_width * IMAGE_CHANNELS
            + s.cells() * s.feature_dim * std::mem::size_of::<f32>();
        std::mem::size_of::<Self>() + self.capacity * per
    }
}
