//! DROID-SLAM's feature encoder `fnet` (DROID-SLAM §3.1, "feature extraction"): an RGB image
//! to a dense `F`-dimensional feature map at 1/8 resolution, used for the correlation volume.
//!
//! Manifest contract (`droid_fnet`): input `image` `[batch, 3, height, width]` f32, normalised
//! with the entry's `normalization`; output `fmap` `[batch, F, height/8, width/8]` f32 with
//! `F` fixed in the manifest. The features are not normalised: DROID-SLAM divides each map by
//! 4 and correlates them as they are (`droid_slam/modules/corr.py`, `CorrBlock.corr`), a dot
//! product scale of `1/16` whatever `F` is, which [`crate::corr`] applies on the learned path
//! ([`crate::corr::CorrScale::Droid`]).

use super::manifest::{Manifest, Normalization};
use super::session::{NetSession, SessionOptions, TensorInput};
use super::tensor::{NET_STRIDE, RGB_CHANNELS, chw_to_hwc, net_input_size, push_image_chw};
use super::{NetError, Tensor};
use crate::features::FeatureMap;
use image::RgbImage;

/// The manifest name of the feature encoder.
pub const FNET_MODEL: &str = "droid_fnet";

/// Feature maps of a batch, channel-first `[batch, dim, height, width]`.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureMaps {
    /// Images in the batch.
    pub batch: usize,
    /// Feature dimension `F`.
    pub dim: usize,
    /// Grid rows (input height / 8).
    pub height: usize,
    /// Grid columns (input width / 8).
    pub width: usize,
    /// `batch · dim · height · width` values.
    pub data: Vec<f32>,
}

impl FeatureMaps {
    /// Item `b` as densa's channel-last [`FeatureMap`].
    pub fn feature_map(&self, b: usize) -> Option<FeatureMap> {
        let n = self.dim * self.height * self.width;
        let item = self.data.get(b * n..(b + 1) * n)?;
        Some(FeatureMap {
            height: self.height,
            width: self.width,
            dim: self.dim,
            data: chw_to_hwc(item, self.dim, self.height, self.width),
        })
    }
}

/// Checks that a 4-D NCHW output has `channels` channels and the grid of the input.
pub(crate) fn check_grid(
    model: &str,
    name: &str,
    t: &Tensor,
    batch: usize,
    channels: usize,
    grid: (usize, usize),
) -> Result<(), NetError> {
    let expected = [batch, channels, grid.1, grid.0];
    if t.shape != expected {
        return Err(NetError::Tensor {
            model: model.into(),
            message: format!(
                "output `{name}` has shape {:?}, expected {expected:?}",
                t.shape
            ),
        });
    }
    Ok(())
}

/// The channel count a manifest spec fixes at `axis`.
pub(crate) fn fixed_dim(
    session: &NetSession,
    output: bool,
    index: usize,
    axis: usize,
) -> Result<usize, NetError> {
    let entry = session.entry();
    let specs = if output {
        &entry.outputs
    } else {
        &entry.inputs
    };
    specs
        .get(index)
        .and_then(|s| s.shape.get(axis))
        .and_then(|d| d.fixed())
        .ok_or_else(|| NetError::Tensor {
            model: entry.name.clone(),
            message: format!(
                "the manifest must fix dimension {axis} of {} {index}",
                if output { "output" } else { "input" }
            ),
        })
}

/// Images → normalised NCHW batch and its size (cropped to multiples of 8).
pub(crate) fn image_batch(
    model: &str,
    images: &[&RgbImage],
    norm: &Normalization,
) -> Result<(Vec<f32>, (usize, usize)), NetError> {
    let Some(first) = images.first() else {
        return Err(NetError::Tensor {
            model: model.into(),
            message: "no images given".into(),
        });
    };
    let size = net_input_size(first.width(), first.height());
    if size.0 < NET_STRIDE || size.1 < NET_STRIDE {
        return Err(NetError::Tensor {
            model: model.into(),
            message: format!(
                "image of {}x{} is smaller than one {NET_STRIDE}x{NET_STRIDE} cell",
                first.width(),
                first.height()
            ),
        });
    }
    let mut data = Vec::with_capacity(images.len() * RGB_CHANNELS * size.0 * size.1);
    for img in images {
        if net_input_size(img.width(), img.height()) != size {
            return Err(NetError::Tensor {
                model: model.into(),
                message: format!(
                    "images of one batch must have the same size: {}x{} and {}x{}",
                    first.width(),
                    first.height(),
                    img.width(),
                    img.height()
                ),
            });
        }
        push_image_chw(img, size, norm, &mut data)?;
    }
    Ok((data, size))
}

/// The normalisation of an image model (an error when the manifest has none).
pub(crate) fn normalization(session: &NetSession) -> Result<Normalization, NetError> {
    session
        .entry()
        .normalization
        .clone()
        .ok_or_else(|| NetError::Tensor {
            model: session.entry().name.clone(),
            message: "the manifest entry needs a [model.normalization] table".into(),
        })
}

/// The feature encoder.
#[derive(Debug)]
pub struct FeatureNet {
    session: NetSession,
    norm: Normalization,
    dim: usize,
}

impl FeatureNet {
    /// Opens [`FNET_MODEL`] from `manifest`.
    pub fn open(manifest: &Manifest, options: &SessionOptions) -> Result<Self, NetError> {
        Self::from_session(NetSession::open(manifest, FNET_MODEL, options)?)
    }

    /// Wraps an open session (checks the manifest fixes `F` and gives a normalisation).
    pub fn from_session(session: NetSession) -> Result<Self, NetError> {
        let dim = fixed_dim(&session, true, 0, 1)?;
        let norm = normalization(&session)?;
        Ok(Self { session, norm, dim })
    }

    /// Feature dimension `F`.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Runs on already normalised `[batch, 3, H, W]` values.
    pub fn run_normalized(
        &mut self,
        batch: usize,
        size: (usize, usize),
        data: &[f32],
    ) -> Result<FeatureMaps, NetError> {
        let shape = [batch, RGB_CHANNELS, size.1, size.0];
        let out = self.session.run(&[TensorInput::F32 {
            shape: &shape,
            data,
        }])?;
        let grid = (size.0 / NET_STRIDE, size.1 / NET_STRIDE);
        let fmap = out.into_iter().next().ok_or_else(|| NetError::Tensor {
            model: FNET_MODEL.into(),
            message: "no output".into(),
        })?;
        check_grid(FNET_MODEL, "fmap", &fmap, batch, self.dim, grid)?;
        Ok(FeatureMaps {
            batch,
            dim: self.dim,
            height: grid.1,
            width: grid.0,
            data: fmap.data,
        })
    }

    /// Features of a batch of same-size RGB images (cropped to multiples of 8).
    pub fn run(&mut self, images: &[&RgbImage]) -> Result<FeatureMaps, NetError> {
        let (data, size) = image_batch(FNET_MODEL, images, &self.norm)?;
        self.run_normalized(images.len(), size, &data)
    }

    /// The features of one image as densa's channel-last map.
    pub fn feature_map(&mut self, image: &RgbImage) -> Result<FeatureMap, NetError> {
        let maps = self.run(&[image])?;
        maps.feature_map(0).ok_or_else(|| NetError::Tensor {
            model: FNET_MODEL.into(),
            message: "empty output".into(),
        })
    }
}
