//! Pose-graph optimisation over Sim(3) (ORB-SLAM T-RO 2015 §VII-C, `OptimizeEssentialGraph`;
//! Strasdat et al., "Scale drift-aware large scale monocular SLAM", RSS 2010).
//!
//! - Nodes are `S_i = cam_i_from_world` as similarities (scale 1 for a metric map); some are
//!   fixed.
//! - An edge `(i, j)` holds a measured relative transform `S_ij ≈ S_i · S_j⁻¹` (camera `i`
//!   from camera `j`) and the residual `e_ij = Log(S_ij · S_j · S_i⁻¹) ∈ ℝ⁷` (`[τ; φ; σ]`),
//!   zero when the nodes agree with the measurement.
//! - Gauss-Newton with Levenberg-Marquardt damping on the left retraction
//!   `S_i ← Exp(δ_i) · S_i`; Jacobians by central differences of the residual (7 small
//!   evaluations per node of an edge), the normal equations solved by faer's sparse Cholesky.
//! - With `fix_scale` (metric modes: rgbd, stereo, prior) the scale coordinate of every
//!   update is zero: the problem is the SE(3) pose graph.

use crate::geometry::sim3::{Sim3, Vec7};
use faer::Side;
use faer::prelude::Solve;

/// One relative-pose constraint.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseEdge {
    /// The first node.
    pub i: usize,
    /// The second node.
    pub j: usize,
    /// Measured `S_i · S_j⁻¹`.
    pub i_from_j: Sim3,
    /// Weight of the squared residual.
    pub weight: f64,
}

/// The outcome of [`optimise`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseGraphReport {
    /// Iterations run.
    pub iterations: usize,
    /// `Σ w |e|²` before.
    pub initial_cost: f64,
    /// `Σ w |e|²` after.
    pub final_cost: f64,
}

/// The residual `Log(S_ij · S_j · S_i⁻¹)`.
pub fn residual(i_from_j: &Sim3, s_i: &Sim3, s_j: &Sim3) -> Vec7 {
    (*i_from_j * *s_j * s_i.inverse()).log()
}

fn cost(nodes: &[Sim3], edges: &[PoseEdge]) -> f64 {
    edges
        .iter()
        .map(|e| {
            let r = residual(&e.i_from_j, &nodes[e.i], &nodes[e.j]);
            e.weight * r.iter().map(|v| v * v).sum::<f64>()
        })
        .sum()
}

/// Optimises `nodes` (those with `fixed[i]` stay) against `edges` for at most `iterations`
/// Levenberg-Marquardt steps (module docs).
pub fn optimise(
    nodes: &mut [Sim3],
    fixed: &[bool],
    edges: &[PoseEdge],
    fix_scale: bool,
    iterations: usize,
) -> PoseGraphReport {
    let n = nodes.len();
    let d = if fix_scale { 6 } else { 7 };
    // Column of each free node's block.
    let mut block = vec![usize::MAX; n];
    let mut n_free = 0;
    for i in 0..n {
        if !fixed[i] {
            block[i] = n_free;
            n_free += 1;
        }
    }
    let initial_cost = cost(nodes, edges);
    let mut report = PoseGraphReport {
        iterations: 0,
        initial_cost,
        final_cost: initial_cost,
    };
    if n_free == 0 || edges.is_empty() {
        return report;
    }
    let dim = d * n_free;
    let mut lambda = 1e-4;
    let mut current = initial_cost;
    const H: f64 = 1e-6;
    for _ in 0..iterations {
        report.iterations += 1;
        let mut hess: std::collections::BTreeMap<(usize, usize), f64> = Default::default();
        let mut grad = vec![0.0; dim];
        for e in edges {
            let r = residual(&e.i_from_j, &nodes[e.i], &nodes[e.j]);
            // Jacobian columns of the free endpoints, by central differences.
            let mut jac: Vec<(usize, [Vec7; 7])> = Vec::with_capacity(2);
            for (node, is_i) in [(e.i, true), (e.j, false)] {
                if fixed[node] {
                    continue;
                }
                let mut cols = [[0.0; 7]; 7];
                for (k, col) in cols.iter_mut().enumerate().take(d) {
                    let mut delta = [0.0; 7];
                    delta[k] = H;
                    let plus = nodes[node].retract(&delta);
                    delta[k] = -H;
                    let minus = nodes[node].retract(&delta);
                    let (rp, rm) = if is_i {
                        (
                            residual(&e.i_from_j, &plus, &nodes[e.j]),
                            residual(&e.i_from_j, &minus, &nodes[e.j]),
                        )
                    } else {
                        (
                            residual(&e.i_from_j, &nodes[e.i], &plus),
                            residual(&e.i_from_j, &nodes[e.i], &minus),
                        )
                    };
                    for m in 0..7 {
                        col[m] = (rp[m] - rm[m]) / (2.0 * H);
                    }
                }
                jac.push((block[node], cols));
            }
            for (ba, ja) in &jac {
                for a in 0..d {
                    let g: f64 = (0..7).map(|m| ja[a][m] * r[m]).sum();
                    grad[ba * d + a] += e.weight * g;
                    for (bb, jb) in &jac {
                        for (b, jbb) in jb.iter().enumerate().take(d) {
                            let (row, col) = (ba * d + a, bb * d + b);
                            if row < col {
                                continue;
                            }
                            let h: f64 = (0..7).map(|m| ja[a][m] * jbb[m]).sum();
                            *hess.entry((row, col)).or_insert(0.0) += e.weight * h;
                        }
                    }
                }
            }
        }
        let mut improved = false;
        for _ in 0..8 {
            let mut triplets: Vec<faer::sparse::Triplet<usize, usize, f64>> = hess
                .iter()
                .map(|(&(r, c), &v)| faer::sparse::Triplet::new(r, c, v))
                .collect();
            for k in 0..dim {
                let diag = hess.get(&(k, k)).copied().unwrap_or(0.0);
                triplets.push(faer::sparse::Triplet::new(
                    k,
                    k,
                    lambda * diag.max(1e-9) + 1e-12,
                ));
            }
            let Ok(a) = faer::sparse::SparseColMat::<usize, f64>::try_new_from_triplets(
                dim, dim, &triplets,
            ) else {
                return report;
            };
            let Ok(llt) = a.sp_cholesky(Side::Lower) else {
                lambda *= 10.0;
                continue;
            };
            let b = faer::Mat::<f64>::from_fn(dim, 1, |r, _| -grad[r]);
            let x = llt.solve(&b);
            let trial: Vec<Sim3> = (0..n)
                .map(|i| {
                    if fixed[i] {
                        return nodes[i];
                    }
                    let mut delta = [0.0; 7];
                    for (k, v) in delta.iter_mut().enumerate().take(d) {
                        *v = x[(block[i] * d + k, 0)];
                    }
                    nodes[i].retract(&delta)
                })
                .collect();
            let c = cost(&trial, edges);
            if c.is_finite() && c < current {
                nodes.copy_from_slice(&trial);
                let gain = (current - c) / current.max(1e-300);
                current = c;
                lambda = (lambda / 3.0).max(1e-9);
                improved = gain > 1e-9;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    report.final_cost = current;
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::so3::So3;
    use glam::DVec3;

    /// A ring of `n` cameras around a circle, `cam_from_world`.
    fn ring(n: usize) -> Vec<Sim3> {
        (0..n)
            .map(|k| {
                let a = k as f64 / n as f64 * std::f64::consts::TAU;
                let world_from_cam = Sim3::new(
                    So3::exp(DVec3::new(0.0, -a, 0.0)),
                    DVec3::new(2.0 * a.cos(), 0.0, 2.0 * a.sin()),
                    1.0,
                );
                world_from_cam.inverse()
            })
            .collect()
    }

    fn max_error(a: &[Sim3], b: &[Sim3]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x.inverse().translation - y.inverse().translation).length())
            .fold(0.0, f64::max)
    }

    /// The odometry of a ring with a drift added to every step, and one exact loop edge.
    fn drifted(truth: &[Sim3], scale_drift: f64) -> (Vec<Sim3>, Vec<PoseEdge>) {
        let n = truth.len();
        let drift = Sim3::new(
            So3::exp(DVec3::new(0.0, 0.01, 0.004)),
            DVec3::new(0.01, 0.0, 0.0),
            scale_drift,
        );
        let mut edges = Vec::new();
        let mut nodes = vec![truth[0]];
        for k in 1..n {
            let meas = drift * truth[k] * truth[k - 1].inverse();
            nodes.push(meas * nodes[k - 1]);
            edges.push(PoseEdge {
                i: k,
                j: k - 1,
                i_from_j: meas,
                weight: 1.0,
            });
        }
        edges.push(PoseEdge {
            i: n - 1,
            j: 0,
            i_from_j: truth[n - 1] * truth[0].inverse(),
            weight: 1.0,
        });
        (nodes, edges)
    }

    #[test]
    fn a_loop_edge_pulls_a_drifted_se3_ring_back() {
        let truth = ring(40);
        let (mut nodes, edges) = drifted(&truth, 1.0);
        let before = max_error(&nodes, &truth);
        let mut fixed = vec![false; nodes.len()];
        fixed[0] = true;
        let r = optimise(&mut nodes, &fixed, &edges, true, 20);
        let after = max_error(&nodes, &truth);
        assert!(r.final_cost < 0.05 * r.initial_cost, "{r:?}");
        assert!(after < 0.25 * before, "{before} -> {after}");
        assert!(nodes.iter().all(|s| (s.scale - 1.0).abs() < 1e-12));
    }

    #[test]
    fn sim3_graphs_correct_scale_drift() {
        let truth = ring(30);
        let (mut nodes, edges) = drifted(&truth, 1.01);
        let before = max_error(&nodes, &truth);
        let mut fixed = vec![false; nodes.len()];
        fixed[0] = true;
        let mut fixed_scale = nodes.clone();
        optimise(&mut fixed_scale, &fixed, &edges, true, 20);
        let r = optimise(&mut nodes, &fixed, &edges, false, 30);
        assert!(r.final_cost < 0.05 * r.initial_cost, "{r:?}");
        let after = max_error(&nodes, &truth);
        assert!(after < 0.3 * before, "{before} -> {after}");
        // Scale is a free coordinate here: the last camera's scale moved towards the truth's.
        assert!((nodes[29].scale - 1.0).abs() < (1.01f64.powi(29) - 1.0).abs());
    }

    #[test]
    fn consistent_edges_leave_the_nodes_alone() {
        let truth = ring(10);
        let mut edges = Vec::new();
        for k in 1..10 {
            edges.push(PoseEdge {
                i: k,
                j: k - 1,
                i_from_j: truth[k] * truth[k - 1].inverse(),
                weight: 1.0,
            });
        }
        let mut nodes = truth.clone();
        let mut fixed = vec![false; 10];
        fixed[3] = true;
        let r = optimise(&mut nodes, &fixed, &edges, false, 5);
        assert!(r.initial_cost < 1e-20 && max_error(&nodes, &truth) < 1e-9);
    }
}
