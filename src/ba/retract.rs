//! Retraction of poses and inverse depths (the depths' part is the CPU twin of
//! `shaders/ba_retract.wgsl`):
//! `G_k ← Exp(Δξ_k) · G_k` (left, tangent `[τ; φ]`) for free poses and
//! `d ← max(d + Δd, min_disp)` for free inverse depths.

use super::problem::DbaProblem;
use super::schur::{Step, depth_is_variable};

/// Applies `step` to the free poses and depths of `problem`.
pub fn retract(problem: &mut DbaProblem, step: &Step, min_disp: f64) {
    for (k, (pose, xi)) in problem
        .cam_from_world
        .iter_mut()
        .zip(&step.poses)
        .enumerate()
    {
        if !problem.fixed_poses[k] {
            *pose = pose.retract(xi);
        }
    }
    for k in 0..problem.disps.len() {
        if depth_is_variable(problem, k) {
            problem.disps[k] = (problem.disps[k] + step.disps[k]).max(min_disp);
        }
    }
}
