//! Test oracle: the full damped normal equations `[[B, E], [Eᵀ, C]] [Δξ; Δd] = [v; w]`
//! assembled densely from the explicit per-pixel Jacobians
//! ([`super::linearize::pixel_jacobians`]) and solved by a dense f64 Cholesky (faer). Only for
//! tiny problems: the matrix has `(6 n_free + n_depths)²` entries.

use super::linearize::{pixel_jacobians, robust};
use super::problem::{BaConfig, DbaProblem};
use super::schur::{PoseIndex, Step, StepFailure, cholesky_solve, depth_is_variable, pose_step};

/// One damped Gauss–Newton step from the dense full system (same damping as
/// [`super::solver::step`]).
pub fn dense_step(problem: &DbaProblem, config: &BaConfig) -> Result<Step, StepFailure> {
    let index = PoseIndex::new(problem);
    let np = 6 * index.free;
    let hw = problem.pixels();
    let mut depth_var = vec![None; problem.disps.len()];
    let mut nd = 0;
    for (k, slot) in depth_var.iter_mut().enumerate() {
        if depth_is_variable(problem, k) {
            *slot = Some(np + nd);
            nd += 1;
        }
    }
    let n = np + nd;
    let mut h = vec![0.0; n * n];
    let mut g = vec![0.0; n];
    for (ei, edge) in problem.edges.iter().enumerate() {
        for y in 0..problem.height {
            for x in 0..problem.width {
                let p = y * problem.width + x;
                let k = edge.source * hw + p;
                if !problem.pixel_valid(k) {
                    continue;
                }
                let Some(pj) = pixel_jacobians(problem, edge, x, y) else {
                    continue;
                };
                if pj.depth_ratio <= config.min_depth_ratio {
                    continue;
                }
                let off = (ei * hw + p) * 2;
                let wt = [problem.weights[off], problem.weights[off + 1]];
                let r = [
                    problem.targets[off] - pj.uv.x,
                    problem.targets[off + 1] - pj.uv.y,
                ];
                let (kf, _) = robust(wt[0] * r[0] * r[0] + wt[1] * r[1] * r[1], config.huber_px);
                for comp in 0..2 {
                    // Sparse row of the Jacobian: (column, value).
                    let mut row: Vec<(usize, f64)> = Vec::with_capacity(13);
                    if let Some(b) = index.block[edge.source] {
                        row.extend((0..6).map(|c| (6 * b + c, pj.ji[comp][c])));
                    }
                    if let Some(b) = index.block[edge.target] {
                        row.extend((0..6).map(|c| (6 * b + c, pj.jj[comp][c])));
                    }
                    if let Some(col) = depth_var[k] {
                        row.push((col, pj.jz[comp]));
                    }
                    let wc = wt[comp] * kf;
                    for &(ca, va) in &row {
                        g[ca] += wc * va * r[comp];
                        for &(cb, vb) in &row {
                            h[ca * n + cb] += wc * va * vb;
                        }
                    }
                }
            }
        }
    }
    for c in 0..np {
        h[c * n + c] = h[c * n + c] * (1.0 + config.lm) + config.ep;
    }
    for (k, slot) in depth_var.iter().enumerate() {
        if let Some(col) = slot {
            h[col * n + col] += problem.eta[k];
            if let Some(s) = &problem.sensor
                && s.is_valid(k)
            {
                h[col * n + col] += s.alpha;
                g[*col] += s.alpha * (s.disps[k] - problem.disps[k]);
            }
        }
    }
    let x = cholesky_solve(&h, &g)?;
    let poses = pose_step(&index, &x[..np]);
    let disps = depth_var
        .iter()
        .map(|slot| slot.map_or(0.0, |c| x[c]))
        .collect();
    Ok(Step { poses, disps })
}
