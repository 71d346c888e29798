//! Dense bundle adjustment (DROID-SLAM §3.3, eqs. 4–5).
//!
//! Given edges `(i, j)`, per-pixel targets `p*_ij` and confidence weights `w_ij` (two per
//! pixel, the diagonal of `Σ_ij⁻¹`), minimise over keyframe poses `G` (SE3, `cam_from_world`)
//! and per-pixel inverse depths `d` at 1/8 resolution
//! ```text
//! E(G, d) = Σ_(i,j) Σ_p ρ(‖p*_ij − Π(G_ij ∘ Π⁻¹(p, d_i)) ‖²_Σij) + α Σ_k [sensor valid] (d_k − d_sensor,k)²
//! ```
//! with `G_ij = C · G_j · G_i⁻¹` (`C = I` for the left camera, `right_from_left` for the right
//! camera of a stereo rig, which is fixed and known) and `ρ` the identity or Huber.
//!
//! Each iteration is a Gauss–Newton step linearised in the Lie algebra (left perturbations
//! `G ← Exp(ξ) G`, tangent `[τ; φ]`), with Levenberg–Marquardt damping on the pose diagonal
//! (`B_kk ← B_kk (1 + lm) + ep`) and the per-pixel damping `η` on inverse depth. The Hessian is
//! `[[B, E], [Eᵀ, C]]` with `C` diagonal; the depths are eliminated
//! (`S = B − E C⁻¹ Eᵀ`, `S Δξ = v − E C⁻¹ w`), the reduced `6n x 6n` system is solved on the host
//! in f64 by Cholesky (faer), then `Δd = C⁻¹ (w − Eᵀ Δξ)` and both are retracted.
//!
//! One driver ([`solver::solve`]) runs the iterations over the stages of a backend
//! ([`solver::BaKernels`]); the status, convergence test, non-finite check and timings are its
//! alone. Its step ([`solver::step`]) is the production step of both backends.
//!
//! | stage | CPU (f64, [`cpu::CpuKernels`]) | wgpu (f32 kernels, [`gpu::WgpuKernels`]) |
//! |---|---|---|
//! | residuals, Jacobians, per-edge blocks | [`linearize::linearize_into`] | `ba_linearize.wgsl` (+ workgroup partial sums) |
//! | block sums, damping, Schur complement | [`schur::reduce`] | `ba_accum.wgsl`, `ba_depth.wgsl`, `ba_schur.wgsl`; pose-pair sums on the host in f64 |
//! | Cholesky of the reduced system | [`schur::cholesky_solve`] (f64, faer), in the driver | same |
//! | back-substitution | [`schur::back_substitute`] | `ba_backsub.wgsl` |
//! | retraction | [`retract::retract`] | `ba_retract.wgsl` (depths); poses on the host in f64 |
//!
//! | module | holds |
//! |---|---|
//! | [`problem`] | [`DbaProblem`], [`BaConfig`], [`BaReport`], errors |
//! | [`solver`] | the driver and the stage trait |
//! | [`linearize`], [`schur`], [`retract`] | the CPU stages (the twins of the kernels) |
//! | [`cpu`], [`gpu`] | the backends ([`BaBackend`]) |
//! | [`dense_ref`] | the dense normal equations (test oracle) |
//! | [`grad`] | implicit differentiation at a solution |
//!
//! Gauge and masks: [`DbaProblem::fixed_poses`] (usually the first `k`), [`DbaProblem::fix_depths`]
//! (motion-only BA; fixing every pose gives depth-only BA), [`DbaProblem::pixel_mask`] and zero
//! weights for invalid pixels, [`BaConfig::huber_px`] for robust weighting.
//!
//! Backends ([`BaBackend`], chosen once and held as `Box<dyn BaBackend>`): [`cpu::CpuBackend`]
//! (f64, rayon, deterministic) and [`gpu::WgpuBackend`] (f32 kernels, no atomics; agrees with
//! the CPU to f32 precision, `tests/ba_gpu.rs`, `tests/ba_kernels.rs`). Differentiation
//! ([`grad`], implicit differentiation at a converged solution) is CPU only.
//!
//! A failed factorisation is reported in [`BaReport::status`] and the estimate of the last
//! completed iteration is kept; no silent zero update is ever applied.

// Small dense blocks (6x6, 2x13) read best as index loops that mirror the equations.
#![allow(clippy::needless_range_loop)]

pub mod cpu;
pub mod dense_ref;
pub mod gpu;
pub mod grad;
pub mod linearize;
pub mod problem;
pub mod retract;
pub mod schur;
pub mod solver;

pub use cpu::{CpuBackend, solve};
pub use problem::{
    BaConfig, BaError, BaReport, BaStatus, BaTimings, Camera, DbaProblem, Edge, SensorDepth,
};

/// A bundle adjustment backend that owns what it needs between solves (a workspace, a device
/// context); one body of tests runs on each, and the engine holds one as `Box<dyn BaBackend>`.
pub trait BaBackend: Send + Sync + std::fmt::Debug {
    /// A short name (`cpu`, `wgpu`).
    fn name(&self) -> &str;
    /// Runs up to `config.iterations` iterations on `problem` in place.
    fn solve(&self, problem: &mut DbaProblem, config: &BaConfig) -> Result<BaReport, BaError>;
    /// Host bytes the backend keeps between solves.
    fn workspace_bytes(&self) -> usize {
        0
    }
}
