//! The damped Gauss–Newton driver of dense bundle adjustment (DROID-SLAM §3.3, eqs. 4–5),
//! written once over the stages of a backend ([`BaKernels`]).
//!
//! Per iteration, at the estimate `(G, d)`:
//! 1. linearise the residuals ([`BaKernels::linearize`]);
//! 2. sum the blocks and eliminate the depths ([`BaKernels::reduce`], [`BaKernels::assemble`]):
//!    `S = B − E C⁻¹ Eᵀ`, `rhs = v − E C⁻¹ w`, with `B_kk ← B_kk (1 + lm) + ep`;
//! 3. solve `S Δξ = rhs` on the host in f64 ([`cholesky_solve`]);
//! 4. back-substitute `Δd = C⁻¹ (w − Eᵀ Δξ)` ([`BaKernels::back_substitute`]);
//! 5. retract `G ← Exp(Δξ) G`, `d ← max(d + Δd, min_disp)` ([`BaKernels::retract`]).
//!
//! Steps 2–4 are [`step`], the one production step of every backend (checked against the dense
//! normal equations in `tests/ba_reference.rs`). The driver alone decides the
//! [`BaStatus`]: a failed factorisation or a non-finite value ends the solve before the step is
//! applied, so the estimate of the last completed iteration is kept; the solve has converged
//! when `max |Δξ| <` [`BaConfig::pose_step_tolerance`] and `max |Δd| <`
//! [`BaConfig::disp_step_tolerance`]. Stage wall times are summed into [`BaTimings`] here.

use super::linearize::cost;
use super::problem::{BaConfig, BaError, BaReport, BaStatus, BaTimings, DbaProblem};
use super::schur::{PoseIndex, Step, StepFailure, cholesky_solve, pose_step};
use crate::geometry::Vec6;
use std::time::Instant;

/// Milliseconds per second.
const MS_PER_SEC: f64 = 1e3;

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * MS_PER_SEC
}

/// The damped reduced pose system `S Δξ = rhs` of one iteration, in f64.
#[derive(Clone, Copy, Debug)]
pub struct PoseSystem<'a> {
    /// Pose numbering of the system.
    pub index: &'a PoseIndex,
    /// `S`, `6n x 6n` row-major (`n` free poses).
    pub s: &'a [f64],
    /// `v − E C⁻¹ w`, `6n`.
    pub rhs: &'a [f64],
}

/// The stages of one backend, in the order the driver calls them each iteration.
///
/// The kernels hold whatever state they carry between the stages (linearisation, depth terms,
/// device buffers); `problem` holds the poses and, unless [`BaKernels::finish`] says otherwise,
/// the depths.
pub trait BaKernels {
    /// Linearises the residuals at the current estimate.
    fn linearize(&mut self, problem: &DbaProblem, config: &BaConfig) -> Result<(), BaError>;

    /// The cost `E(G, d)` at the last linearisation point when the kernels computed it there in
    /// f64 ([`cost`]'s value); `None` when the driver is to evaluate [`cost`].
    fn linearized_cost(&self, problem: &DbaProblem) -> Option<f64>;

    /// Sums the linearisation into block sums and depth terms (on the kernels' device).
    fn reduce(&mut self, problem: &DbaProblem, config: &BaConfig) -> Result<(), BaError>;

    /// Maps the block sums of [`BaKernels::reduce`] to the damped reduced pose system (host,
    /// f64).
    fn assemble(
        &mut self,
        problem: &DbaProblem,
        config: &BaConfig,
    ) -> Result<PoseSystem<'_>, BaError>;

    /// `[N, H, W]` `Δd = C⁻¹ (w − Eᵀ Δξ)` for the `[N]` pose updates `poses` (0 where the depth
    /// is not a variable). Nothing is applied.
    fn back_substitute(
        &mut self,
        problem: &DbaProblem,
        poses: &[Vec6],
    ) -> Result<Vec<f64>, BaError>;

    /// Applies `step` to the free poses and depths.
    fn retract(
        &mut self,
        problem: &mut DbaProblem,
        step: &Step,
        config: &BaConfig,
    ) -> Result<(), BaError>;

    /// Leaves the final estimate in `problem` (kernels that keep the depths on a device copy
    /// them back).
    fn finish(&mut self, problem: &mut DbaProblem) -> Result<(), BaError>;
}

/// One damped Gauss–Newton step at the kernels' last linearisation: reduce and eliminate the
/// depths, solve the reduced system in f64, back-substitute. `Ok(Err(_))` when no step could be
/// computed (a factorisation failure or a non-finite value); an `Err` is a backend error.
pub fn step<K: BaKernels + ?Sized>(
    kernels: &mut K,
    problem: &DbaProblem,
    config: &BaConfig,
    timings: &mut BaTimings,
) -> Result<Result<Step, StepFailure>, BaError> {
    let t = Instant::now();
    kernels.reduce(problem, config)?;
    let t_host = Instant::now();
    let sys = kernels.assemble(problem, config)?;
    timings.host_assemble_ms += ms_since(t_host);
    timings.reduce_ms += ms_since(t);
    let t = Instant::now();
    let solved = cholesky_solve(sys.s, sys.rhs);
    timings.solve_ms += ms_since(t);
    let x = match solved {
        Ok(x) => x,
        Err(failure) => return Ok(Err(failure)),
    };
    let t = Instant::now();
    let poses = pose_step(sys.index, &x);
    let disps = kernels.back_substitute(problem, &poses)?;
    let finite = disps.iter().all(|v| v.is_finite());
    timings.backsub_ms += ms_since(t);
    Ok(if finite {
        Ok(Step { poses, disps })
    } else {
        Err(StepFailure::NonFinite)
    })
}

/// Runs up to `config.iterations` iterations on `problem` in place with the kernels that
/// `kernels_for` builds for the validated problem.
///
/// Bad input is an error; a numerical failure ends the solve with the estimate of the last
/// completed iteration and a status saying why.
pub fn solve<K: BaKernels>(
    problem: &mut DbaProblem,
    config: &BaConfig,
    kernels_for: impl FnOnce(&DbaProblem) -> Result<K, BaError>,
) -> Result<BaReport, BaError> {
    problem.validate()?;
    config.validate()?;
    let mut kernels = kernels_for(problem)?;
    let mut timings = BaTimings::default();
    let mut status = BaStatus::MaxIterations;
    let mut iterations = 0;
    let mut initial_cost = None;
    for it in 0..config.iterations {
        let t = Instant::now();
        kernels.linearize(problem, config)?;
        timings.linearize_ms += ms_since(t);
        if initial_cost.is_none() {
            initial_cost = Some(
                kernels
                    .linearized_cost(problem)
                    .unwrap_or_else(|| cost(problem, config)),
            );
        }
        let step = match step(&mut kernels, problem, config, &mut timings)? {
            Ok(step) => step,
            Err(failure) => {
                status = failure.status(it);
                break;
            }
        };
        let t = Instant::now();
        kernels.retract(problem, &step, config)?;
        timings.backsub_ms += ms_since(t);
        iterations += 1;
        let max_pose = step
            .poses
            .iter()
            .flatten()
            .fold(0.0_f64, |m, v| m.max(v.abs()));
        let max_disp = step.disps.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        if max_pose < config.pose_step_tolerance && max_disp < config.disp_step_tolerance {
            status = BaStatus::Converged;
            break;
        }
    }
    kernels.finish(problem)?;
    let final_cost = cost(problem, config);
    Ok(BaReport {
        status,
        iterations,
        initial_cost: initial_cost.unwrap_or(final_cost),
        final_cost,
        timings,
    })
}
