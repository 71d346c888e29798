//! The one [`Dataset`] implementation every reader builds: a list of source frames on disk plus
//! the preprocessing pipeline (undistort or rectify → resize → crop, see [`super`]) fixed at
//! open time, so that every frame and the reported intrinsics agree.

use super::image_io::{check_size, load_depth_u16, load_rgb};
use super::preprocess::{
    Calibration, CropRect, DepthGather, RemapTable, ResizeCrop, StereoRectification,
    remap_bilinear_rect, remap_depth_nearest,
};
use super::{Dataset, DatasetError, DepthMap, Frame, LoadOptions, RowTiming, StereoRig};
use crate::Trajectory;
use crate::geometry::Intrinsics;
use image::RgbImage;
use std::path::PathBuf;

/// One frame as listed by a reader, before loading.
#[derive(Clone, Debug, PartialEq)]
pub struct SourceFrame {
    /// Timestamp, seconds.
    pub stamp_secs: f64,
    /// The (left) image file.
    pub left: PathBuf,
    /// The right image file, for stereo.
    pub right: Option<PathBuf>,
    /// The depth image file, for RGB-D.
    pub depth: Option<PathBuf>,
    /// When the depth image was captured, seconds (`None`: with the image).
    pub depth_stamp_secs: Option<f64>,
}

/// How source images are resampled before resizing.
#[derive(Clone, Debug)]
pub enum SourceGeometry {
    /// Use the images as they are with this pinhole calibration (distortion ignored).
    Pinhole(Intrinsics),
    /// Undistort with this map; the pinhole `K` is kept.
    Undistort {
        /// The pinhole intrinsics of the undistorted image.
        intrinsics: Intrinsics,
        /// The undistortion map (RGB and depth).
        map: RemapTable,
    },
    /// Stereo rectification of both images.
    Rectify(Box<StereoRectification>),
    /// Already rectified stereo (KITTI) with this baseline.
    RectifiedStereo {
        /// The shared intrinsics.
        intrinsics: Intrinsics,
        /// Baseline, metres.
        baseline_m: f64,
    },
}

impl SourceGeometry {
    /// The undistortion map for a calibration when `undistort` is set and the calibration has
    /// distortion; the pinhole geometry otherwise.
    pub fn for_monocular(calib: &Calibration, size: (u32, u32), undistort: bool) -> Self {
        if undistort && !calib.distortion.is_zero() {
            let cam = super::preprocess::CameraModel {
                calibration: *calib,
                width: size.0,
                height: size.1,
            };
            Self::Undistort {
                intrinsics: calib.intrinsics,
                map: super::preprocess::undistort_map(&cam),
            }
        } else {
            Self::Pinhole(calib.intrinsics)
        }
    }

    fn intrinsics(&self) -> Intrinsics {
        match self {
            Self::Pinhole(k) => *k,
            Self::Undistort { intrinsics, .. } => *intrinsics,
            Self::Rectify(r) => r.intrinsics,
            Self::RectifiedStereo { intrinsics, .. } => *intrinsics,
        }
    }

    fn stereo(&self) -> Option<StereoRig> {
        match self {
            Self::Rectify(r) => Some(StereoRig::rectified(r.baseline_m)),
            Self::RectifiedStereo { baseline_m, .. } => Some(StereoRig::rectified(*baseline_m)),
            _ => None,
        }
    }
}

/// What a reader hands to [`SequenceDataset::new`].
#[derive(Clone, Debug)]
pub struct SequenceParts {
    /// Dataset name for messages.
    pub name: String,
    /// All source frames in time order (selection is applied by `new`).
    pub frames: Vec<SourceFrame>,
    /// Expected size of every source image (and depth map).
    pub source_size: (u32, u32),
    /// Resampling of the sources.
    pub geometry: SourceGeometry,
    /// Depth PNG scale (`depth_m = value / scale`), for RGB-D.
    pub depth_scale: Option<f64>,
    /// Ground truth of the delivered camera.
    pub ground_truth: Option<Trajectory>,
    /// Why the ground-truth file could not be used, when it does not parse
    /// ([`Dataset::ground_truth_unusable`]).
    pub ground_truth_unusable: Option<String>,
}

/// A dataset backed by image files, with a fixed preprocessing pipeline.
#[derive(Debug)]
pub struct SequenceDataset {
    name: String,
    frames: Vec<SourceFrame>,
    source_indices: Vec<usize>,
    source_size: (u32, u32),
    geometry: SourceGeometry,
    /// The resize and crop after the undistortion or rectification.
    resize_crop: ResizeCrop,
    /// Depth's undistortion, resize and crop in one copy (undistorted RGB-D).
    depth_gather: Option<DepthGather>,
    intrinsics: Intrinsics,
    out_size: (u32, u32),
    /// Rolling-shutter timing of the delivered frames (`LoadOptions::readout_s`).
    row_timing: Option<RowTiming>,
    depth_scale: Option<f64>,
    ground_truth: Option<Trajectory>,
    ground_truth_unusable: Option<String>,
    load_right: bool,
    load_depth: bool,
}

impl SequenceDataset {
    /// Applies the frame selection and fixes the output geometry from `options`.
    pub fn new(parts: SequenceParts, options: &LoadOptions) -> Result<Self, DatasetError> {
        options.validate()?;
        let source_indices = options.select(parts.frames.len());
        if source_indices.is_empty() {
            return Err(DatasetError::Options {
                message: format!(
                    "{}: no frames selected ({} source frames, start {}, stride {})",
                    parts.name,
                    parts.frames.len(),
                    options.start,
                    options.stride
                ),
            });
        }
        let frames: Vec<SourceFrame> = source_indices
            .iter()
            .map(|&i| parts.frames[i].clone())
            .collect();
        // Only the right images of the frames delivered, and only when they are loaded.
        if options.load_right
            && let Some(r) = frames
                .iter()
                .filter_map(|f| f.right.as_ref())
                .find(|r| !r.is_file())
        {
            return Err(DatasetError::Missing {
                path: r.clone(),
                what: "right image matching the left one".into(),
            });
        }
        let (w0, h0) = parts.source_size;
        let mut k = parts.geometry.intrinsics();
        let mut size = (w0, h0);
        let mut resize_to = None;
        if let Some(r) = &options.resize {
            let (w1, h1) = r.target(w0, h0)?;
            if (w1, h1) != (w0, h0) {
                k = k.scaled(f64::from(w1) / f64::from(w0), f64::from(h1) / f64::from(h0));
                resize_to = Some((w1, h1));
                size = (w1, h1);
            }
        }
        let mut crop = options.crop;
        if let Some(c) = &crop {
            c.check(size.0, size.1)?;
            size = (c.width, c.height);
        }
        if let Some(m) = options.crop_to_multiple_of {
            let (w, h) = (size.0 - size.0 % m, size.1 - size.1 % m);
            if w == 0 || h == 0 {
                return Err(DatasetError::Options {
                    message: format!(
                        "trimming {}x{} to a multiple of {m} leaves nothing",
                        size.0, size.1
                    ),
                });
            }
            if (w, h) != size {
                let base = crop.unwrap_or(CropRect {
                    x0: 0,
                    y0: 0,
                    width: size.0,
                    height: size.1,
                });
                crop = Some(CropRect {
                    width: w,
                    height: h,
                    ..base
                });
                size = (w, h);
            }
        }
        if let Some(c) = &crop {
            k = k.cropped(f64::from(c.x0), f64::from(c.y0));
        }
        let row_timing =
            Self::row_timing(options.readout_s, &parts.geometry, h0, resize_to, &crop)?;
        let resize_crop = ResizeCrop::new(w0, h0, resize_to, crop)?;
        let depth_gather = match &parts.geometry {
            SourceGeometry::Undistort { map, .. } if options.load_depth => {
                Some(resize_crop.depth_gather(map))
            }
            _ => None,
        };
        Ok(Self {
            name: parts.name,
            frames,
            source_indices,
            source_size: parts.source_size,
            geometry: parts.geometry,
            resize_crop,
            depth_gather,
            intrinsics: k,
            out_size: size,
            depth_scale: parts.depth_scale,
            ground_truth: parts.ground_truth,
            ground_truth_unusable: parts.ground_truth_unusable,
            load_right: options.load_right,
            load_depth: options.load_depth,
            row_timing,
        })
    }

    /// The delivered rows' timing for a rolling-shutter readout of `readout_s` over the `h0`
    /// source rows: delivered row `v` is resized row `v + y0`, source row
    /// `(v + y0 + ½)/s − ½` with `s` the vertical resize factor, so it is exposed
    /// `(v − (s·h0/2 − y0 − ½)) · readout_s/(s·h0)` after the middle row.
    fn row_timing(
        readout_s: f64,
        geometry: &SourceGeometry,
        h0: u32,
        resize_to: Option<(u32, u32)>,
        crop: &Option<CropRect>,
    ) -> Result<Option<RowTiming>, DatasetError> {
        if !RowTiming::is_valid_readout_s(readout_s) {
            return Err(DatasetError::Options {
                message: format!("readout_s must be in [0, 1) seconds, got {readout_s}"),
            });
        }
        if readout_s == 0.0 {
            return Ok(None);
        }
        if matches!(geometry, SourceGeometry::Rectify(_)) {
            return Err(DatasetError::Options {
                message: "readout_s (rolling shutter) is not supported with stereo rectification: \
                          the rectified rows are not the sensor's rows"
                    .into(),
            });
        }
        let s = resize_to.map_or(1.0, |(_, h1)| f64::from(h1) / f64::from(h0));
        let y0 = crop.as_ref().map_or(0.0, |c| f64::from(c.y0));
        Ok(Some(RowTiming {
            secs_per_row: readout_s / (s * f64::from(h0)),
            mid_row: s * f64::from(h0) / 2.0 - y0 - 0.5,
        }))
    }

    /// The source index (in the reader's full list) of delivered frame `i`.
    pub fn source_index(&self, i: usize) -> Option<usize> {
        self.source_indices.get(i).copied()
    }

    /// The source files of delivered frame `i`.
    pub fn source_frame(&self, i: usize) -> Option<&SourceFrame> {
        self.frames.get(i)
    }

    /// The stereo rectification, for datasets rectified at load time (EuRoC).
    pub fn rectification(&self) -> Option<&StereoRectification> {
        match &self.geometry {
            SourceGeometry::Rectify(r) => Some(r),
            _ => None,
        }
    }

    /// The expected size of the source images.
    pub fn source_size(&self) -> (u32, u32) {
        self.source_size
    }

    fn load_image(&self, path: &std::path::Path, right: bool) -> Result<RgbImage, DatasetError> {
        let img = load_rgb(path)?;
        check_size(path, img.dimensions(), self.source_size)?;
        // Only the pixels the resize and crop read are remapped.
        let (cols, rows) = (
            self.resize_crop.source_cols(),
            self.resize_crop.source_rows(),
        );
        let img = match &self.geometry {
            SourceGeometry::Undistort { map, .. } => remap_bilinear_rect(&img, map, cols, rows),
            SourceGeometry::Rectify(r) => {
                let map = if right { &r.right_map } else { &r.left_map };
                remap_bilinear_rect(&img, map, cols, rows)
            }
            _ => img,
        };
        Ok(self.resize_crop.rgb(&img))
    }

    fn load_depth(&self, path: &std::path::Path, scale: f64) -> Result<DepthMap, DatasetError> {
        let d = load_depth_u16(path, scale)?;
        check_size(path, (d.width, d.height), self.source_size)?;
        if let Some(out) = self.depth_gather.as_ref().and_then(|g| g.apply(&d)) {
            return Ok(out);
        }
        let d = match &self.geometry {
            SourceGeometry::Undistort { map, .. } => remap_depth_nearest(&d, map),
            _ => d,
        };
        Ok(self.resize_crop.depth(&d))
    }
}

impl Dataset for SequenceDataset {
    fn name(&self) -> &str {
        &self.name
    }

    fn len(&self) -> usize {
        self.frames.len()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn image_size(&self) -> (u32, u32) {
        self.out_size
    }

    fn stereo(&self) -> Option<StereoRig> {
        self.geometry.stereo()
    }

    fn has_depth(&self) -> bool {
        self.load_depth
            && self.depth_scale.is_some()
            && self.frames.iter().all(|f| f.depth.is_some())
    }

    fn timestamp_secs(&self, i: usize) -> Result<f64, DatasetError> {
        self.frames
            .get(i)
            .map(|f| f.stamp_secs)
            .ok_or_else(|| DatasetError::FrameIndex {
                dataset: self.name.clone(),
                index: i,
                len: self.frames.len(),
            })
    }

    fn frame(&self, i: usize) -> Result<Frame, DatasetError> {
        let src = self.frames.get(i).ok_or_else(|| DatasetError::FrameIndex {
            dataset: self.name.clone(),
            index: i,
            len: self.frames.len(),
        })?;
        let image = self.load_image(&src.left, false)?;
        let right = match (&src.right, self.load_right) {
            (Some(p), true) => Some(self.load_image(p, true)?),
            _ => None,
        };
        let depth_m = match (&src.depth, self.depth_scale) {
            (Some(p), Some(scale)) if self.load_depth => Some(self.load_depth(p, scale)?),
            _ => None,
        };
        Ok(Frame {
            index: i,
            tstamp_secs: src.stamp_secs,
            image,
            right,
            intrinsics: self.intrinsics,
            depth_m,
            depth_tstamp_secs: src.depth_stamp_secs,
            rolling_shutter: self.row_timing,
        })
    }

    fn ground_truth(&self) -> Option<&Trajectory> {
        self.ground_truth.as_ref()
    }

    fn ground_truth_unusable(&self) -> Option<&str> {
        self.ground_truth_unusable.as_deref()
    }

    fn source_image(&self) -> Option<(&std::path::Path, (u32, u32))> {
        let first = self.frames.first()?;
        Some((first.left.as_path(), self.source_size))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_timing_follows_resize_and_crop() {
        // TUM preset: 480 source rows resized to 256, rows 8.. kept.
        let crop = Some(CropRect {
            x0: 16,
            y0: 8,
            width: 320,
            height: 240,
        });
        let geometry =
            SourceGeometry::Pinhole(crate::geometry::Intrinsics::new(500.0, 500.0, 320.0, 240.0));
        let t = SequenceDataset::row_timing(0.03, &geometry, 480, Some((352, 256)), &crop)
            .unwrap()
            .unwrap();
        assert!((t.secs_per_row - 0.03 / 256.0).abs() < 1e-15);
        // Source middle (row 239.5 of 480) = resized row 127.5 = delivered row 119.5.
        assert!((t.mid_row - 119.5).abs() < 1e-12);
        assert!(
            SequenceDataset::row_timing(0.0, &geometry, 480, None, &None)
                .unwrap()
                .is_none()
        );
        assert!(SequenceDataset::row_timing(-1.0, &geometry, 480, None, &None).is_err());
        assert!(SequenceDataset::row_timing(f64::NAN, &geometry, 480, None, &None).is_err());
    }
}
