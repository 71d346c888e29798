//! The frame type every dataset reader delivers, its depth map and the stereo rig.
//!
//! - Images are 8-bit RGB ([`image::RgbImage`]); grayscale sources are replicated to RGB.
//! - Depth is metric (metres) in a row-major `f32` grid; **`0.0` marks an invalid pixel**
//!   (NaN never appears in loaded depth).
//! - Intrinsics are those of the delivered image (after undistortion, rectification, resize
//!   and crop).
//! - For rectified stereo the right camera is a pure translation of the left one along +x:
//!   `right_from_left = Se3::from_translation((−baseline_m, 0, 0))`, both with the same `K`,
//!   so a point at depth `Z` appears `fx · baseline_m / Z` pixels further left in the right
//!   image.

use crate::geometry::{Intrinsics, Se3};
use glam::DVec3;

/// Rolling-shutter timing of a delivered image: row `v` (delivered pixel rows, centres at
/// integers) was exposed at `tstamp_secs + (v − mid_row) · secs_per_row`. A global-shutter image
/// has none ([`Frame::rolling_shutter`] is `None`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RowTiming {
    /// Exposure time between consecutive delivered rows, seconds (the readout time over the
    /// delivered row count; rows run top to bottom).
    pub secs_per_row: f64,
    /// The delivered row exposed at the frame's timestamp (the source image's middle row).
    pub mid_row: f64,
}

impl RowTiming {
    /// Whether `readout_s` is an accepted rolling-shutter readout time: finite, in `[0, 1)`
    /// seconds (0 = a global shutter).
    pub fn is_valid_readout_s(readout_s: f64) -> bool {
        readout_s.is_finite() && (0.0..1.0).contains(&readout_s)
    }

    /// Exposure time of delivered row `v` relative to the frame's timestamp, seconds.
    pub fn offset_secs(&self, v: f64) -> f64 {
        (v - self.mid_row) * self.secs_per_row
    }
}

/// A metric depth map: row-major, `data[y * width + x]`, metres, `0.0` = invalid.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Depth in metres, row-major; `0.0` = invalid.
    pub data: Vec<f32>,
}

impl DepthMap {
    /// A map of the given size filled with invalid (`0.0`) depth.
    pub fn zeros(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![0.0; width as usize * height as usize],
        }
    }

    /// Depth at pixel `(x, y)` (metres, `0.0` = invalid), or `None` outside the map.
    pub fn get(&self, x: u32, y: u32) -> Option<f32> {
        if x < self.width && y < self.height {
            self.data
                .get(y as usize * self.width as usize + x as usize)
                .copied()
        } else {
            None
        }
    }

    /// True for a usable depth value (finite and positive).
    pub fn is_valid_value(d: f32) -> bool {
        d.is_finite() && d > 0.0
    }

    /// The valid depth values.
    pub fn valid_values(&self) -> impl Iterator<Item = f32> + '_ {
        self.data
            .iter()
            .copied()
            .filter(|&d| Self::is_valid_value(d))
    }

    /// The median of the valid depths (upper median), or `None` when no pixel is valid.
    pub fn median_valid(&self) -> Option<f32> {
        let mut v: Vec<f32> = self.valid_values().collect();
        if v.is_empty() {
            return None;
        }
        let mid = v.len() / 2;
        let (_, m, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
        Some(*m)
    }

    /// Fraction of valid pixels in `[0, 1]`.
    pub fn valid_fraction(&self) -> f64 {
        if self.data.is_empty() {
            return 0.0;
        }
        self.valid_values().count() as f64 / self.data.len() as f64
    }
}

/// A rectified stereo pair: both cameras share the delivered intrinsics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoRig {
    /// Distance between the optical centres, metres.
    pub baseline_m: f64,
    /// Pose of the left camera in the right camera frame: `(−baseline_m, 0, 0)`, no rotation.
    pub right_from_left: Se3,
}

impl StereoRig {
    /// The rectified rig with the given baseline.
    pub fn rectified(baseline_m: f64) -> Self {
        Self {
            baseline_m,
            right_from_left: Se3::from_translation(DVec3::new(-baseline_m, 0.0, 0.0)),
        }
    }

    /// Disparity in pixels (left x − right x) of a point at depth `depth_m` for focal `fx`.
    pub fn disparity_px(&self, fx: f64, depth_m: f64) -> f64 {
        fx * self.baseline_m / depth_m
    }
}

/// One frame as delivered by a [`super::Dataset`].
#[derive(Clone, Debug)]
pub struct Frame {
    /// Position in the delivered sequence (after stride / max_frames), from 0.
    pub index: usize,
    /// Timestamp in seconds.
    pub tstamp_secs: f64,
    /// The (left) image, RGB.
    pub image: image::RgbImage,
    /// The rectified right image, for stereo datasets.
    pub right: Option<image::RgbImage>,
    /// Intrinsics of `image` as delivered.
    pub intrinsics: Intrinsics,
    /// Metric depth registered to `image`, same size, for RGB-D datasets.
    pub depth_m: Option<DepthMap>,
    /// When `depth_m` was captured, seconds (TUM's Kinect streams are not synchronised: the
    /// associated depth map is up to 20 ms away); `None` means at `tstamp_secs`.
    pub depth_tstamp_secs: Option<f64>,
    /// Row timing of a rolling-shutter camera (TUM's Kinect); `None` for a global shutter.
    pub rolling_shutter: Option<RowTiming>,
}

impl Frame {
    /// `(width, height)` of the image.
    pub fn size(&self) -> (u32, u32) {
        self.image.dimensions()
    }
}
