//! Memory accounting: bytes per edge of each correlation variant, and a budgeted choice.
//!
//! Per edge with `P = H·W` source pixels, `cells_k = (H >> k)·(W >> k)` and
//! `C = levels·(2r + 1)²` output channels:
//! - stored, f32: `Σ_k P·cells_k·4` (the pyramid) `+ P·C·4` (lookup output) `+ P·2·4` (coords);
//! - stored, f16: each volume row is packed two halves per `u32` word (a row of odd length is
//!   padded by one half): `Σ_k P·ceil(cells_k / 2)·4 + P·C·4 + P·2·4`;
//! - alternate (on the fly): no volume; `P·C·4 + P·2·4` plus the pooled target features
//!   `Σ_{k≥1} cells_k·D·4`, charged to every edge (an upper bound: edges that share a target
//!   frame share its pooled maps).
//!
//! The feature maps themselves belong to the frames, not the edges, and are not counted.
//! For 48×64 maps, D = 128, 4 levels: stored f32 = 52 568 064 B (≈ 52.6 MB), stored f16 =
//! 27 500 544 B (≈ 27.5 MB), alternate = 2 949 120 B (≈ 2.9 MB) per edge.

use super::{CorrConfig, CorrError, level_shape};
use serde::Serialize;

/// Bytes of one f32.
const F32_BYTES: u64 = 4;
/// Bytes of one packed word (two f16 halves).
const WORD_BYTES: u64 = 4;

/// How the correlation of a batch of edges is computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize)]
pub enum CorrVariant {
    /// The pyramid is built and stored; f32 values.
    StoredF32,
    /// The pyramid is built and stored as f16 (GPU with packed halves): half the memory.
    StoredF16,
    /// Nothing stored: every lookup window is correlated from the features on the fly.
    Alternate,
}

impl CorrVariant {
    /// Every variant, most memory first.
    pub const ALL: [CorrVariant; 3] = [Self::StoredF32, Self::StoredF16, Self::Alternate];
}

/// Words of one packed-f16 row of `cells` values.
pub fn f16_row_words(cells: usize) -> usize {
    cells.div_ceil(2)
}

/// Bytes per edge of `variant` for `h × w` maps with feature dimension `d` (see the module
/// docs for the formula).
pub fn bytes_per_edge(
    variant: CorrVariant,
    h: usize,
    w: usize,
    d: usize,
    config: CorrConfig,
) -> u64 {
    let p = (h * w) as u64;
    let io = p * config.channels() as u64 * F32_BYTES + p * 2 * F32_BYTES;
    let cells = |k: usize| {
        let (h2, w2) = level_shape(h, w, k);
        h2 * w2
    };
    match variant {
        CorrVariant::StoredF32 => {
            io + (0..config.levels)
                .map(|k| p * cells(k) as u64 * F32_BYTES)
                .sum::<u64>()
        }
        CorrVariant::StoredF16 => {
            io + (0..config.levels)
                .map(|k| p * f16_row_words(cells(k)) as u64 * WORD_BYTES)
                .sum::<u64>()
        }
        CorrVariant::Alternate => {
            io + (1..config.levels)
                .map(|k| cells(k) as u64 * d as u64 * F32_BYTES)
                .sum::<u64>()
        }
    }
}

/// The most accurate, fastest variant whose `edges · bytes_per_edge` fits `budget_bytes`:
/// stored f32, else stored f16 (when `f16_available`), else alternate; an error when even the
/// alternate path does not fit.
pub fn choose_variant(
    budget_bytes: u64,
    edges: usize,
    h: usize,
    w: usize,
    d: usize,
    config: CorrConfig,
    f16_available: bool,
) -> Result<CorrVariant, CorrError> {
    let need = |v| bytes_per_edge(v, h, w, d, config).saturating_mul(edges as u64);
    CorrVariant::ALL
        .into_iter()
        .filter(|&v| v != CorrVariant::StoredF16 || f16_available)
        .find(|&v| need(v) <= budget_bytes)
        .ok_or(CorrError::Budget {
            budget_bytes,
            edges,
            needed_bytes: need(CorrVariant::Alternate),
        })
}
