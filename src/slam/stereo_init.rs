//! Stereo initialisation of a keyframe's inverse depth from its rectified pair.
//!
//! The stereo edge of dense BA refines depth from a starting guess, but the weight-free
//! operator only sees a few grid pixels around the current reprojection, so a guess far from
//! the truth (KITTI: objects at 5–80 m against a default of 2 m, a stereo offset of 15 grid
//! pixels where the truth is 0.5–6) is never corrected. This module gives the start instead:
//!
//! For a rectified pair (`right_from_left = (−b, 0, 0)`, same `K`), a point at depth `Z`
//! appears `δ = f_x b / Z` grid pixels further left in the right image, so
//! `disp = 1/Z = δ / (f_x b)`. For every left cell, a winner-take-all search over the integer
//! disparities `0..=max_disparity` scores the descriptor correlation `⟨L(x, y), R(x − δ, y)⟩`
//! (cosines: the descriptors are unit vectors), and a parabola through the best score and its
//! neighbours gives the sub-cell disparity. A cell is kept only when
//! - the best score is at least `min_score`,
//! - it beats the best score outside `best ± 1` by `min_margin` (unique),
//! - the right-to-left search from the matched right cell returns to within one cell (left–
//!   right consistency, which rejects occlusions and repeated texture),
//!
//! and its disparity is at least `min_disparity` (a smaller one is too far to measure at this
//! resolution and stays unknown). Deterministic; no allocation per cell.

use crate::features::{FeatureMap, correlation};

/// Settings of the stereo initialisation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StereoInitConfig {
    /// Largest disparity searched, as a fraction of the grid width.
    pub max_disparity_frac: f64,
    /// Smallest best correlation (cosine) accepted.
    pub min_score: f32,
    /// Smallest margin of the best score over the best one outside `best ± 1`.
    pub min_margin: f32,
    /// Smallest disparity kept, grid pixels.
    pub min_disparity: f64,
}

/// Default [`StereoInitConfig::max_disparity_frac`]: a quarter of the width (KITTI's nearest
/// objects at ~3 m are about 10 of 100 cells).
pub const DEFAULT_MAX_DISPARITY_FRAC: f64 = 0.25;
/// Default [`StereoInitConfig::min_score`].
pub const DEFAULT_MIN_SCORE: f32 = 0.6;
/// Default [`StereoInitConfig::min_margin`].
pub const DEFAULT_MIN_MARGIN: f32 = 0.02;
/// Default [`StereoInitConfig::min_disparity`], grid pixels.
pub const DEFAULT_MIN_DISPARITY: f64 = 0.25;

impl Default for StereoInitConfig {
    fn default() -> Self {
        Self {
            max_disparity_frac: DEFAULT_MAX_DISPARITY_FRAC,
            min_score: DEFAULT_MIN_SCORE,
            min_margin: DEFAULT_MIN_MARGIN,
            min_disparity: DEFAULT_MIN_DISPARITY,
        }
    }
}

/// Best match of one cell along its row: `(integer disparity, score, sub-cell disparity)`.
/// `sign = −1` searches leftwards (left image cell into the right image), `+1` rightwards.
fn search(
    from: &FeatureMap,
    to: &FeatureMap,
    x: usize,
    y: usize,
    max_d: usize,
    sign: isize,
    scores: &mut Vec<f32>,
) -> Option<(usize, f32, f64)> {
    let a = from.cell(x, y)?;
    scores.clear();
    for d in 0..=max_d {
        let xt = x as isize + sign * d as isize;
        if xt < 0 || xt >= to.width as isize {
            break;
        }
        let b = to.cell(xt as usize, y)?;
        scores.push(correlation(a, b));
    }
    let (best, &score) = scores
        .iter()
        .enumerate()
        .max_by(|p, q| p.1.total_cmp(q.1).then(q.0.cmp(&p.0)))?;
    let mut sub = best as f64;
    if best > 0 && best + 1 < scores.len() {
        let (l, c, r) = (
            f64::from(scores[best - 1]),
            f64::from(score),
            f64::from(scores[best + 1]),
        );
        let den = l - 2.0 * c + r;
        if den < 0.0 {
            sub += (0.5 * (l - r) / den).clamp(-0.5, 0.5);
        }
    }
    Some((best, score, sub))
}

/// Inverse depth per left cell from a rectified pair of descriptor maps (see the module
/// docs), with a mask of the cells that passed every test. `fx_grid` is the focal length at
/// grid resolution, `baseline_m` the rig baseline. Maps of different shapes give no cell.
pub fn stereo_disp(
    left: &FeatureMap,
    right: &FeatureMap,
    fx_grid: f64,
    baseline_m: f64,
    config: &StereoInitConfig,
) -> (Vec<f64>, Vec<bool>) {
    let (w, h) = (left.width, left.height);
    let mut disp = vec![0.0; w * h];
    let mut known = vec![false; w * h];
    if (right.width, right.height, right.dim) != (w, h, left.dim)
        || !(fx_grid > 0.0 && baseline_m > 0.0)
    {
        return (disp, known);
    }
    let max_d = ((w as f64 * config.max_disparity_frac).round() as usize).max(1);
    let mut scores = Vec::with_capacity(max_d + 1);
    for y in 0..h {
        for x in 0..w {
            let Some((best, score, sub)) = search(left, right, x, y, max_d, -1, &mut scores) else {
                continue;
            };
            if score < config.min_score {
                continue;
            }
            let runner_up = scores
                .iter()
                .enumerate()
                .filter(|(d, _)| d.abs_diff(best) > 1)
                .map(|(_, s)| *s)
                .fold(f32::NEG_INFINITY, f32::max);
            if score - runner_up < config.min_margin {
                continue;
            }
            // Left–right consistency from the matched right cell.
            let xr = x - best;
            let Some((back, _, _)) = search(right, left, xr, y, max_d, 1, &mut scores) else {
                continue;
            };
            if back.abs_diff(best) > 1 || sub < config.min_disparity {
                continue;
            }
            let k = y * w + x;
            disp[k] = sub / (fx_grid * baseline_m);
            known[k] = true;
        }
    }
    (disp, known)
}

/// Puts the stereo estimate of a new keyframe into its starting inverse depths: every cell
/// that passed the tests when `replace_all` (the first keyframe, which has nothing better),
/// else only the cells not carried over from the previous keyframe (`known == false`); those
/// become known. With `replace_all`, the cells without an estimate take the median of the
/// estimates. Returns the number of cells set.
pub fn apply(
    stereo: (&[f64], &[bool]),
    disp: &mut [f64],
    known: &mut [bool],
    replace_all: bool,
) -> usize {
    let (sd, sk) = stereo;
    let mut set = 0;
    for k in 0..disp.len().min(sd.len()) {
        if sk[k] && (replace_all || !known[k]) {
            disp[k] = sd[k];
            known[k] = true;
            set += 1;
        }
    }
    if replace_all && set > 0 {
        let mut vals: Vec<f64> = sd
            .iter()
            .zip(sk)
            .filter(|(_, k)| **k)
            .map(|(d, _)| *d)
            .collect();
        vals.sort_by(f64::total_cmp);
        let median = vals[vals.len() / 2];
        for k in 0..disp.len().min(sk.len()) {
            if !sk[k] {
                disp[k] = median;
            }
        }
    }
    set
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_map(w: usize, h: usize, dim: usize, rng: &mut ChaCha8Rng) -> FeatureMap {
        let mut data = Vec::with_capacity(w * h * dim);
        for _ in 0..w * h {
            let v: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            data.extend(v.iter().map(|x| x / n));
        }
        FeatureMap {
            height: h,
            width: w,
            dim,
            data,
        }
    }

    #[test]
    fn recovers_a_known_integer_disparity_and_rejects_unmatched_cells() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (w, h, dim, shift) = (40, 6, 32, 5usize);
        let right = random_map(w, h, dim, &mut rng);
        // left(x) = right(x − shift): every left cell at x ≥ shift has disparity `shift`.
        let mut left = random_map(w, h, dim, &mut rng);
        for y in 0..h {
            for x in shift..w {
                let src = (y * w + x - shift) * dim;
                let dst = (y * w + x) * dim;
                let cell = right.data[src..src + dim].to_vec();
                left.data[dst..dst + dim].copy_from_slice(&cell);
            }
        }
        let (fx, b) = (50.0, 0.5);
        let (disp, known) = stereo_disp(&left, &right, fx, b, &StereoInitConfig::default());
        let mut kept = 0;
        for y in 0..h {
            for x in 0..w {
                let k = y * w + x;
                if x < shift {
                    assert!(!known[k], "cell ({x},{y}) has no true match but was kept");
                } else if known[k] {
                    kept += 1;
                    // Random descriptors make the parabola's neighbours noise: within half a
                    // cell of the integer match.
                    let d_px = disp[k] * fx * b;
                    assert!(
                        (d_px - shift as f64).abs() <= 0.5,
                        "({x},{y}): disparity {d_px} vs {shift}"
                    );
                }
            }
        }
        assert!(kept > (w - shift) * h * 9 / 10, "only {kept} cells kept");
    }

    #[test]
    fn mismatched_shapes_or_a_bad_rig_give_no_cells() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let a = random_map(10, 4, 8, &mut rng);
        let b = random_map(9, 4, 8, &mut rng);
        let c = StereoInitConfig::default();
        assert!(!stereo_disp(&a, &b, 50.0, 0.5, &c).1.iter().any(|k| *k));
        assert!(!stereo_disp(&a, &a, 50.0, 0.0, &c).1.iter().any(|k| *k));
    }
}
