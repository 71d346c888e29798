//! DROID-SLAM's update operator (DROID-SLAM §3.2): one ConvGRU step per edge, with the
//! pooling across edges that share a source frame inside the model.
//!
//! Manifest contract (`droid_update`), `E` edges on an `h × w` grid, all channel-first:
//! - inputs: `net` `[E, Hd, h, w]` hidden state; `inp` `[E, Ci, h, w]` context of the edge's
//!   source frame; `corr` `[E, L(2r+1)², h, w]` correlation features (channel order of
//!   [`crate::corr`], DROID's); `flow` `[E, 4, h, w]` motion features
//!   `[coords − grid; target − coords]` clamped to ±64 grid px; `ii` `[E]` i64 source-frame
//!   ids (any integers: only equality matters).
//! - outputs: `net_out` `[E, Hd, h, w]` new hidden state; `delta` `[E, h, w, 2]` flow
//!   revision (grid px, x then y); `weight` `[E, h, w, 2]` confidence in (0, 1) (sigmoid);
//!   `eta` `[E, h, w]` inverse-depth damping `0.01 · softplus(·) > 0`; `upmask`
//!   `[E, 576, h, w]` the convex-upsampling logits (8·8 sub-pixels × 3·3 neighbours).
//!
//! ## Pooling across edges (GraphAgg)
//! DROID averages a convolution of the hidden state over the edges with the same source
//! frame `ii` (a scatter-mean) and predicts `eta` and `upmask` once per frame. The exported
//! graph does the same with a dense `[E, E]` averaging matrix
//! `A[a, b] = [ii_a = ii_b] / #{c : ii_c = ii_a}`, so every edge gets its frame's values:
//! edges with the same `ii` have identical `eta` and `upmask` (checked in
//! `tests/net_fixture.rs`), and a frame's value depends only on its own edges.

use super::fnet::fixed_dim;
use super::manifest::Manifest;
use super::session::{NetSession, SessionOptions, TensorInput};
use super::{NetError, Tensor};

/// The manifest name of the update operator.
pub const UPDATE_MODEL: &str = "droid_update";
/// Channels of the motion input: `coords − grid` and `target − coords`, `(x, y)` each.
pub const FLOW_CHANNELS: usize = 4;
/// Channels of the upsampling mask (8 · 8 sub-pixels × 3 · 3 neighbours).
pub const UPMASK_CHANNELS: usize = 8 * 8 * 9;

/// Inputs of one update call (see the module docs for shapes).
#[derive(Clone, Copy, Debug)]
pub struct UpdateNetInput<'a> {
    /// Edges `E`.
    pub edges: usize,
    /// Grid rows `h`.
    pub height: usize,
    /// Grid columns `w`.
    pub width: usize,
    /// `[E, Hd, h, w]`.
    pub net: &'a [f32],
    /// `[E, Ci, h, w]`.
    pub inp: &'a [f32],
    /// `[E, C, h, w]`.
    pub corr: &'a [f32],
    /// `[E, 4, h, w]`.
    pub flow: &'a [f32],
    /// `[E]` source-frame ids.
    pub ii: &'a [i64],
}

/// Outputs of one update call (see the module docs for shapes and ranges).
#[derive(Clone, Debug, PartialEq)]
pub struct UpdateOutput {
    /// `[E, Hd, h, w]` new hidden state.
    pub net: Vec<f32>,
    /// `[E, h, w, 2]` flow revision, grid px.
    pub delta: Vec<f32>,
    /// `[E, h, w, 2]` confidence in (0, 1).
    pub weight: Vec<f32>,
    /// `[E, h, w]` damping.
    pub eta: Vec<f32>,
    /// `[E, 576, h, w]` upsampling logits.
    pub upmask: Vec<f32>,
}

/// The update operator network.
#[derive(Debug)]
pub struct UpdateNet {
    session: NetSession,
    hidden_dim: usize,
    context_dim: usize,
    corr_channels: usize,
}

impl UpdateNet {
    /// Opens [`UPDATE_MODEL`] from `manifest`.
    pub fn open(manifest: &Manifest, options: &SessionOptions) -> Result<Self, NetError> {
        Self::from_session(NetSession::open(manifest, UPDATE_MODEL, options)?)
    }

    /// Wraps an open session (the manifest must fix `Hd`, `Ci` and `C`).
    pub fn from_session(session: NetSession) -> Result<Self, NetError> {
        Ok(Self {
            hidden_dim: fixed_dim(&session, false, 0, 1)?,
            context_dim: fixed_dim(&session, false, 1, 1)?,
            corr_channels: fixed_dim(&session, false, 2, 1)?,
            session,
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

    /// Correlation channels `C = L(2r+1)²` the model expects.
    pub fn corr_channels(&self) -> usize {
        self.corr_channels
    }

    /// One update step.
    pub fn run(&mut self, x: &UpdateNetInput<'_>) -> Result<UpdateOutput, NetError> {
        let (e, h, w) = (x.edges, x.height, x.width);
        let grid = |c: usize| [e, c, h, w];
        let (s_net, s_inp, s_corr, s_flow) = (
            grid(self.hidden_dim),
            grid(self.context_dim),
            grid(self.corr_channels),
            grid(FLOW_CHANNELS),
        );
        let s_ii = [e];
        let out = self.session.run(&[
            TensorInput::F32 {
                shape: &s_net,
                data: x.net,
            },
            TensorInput::F32 {
                shape: &s_inp,
                data: x.inp,
            },
            TensorInput::F32 {
                shape: &s_corr,
                data: x.corr,
            },
            TensorInput::F32 {
                shape: &s_flow,
                data: x.flow,
            },
            TensorInput::I64 {
                shape: &s_ii,
                data: x.ii,
            },
        ])?;
        let expected: [Vec<usize>; 5] = [
            vec![e, self.hidden_dim, h, w],
            vec![e, h, w, 2],
            vec![e, h, w, 2],
            vec![e, h, w],
            vec![e, UPMASK_CHANNELS, h, w],
        ];
        if out.len() != expected.len() {
            return Err(NetError::Tensor {
                model: UPDATE_MODEL.into(),
                message: format!("{} outputs, expected 5", out.len()),
            });
        }
        for (t, shape) in out.iter().zip(&expected) {
            if &t.shape != shape {
                return Err(NetError::Tensor {
                    model: UPDATE_MODEL.into(),
                    message: format!("an output has shape {:?}, expected {shape:?}", t.shape),
                });
            }
        }
        let mut it = out.into_iter().map(|t: Tensor| t.data);
        let mut next = || it.next().unwrap_or_default();
        Ok(UpdateOutput {
            net: next(),
            delta: next(),
            weight: next(),
            eta: next(),
            upmask: next(),
        })
    }
}
