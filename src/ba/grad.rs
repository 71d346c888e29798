//! Gradients of a scalar loss on the BA output with respect to the targets and weights, by
//! implicit differentiation at a converged solution (CPU backend only; the wgpu backend does
//! not support it).
//!
//! With `F(x, θ) = ∂E/∂x` (`x` = free poses as left tangents and free inverse depths,
//! `θ` = targets and weights), the solution satisfies `F(x*, θ) = 0`, so
//! `dx*/dθ = −H⁻¹ ∂F/∂θ` with `H = ∂F/∂x` the **exact** Hessian of `E` at `x*`, and for a loss
//! `L(x*)`:
//! ```text
//! H λ = ∂L/∂x,   dL/dθ = −(∂F/∂θ)ᵀ λ
//! dL/dp*_c = 2 w_c (J_c · λ_loc),   dL/dw_c = 2 r_c (J_c · λ_loc)
//! ```
//! per edge, pixel and coordinate `c`, where `J_c = [J_i, J_j, J_z]_c` and `λ_loc` gathers the
//! entries of `λ` of the pixel's two poses and its depth (zero when fixed).
//!
//! `H` has the BA structure `[[B, E], [Eᵀ, C]]` (C diagonal) and is solved by the same Schur
//! elimination, undamped. Its per-pixel 13x13 blocks (two poses and one depth) are the exact
//! Gauss–Newton term plus the second-order term `Σ w r ∇²r`, computed by central differences
//! of the analytic per-pixel gradient (step [`HESSIAN_FD_STEP`]); the connection terms of
//! the left retraction cancel because `F(x*) = 0`.
//!
//! Assumptions: the solve has converged (`BaStatus::Converged`); otherwise this is the
//! gradient of the nearby fixed point, not of the k-step output. The gauge must be fixed
//! (monocular problems need two fixed poses; stereo and RGB-D fix the scale). Huber weighting
//! is not supported. The damping (`lm`, `ep`, `η`) does not move the fixed point and plays
//! no part.

use super::linearize::project_pixel;
use super::problem::{BaConfig, BaError, DbaProblem};
use super::schur::{PoseIndex, StepFailure, cholesky_solve, depth_is_variable, source_ranges};
use crate::geometry::{Se3, Vec6};

/// Central-difference step of the second-order Hessian term (tangent units and inverse
/// depth).
pub const HESSIAN_FD_STEP: f64 = 1e-5;

/// Number of local variables of one pixel: two poses and one depth.
const LOCAL: usize = 13;

/// The gradient of the loss with respect to the BA output.
#[derive(Clone, Debug, PartialEq)]
pub struct LossGradient {
    /// `[N]` `∂L/∂ξ_k` for left perturbations `G_k ← Exp(ξ) G_k` (ignored for fixed poses).
    pub poses: Vec<Vec6>,
    /// `[N, H, W]` `∂L/∂d` (ignored for fixed depths).
    pub disps: Vec<f64>,
}

/// Gradients of the loss with respect to the BA inputs.
#[derive(Clone, Debug, PartialEq)]
pub struct BaGradient {
    /// `[E, H, W, 2]` `dL/dp*`.
    pub targets: Vec<f64>,
    /// `[E, H, W, 2]` `dL/dw`.
    pub weights: Vec<f64>,
}

/// One pixel of one edge at the base point.
#[derive(Clone, Copy)]
struct PixelContext<'a> {
    problem: &'a DbaProblem,
    c: Se3,
    gi: Se3,
    gj: Se3,
    x: f64,
    y: f64,
    disp: f64,
    target: [f64; 2],
}

/// Local projection Jacobians `[J_i | J_j | J_z]` (2 x 13) and the residual of one pixel at
/// poses perturbed by `delta` (left, source and target) and inverse depth `disp + delta[12]`.
fn local_jacobian(
    px: &PixelContext<'_>,
    delta: &[f64; LOCAL],
) -> ([[f64; LOCAL]; 2], [f64; 2], f64) {
    let PixelContext {
        problem,
        c,
        gi,
        gj,
        x,
        y,
        disp,
        target,
    } = *px;
    let di: Vec6 = std::array::from_fn(|k| delta[k]);
    let dj: Vec6 = std::array::from_fn(|k| delta[6 + k]);
    let g_ij = c * gj.retract(&dj) * gi.retract(&di).inverse();
    let pp = project_pixel(problem, &g_ij, x, y, disp + delta[12]);
    let mut a_i = g_ij.adjoint();
    for row in a_i.iter_mut() {
        for v in row.iter_mut() {
            *v = -*v;
        }
    }
    let a_j = c.adjoint();
    let mut j = [[0.0; LOCAL]; 2];
    for r in 0..2 {
        for col in 0..6 {
            j[r][col] = (0..6).map(|k| pp.k[r][k] * a_i[k][col]).sum();
            j[r][6 + col] = (0..6).map(|k| pp.k[r][k] * a_j[k][col]).sum();
        }
        j[r][12] = pp.jz[r];
    }
    let res = [target[0] - pp.uv.x, target[1] - pp.uv.y];
    (j, res, pp.depth_ratio)
}

/// `γ = ∂e/∂δ = −2 Σ_c w_c r_c J_c` of one pixel.
fn local_gradient(j: &[[f64; LOCAL]; 2], r: &[f64; 2], w: &[f64; 2]) -> [f64; LOCAL] {
    std::array::from_fn(|k| -2.0 * (w[0] * r[0] * j[0][k] + w[1] * r[1] * j[1][k]))
}

/// `dL/dθ` at the problem's current (converged) estimate; see the module docs.
pub fn implicit_gradient(
    problem: &DbaProblem,
    config: &BaConfig,
    loss: &LossGradient,
) -> Result<BaGradient, BaError> {
    problem.validate()?;
    config.validate()?;
    if config.huber_px.is_some() {
        return Err(BaError::Unsupported(
            "implicit_gradient supports plain weighted least squares only (huber_px must be None)"
                .into(),
        ));
    }
    let n = problem.num_frames();
    let hw = problem.pixels();
    if loss.poses.len() != n || loss.disps.len() != n * hw {
        return Err(BaError::Shape {
            field: "loss gradient",
            expected: n + n * hw,
            actual: loss.poses.len() + loss.disps.len(),
            shape: "poses [N] + disps [N, H, W]",
        });
    }
    let index = PoseIndex::new(problem);
    let np = 6 * index.free;
    let ne = problem.edges.len();
    let mut b = vec![0.0; np * np];
    let mut c = vec![0.0; n * hw];
    // Per edge and pixel, the E column entries of the source and target pose.
    let mut e_src = vec![[0.0; 6]; ne * hw];
    let mut e_tgt = vec![[0.0; 6]; ne * hw];
    // Base-point Jacobians and residuals, reused for the gradient.
    let mut jac = vec![None; ne * hw];
    for (ei, edge) in problem.edges.iter().enumerate() {
        let cam = problem
            .camera_from_left(edge.target_camera)
            .ok_or_else(|| BaError::Unsupported(format!("edge {ei} needs a stereo rig")))?;
        let gi = problem.cam_from_world[edge.source];
        let gj = problem.cam_from_world[edge.target];
        for y in 0..problem.height {
            for x in 0..problem.width {
                let p = y * problem.width + x;
                let k = edge.source * hw + p;
                if !problem.pixel_valid(k) {
                    continue;
                }
                let off = (ei * hw + p) * 2;
                let w = [problem.weights[off], problem.weights[off + 1]];
                if w[0] == 0.0 && w[1] == 0.0 {
                    continue;
                }
                let t = [problem.targets[off], problem.targets[off + 1]];
                let px = PixelContext {
                    problem,
                    c: cam,
                    gi,
                    gj,
                    x: x as f64,
                    y: y as f64,
                    disp: problem.disps[k],
                    target: t,
                };
                let (j0, r0, ratio) = local_jacobian(&px, &[0.0; LOCAL]);
                if ratio <= config.min_depth_ratio {
                    continue;
                }
                jac[ei * hw + p] = Some((j0, r0));
                let mut h = [[0.0; LOCAL]; LOCAL];
                for col in 0..LOCAL {
                    let mut dp = [0.0; LOCAL];
                    dp[col] = HESSIAN_FD_STEP;
                    let (jp, rp, _) = local_jacobian(&px, &dp);
                    dp[col] = -HESSIAN_FD_STEP;
                    let (jm, rm, _) = local_jacobian(&px, &dp);
                    let gp = local_gradient(&jp, &rp, &w);
                    let gm = local_gradient(&jm, &rm, &w);
                    for row in 0..LOCAL {
                        h[row][col] = (gp[row] - gm[row]) / (2.0 * HESSIAN_FD_STEP);
                    }
                }
                for r in 0..LOCAL {
                    for s in r + 1..LOCAL {
                        let m = 0.5 * (h[r][s] + h[s][r]);
                        h[r][s] = m;
                        h[s][r] = m;
                    }
                }
                let slots = [
                    (index.block[edge.source], 0usize),
                    (index.block[edge.target], 6usize),
                ];
                for &(sa, oa) in &slots {
                    let Some(ba) = sa else { continue };
                    for &(sb, ob) in &slots {
                        let Some(bb) = sb else { continue };
                        for r in 0..6 {
                            for s in 0..6 {
                                b[(6 * ba + r) * np + 6 * bb + s] += h[oa + r][ob + s];
                            }
                        }
                    }
                }
                if depth_is_variable(problem, k) {
                    c[k] += h[12][12];
                    for r in 0..6 {
                        e_src[ei * hw + p][r] = h[r][12];
                        e_tgt[ei * hw + p][r] = h[6 + r][12];
                    }
                }
            }
        }
    }
    if let Some(s) = &problem.sensor {
        for (k, ck) in c.iter_mut().enumerate() {
            if s.is_valid(k) && depth_is_variable(problem, k) {
                *ck += 2.0 * s.alpha;
            }
        }
    }
    // Schur elimination of the depths, then the reduced solve.
    let ranges = source_ranges(problem);
    let mut rhs = vec![0.0; np];
    for (k, blk) in index.block.iter().enumerate() {
        if let Some(bk) = blk {
            rhs[6 * bk..6 * bk + 6].copy_from_slice(&loss.poses[k]);
        }
    }
    let mut s = b;
    let column = |frame: usize, p: usize| -> Vec<(usize, Vec6)> {
        let (e0, e1) = ranges[frame];
        let mut col = Vec::new();
        for e in e0..e1 {
            let edge = &problem.edges[e];
            if let Some(bs) = index.block[edge.source] {
                col.push((bs, e_src[e * hw + p]));
            }
            if let Some(bt) = index.block[edge.target] {
                col.push((bt, e_tgt[e * hw + p]));
            }
        }
        col
    };
    for frame in 0..n {
        for p in 0..hw {
            let k = frame * hw + p;
            if !depth_is_variable(problem, k) {
                continue;
            }
            let ck = c[k];
            if ck == 0.0 {
                continue;
            }
            if ck < 0.0 {
                return Err(BaError::SingularHessian { pivot: usize::MAX });
            }
            let col = column(frame, p);
            for (ba, ea) in &col {
                for r in 0..6 {
                    rhs[6 * ba + r] -= ea[r] * loss.disps[k] / ck;
                }
                for (bb, eb) in &col {
                    for r in 0..6 {
                        for t in 0..6 {
                            s[(6 * ba + r) * np + 6 * bb + t] -= ea[r] * eb[t] / ck;
                        }
                    }
                }
            }
        }
    }
    let lambda_p = cholesky_solve(&s, &rhs).map_err(|e| match e {
        StepFailure::NotPositiveDefinite { pivot } => BaError::SingularHessian { pivot },
        StepFailure::NonFinite => BaError::SingularHessian { pivot: usize::MAX },
    })?;
    let lambda_pose = |frame: usize| -> Vec6 {
        index.block[frame].map_or([0.0; 6], |bk| std::array::from_fn(|r| lambda_p[6 * bk + r]))
    };
    let mut lambda_d = vec![0.0; n * hw];
    for frame in 0..n {
        for p in 0..hw {
            let k = frame * hw + p;
            if !depth_is_variable(problem, k) || c[k] <= 0.0 {
                continue;
            }
            let mut acc = loss.disps[k];
            for (bk, e) in column(frame, p) {
                acc -= (0..6).map(|r| e[r] * lambda_p[6 * bk + r]).sum::<f64>();
            }
            lambda_d[k] = acc / c[k];
        }
    }
    let mut out = BaGradient {
        targets: vec![0.0; ne * hw * 2],
        weights: vec![0.0; ne * hw * 2],
    };
    for (ei, edge) in problem.edges.iter().enumerate() {
        let li = lambda_pose(edge.source);
        let lj = lambda_pose(edge.target);
        for p in 0..hw {
            let Some((j, r)) = &jac[ei * hw + p] else {
                continue;
            };
            let mut loc = [0.0; LOCAL];
            loc[..6].copy_from_slice(&li);
            loc[6..12].copy_from_slice(&lj);
            loc[12] = lambda_d[edge.source * hw + p];
            let off = (ei * hw + p) * 2;
            for comp in 0..2 {
                let jl: f64 = (0..LOCAL).map(|t| j[comp][t] * loc[t]).sum();
                out.targets[off + comp] = 2.0 * problem.weights[off + comp] * jl;
                out.weights[off + comp] = 2.0 * r[comp] * jl;
            }
        }
    }
    Ok(out)
}
