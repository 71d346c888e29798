//! The engine's correlation backend: the on-the-fly ("alt") lookups of one tracking or BA
//! call (DROID-SLAM §3.1, the correlation pyramid sampled at the reprojections), chosen once
//! from `--backend`.
//!
//! A call prepares its lookups once over its feature maps and edges
//! ([`CorrLookup::prepare`]: the CPU pools the target maps, the GPU compiles its volume
//! pipeline), then looks up every round at the round's coordinates. Both give the operator the
//! same values ([`crate::corr::CorrBackend::lookup_alt`]): the CPU computes only the levels the
//! operator reads ([`crate::update::UpdateOperator::alt_levels`]) and leaves the pixels `skip`
//! names untouched; the GPU computes every level and pixel (callers give skipped pixels far
//! coordinates, which read 0 cheaply).

use super::SlamError;
use crate::corr::{AltLevels, CorrConfig, CpuCorr, Edge, FeatureMaps, PooledTargets};
use crate::gpu::GpuContext;
use std::sync::Arc;

/// A correlation backend for the engine (see the module docs).
pub(crate) trait CorrLookup: Send + Sync {
    /// The lookups of one call over `fmaps` and `edges`.
    fn prepare<'a>(
        &'a self,
        fmaps: &'a FeatureMaps<'a>,
        edges: &'a [Edge],
    ) -> Result<Box<dyn PreparedLookup + 'a>, SlamError>;
}

/// The prepared lookups of one call.
pub(crate) trait PreparedLookup {
    /// Looks up the call's edges in `edge_range` at `coords` (theirs only, `[E, H, W, 2]`)
    /// into `out` (`[E, H, W, C]`), computing at least the `levels` the operator reads and
    /// leaving the pixels `skip` names to the caller.
    fn lookup(
        &self,
        edge_range: std::ops::Range<usize>,
        coords: &[f32],
        levels: AltLevels,
        skip: Option<&[bool]>,
        out: &mut [f32],
    ) -> Result<(), SlamError>;
}

/// The CPU's lookups ([`CpuCorr`]).
pub(crate) struct CpuLookup {
    corr: CpuCorr,
}

impl CpuLookup {
    /// The CPU backend of `corr`.
    pub fn new(corr: CpuCorr) -> Self {
        Self { corr }
    }
}

struct CpuPrepared<'a> {
    corr: &'a CpuCorr,
    fmaps: &'a FeatureMaps<'a>,
    edges: &'a [Edge],
    pooled: PooledTargets,
}

impl CorrLookup for CpuLookup {
    fn prepare<'a>(
        &'a self,
        fmaps: &'a FeatureMaps<'a>,
        edges: &'a [Edge],
    ) -> Result<Box<dyn PreparedLookup + 'a>, SlamError> {
        Ok(Box::new(CpuPrepared {
            corr: &self.corr,
            fmaps,
            edges,
            pooled: self.corr.pool_targets(fmaps, edges),
        }))
    }
}

impl PreparedLookup for CpuPrepared<'_> {
    fn lookup(
        &self,
        edge_range: std::ops::Range<usize>,
        coords: &[f32],
        levels: AltLevels,
        skip: Option<&[bool]>,
        out: &mut [f32],
    ) -> Result<(), SlamError> {
        Ok(self.corr.lookup_alt_pooled_into(
            self.fmaps,
            &self.edges[edge_range],
            &self.pooled,
            coords,
            levels,
            skip,
            out,
        )?)
    }
}

/// The GPU's lookups ([`crate::corr::GpuCorr`] on a shared context).
pub(crate) struct GpuLookup {
    ctx: Arc<GpuContext>,
    config: CorrConfig,
}

impl GpuLookup {
    /// The GPU backend on `ctx` for `config`.
    pub fn new(ctx: Arc<GpuContext>, config: CorrConfig) -> Self {
        Self { ctx, config }
    }
}

struct GpuPrepared<'a> {
    gpu: crate::corr::GpuCorr<'a>,
    fmaps: &'a FeatureMaps<'a>,
    edges: &'a [Edge],
}

impl CorrLookup for GpuLookup {
    fn prepare<'a>(
        &'a self,
        fmaps: &'a FeatureMaps<'a>,
        edges: &'a [Edge],
    ) -> Result<Box<dyn PreparedLookup + 'a>, SlamError> {
        // Building the correlation compiles its volume pipeline: once per call, not per round.
        let gpu = crate::corr::GpuCorr::new(
            &self.ctx,
            self.config,
            crate::corr::GpuCorrOptions::default(),
        )?;
        Ok(Box::new(GpuPrepared { gpu, fmaps, edges }))
    }
}

impl PreparedLookup for GpuPrepared<'_> {
    fn lookup(
        &self,
        edge_range: std::ops::Range<usize>,
        coords: &[f32],
        _levels: AltLevels,
        _skip: Option<&[bool]>,
        out: &mut [f32],
    ) -> Result<(), SlamError> {
        use crate::corr::CorrBackend as _;
        let values = self
            .gpu
            .lookup_alt(self.fmaps, &self.edges[edge_range], coords)?;
        if values.len() != out.len() {
            return Err(SlamError::Corr(crate::corr::CorrError::Shape {
                what: "gpu alt lookup output",
                expected: out.len().to_string(),
                got: values.len().to_string(),
            }));
        }
        out.copy_from_slice(&values);
        Ok(())
    }
}
