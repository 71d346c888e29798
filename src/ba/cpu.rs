//! The CPU backend: the stages of [`super::solver`] in f64 (linearise → reduce and eliminate →
//! back-substitute → retract), parallel over edges and frames with rayon and deterministic for
//! any thread count.

use super::BaBackend;
use super::linearize::{Linearization, linearize_into, sensor_cost};
use super::problem::{BaConfig, BaError, BaReport, DbaProblem};
use super::retract::retract;
use super::schur::{ReducedSystem, Step, back_substitute, reduce};
use super::solver::{self, BaKernels, PoseSystem};
use crate::geometry::Vec6;
use std::sync::{Mutex, PoisonError};

/// The CPU stages over a linearisation workspace (kept from one solve to the next by
/// [`CpuBackend`]; the values left in it are never read, so a fresh one gives the same result).
#[derive(Debug)]
pub struct CpuKernels<'a> {
    lin: &'a mut Linearization,
    sys: Option<ReducedSystem>,
}

impl<'a> CpuKernels<'a> {
    /// The stages over the buffers of `lin`.
    pub fn new(lin: &'a mut Linearization) -> Self {
        Self { lin, sys: None }
    }

    /// The linearisation of the last [`BaKernels::linearize`].
    pub fn linearization(&self) -> &Linearization {
        self.lin
    }

    /// The reduced system and depth terms of the last [`BaKernels::reduce`].
    pub fn reduced(&self) -> Option<&ReducedSystem> {
        self.sys.as_ref()
    }
}

/// A stage called out of the driver's order.
fn not_reduced() -> BaError {
    BaError::Unsupported("a CPU BA stage ran before `reduce`".into())
}

impl BaKernels for CpuKernels<'_> {
    fn linearize(&mut self, problem: &DbaProblem, config: &BaConfig) -> Result<(), BaError> {
        linearize_into(problem, config, self.lin);
        Ok(())
    }

    fn linearized_cost(&self, problem: &DbaProblem) -> Option<f64> {
        Some(self.lin.reprojection_cost() + sensor_cost(problem))
    }

    fn reduce(&mut self, problem: &DbaProblem, config: &BaConfig) -> Result<(), BaError> {
        // The last system is dropped first: two are never held at once.
        self.sys = None;
        self.sys = Some(reduce(problem, config, self.lin));
        Ok(())
    }

    fn assemble(&mut self, _: &DbaProblem, _: &BaConfig) -> Result<PoseSystem<'_>, BaError> {
        let sys = self.sys.as_ref().ok_or_else(not_reduced)?;
        Ok(PoseSystem {
            index: &sys.index,
            s: &sys.s,
            rhs: &sys.rhs,
        })
    }

    fn back_substitute(
        &mut self,
        problem: &DbaProblem,
        poses: &[Vec6],
    ) -> Result<Vec<f64>, BaError> {
        let sys = self.sys.as_ref().ok_or_else(not_reduced)?;
        Ok(back_substitute(problem, self.lin, sys, poses))
    }

    fn retract(
        &mut self,
        problem: &mut DbaProblem,
        step: &Step,
        config: &BaConfig,
    ) -> Result<(), BaError> {
        retract(problem, step, config.min_disp);
        Ok(())
    }

    fn finish(&mut self, _: &mut DbaProblem) -> Result<(), BaError> {
        Ok(())
    }
}

/// The f64 CPU backend, with its linearisation workspace kept between solves (behind a lock,
/// since [`BaBackend::solve`] takes `&self`; concurrent solves take turns).
#[derive(Debug, Default)]
pub struct CpuBackend {
    workspace: Mutex<Linearization>,
}

impl CpuBackend {
    /// A backend with an empty workspace.
    pub fn new() -> Self {
        Self::default()
    }
}

impl BaBackend for CpuBackend {
    fn name(&self) -> &str {
        "cpu"
    }

    fn solve(&self, problem: &mut DbaProblem, config: &BaConfig) -> Result<BaReport, BaError> {
        let mut lin = self
            .workspace
            .lock()
            .unwrap_or_else(PoisonError::into_inner);
        solve_with(problem, config, &mut lin)
    }

    fn workspace_bytes(&self) -> usize {
        self.workspace.lock().map_or(0, |lin| lin.capacity_bytes())
    }
}

/// Runs up to `config.iterations` damped Gauss–Newton iterations on `problem` in place on the
/// CPU ([`solver::solve`]).
///
/// Bad input is an error; a numerical failure ends the solve with the estimate of the last
/// completed iteration and a status saying why.
pub fn solve(problem: &mut DbaProblem, config: &BaConfig) -> Result<BaReport, BaError> {
    solve_with(problem, config, &mut Linearization::default())
}

/// [`solve`] with a caller's linearisation buffers, kept from one solve to the next (the values
/// left in `lin` are never read, so the result is the same as [`solve`]'s).
pub fn solve_with(
    problem: &mut DbaProblem,
    config: &BaConfig,
    lin: &mut Linearization,
) -> Result<BaReport, BaError> {
    solver::solve(problem, config, |_| Ok(CpuKernels::new(lin)))
}
