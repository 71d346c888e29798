//! Frame preparation: what the system makes of an input frame before tracking it
//! ([`FrameData`]): luma at input resolution, features on the 1/`s` grid (the weight-free
//! descriptor, or fnet's with the learned operator, which also runs cnet), the right image's
//! (stereo), and the sensor's inverse depth per grid cell (RGB-D).
//!
//! # Grid depths
//! A cell's inverse depth is `1 / median` of its valid depths when more than half of its
//! pixels have one and they spread over less than a tenth of the median (else 0, left to the
//! BA: holes and depth edges), [`crate::geometry::cell_stats`].
//!
//! # Depth time offset
//! TUM's Kinect depth is captured up to 20 ms away from its image; with
//! [`SystemTuning::depth_time_sync`](crate::config::SystemTuning::depth_time_sync) the depth
//! map is first moved to the image time ([`warp_depth`]) with the constant-velocity motion
//! `exp(−(t_d − t)/Δt · log V)`, `V` the last frame-to-frame motion over `Δt`.
//!
//! # Preparing the next frame ahead
//! [`Preparer`] keeps at most one frame prepared ahead of its turn ([`Ahead`]): the next
//! frame, rectified with the angular velocity its turn will predict, is prepared on another
//! worker while the current frame's keyframe, frontend and refill work runs. A [`Prep`] is a
//! snapshot of what preparation reads, so that it can run beside the system.

use super::rolling_shutter;
use super::video::FrameData;
use super::{SlamError, SlamMode};
use crate::features::{FeatureExtractor, FeatureMap};
use crate::geometry::Se3;
use crate::io::Frame;
use crate::update::Luma;
use glam::{DVec2, DVec3};
use image::RgbImage;
use std::sync::Arc;

/// Depth–image time offsets below this are not corrected, seconds.
const DEPTH_SYNC_MIN_SECS: f64 = 1e-6;

/// The learned operator's feature and context networks.
pub(crate) type Encoders = (crate::net::FeatureNet, crate::net::ContextNet);

/// `depth` (captured by a camera with intrinsics `k`) seen from a camera at
/// `image_from_depth`: each valid pixel is back-projected, moved, and splatted to its
/// nearest pixel, the nearest surface winning; pixels nothing lands on are invalid (0).
pub fn warp_depth(
    depth: &crate::io::DepthMap,
    k: &crate::geometry::Intrinsics,
    image_from_depth: &Se3,
) -> crate::io::DepthMap {
    let (w, h) = (depth.width as usize, depth.height as usize);
    let mut out = crate::io::DepthMap::zeros(depth.width, depth.height);
    for y in 0..h {
        for x in 0..w {
            let z = depth.data[y * w + x];
            if !(z.is_finite() && z > 0.0) {
                continue;
            }
            let p = k.backproject(DVec2::new(x as f64, y as f64), 1.0 / z as f64, None, None);
            let q = image_from_depth.act(p);
            if q.z <= 0.0 {
                continue;
            }
            let uv = k.proj(q, None);
            let (u, v) = (uv.x.round(), uv.y.round());
            if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
                continue;
            }
            let c = v as usize * w + u as usize;
            let zq = q.z as f32;
            if out.data[c] == 0.0 || zq < out.data[c] {
                out.data[c] = zq;
            }
        }
    }
    out
}

/// Inverse depth per cell of a stride-`s` grid `gw x gh` over `depth` (see the module docs).
pub fn grid_disp(depth: &crate::io::DepthMap, s: usize, gw: usize, gh: usize) -> Vec<f64> {
    crate::geometry::cell_stats(
        &depth.data,
        depth.width as usize,
        depth.height as usize,
        s,
        gw,
        gh,
        |d| d.is_finite() && d > 0.0,
    )
    .into_iter()
    .map(|cell| match cell {
        // Cells that straddle a depth edge are left to the BA.
        Some(c) if f64::from(c.max) - f64::from(c.min) < 0.1 * f64::from(c.median) => {
            1.0 / f64::from(c.median)
        }
        _ => 0.0,
    })
    .collect()
}

/// What preparing a frame ([`Prep::prepare`]) reads from the system: a snapshot, so that the
/// next frame can be prepared while the current one is still being processed.
#[derive(Clone)]
pub(crate) struct Prep {
    pub extractor: Arc<FeatureExtractor>,
    pub mode: SlamMode,
    pub stride: usize,
    pub gw: usize,
    pub gh: usize,
    /// The last frame-to-frame motion and the time it spans, when the depth map is moved to
    /// the image time.
    pub depth_sync: Option<(Se3, f64)>,
}

impl Prep {
    /// `frame` rectified for a rolling shutter with `omega` when one is given (else used as
    /// it is: `None` comes back for the frame), and [`Self::prepare`]'s data for it.
    pub fn rectify_and_prepare(
        &self,
        frame: &Frame,
        omega: Option<DVec3>,
        encoders: Option<&mut Encoders>,
    ) -> Result<(Option<Frame>, FrameData), SlamError> {
        let rectified = omega.map(|w| rolling_shutter::rectify_frame(frame, w));
        let data = self.prepare(rectified.as_ref().unwrap_or(frame), encoders)?;
        Ok((rectified, data))
    }

    /// Features of one image: fnet's with the learned operator, else the weight-free ones.
    fn features_of(
        &self,
        encoders: &mut Option<&mut Encoders>,
        image: &RgbImage,
        luma: &Luma,
    ) -> Result<FeatureMap, SlamError> {
        match encoders {
            Some((fnet, _)) => Ok(fnet.feature_map(image)?),
            None => Ok(self
                .extractor
                .extract_luma(luma.width, luma.height, &luma.data)?),
        }
    }

    /// `frame`'s luma, features (from fnet when `encoders` are given, else the weight-free
    /// extractor), cnet context, right image and sensor depths on the grid.
    pub fn prepare(
        &self,
        frame: &Frame,
        mut encoders: Option<&mut Encoders>,
    ) -> Result<FrameData, SlamError> {
        let luma = Luma::from_rgb(&frame.image);
        let features = self.features_of(&mut encoders, &frame.image, &luma)?;
        // cnet runs on every frame: whether it becomes a keyframe is known only after
        // tracking (DROID-SLAM runs it on admitted frames only).
        let context = match &mut encoders {
            Some((_, cnet)) => Some(cnet.run(&[&frame.image])?),
            None => None,
        };
        let right = match (self.mode, &frame.right) {
            (SlamMode::Stereo, Some(img)) => {
                let l = Luma::from_rgb(img);
                let f = self.features_of(&mut encoders, img, &l)?;
                Some((l, Arc::new(f)))
            }
            (SlamMode::Stereo, None) => {
                return Err(SlamError::Input(format!(
                    "frame {}: stereo mode needs the right image",
                    frame.index
                )));
            }
            _ => None,
        };
        let sensor_disp = match (self.mode, &frame.depth_m) {
            (SlamMode::Rgbd, Some(d)) => match self.depth_to_image_time(frame) {
                Some(image_from_depth) => {
                    Some(self.grid_disp(&warp_depth(d, &frame.intrinsics, &image_from_depth)))
                }
                None => Some(self.grid_disp(d)),
            },
            (SlamMode::Rgbd, None) => {
                return Err(SlamError::Input(format!(
                    "frame {}: rgbd mode needs a depth image",
                    frame.index
                )));
            }
            _ => None,
        };
        Ok(FrameData {
            tstamp_secs: frame.tstamp_secs,
            frame_id: frame.index as u64,
            context,
            luma,
            features: Arc::new(features),
            right,
            sensor_disp,
        })
    }

    /// The motion from `frame`'s depth capture time to its image time under the
    /// constant-velocity estimate (see the module docs); `None` when there is nothing to
    /// correct (the same time, no velocity yet, or the correction off).
    fn depth_to_image_time(&self, frame: &Frame) -> Option<Se3> {
        let td = frame.depth_tstamp_secs?;
        let (velocity, dt) = self.depth_sync?;
        let offset = td - frame.tstamp_secs;
        if offset.abs() < DEPTH_SYNC_MIN_SECS {
            return None;
        }
        let xi = velocity.log().map(|v| -v * offset / dt);
        Some(Se3::exp(&xi))
    }

    /// Inverse depth per grid cell ([`grid_disp`]).
    pub fn grid_disp(&self, depth: &crate::io::DepthMap) -> Vec<f64> {
        grid_disp(depth, self.stride, self.gw, self.gh)
    }
}

/// A frame rectified and prepared ahead of its turn.
pub(crate) struct Ahead {
    /// The frame's index ([`Frame::index`]).
    pub index: usize,
    /// The angular velocity it was rectified with (the prediction its turn would use).
    pub omega: DVec3,
    /// The rectified frame (`None`: not a rolling-shutter frame, used as it is) and its
    /// data ([`Prep::rectify_and_prepare`]).
    pub prepared: Result<(Option<Frame>, FrameData), SlamError>,
    /// Seconds it took (feature work, concurrent with the previous frame's).
    pub secs: f64,
}

/// The frame-preparation stage: the feature extractor, the learned operator's encoders, and
/// the frame prepared ahead.
pub(crate) struct Preparer {
    pub extractor: Arc<FeatureExtractor>,
    /// fnet and cnet when the learned operator runs (features then come from fnet).
    pub encoders: Option<Encoders>,
    /// The next frame, rectified and prepared while the last one was finished.
    pub ahead: Option<Ahead>,
}

impl Preparer {
    /// Dimension of the correlated features (fnet's with the learned operator).
    pub fn feature_dim(&self) -> usize {
        match &self.encoders {
            Some((fnet, _)) => fnet.dim(),
            None => self.extractor.config().dim,
        }
    }

    /// The prepared frame for `frame` when one was made ahead with angular velocity `omega`
    /// (else `None`: it is prepared in turn).
    pub fn take_ahead(&mut self, frame: &Frame, omega: DVec3) -> Option<Ahead> {
        self.ahead
            .take()
            .filter(|a| a.index == frame.index && a.omega == omega)
    }
}
