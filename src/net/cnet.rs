//! DROID-SLAM's context encoder `cnet` (DROID-SLAM §3.1, "context features"): an RGB image to
//! the initial ConvGRU hidden state `net = tanh(·)` and the context input `inp = relu(·)` at
//! 1/8 resolution. Both are computed once per keyframe and reused by every edge leaving it.
//!
//! Manifest contract (`droid_cnet`): input `image` `[batch, 3, height, width]` f32
//! (normalised like fnet); outputs `net` `[batch, Hd, height/8, width/8]` and `inp`
//! `[batch, Ci, height/8, width/8]`, with `Hd` and `Ci` fixed in the manifest.

use super::fnet::{check_grid, fixed_dim, image_batch, normalization};
use super::manifest::{Manifest, Normalization};
use super::session::{NetSession, SessionOptions, TensorInput};
use super::tensor::{NET_STRIDE, RGB_CHANNELS};
use super::{NetError, Tensor};
use image::RgbImage;

/// The manifest name of the context encoder.
pub const CNET_MODEL: &str = "droid_cnet";

/// Context of a batch, channel-first.
#[derive(Clone, Debug, PartialEq)]
pub struct ContextMaps {
    /// Images in the batch.
    pub batch: usize,
    /// Hidden-state channels `Hd`.
    pub hidden_dim: usize,
    /// Context channels `Ci`.
    pub context_dim: usize,
    /// Grid rows.
    pub height: usize,
    /// Grid columns.
    pub width: usize,
    /// `[batch, Hd, height, width]` initial hidden state (tanh).
    pub net: Vec<f32>,
    /// `[batch, Ci, height, width]` context input (relu).
    pub inp: Vec<f32>,
}

impl ContextMaps {
    /// Item `b`'s hidden state `[Hd, h, w]`.
    pub fn net_of(&self, b: usize) -> Option<&[f32]> {
        let n = self.hidden_dim * self.height * self.width;
        self.net.get(b * n..(b + 1) * n)
    }

    /// Item `b`'s context input `[Ci, h, w]`.
    pub fn inp_of(&self, b: usize) -> Option<&[f32]> {
        let n = self.context_dim * self.height * self.width;
        self.inp.get(b * n..(b + 1) * n)
    }

    /// Bytes held.
    pub fn memory_bytes(&self) -> usize {
        (self.net.len() + self.inp.len()) * std::mem::size_of::<f32>()
    }
}

/// The context encoder.
#[derive(Debug)]
pub struct ContextNet {
    session: NetSession,
    norm: Normalization,
    hidden_dim: usize,
    context_dim: usize,
}

impl ContextNet {
    /// Opens [`CNET_MODEL`] from `manifest`.
    pub fn open(manifest: &Manifest, options: &SessionOptions) -> Result<Self, NetError> {
        Self::from_session(NetSession::open(manifest, CNET_MODEL, options)?)
    }

    /// Wraps an open session.
    pub fn from_session(session: NetSession) -> Result<Self, NetError> {
        let hidden_dim = fixed_dim(&session, true, 0, 1)?;
        let context_dim = fixed_dim(&session, true, 1, 1)?;
        let norm = normalization(&session)?;
        Ok(Self {
            session,
            norm,
            hidden_dim,
            context_dim,
        })
    }

    /// `Hd`.
    pub fn hidden_dim(&self) -> usize {
        self.hidden_dim
    }

    /// `Ci`.
    pub fn context_dim(&self) -> usize {
        self.context_dim
    }

    /// Runs on already normalised `[batch, 3, H, W]` values.
    pub fn run_normalized(
        &mut self,
        batch: usize,
        size: (usize, usize),
        data: &[f32],
    ) -> Result<ContextMaps, NetError> {
        let shape = [batch, RGB_CHANNELS, size.1, size.0];
        let out = self.session.run(&[TensorInput::F32 {
            shape: &shape,
            data,
        }])?;
        let grid = (size.0 / NET_STRIDE, size.1 / NET_STRIDE);
        let mut it = out.into_iter();
        let (Some(net), Some(inp)) = (it.next(), it.next()) else {
            return Err(NetError::Tensor {
                model: CNET_MODEL.into(),
                message: "expected two outputs (net, inp)".into(),
            });
        };
        check_grid(CNET_MODEL, "net", &net, batch, self.hidden_dim, grid)?;
        check_grid(CNET_MODEL, "inp", &inp, batch, self.context_dim, grid)?;
        let (Tensor { data: net, .. }, Tensor { data: inp, .. }) = (net, inp);
        Ok(ContextMaps {
            batch,
            hidden_dim: self.hidden_dim,
            context_dim: self.context_dim,
            height: grid.1,
            width: grid.0,
            net,
            inp,
        })
    }

    /// Context of a batch of same-size RGB images (cropped to multiples of 8).
    pub fn run(&mut self, images: &[&RgbImage]) -> Result<ContextMaps, NetError> {
        let (data, size) = image_batch(CNET_MODEL, images, &self.norm)?;
        self.run_normalized(images.len(), size, &data)
    }
}
