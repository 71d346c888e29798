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
//!
//! ## Convex upsampling
//! [`convex_upsample`] is DROID-SLAM's `cvx_upsample` (`droid_slam/droid_net.py`, used by
//! `upsample_disp` and `DepthVideo.upsample`): sub-pixel `(a, b)` of cell `(x, y)` of the
//! `8h × 8w` output is a convex combination of the cell's 3 × 3 neighbourhood (zero outside
//! the grid), the weights a softmax over the 9 logits
//! `upmask[k·64 + a·8 + b, y, x]`, `k = 3·(dy + 1) + (dx + 1)`:
//!
//! ```text
//! up(8y + a, 8x + b) = Σ_k softmax_k(upmask[k·64 + a·8 + b, y, x]) · data(y + dy_k, x + dx_k)
//! ```
//!
//! densa's system keeps depth at 1/8 resolution and does not call it (DROID-SLAM upsamples
//! only with `--upsample`, into `disps_up` beside the disparities its BA works on).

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

/// Side of the sub-pixel block one grid cell upsamples to.
pub const UPSAMPLE_FACTOR: usize = 8;

/// DROID-SLAM's convex upsampling (see the module docs) of one `h × w` grid `data` with its
/// mask `[576, h, w]` (one edge's `upmask`): `8h × 8w` values, row-major. None when a length
/// does not match.
pub fn convex_upsample(data: &[f32], mask: &[f32], h: usize, w: usize) -> Option<Vec<f32>> {
    let hw = h.checked_mul(w)?;
    if data.len() != hw || mask.len() != UPMASK_CHANNELS.checked_mul(hw)? {
        return None;
    }
    const F: usize = UPSAMPLE_FACTOR;
    let (ow, sub) = (w * F, F * F);
    let mut out = vec![0.0f32; hw * sub];
    for y in 0..h {
        for x in 0..w {
            let neighbour = |k: usize| {
                let (yy, xx) = ((y + k / 3).checked_sub(1), (x + k % 3).checked_sub(1));
                match (yy, xx) {
                    (Some(yy), Some(xx)) if yy < h && xx < w => data[yy * w + xx],
                    _ => 0.0,
                }
            };
            let values: [f32; 9] = std::array::from_fn(neighbour);
            for a in 0..F {
                for b in 0..F {
                    let logit = |k: usize| mask[(k * sub + a * F + b) * hw + y * w + x];
                    let peak = (0..9).map(logit).fold(f32::NEG_INFINITY, f32::max);
                    let (mut num, mut den) = (0.0f32, 0.0f32);
                    for (k, v) in values.iter().enumerate() {
                        let e = (logit(k) - peak).exp();
                        num += e * v;
                        den += e;
                    }
                    out[(y * F + a) * ow + x * F + b] = num / den;
                }
            }
        }
    }
    Some(out)
}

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

#[cfg(test)]
mod tests {
    use super::*;

    /// A mask whose logit `k` dominates for every sub-pixel of every cell.
    fn one_hot(k: usize, hw: usize) -> Vec<f32> {
        let mut m = vec![0.0f32; UPMASK_CHANNELS * hw];
        for s in 0..64 {
            m[(k * 64 + s) * hw..(k * 64 + s + 1) * hw].fill(80.0);
        }
        m
    }

    #[test]
    fn convex_upsampling_picks_the_dominant_neighbour_and_keeps_constants() {
        let (h, w) = (3, 4);
        let data: Vec<f32> = (0..h * w).map(|v| v as f32 + 1.0).collect();
        // Logit 4 (the cell itself): nearest-neighbour upsampling.
        let up = convex_upsample(&data, &one_hot(4, h * w), h, w).unwrap();
        for (i, v) in up.iter().enumerate() {
            let (yy, xx) = (i / (8 * w), i % (8 * w));
            assert!((v - data[(yy / 8) * w + xx / 8]).abs() < 1e-6);
        }
        // Logit 0 is the up-left neighbour (dy = dx = -1), 0 outside the grid.
        let up = convex_upsample(&data, &one_hot(0, h * w), h, w).unwrap();
        let at = |y: usize, x: usize| up[(8 * y + 3) * 8 * w + 8 * x + 5];
        assert!(at(0, 2).abs() < 1e-6);
        assert!(at(2, 0).abs() < 1e-6);
        assert!((at(2, 3) - data[w + 2]).abs() < 1e-6);
        // Equal logits average the 3x3 neighbourhood.
        let up = convex_upsample(&data, &vec![0.0; UPMASK_CHANNELS * h * w], h, w).unwrap();
        let mean: f32 = [0, 1, 2, w, w + 1, w + 2, 2 * w, 2 * w + 1, 2 * w + 2]
            .iter()
            .map(|&i| data[i])
            .sum::<f32>()
            / 9.0;
        assert!((up[(8 + 4) * 8 * w + 8 + 4] - mean).abs() < 1e-6);
        // A lone cell (its neighbours are padding) keeps its softmax share, sub-pixel by
        // sub-pixel.
        let mask: Vec<f32> = (0..UPMASK_CHANNELS)
            .map(|k| (k % 13) as f32 - 6.0)
            .collect();
        let up = convex_upsample(&[2.5], &mask, 1, 1).unwrap();
        for (s, v) in up.iter().enumerate() {
            let logits: Vec<f32> = (0..9).map(|k| mask[k * 64 + s]).collect();
            let m = logits.iter().cloned().fold(f32::MIN, f32::max);
            let den: f32 = logits.iter().map(|l| (l - m).exp()).sum();
            let centre = (logits[4] - m).exp() / den;
            assert!((v - 2.5 * centre).abs() < 1e-5, "sub-pixel {s}");
        }
        assert!(convex_upsample(&data, &[0.0; 3], h, w).is_none());
    }
}
