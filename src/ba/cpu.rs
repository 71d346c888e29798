//! The CPU backend: damped Gauss–Newton iterations in f64 (linearise → reduce and eliminate →
//! Cholesky → back-substitute and retract), parallel over edges and frames with rayon and
//! deterministic for any thread count.

use super::BaBackend;
use super::linearize::{Linearization, cost, linearize_into, sensor_cost};
use super::problem::{BaConfig, BaError, BaReport, BaStatus, BaTimings, DbaProblem};
use super::retract::retract;
use super::schur::{back_substitute, cholesky_solve, pose_step, reduce};
use std::time::Instant;

/// Milliseconds per second.
const MS_PER_SEC: f64 = 1e3;

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * MS_PER_SEC
}

/// The f64 CPU backend.
#[derive(Clone, Copy, Debug, Default)]
pub struct CpuBackend;

impl BaBackend for CpuBackend {
    fn name(&self) -> &str {
        "cpu"
    }

    fn solve(&self, problem: &mut DbaProblem, config: &BaConfig) -> Result<BaReport, BaError> {
        solve(problem, config)
    }
}

/// Runs up to `config.iterations` damped Gauss–Newton iterations on `problem` in place.
///
/// Bad input is an error; a numerical failure ends the solve with the estimate of the last
/// completed iteration and a status saying why.
pub fn solve(problem: &mut DbaProblem, config: &BaConfig) -> Result<BaReport, BaError> {
    solve_with(problem, config, &mut Linearization::default())
}

/// [`solve`] with a caller's linearisation buffers, kept from one solve to the next (a SLAM
/// run solves thousands of windows of similar size; the values left in `lin` are never read,
/// so the result is the same as [`solve`]'s).
pub fn solve_with(
    problem: &mut DbaProblem,
    config: &BaConfig,
    lin: &mut Linearization,
) -> Result<BaReport, BaError> {
    problem.validate()?;
    config.validate()?;
    let mut timings = BaTimings::default();
    let mut status = BaStatus::MaxIterations;
    let mut iterations = 0;
    let mut initial_cost = None;
    for it in 0..config.iterations {
        let t = Instant::now();
        linearize_into(problem, config, lin);
        timings.linearize_ms += ms_since(t);
        if initial_cost.is_none() {
            initial_cost = Some(lin.reprojection_cost() + sensor_cost(problem));
        }
        let t = Instant::now();
        let sys = reduce(problem, config, lin);
        timings.reduce_ms += ms_since(t);
        let t = Instant::now();
        let solved = cholesky_solve(&sys.s, &sys.rhs);
        timings.solve_ms += ms_since(t);
        let x = match solved {
            Ok(x) => x,
            Err(failure) => {
                status = failure.status(it);
                break;
            }
        };
        let t = Instant::now();
        let poses = pose_step(&sys.index, &x);
        let disps = back_substitute(problem, lin, &sys, &poses);
        if !disps.iter().all(|v| v.is_finite()) {
            status = BaStatus::NonFinite { iteration: it };
            timings.backsub_ms += ms_since(t);
            break;
        }
        let step = super::schur::Step { poses, disps };
        retract(problem, &step, config.min_disp);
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
    let final_cost = cost(problem, config);
    Ok(BaReport {
        status,
        iterations,
        initial_cost: initial_cost.unwrap_or(final_cost),
        final_cost,
        timings,
    })
}
