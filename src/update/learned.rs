//! The learned update operator: DROID-SLAM's ConvGRU (DROID-SLAM §3.2) from ONNX
//! ([`crate::net::update`]), behind the same [`UpdateOperator`] trait as the weight-free one.
//!
//! ## State
//! Per edge, keyed by `(source_id, target_id, target_right)` of [`EdgeFrames`]:
//! - the ConvGRU hidden state `net_ij` `[Hd, h, w]`, initialised from cnet's `net` of the
//!   source frame (DROID: `self.net = video.nets[ii]` when a factor is added);
//! - the previous target `p*_ij = coords + delta` `[h, w, 2]`, initialised to the current
//!   reprojection (DROID's `target` at `add_factors`).
//!
//! An edge not seen for [`MAX_STALE_CALLS`] calls is forgotten (DROID drops factors when they
//! leave the window); a later call starts it afresh. The map is a `BTreeMap`, so runs are
//! deterministic.
//!
//! ## One call, per edge `(i, j)` and grid pixel `p = (x, y)`
//! - `inp` = cnet's context of frame `i`;
//! - `corr` = the correlation features at `coords` (`UpdateInput::corr`, DROID's channel
//!   order), transposed to channel-first; the system must correlate **fnet** features (see
//!   `slam`), since the weights were trained on them, at DROID's scale `1/16`
//!   ([`UpdateOperator::corr_scale`], [`crate::corr::CorrScale::Droid`]), with DROID's
//!   4 levels and radius 3 (the model's 196 correlation channels admit no other pair);
//! - `flow` = `[coords − p; p*_prev − coords]`, clamped to ±[`FLOW_CLAMP_PX`] (DROID's `motn`
//!   in `factor_graph.py`, `FactorGraph.update`: `torch.cat([coords1 - self.coords0,
//!   self.target - coords1], dim=-1)` then `.clamp(-64.0, 64.0)`), with `p` the grid pixel
//!   centre (DROID's `coords_grid`: the top-left centre at (0, 0), as densa's convention);
//! - `ii` = `source_id`, so the model's GraphAgg pools the edges leaving one frame.
//!
//! Outputs: `delta` (revision, grid px), `weight = sigmoid(·)` (0 where the reprojection is
//! invalid, so BA ignores those pixels, as the weight-free operator does), and the damping
//! `η = 0.2 · eta + 1e-7` ([`DROID_DAMPING_SCALE`], [`DROID_DAMPING_EPS`]) that DROID hands
//! its BA (`FactorGraph.update`: `damping = .2 * self.damping[torch.unique(ii)] + EP`),
//! the same for all edges of one source frame (the system averages it per frame, which the
//! affine map commutes with). The upsampling mask `upmask` is exported and checked but not
//! used: densa keeps depth at 1/8 resolution, as DROID-SLAM does unless run with
//! `--upsample` (its `FactorGraph(upsample=False)` default; with it, `DepthVideo.upsample`
//! stores convex-upsampled disparities `disps_up` beside the 1/8-resolution ones its BA
//! works on). [`crate::net::update::convex_upsample`] is that step, for a caller that keeps
//! the masks (576 values per grid cell and keyframe).

use super::{EdgeFrames, UpdateError, UpdateInput, UpdateOperator, UpdateOutput, check_len};
use crate::net::session::{ExecutionProvider, SessionOptions};
use crate::net::update::{FLOW_CHANNELS, UpdateNet, UpdateNetInput};
use crate::net::{ContextMaps, Manifest};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// DROID-SLAM clamps the motion features to ±64 grid pixels (`factor_graph.py`).
pub const FLOW_CLAMP_PX: f32 = 64.0;
/// DROID-SLAM scales the network's damping by 0.2 before its BA (`factor_graph.py`,
/// `FactorGraph.update` and `update_lowmem`).
pub const DROID_DAMPING_SCALE: f32 = 0.2;
/// DROID-SLAM adds `EP = 1e-7` to the scaled damping (`FactorGraph.update(..., EP=1e-7)`).
pub const DROID_DAMPING_EPS: f32 = 1e-7;
/// Calls after which an edge's state is forgotten when it is not used.
pub const MAX_STALE_CALLS: u64 = 64;
const NAME: &str = "learned";

/// Which update operator the system runs.
#[derive(
    Clone,
    Copy,
    Debug,
    Default,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum OperatorKind {
    /// The weight-free operator ([`super::ClassicalOperator`]) on the weight-free descriptor.
    #[default]
    Classical,
    /// DROID-SLAM's networks from ONNX: fnet features, cnet context, the ConvGRU update.
    Learned,
}

impl std::str::FromStr for OperatorKind {
    type Err = UpdateError;
    fn from_str(s: &str) -> Result<Self, UpdateError> {
        match s.trim().to_ascii_lowercase().as_str() {
            "classical" => Ok(Self::Classical),
            "learned" => Ok(Self::Learned),
            _ => Err(UpdateError::Config {
                field: "update.operator",
                expected: "classical or learned",
                value: s.into(),
            }),
        }
    }
}

/// The `[update]` section of the configuration.
#[derive(
    Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize, schemars::JsonSchema,
)]
#[serde(default, deny_unknown_fields)]
pub struct UpdateSettings {
    /// Which operator (default classical).
    pub operator: OperatorKind,
    /// The weights folder of the learned operator: `manifest.toml` with `droid_fnet`,
    /// `droid_cnet` and `droid_update`, and their ONNX files.
    pub weights: Option<PathBuf>,
    /// ONNX Runtime execution provider (default cpu; see [`crate::net::session`]).
    pub provider: ExecutionProvider,
    /// ONNX Runtime intra-op threads (default: ONNX Runtime's choice).
    pub threads: Option<usize>,
}

impl UpdateSettings {
    /// The session options these settings ask for.
    pub fn session_options(&self) -> SessionOptions {
        SessionOptions {
            provider: self.provider,
            intra_threads: self.threads,
        }
    }

    /// The weights manifest of the learned operator (an error when none is set).
    pub fn manifest(&self) -> Result<Manifest, UpdateError> {
        let dir = self.weights.as_ref().ok_or_else(|| UpdateError::Missing {
            operator: NAME,
            message: "the learned operator needs a weights folder (--weights DIR or \
                      update.weights)"
                .into(),
        })?;
        Ok(Manifest::load(dir)?)
    }
}

#[derive(Clone, Debug)]
struct EdgeState {
    hidden: Vec<f32>,
    target: Vec<f32>,
    last_used: u64,
}

/// DROID-SLAM's learned operator (see the module docs).
#[derive(Debug)]
pub struct LearnedOperator {
    net: UpdateNet,
    states: BTreeMap<(u64, u64, bool), EdgeState>,
    calls: u64,
}

impl LearnedOperator {
    /// The operator around an opened update network.
    pub fn new(net: UpdateNet) -> Self {
        Self {
            net,
            states: BTreeMap::new(),
            calls: 0,
        }
    }

    /// Edges with a hidden state now.
    pub fn live_edges(&self) -> usize {
        self.states.len()
    }

    fn context<'a>(
        &self,
        f: &EdgeFrames<'a>,
        h: usize,
        w: usize,
    ) -> Result<&'a ContextMaps, UpdateError> {
        let c = f.context.ok_or_else(|| UpdateError::Missing {
            operator: NAME,
            message: format!("no cnet context for source frame {}", f.source_id),
        })?;
        if c.height != h
            || c.width != w
            || c.hidden_dim != self.net.hidden_dim()
            || c.context_dim != self.net.context_dim()
            || c.batch < 1
        {
            return Err(UpdateError::Missing {
                operator: NAME,
                message: format!(
                    "context of frame {} is [{}+{}, {}, {}], the update needs [{}+{}, {h}, {w}]",
                    f.source_id,
                    c.hidden_dim,
                    c.context_dim,
                    c.height,
                    c.width,
                    self.net.hidden_dim(),
                    self.net.context_dim()
                ),
            });
        }
        Ok(c)
    }
}

impl UpdateOperator for LearnedOperator {
    fn name(&self) -> &str {
        NAME
    }

    fn update(&mut self, input: &UpdateInput<'_>) -> Result<UpdateOutput, UpdateError> {
        let (e, h, w) = (input.edges, input.height, input.width);
        let hw = h * w;
        let c = input.corr_config.channels();
        check_len("corr", input.corr.len(), e * hw * c, "[E, H, W, C]")?;
        check_len("coords", input.coords.len(), e * hw * 2, "[E, H, W, 2]")?;
        check_len("valid", input.valid.len(), e * hw, "[E, H, W]")?;
        if c != self.net.corr_channels() {
            return Err(UpdateError::Config {
                field: "corr.levels / corr.radius",
                expected: "the correlation channels the update model was trained with",
                value: format!("{c} channels, the model takes {}", self.net.corr_channels()),
            });
        }
        let frames = input.edge_frames.ok_or_else(|| UpdateError::Missing {
            operator: NAME,
            message: "the caller gave no edge frame ids".into(),
        })?;
        check_len("edge_frames", frames.len(), e, "[E]")?;
        self.calls += 1;
        let (hd, ci) = (self.net.hidden_dim(), self.net.context_dim());
        let mut net = Vec::with_capacity(e * hd * hw);
        let mut inp = Vec::with_capacity(e * ci * hw);
        let mut corr = vec![0.0f32; e * c * hw];
        let mut flow = vec![0.0f32; e * FLOW_CHANNELS * hw];
        let mut ii = Vec::with_capacity(e);
        let clamp = |v: f32| v.clamp(-FLOW_CLAMP_PX, FLOW_CLAMP_PX);
        for (k, f) in frames.iter().enumerate() {
            let ctx = self.context(f, h, w)?;
            let coords = &input.coords[k * hw * 2..(k + 1) * hw * 2];
            let key = (f.source_id, f.target_id, f.target_right);
            let calls = self.calls;
            let state = self.states.entry(key).or_insert_with(|| EdgeState {
                hidden: ctx.net_of(0).unwrap_or_default().to_vec(),
                target: coords.to_vec(),
                last_used: calls,
            });
            state.last_used = calls;
            net.extend_from_slice(&state.hidden);
            inp.extend_from_slice(ctx.inp_of(0).unwrap_or_default());
            let fl = &mut flow[k * FLOW_CHANNELS * hw..(k + 1) * FLOW_CHANNELS * hw];
            for p in 0..hw {
                let (x, y) = ((p % w) as f32, (p / w) as f32);
                let (cx, cy) = (coords[2 * p], coords[2 * p + 1]);
                let (tx, ty) = (state.target[2 * p], state.target[2 * p + 1]);
                fl[p] = clamp(cx - x);
                fl[hw + p] = clamp(cy - y);
                fl[2 * hw + p] = clamp(tx - cx);
                fl[3 * hw + p] = clamp(ty - cy);
            }
            let src = &input.corr[k * hw * c..(k + 1) * hw * c];
            let dst = &mut corr[k * hw * c..(k + 1) * hw * c];
            for p in 0..hw {
                for ch in 0..c {
                    dst[ch * hw + p] = src[p * c + ch];
                }
            }
            // Only equality of ids matters to the model; they stay exact up to 2^63.
            ii.push(f.source_id as i64);
        }
        let out = self.net.run(&UpdateNetInput {
            edges: e,
            height: h,
            width: w,
            net: &net,
            inp: &inp,
            corr: &corr,
            flow: &flow,
            ii: &ii,
        })?;
        for (k, f) in frames.iter().enumerate() {
            let key = (f.source_id, f.target_id, f.target_right);
            if let Some(state) = self.states.get_mut(&key) {
                state
                    .hidden
                    .copy_from_slice(&out.net[k * hd * hw..(k + 1) * hd * hw]);
                let coords = &input.coords[k * hw * 2..(k + 1) * hw * 2];
                let delta = &out.delta[k * hw * 2..(k + 1) * hw * 2];
                for ((t, c), d) in state.target.iter_mut().zip(coords).zip(delta) {
                    *t = c + d;
                }
            }
        }
        let calls = self.calls;
        self.states
            .retain(|_, s| s.last_used + MAX_STALE_CALLS >= calls);
        let mut weight = out.weight;
        for (p, ok) in input.valid.iter().enumerate() {
            if !ok {
                weight[2 * p] = 0.0;
                weight[2 * p + 1] = 0.0;
            }
        }
        let eta = out
            .eta
            .iter()
            .map(|e| DROID_DAMPING_SCALE * e + DROID_DAMPING_EPS)
            .collect();
        Ok(UpdateOutput {
            delta: out.delta,
            weight,
            eta,
        })
    }

    fn corr_scale(&self) -> crate::corr::CorrScale {
        crate::corr::CorrScale::Droid
    }
}
