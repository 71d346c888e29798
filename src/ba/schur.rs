//! Reduction, Schur complement, f64 solve and back-substitution (DROID-SLAM §3.3, eq. 5),
//! the CPU twin of `shaders/ba_schur.wgsl` and `shaders/ba_backsub.wgsl`.
//!
//! Unknowns are the free poses (in order, 6 each, tangent `[τ; φ]`) and the free inverse depths.
//! The damped normal equations are
//! ```text
//! [ B  E ] [Δξ]   [v]      B_kk ← B_kk (1 + lm) + ep,   C = Σ_e c + η + α·[sensor valid]
//! [ Eᵀ C ] [Δd] = [w]      w = Σ_e w_e + α (d_sensor − d)
//! ```
//! with `C` diagonal. Eliminating the depths gives `S = B − E C⁻¹ Eᵀ`, `S Δξ = v − E C⁻¹ w`,
//! then `Δd = C⁻¹ (w − Eᵀ Δξ)`.
//!
//! `E` is never stored densely: for two edges `a, b` out of the same source frame the pixel sums
//! `M_ab = Σ_p e_K,a e_K,bᵀ / C_p` (6x6) are mapped to pose blocks as `A_sᵀ M_ab A_t`
//! ([`super::linearize`]). The LM damping is applied to `B` before elimination, so the Schur path
//! solves exactly the damped full system (DROID-SLAM damps the reduced `S` instead).
//!
//! Every sum runs in a fixed order (frames in parallel, merged sequentially), so results do
//! not depend on the thread count.

use super::linearize::{EdgeGeometry, Linearization};
use super::problem::{BaConfig, DbaProblem};
use crate::geometry::{Mat6, Vec6};
use faer::prelude::*;
use faer::{Mat, Side};
use rayon::prelude::*;

/// Where each pose sits in the reduced system.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseIndex {
    /// `[N]`: the block index of each free pose, `None` for a fixed one.
    pub block: Vec<Option<usize>>,
    /// Number of free poses.
    pub free: usize,
}

impl PoseIndex {
    /// Numbers the poses not marked fixed, in frame order.
    pub fn new(problem: &DbaProblem) -> Self {
        let mut free = 0;
        let block = problem
            .fixed_poses
            .iter()
            .map(|&fixed| {
                (!fixed).then(|| {
                    free += 1;
                    free - 1
                })
            })
            .collect();
        Self { block, free }
    }
}

/// `[start, end)` edge ranges per source frame (the edges are sorted by source).
pub fn source_ranges(problem: &DbaProblem) -> Vec<(usize, usize)> {
    let mut ranges = vec![(0, 0); problem.num_frames()];
    let mut start = 0;
    while start < problem.edges.len() {
        let src = problem.edges[start].source;
        let mut end = start;
        while end < problem.edges.len() && problem.edges[end].source == src {
            end += 1;
        }
        ranges[src] = (start, end);
        start = end;
    }
    ranges
}

/// An update of every pose and depth (zeros for fixed ones).
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// `[N]` pose updates `Δξ` (left, `[τ; φ]`).
    pub poses: Vec<Vec6>,
    /// `[N, H, W]` inverse-depth updates `Δd`.
    pub disps: Vec<f64>,
}

/// Why no step could be computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepFailure {
    /// The reduced system was not positive definite at this pivot row.
    NotPositiveDefinite {
        /// The pivot row.
        pivot: usize,
    },
    /// The system or its solution held a non-finite value.
    NonFinite,
}

impl StepFailure {
    /// The [`super::BaStatus`] of a solve that stopped with this failure at `iteration`.
    pub fn status(self, iteration: usize) -> super::BaStatus {
        match self {
            StepFailure::NotPositiveDefinite { pivot } => {
                super::BaStatus::CholeskyFailed { iteration, pivot }
            }
            StepFailure::NonFinite => super::BaStatus::NonFinite { iteration },
        }
    }
}

/// The reduced pose system and the depth terms needed for back-substitution.
#[derive(Clone, Debug)]
pub struct ReducedSystem {
    /// Pose numbering.
    pub index: PoseIndex,
    /// `S` (or damped `B` when depths are fixed), `6n x 6n` row-major.
    pub s: Vec<f64>,
    /// `v − E C⁻¹ w`, `6n`.
    pub rhs: Vec<f64>,
    /// `[N, H, W]` damped `C`; 0 where the depth is not a variable.
    pub c: Vec<f64>,
    /// `[N, H, W]` `w`; 0 where the depth is not a variable.
    pub w: Vec<f64>,
}

/// `aᵀ m b` for 6x6 matrices.
pub fn at_m_b(a: &Mat6, m: &Mat6, b: &Mat6) -> Mat6 {
    let mut mb = [[0.0; 6]; 6];
    for r in 0..6 {
        for c in 0..6 {
            mb[r][c] = (0..6).map(|k| m[r][k] * b[k][c]).sum();
        }
    }
    let mut out = [[0.0; 6]; 6];
    for r in 0..6 {
        for c in 0..6 {
            out[r][c] = (0..6).map(|k| a[k][r] * mb[k][c]).sum();
        }
    }
    out
}

/// `aᵀ v` for a 6x6 `a`.
pub fn at_v(a: &Mat6, v: &Vec6) -> Vec6 {
    let mut out = [0.0; 6];
    for (c, o) in out.iter_mut().enumerate() {
        *o = (0..6).map(|k| a[k][c] * v[k]).sum();
    }
    out
}

/// `a v` for a 6x6 `a`.
pub fn a_v(a: &Mat6, v: &Vec6) -> Vec6 {
    let mut out = [0.0; 6];
    for (r, o) in out.iter_mut().enumerate() {
        *o = (0..6).map(|k| a[r][k] * v[k]).sum();
    }
    out
}

/// The free pose slots of an edge: `(block, A)` for source and target.
fn slots<'a>(
    index: &PoseIndex,
    source: usize,
    target: usize,
    geo: &'a EdgeGeometry,
) -> [Option<(usize, &'a Mat6)>; 2] {
    [
        index.block[source].map(|b| (b, &geo.a_source)),
        index.block[target].map(|b| (b, &geo.a_target)),
    ]
}

fn add_block(s: &mut [f64], n: usize, r0: usize, c0: usize, blk: &Mat6, sign: f64) {
    for (r, row) in blk.iter().enumerate() {
        let base = (6 * r0 + r) * n + 6 * c0;
        for (c, v) in row.iter().enumerate() {
            s[base + c] += sign * v;
        }
    }
}

fn transpose(m: &Mat6) -> Mat6 {
    let mut t = [[0.0; 6]; 6];
    for r in 0..6 {
        for c in 0..6 {
            t[c][r] = m[r][c];
        }
    }
    t
}

/// True when the depth at flat index `k` is an unknown.
pub fn depth_is_variable(problem: &DbaProblem, k: usize) -> bool {
    !problem.fix_depths && problem.pixel_valid(k)
}

/// Per-frame pixel sums of the Schur complement (the CPU twin of `shaders/ba_schur.wgsl`).
#[derive(Clone, Debug, Default)]
pub struct FrameSchur {
    /// `(a, b, M_ab)`, `M_ab = Σ_p e_K,a e_K,bᵀ / C_p`, for edge pairs `a ≤ b` out of the frame.
    pub pairs: Vec<(usize, usize, Mat6)>,
    /// `(a, r_a)`, `r_a = Σ_p e_K,a w_p / C_p`, for each edge `a` out of the frame.
    pub rhs: Vec<(usize, Vec6)>,
}

/// The Schur pixel sums of `frame`, whose edges are `range` ([`source_ranges`]), from the
/// linearisation and the damped depth terms `c`, `w` ([`ReducedSystem`]).
pub fn frame_schur(
    lin: &Linearization,
    hw: usize,
    frame: usize,
    range: (usize, usize),
    c: &[f64],
    w: &[f64],
) -> FrameSchur {
    let (e0, e1) = range;
    let base = frame * hw;
    // 1 / C_p (0 where the depth is not a variable) and w_p / C_p.
    let inv_c: Vec<f64> = c[base..base + hw]
        .iter()
        .map(|&cp| if cp > 0.0 { 1.0 / cp } else { 0.0 })
        .collect();
    let w_over_c: Vec<f64> = inv_c
        .iter()
        .zip(&w[base..base + hw])
        .map(|(ic, wp)| ic * wp)
        .collect();
    let edge_slice = |e: usize| &lin.e_k[e * hw..(e + 1) * hw];
    let mut pairs = Vec::new();
    let mut rhs = Vec::new();
    // Pair-major: each pair streams two contiguous edge slices (no bounds checks inside).
    for a in e0..e1 {
        let ea = edge_slice(a);
        let mut r = [0.0; 6];
        for (ek, wc) in ea.iter().zip(&w_over_c) {
            for t in 0..6 {
                r[t] += ek[t] * wc;
            }
        }
        rhs.push((a, r));
        for b in a..e1 {
            let eb = edge_slice(b);
            let mut m = [[0.0; 6]; 6];
            for ((xa, xb), ic) in ea.iter().zip(eb).zip(&inv_c) {
                for row in 0..6 {
                    let u = xa[row] * ic;
                    for col in 0..6 {
                        m[row][col] += u * xb[col];
                    }
                }
            }
            pairs.push((a, b, m));
        }
    }
    FrameSchur { pairs, rhs }
}

/// Adds the per-edge `K`-space blocks (`H_K`, `v_K`) to the pose system as
/// `A_aᵀ H_K A_b`, `A_aᵀ v_K`, then applies the LM damping `B_kk ← B_kk (1 + lm) + ep`.
pub fn assemble_pose_blocks(
    problem: &DbaProblem,
    config: &BaConfig,
    index: &PoseIndex,
    geometry: &[EdgeGeometry],
    blocks: &[(Mat6, Vec6)],
) -> (Vec<f64>, Vec<f64>) {
    let n = 6 * index.free;
    let mut s = vec![0.0; n * n];
    let mut rhs = vec![0.0; n];
    for (ei, edge) in problem.edges.iter().enumerate() {
        let (h, v) = &blocks[ei];
        let sl = slots(index, edge.source, edge.target, &geometry[ei]);
        for (ba, aa) in sl.iter().flatten() {
            let va = at_v(aa, v);
            for (r, v) in va.iter().enumerate() {
                rhs[6 * ba + r] += v;
            }
            for (bb, ab) in sl.iter().flatten() {
                add_block(&mut s, n, *ba, *bb, &at_m_b(aa, h, ab), 1.0);
            }
        }
    }
    for k in 0..n {
        s[k * n + k] = s[k * n + k] * (1.0 + config.lm) + config.ep;
    }
    (s, rhs)
}

/// Subtracts `E C⁻¹ Eᵀ` from `s` and `E C⁻¹ w` from `rhs`, given the per edge-pair pixel sums
/// `M_ab` (`(a, b, M_ab)` with `a ≤ b`, both out of the same source frame) and
/// `r_a = Σ_p e_K,a w_p / C_p`.
pub fn apply_schur_sums(
    problem: &DbaProblem,
    index: &PoseIndex,
    geometry: &[EdgeGeometry],
    pairs: &[(usize, usize, Mat6)],
    edge_rhs: &[(usize, Vec6)],
    s: &mut [f64],
    rhs: &mut [f64],
) {
    let n = 6 * index.free;
    for (ea, eb, m) in pairs {
        let (edge_a, edge_b) = (&problem.edges[*ea], &problem.edges[*eb]);
        let sa = slots(index, edge_a.source, edge_a.target, &geometry[*ea]);
        let sb = slots(index, edge_b.source, edge_b.target, &geometry[*eb]);
        for (ba, aa) in sa.iter().flatten() {
            for (bb, ab) in sb.iter().flatten() {
                let blk = at_m_b(aa, m, ab);
                add_block(s, n, *ba, *bb, &blk, -1.0);
                if ea != eb {
                    add_block(s, n, *bb, *ba, &transpose(&blk), -1.0);
                }
            }
        }
    }
    for (ea, r) in edge_rhs {
        let edge = &problem.edges[*ea];
        for (ba, aa) in slots(index, edge.source, edge.target, &geometry[*ea])
            .iter()
            .flatten()
        {
            for (i, v) in at_v(aa, r).iter().enumerate() {
                rhs[6 * ba + i] -= v;
            }
        }
    }
}

/// The edge pairs `(a, b)`, `a ≤ b`, out of the same source frame, in frame order.
pub fn schur_pairs(problem: &DbaProblem) -> Vec<(usize, usize)> {
    let mut pairs = Vec::new();
    for (e0, e1) in source_ranges(problem) {
        for a in e0..e1 {
            for b in a..e1 {
                pairs.push((a, b));
            }
        }
    }
    pairs
}

/// Sums the per-edge blocks into the damped `B`, `v`, `C`, `w` and eliminates the depths.
pub fn reduce(problem: &DbaProblem, config: &BaConfig, lin: &Linearization) -> ReducedSystem {
    let index = PoseIndex::new(problem);
    let n = 6 * index.free;
    let hw = problem.pixels();
    let blocks: Vec<(Mat6, Vec6)> = lin.blocks.iter().map(|b| (b.h, b.v)).collect();
    let (mut s, mut rhs) = assemble_pose_blocks(problem, config, &index, &lin.geometry, &blocks);
    // Depth terms, per source pixel.
    let ranges = source_ranges(problem);
    let mut c = vec![0.0; problem.disps.len()];
    let mut w = vec![0.0; problem.disps.len()];
    c.par_chunks_mut(hw)
        .zip(w.par_chunks_mut(hw))
        .enumerate()
        .for_each(|(frame, (cf, wf))| {
            let (e0, e1) = ranges[frame];
            for p in 0..hw {
                let k = frame * hw + p;
                if !depth_is_variable(problem, k) {
                    continue;
                }
                let mut ck = problem.eta[k];
                let mut wk = 0.0;
                for e in e0..e1 {
                    ck += lin.c[e * hw + p];
                    wk += lin.w[e * hw + p];
                }
                if let Some(sensor) = &problem.sensor
                    && sensor.is_valid(k)
                {
                    ck += sensor.alpha;
                    wk += sensor.alpha * (sensor.disps[k] - problem.disps[k]);
                }
                if ck > 0.0 {
                    cf[p] = ck;
                    wf[p] = wk;
                }
            }
        });
    if !problem.fix_depths && n > 0 {
        let per_frame: Vec<FrameSchur> = ranges
            .par_iter()
            .enumerate()
            .map(|(frame, &range)| frame_schur(lin, hw, frame, range, &c, &w))
            .collect();
        for fs in &per_frame {
            apply_schur_sums(
                problem,
                &index,
                &lin.geometry,
                &fs.pairs,
                &fs.rhs,
                &mut s,
                &mut rhs,
            );
        }
    }
    ReducedSystem {
        index,
        s,
        rhs,
        c,
        w,
    }
}

/// Solves `S x = rhs` (row-major `n x n`) by Cholesky in f64 with faer: the dense
/// factorisation, or the sparse one for large sparse systems ([`SPARSE_SOLVE_MIN_DIM`]).
pub fn cholesky_solve(s: &[f64], rhs: &[f64]) -> Result<Vec<f64>, StepFailure> {
    let n = rhs.len();
    if n == 0 {
        return Ok(Vec::new());
    }
    if !s.iter().chain(rhs).all(|v| v.is_finite()) {
        return Err(StepFailure::NonFinite);
    }
    let sparse = match sparse_lower(s, n) {
        Some(lower) => sparse_cholesky_solve(n, &lower, rhs)?,
        None => None,
    };
    let out = match sparse {
        Some(x) => x,
        None => {
            let a = Mat::<f64>::from_fn(n, n, |r, c| s[r * n + c]);
            let b = Mat::<f64>::from_fn(n, 1, |r, _| rhs[r]);
            let llt = a.llt(Side::Lower).map_err(|e| match e {
                faer::linalg::solvers::LltError::NonPositivePivot { index } => {
                    StepFailure::NotPositiveDefinite { pivot: index }
                }
            })?;
            let x = llt.solve(&b);
            (0..n).map(|r| x[(r, 0)]).collect()
        }
    };
    if out.iter().all(|v| v.is_finite()) {
        Ok(out)
    } else {
        Err(StepFailure::NonFinite)
    }
}

/// Reduced systems of at least this many unknowns (128 free poses) go to faer's sparse
/// Cholesky when they are sparse enough ([`SPARSE_SOLVE_MAX_FILL`]). A global pass over many
/// keyframes with neighbourhood edges couples each pose only with its neighbours' (a band),
/// while the dense factorisation grows with the cube of the poses; smaller systems use the
/// dense one.
pub const SPARSE_SOLVE_MIN_DIM: usize = 6 * 128;
/// Largest share of non-zero entries in the lower triangle for the sparse solve.
pub const SPARSE_SOLVE_MAX_FILL: f64 = 0.2;

/// The non-zero entries of the lower triangle of the row-major `n x n` matrix `s`, when
/// [`cholesky_solve`] should take the sparse path.
fn sparse_lower(s: &[f64], n: usize) -> Option<Vec<faer::sparse::Triplet<usize, usize, f64>>> {
    if n < SPARSE_SOLVE_MIN_DIM {
        return None;
    }
    let budget = (SPARSE_SOLVE_MAX_FILL * (n * (n + 1) / 2) as f64) as usize;
    let mut lower = Vec::new();
    for r in 0..n {
        for (c, &v) in s[r * n..r * n + r + 1].iter().enumerate() {
            if v != 0.0 {
                lower.push(faer::sparse::Triplet::new(r, c, v));
            }
        }
        if lower.len() > budget {
            return None;
        }
    }
    Some(lower)
}

/// `S x = rhs` with faer's sparse Cholesky (a fill-reducing ordering, then a supernodal or
/// simplicial factorisation) of the lower-triangle entries `lower`. A failed pivot is
/// reported at its index in that ordering; `None` when faer could not build the structures
/// (memory, index overflow), so that the caller falls back to the dense solve.
fn sparse_cholesky_solve(
    n: usize,
    lower: &[faer::sparse::Triplet<usize, usize, f64>],
    rhs: &[f64],
) -> Result<Option<Vec<f64>>, StepFailure> {
    use faer::sparse::linalg::LltError;
    let Ok(a) = faer::sparse::SparseColMat::<usize, f64>::try_new_from_triplets(n, n, lower) else {
        return Ok(None);
    };
    let llt = match a.sp_cholesky(Side::Lower) {
        Ok(llt) => llt,
        Err(LltError::Numeric(
            faer::linalg::cholesky::llt::factor::LltError::NonPositivePivot { index },
        )) => return Err(StepFailure::NotPositiveDefinite { pivot: index }),
        Err(LltError::Generic(_)) => return Ok(None),
    };
    let b = Mat::<f64>::from_fn(n, 1, |r, _| rhs[r]);
    let x = llt.solve(&b);
    Ok(Some((0..n).map(|r| x[(r, 0)]).collect()))
}

/// Expands the reduced solution into per-frame pose updates (zero for fixed poses).
pub fn pose_step(index: &PoseIndex, x: &[f64]) -> Vec<Vec6> {
    index
        .block
        .iter()
        .map(|b| match b {
            Some(b) => {
                let mut v = [0.0; 6];
                v.copy_from_slice(&x[6 * b..6 * b + 6]);
                v
            }
            None => [0.0; 6],
        })
        .collect()
}

/// Back-substitution `Δd = C⁻¹ (w − Eᵀ Δξ)` (parallel over frames).
pub fn back_substitute(
    problem: &DbaProblem,
    lin: &Linearization,
    sys: &ReducedSystem,
    poses: &[Vec6],
) -> Vec<f64> {
    let hw = problem.pixels();
    let ranges = source_ranges(problem);
    let mut out = vec![0.0; problem.disps.len()];
    out.par_chunks_mut(hw).enumerate().for_each(|(frame, dd)| {
        let (e0, e1) = ranges[frame];
        let ys: Vec<Vec6> = (e0..e1)
            .map(|e| {
                let edge = &problem.edges[e];
                let geo = &lin.geometry[e];
                let yi = a_v(&geo.a_source, &poses[edge.source]);
                let yj = a_v(&geo.a_target, &poses[edge.target]);
                std::array::from_fn(|k| yi[k] + yj[k])
            })
            .collect();
        for (p, d) in dd.iter_mut().enumerate() {
            let k = frame * hw + p;
            let ck = sys.c[k];
            if ck <= 0.0 {
                continue;
            }
            let mut acc = sys.w[k];
            for (e, y) in (e0..e1).zip(&ys) {
                let ek = &lin.e_k[e * hw + p];
                acc -= (0..6).map(|t| ek[t] * y[t]).sum::<f64>();
            }
            *d = acc / ck;
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A symmetric positive definite matrix with `bw` off-diagonals on each side.
    fn banded(n: usize, bw: usize, diag: f64) -> Vec<f64> {
        let mut s = vec![0.0; n * n];
        for r in 0..n {
            for c in r.saturating_sub(bw)..(r + bw + 1).min(n) {
                s[r * n + c] = if r == c {
                    diag
                } else {
                    1.0 / (1.0 + (r as f64 - c as f64).abs()) + 0.01 * ((r + c) % 7) as f64
                };
            }
        }
        s
    }

    fn residual(s: &[f64], x: &[f64], b: &[f64]) -> f64 {
        let n = b.len();
        let mut worst = 0.0f64;
        for r in 0..n {
            let sx: f64 = (0..n).map(|c| s[r * n + c] * x[c]).sum();
            worst = worst.max((sx - b[r]).abs());
        }
        worst
    }

    #[test]
    fn large_banded_systems_take_the_sparse_path_and_solve_them() {
        let n = SPARSE_SOLVE_MIN_DIM + 60;
        let s = banded(n, 24, 60.0);
        assert!(sparse_lower(&s, n).is_some(), "a band of 24 is sparse");
        let b: Vec<f64> = (0..n).map(|i| ((i * 37) % 11) as f64 - 5.0).collect();
        let x = cholesky_solve(&s, &b).unwrap();
        assert!(
            residual(&s, &x, &b) < 1e-9,
            "residual {}",
            residual(&s, &x, &b)
        );
        // The dense factorisation of the same matrix agrees.
        let a = Mat::<f64>::from_fn(n, n, |r, c| s[r * n + c]);
        let dense = a
            .llt(Side::Lower)
            .unwrap()
            .solve(Mat::<f64>::from_fn(n, 1, |r, _| b[r]));
        let diff = (0..n)
            .map(|r| (dense[(r, 0)] - x[r]).abs())
            .fold(0.0, f64::max);
        assert!(diff < 1e-10, "sparse and dense differ by {diff}");
        // Smaller or fuller systems stay dense.
        assert!(
            sparse_lower(
                &banded(SPARSE_SOLVE_MIN_DIM - 6, 24, 60.0),
                SPARSE_SOLVE_MIN_DIM - 6
            )
            .is_none()
        );
        assert!(sparse_lower(&banded(n, n, 2.0 * n as f64), n).is_none());
    }

    #[test]
    fn an_indefinite_sparse_system_is_reported() {
        let n = SPARSE_SOLVE_MIN_DIM;
        let mut s = banded(n, 6, 60.0);
        s[(n / 2) * n + n / 2] = -1.0;
        let b = vec![1.0; n];
        assert!(matches!(
            cholesky_solve(&s, &b),
            Err(StepFailure::NotPositiveDefinite { .. })
        ));
    }
}
