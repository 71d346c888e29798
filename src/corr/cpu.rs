//! CPU correlation backend: the volume through faer's GEMM, pooling and lookup on rayon.
//!
//! - Volume: per edge, `C = F_i F_jᵀ · s` (the maps' scale, `1/sqrt(D)` by default) with `F_i, F_j` viewed as row-major
//!   `[H·W, D]` matrices and `C` as a row-major `[H·W, H·W]` matrix; the scale is folded into
//!   the GEMM's `alpha`, so no pass over the output follows. faer parallelises each GEMM
//!   (`Par::rayon(0)`: rayon's pool).
//! - Pooling: level `k` from level `k − 1`, 2×2 average with floor sizes, rows in parallel.
//! - Lookup: with integer offsets the `(2r + 1)²` samples of one level share the pixel's
//!   fractional weights, so each is a bilinear mix of four of the `(2r + 2)²` cells around the
//!   window (see [`super`] for the order of the channels and the gradient convention). An
//!   interior window (no cell outside the map) reads the level row in place; a border window
//!   first gathers the cells into a zero-padded grid. Pixels run in parallel in tasks of
//!   consecutive pixels; within a task the cells of the pixel `LOOKUP_PREFETCH_PIXELS` ahead
//!   are software-prefetched (the volume rows are scattered, so the lookup is bound by memory
//!   latency), and the default radius gets a fixed-size, vectorised interpolation. Every path
//!   evaluates the same expressions in the same order, so all give the same bits (tested).
//! - VJP: fused per pixel (values and Jacobian on the stack), no `[E, H, W, C, 2]` array.
//! - Alternate path: the same gather, but each cell is `s · <f_i(p), pool_k(f_j)(cell)>`
//!   computed on the fly from the average-pooled target features (compute-bound: `(2r + 2)²`
//!   dot products of length D per pixel and level).
//!
//! All functions are deterministic: every output element is computed by one task in a fixed
//! order, so results do not depend on the number of threads (faer's GEMM included, which
//! splits over output blocks, not over D).

use super::{
    AltLevels, CorrBackend, CorrConfig, CorrError, CorrLevel, CorrPyramid, Edge, FAR_COORD_PX,
    FeatureMaps, MAX_LEVELS, MAX_RADIUS, check_coords, level_shape, peak_is_interior, window_peak,
};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Source pixels per rayon task in the lookup (amortises task overhead, keeps caches warm).
const LOOKUP_PIXELS_PER_TASK: usize = 64;
/// Volume rows per rayon task in the pooling.
const POOL_ROWS_PER_TASK: usize = 64;
/// Source pixels per rayon task in the alternate (on-the-fly) lookup.
const ALT_PIXELS_PER_TASK: usize = 16;
/// Pixels ahead of the current one whose level rows the stored lookup prefetches (hides the
/// memory latency of the scattered volume rows).
const LOOKUP_PREFETCH_PIXELS: usize = 8;
/// Largest channel count `MAX_LEVELS · (2·MAX_RADIUS + 1)²` (per-pixel stack buffers).
const MAX_CHANNELS: usize = MAX_LEVELS * (2 * MAX_RADIUS + 1) * (2 * MAX_RADIUS + 1);
/// Largest gather grid `(2·MAX_RADIUS + 2)²`, kept on the stack.
const MAX_GRID: usize = (2 * MAX_RADIUS + 2) * (2 * MAX_RADIUS + 2);
/// Independent accumulators in [`dot`] (lets the compiler vectorise the sum).
const DOT_LANES: usize = 8;

/// The CPU backend.
#[derive(Clone, Copy, Debug)]
pub struct CpuCorr {
    config: CorrConfig,
}

impl CpuCorr {
    /// A backend with the given levels and radius.
    pub fn new(config: CorrConfig) -> Result<Self, CorrError> {
        config.validate()?;
        Ok(Self { config })
    }

    /// Threads rayon (and so faer) uses.
    pub fn threads(&self) -> usize {
        rayon::current_num_threads()
    }

    /// Builds the pyramid into `pyramid`, reusing its allocation when the shape matches (the
    /// steady state of a SLAM loop); otherwise it is reallocated.
    pub fn build_into(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        pyramid: &mut CorrPyramid,
    ) -> Result<(), CorrError> {
        self.volume_into(fmaps, edges, pyramid)?;
        self.pool_into(pyramid);
        Ok(())
    }

    /// Level 0 only (the GEMMs); levels `≥ 1` are left stale until [`Self::pool_into`].
    pub fn volume_into(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        pyramid: &mut CorrPyramid,
    ) -> Result<(), CorrError> {
        fmaps.check_edges(edges)?;
        let (h, w, d) = (fmaps.h(), fmaps.w(), fmaps.d());
        let fresh = CorrPyramid::zeros(0, h, w, self.config);
        let same = pyramid.edges == edges.len()
            && pyramid.h == h
            && pyramid.w == w
            && pyramid.config == self.config
            && pyramid
                .levels
                .iter()
                .zip(&fresh.levels)
                .all(|(a, b)| a.h2 == b.h2 && a.w2 == b.w2)
            && pyramid.levels.len() == fresh.levels.len();
        if !same {
            *pyramid = CorrPyramid::zeros(edges.len(), h, w, self.config);
        }
        let hw = h * w;
        let scale = fmaps.scale();
        let level0 = &mut pyramid.levels[0].data;
        for (e, dst) in edges.iter().zip(level0.chunks_exact_mut(hw * hw)) {
            let lhs = MatRef::from_row_major_slice(fmaps.frame(e.i), hw, d);
            let rhs = MatRef::from_row_major_slice(fmaps.frame(e.j), hw, d).transpose();
            let out = MatMut::from_row_major_slice_mut(dst, hw, hw);
            matmul(out, Accum::Replace, lhs, rhs, scale, Par::rayon(0));
        }
        Ok(())
    }

    /// Levels `1..levels` from level 0 (2×2 average pooling, floor sizes).
    pub fn pool_into(&self, pyramid: &mut CorrPyramid) {
        for k in 1..pyramid.levels.len() {
            let (done, rest) = pyramid.levels.split_at_mut(k);
            pool_level(&done[k - 1], &mut rest[0]);
        }
    }

    /// Samples `pyramid` at `coords` `[E, H, W, 2]` into `out` `[E, H, W, C]`.
    pub fn lookup_into(
        &self,
        pyramid: &CorrPyramid,
        coords: &[f32],
        out: &mut [f32],
    ) -> Result<(), CorrError> {
        self.check_pyramid(pyramid)?;
        check_coords(coords, pyramid.edges, pyramid.h, pyramid.w)?;
        check_out(
            out,
            "lookup output",
            pyramid.edges * pyramid.pixels(),
            self.config.channels(),
        )?;
        self.sample_stored(pyramid, coords, out, None);
        Ok(())
    }

    /// The lookup and its Jacobian with respect to the coordinates: returns `(values, jac)`
    /// with `values` `[E, H, W, C]` and `jac` `[E, H, W, C, 2]` (`∂/∂x, ∂/∂y` in level-0
    /// pixels; one-sided at integer coordinates, see [`super`]).
    pub fn lookup_with_jacobian(
        &self,
        pyramid: &CorrPyramid,
        coords: &[f32],
    ) -> Result<(Vec<f32>, Vec<f32>), CorrError> {
        self.check_pyramid(pyramid)?;
        check_coords(coords, pyramid.edges, pyramid.h, pyramid.w)?;
        let n = pyramid.edges * pyramid.pixels() * self.config.channels();
        let mut out = vec![0.0; n];
        let mut jac = vec![0.0; 2 * n];
        self.sample_stored(pyramid, coords, &mut out, Some(&mut jac));
        Ok((out, jac))
    }

    /// Vector-Jacobian product for the differentiable path: given `grad_out = ∂L/∂out`
    /// `[E, H, W, C]`, returns `∂L/∂coords` `[E, H, W, 2]`.
    pub fn lookup_vjp_coords(
        &self,
        pyramid: &CorrPyramid,
        coords: &[f32],
        grad_out: &[f32],
    ) -> Result<Vec<f32>, CorrError> {
        self.check_pyramid(pyramid)?;
        check_coords(coords, pyramid.edges, pyramid.h, pyramid.w)?;
        let c = self.config.channels();
        let total = pyramid.edges * pyramid.pixels();
        check_out(grad_out, "grad_out", total, c)?;
        // Fused: each pixel's values and Jacobian live only on the stack, and the sum runs over
        // the channels in order (the same as reducing `lookup_with_jacobian`'s output).
        let mut grad = vec![0.0f32; 2 * total];
        grad.par_chunks_mut(2 * LOOKUP_PIXELS_PER_TASK)
            .enumerate()
            .for_each(|(t, chunk)| {
                let mut grid = [0.0f32; MAX_GRID];
                let mut out_px = [0.0f32; MAX_CHANNELS];
                let mut jac_px = [0.0f32; 2 * MAX_CHANNELS];
                for (n, gp) in chunk.chunks_exact_mut(2).enumerate() {
                    let global = t * LOOKUP_PIXELS_PER_TASK + n;
                    let (out_px, jac_px) = (&mut out_px[..c], &mut jac_px[..2 * c]);
                    self.sample_pixel(
                        pyramid,
                        coords,
                        global,
                        &mut grid,
                        out_px,
                        Some(jac_px),
                        Path::Fast,
                    );
                    let (mut gx, mut gy) = (0.0f32, 0.0f32);
                    let g = &grad_out[global * c..(global + 1) * c];
                    for (gc, jc) in g.iter().zip(jac_px.chunks_exact(2)) {
                        gx += gc * jc[0];
                        gy += gc * jc[1];
                    }
                    gp[0] = gx;
                    gp[1] = gy;
                }
            });
        Ok(grad)
    }

    /// The on-the-fly lookup into `out` `[E, H, W, C]` (see [`CorrBackend::lookup_alt`]).
    pub fn lookup_alt_into(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        coords: &[f32],
        out: &mut [f32],
    ) -> Result<(), CorrError> {
        self.lookup_alt_levels_into(fmaps, edges, coords, AltLevels::All, out)
    }

    /// [`Self::lookup_alt_into`] computing, per pixel, only the levels `levels` asks for (the
    /// other windows are 0).
    pub fn lookup_alt_levels_into(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        coords: &[f32],
        levels: AltLevels,
        out: &mut [f32],
    ) -> Result<(), CorrError> {
        self.lookup_alt_skipping_into(fmaps, edges, coords, levels, None, out)
    }

    /// [`Self::lookup_alt_levels_into`] that leaves the pixels with `skip[e·H·W + p]` set as
    /// they are in `out` (not even zeroed): for callers that do not read them.
    pub fn lookup_alt_skipping_into(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        coords: &[f32],
        levels: AltLevels,
        skip: Option<&[bool]>,
        out: &mut [f32],
    ) -> Result<(), CorrError> {
        // The edges are checked by the lookup (pooling skips out-of-range targets).
        let pooled = self.pool_targets(fmaps, edges);
        self.lookup_alt_pooled_into(fmaps, edges, &pooled, coords, levels, skip, out)
    }

    /// The pooled maps (levels `1..levels`) of every frame that is some edge's target, the
    /// frames in parallel. Pooling depends on the feature maps only, so a caller that looks up
    /// the same `fmaps` in several rounds pools once ([`Self::lookup_alt_pooled_into`]).
    /// Edges with an out-of-range target are ignored here (the lookup reports them).
    pub fn pool_targets(&self, fmaps: &FeatureMaps<'_>, edges: &[Edge]) -> PooledTargets {
        let (h, w, d) = (fmaps.h(), fmaps.w(), fmaps.d());
        let mut targets: Vec<usize> = edges
            .iter()
            .map(|e| e.j)
            .filter(|&j| j < fmaps.frames())
            .collect();
        targets.sort_unstable();
        targets.dedup();
        let levels = self.config.levels;
        let maps: Vec<(usize, Vec<Vec<f32>>)> = targets
            .par_iter()
            .map(|&j| (j, pool_fmap(fmaps.frame(j), h, w, d, levels)))
            .collect();
        let mut frames = vec![None; fmaps.frames()];
        for (j, m) in maps {
            frames[j] = Some(m);
        }
        PooledTargets {
            shape: (fmaps.frames(), h, w, d),
            levels,
            frames,
        }
    }

    /// [`Self::lookup_alt_skipping_into`] with the target maps pooled beforehand by
    /// [`Self::pool_targets`] for the same `fmaps` (checked: shape, levels, and every edge's
    /// target pooled). The output is the same.
    #[allow(clippy::too_many_arguments)]
    pub fn lookup_alt_pooled_into(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        pooled: &PooledTargets,
        coords: &[f32],
        levels: AltLevels,
        skip: Option<&[bool]>,
        out: &mut [f32],
    ) -> Result<(), CorrError> {
        fmaps.check_edges(edges)?;
        let (h, w, d) = (fmaps.h(), fmaps.w(), fmaps.d());
        let hw = h * w;
        check_coords(coords, edges.len(), h, w)?;
        let c = self.config.channels();
        check_out(out, "alt lookup output", edges.len() * hw, c)?;
        if let Some(skip) = skip
            && skip.len() != edges.len() * hw
        {
            return Err(CorrError::Shape {
                what: "alt lookup skip mask",
                expected: format!("{} values ([E, H, W])", edges.len() * hw),
                got: format!("{} values", skip.len()),
            });
        }
        if pooled.shape != (fmaps.frames(), h, w, d) || pooled.levels != self.config.levels {
            return Err(CorrError::Shape {
                what: "pooled target maps",
                expected: format!(
                    "{} frames of {h}x{w}x{d}, {} levels",
                    fmaps.frames(),
                    self.config.levels
                ),
                got: format!(
                    "{} frames of {}x{}x{}, {} levels",
                    pooled.shape.0, pooled.shape.1, pooled.shape.2, pooled.shape.3, pooled.levels
                ),
            });
        }
        if let Some(e) = edges.iter().find(|e| pooled.frames[e.j].is_none()) {
            return Err(CorrError::Shape {
                what: "pooled target maps",
                expected: format!("frame {} pooled (a target)", e.j),
                got: "not pooled".into(),
            });
        }
        let scale = fmaps.scale();
        let config = self.config;
        let job = AltJob {
            fmaps,
            edges,
            coords,
            pooled: &pooled.frames,
            config,
            levels,
            scale,
            skip,
        };
        out.par_chunks_mut(c * ALT_PIXELS_PER_TASK)
            .enumerate()
            .for_each(|(task, chunk)| alt_task(&job, task * ALT_PIXELS_PER_TASK, chunk));
        Ok(())
    }

    fn check_pyramid(&self, pyramid: &CorrPyramid) -> Result<(), CorrError> {
        if pyramid.config != self.config {
            return Err(CorrError::Pyramid(format!(
                "pyramid built with {:?}, backend uses {:?}",
                pyramid.config, self.config
            )));
        }
        let hw = pyramid.pixels();
        for (k, level) in pyramid.levels.iter().enumerate() {
            let (h2, w2) = level_shape(pyramid.h, pyramid.w, k);
            if level.h2 != h2 || level.w2 != w2 || level.data.len() != pyramid.edges * hw * h2 * w2
            {
                return Err(CorrError::Pyramid(format!(
                    "level {k}: expected [{}, {hw}, {h2}·{w2}], got {}x{} cells, {} values",
                    pyramid.edges,
                    level.h2,
                    level.w2,
                    level.data.len()
                )));
            }
        }
        if pyramid.levels.len() != self.config.levels {
            return Err(CorrError::Pyramid(format!(
                "expected {} levels, got {}",
                self.config.levels,
                pyramid.levels.len()
            )));
        }
        Ok(())
    }

    fn sample_stored(
        &self,
        pyramid: &CorrPyramid,
        coords: &[f32],
        out: &mut [f32],
        jac: Option<&mut [f32]>,
    ) {
        self.sample_stored_impl(pyramid, coords, out, jac, Path::Fast);
    }

    /// The stored lookup with an explicit choice of path ([`Path::Gather`] is the plain
    /// gather-then-interpolate path every pixel can take; the tests check that both agree bit
    /// for bit).
    fn sample_stored_impl(
        &self,
        pyramid: &CorrPyramid,
        coords: &[f32],
        out: &mut [f32],
        jac: Option<&mut [f32]>,
        path: Path,
    ) {
        let c = self.config.channels();
        let total = pyramid.edges * pyramid.pixels();
        let task = |(t, chunk): (usize, &mut [f32]), mut jac_chunk: Option<&mut [f32]>| {
            let mut grid = [0.0f32; MAX_GRID];
            let first = t * LOOKUP_PIXELS_PER_TASK;
            let pixels = chunk.len() / c;
            if path == Path::Fast {
                for n in 0..LOOKUP_PREFETCH_PIXELS.min(pixels) {
                    self.prefetch_pixel(pyramid, coords, first + n);
                }
            }
            for (n, out_px) in chunk.chunks_exact_mut(c).enumerate() {
                let global = first + n;
                if path == Path::Fast
                    && n + LOOKUP_PREFETCH_PIXELS < pixels
                    && global + LOOKUP_PREFETCH_PIXELS < total
                {
                    self.prefetch_pixel(pyramid, coords, global + LOOKUP_PREFETCH_PIXELS);
                }
                let jac_px = jac_chunk
                    .as_deref_mut()
                    .map(|j| &mut j[2 * n * c..2 * (n + 1) * c]);
                self.sample_pixel(pyramid, coords, global, &mut grid, out_px, jac_px, path);
            }
        };
        let per_task = c * LOOKUP_PIXELS_PER_TASK;
        match jac {
            None => out
                .par_chunks_mut(per_task)
                .enumerate()
                .for_each(|tc| task(tc, None)),
            Some(jac) => out
                .par_chunks_mut(per_task)
                .enumerate()
                .zip(jac.par_chunks_mut(2 * per_task))
                .for_each(|(tc, j)| task(tc, Some(j))),
        }
    }

    /// Prefetches the grid cells of every level of source pixel `global` (`e·H·W + p`).
    #[inline]
    fn prefetch_pixel(&self, pyramid: &CorrPyramid, coords: &[f32], global: usize) {
        let (x, y) = (coords[2 * global], coords[2 * global + 1]);
        let g = self.config.window_side() + 1;
        for (k, level) in pyramid.levels.iter().enumerate() {
            if let Some(pl) = Placement::new(&self.config, k, x, y, level.h2, level.w2) {
                let cells = level.h2 * level.w2;
                let row = &level.data[global * cells..(global + 1) * cells];
                pl.prefetch(row, level.h2, level.w2, g);
            }
        }
    }

    /// Every level's window of source pixel `global` into `out_px` `[C]` (and `jac_px`
    /// `[C, 2]`).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn sample_pixel(
        &self,
        pyramid: &CorrPyramid,
        coords: &[f32],
        global: usize,
        grid: &mut [f32; MAX_GRID],
        out_px: &mut [f32],
        mut jac_px: Option<&mut [f32]>,
        path: Path,
    ) {
        let config = &self.config;
        let wl = config.window_len();
        let g = config.window_side() + 1;
        let (x, y) = (coords[2 * global], coords[2 * global + 1]);
        for (k, level) in pyramid.levels.iter().enumerate() {
            let (h2, w2) = (level.h2, level.w2);
            let cells = h2 * w2;
            let row = &level.data[global * cells..(global + 1) * cells];
            let win = &mut out_px[k * wl..(k + 1) * wl];
            let jac_win = jac_px
                .as_deref_mut()
                .map(|j| &mut j[2 * k * wl..2 * (k + 1) * wl]);
            let Some(pl) = Placement::new(config, k, x, y, h2, w2) else {
                zero_window(win, jac_win);
                continue;
            };
            if path == Path::Fast && pl.interior(g, h2, w2) {
                let base = pl.by as usize * w2 + pl.bx as usize;
                interpolate(config, &pl, row, base, w2, win, jac_win);
            } else {
                let grid = &mut grid[..g * g];
                gather_row(grid, pl.bx, pl.by, h2, w2, config.radius, row);
                interpolate(config, &pl, grid, 0, g, win, jac_win);
            }
        }
    }
}

impl CorrBackend for CpuCorr {
    type Pyramid = CorrPyramid;

    fn name(&self) -> String {
        "cpu".to_string()
    }

    fn config(&self) -> CorrConfig {
        self.config
    }

    fn build(&self, fmaps: &FeatureMaps<'_>, edges: &[Edge]) -> Result<CorrPyramid, CorrError> {
        let mut pyramid = CorrPyramid::zeros(edges.len(), fmaps.h(), fmaps.w(), self.config);
        self.build_into(fmaps, edges, &mut pyramid)?;
        Ok(pyramid)
    }

    fn lookup(&self, pyramid: &CorrPyramid, coords: &[f32]) -> Result<Vec<f32>, CorrError> {
        let mut out = vec![0.0; pyramid.edges * pyramid.pixels() * self.config.channels()];
        self.lookup_into(pyramid, coords, &mut out)?;
        Ok(out)
    }

    fn lookup_alt(
        &self,
        fmaps: &FeatureMaps<'_>,
        edges: &[Edge],
        coords: &[f32],
    ) -> Result<Vec<f32>, CorrError> {
        let mut out = vec![0.0; edges.len() * fmaps.pixels() * self.config.channels()];
        self.lookup_alt_into(fmaps, edges, coords, &mut out)?;
        Ok(out)
    }

    fn to_host(&self, pyramid: &CorrPyramid) -> Result<CorrPyramid, CorrError> {
        Ok(pyramid.clone())
    }
}

fn check_out(out: &[f32], what: &'static str, pixels: usize, c: usize) -> Result<(), CorrError> {
    if out.len() != pixels * c {
        return Err(CorrError::Shape {
            what,
            expected: format!("{pixels} pixels × {c} channels = {} values", pixels * c),
            got: format!("{} values", out.len()),
        });
    }
    Ok(())
}

/// 2×2 average pooling of every row of `src` (`[rows, hp·wp]`) into `dst` (`[rows, h2·w2]`).
fn pool_level(src: &CorrLevel, dst: &mut CorrLevel) {
    let (wp, h2, w2) = (src.w2, dst.h2, dst.w2);
    let (src_cells, dst_cells) = (src.h2 * src.w2, h2 * w2);
    if dst_cells == 0 || src_cells == 0 {
        return;
    }
    dst.data
        .par_chunks_mut(dst_cells * POOL_ROWS_PER_TASK)
        .zip(src.data.par_chunks(src_cells * POOL_ROWS_PER_TASK))
        .for_each(|(d, s)| {
            for (drow, srow) in d.chunks_exact_mut(dst_cells).zip(s.chunks_exact(src_cells)) {
                for y in 0..h2 {
                    let r0 = &srow[2 * y * wp..2 * y * wp + 2 * w2];
                    let r1 = &srow[(2 * y + 1) * wp..(2 * y + 1) * wp + 2 * w2];
                    for (x, o) in drow[y * w2..(y + 1) * w2].iter_mut().enumerate() {
                        *o = 0.25 * ((r0[2 * x] + r0[2 * x + 1]) + (r1[2 * x] + r1[2 * x + 1]));
                    }
                }
            }
        });
}

/// Average-pools one `[h, w, d]` map into the `levels − 1` maps `[h >> k, w >> k, d]`,
/// `k = 1..levels` (2×2 cascade with floor sizes, the same arithmetic order as `pool_level`);
/// level 0, the map itself, is not copied.
pub fn pool_fmap(fmap: &[f32], h: usize, w: usize, d: usize, levels: usize) -> Vec<Vec<f32>> {
    let mut out: Vec<Vec<f32>> = Vec::with_capacity(levels.saturating_sub(1));
    for k in 1..levels {
        let (hp, wp) = level_shape(h, w, k - 1);
        let (h2, w2) = level_shape(h, w, k);
        let prev: &[f32] = if k == 1 { fmap } else { &out[k - 2] };
        let mut next = Vec::with_capacity(h2 * w2 * d);
        for y in 0..h2 {
            for x in 0..w2 {
                let at = |yy: usize, xx: usize| &prev[(yy * wp + xx) * d..(yy * wp + xx + 1) * d];
                let (a, b) = (at(2 * y, 2 * x), at(2 * y, 2 * x + 1));
                let (c, e) = (at(2 * y + 1, 2 * x), at(2 * y + 1, 2 * x + 1));
                next.extend((0..d).map(|ch| 0.25 * ((a[ch] + b[ch]) + (c[ch] + e[ch]))));
            }
        }
        debug_assert!(hp >= 2 * h2 && wp >= 2 * w2);
        out.push(next);
    }
    out
}

/// The `2^k`-pooled maps of the frames that are targets of an on-the-fly lookup
/// ([`CpuCorr::pool_targets`]); level 0 is the frame's own map and is not copied.
#[derive(Clone, Debug)]
pub struct PooledTargets {
    /// `(frames, H, W, D)` of the feature maps pooled.
    shape: (usize, usize, usize, usize),
    /// Pyramid levels (level 0 included).
    levels: usize,
    /// Per frame, levels `1..levels` when it is a target.
    frames: Vec<Option<Vec<Vec<f32>>>>,
}

impl PooledTargets {
    /// Bytes of the pooled maps.
    pub fn memory_bytes(&self) -> usize {
        self.frames
            .iter()
            .flatten()
            .flatten()
            .map(|l| l.len() * std::mem::size_of::<f32>())
            .sum()
    }
}

/// The shared inputs of one on-the-fly lookup ([`CpuCorr::lookup_alt_levels_into`]).
struct AltJob<'a> {
    fmaps: &'a FeatureMaps<'a>,
    edges: &'a [Edge],
    coords: &'a [f32],
    /// Per frame, its `2^k`-pooled maps (`k ≥ 1`) when it is some edge's target.
    pooled: &'a [Option<Vec<Vec<f32>>>],
    config: CorrConfig,
    levels: AltLevels,
    scale: f32,
    /// Pixels to leave untouched.
    skip: Option<&'a [bool]>,
}

/// The on-the-fly windows of the pixels `first..` that `chunk` `[n, C]` holds (global pixel
/// index over edges × pixels). Compiled for AVX2+FMA too and picked at run time.
#[multiversion::multiversion(targets("x86_64+avx2+fma"))]
fn alt_task(job: &AltJob<'_>, first: usize, chunk: &mut [f32]) {
    let (h, w, d) = (job.fmaps.h(), job.fmaps.w(), job.fmaps.d());
    let hw = h * w;
    let config = job.config;
    let c = config.channels();
    let wl = config.window_len();
    let g = config.window_side() + 1;
    let mut grid = [0.0f32; MAX_GRID];
    for (n, out_px) in chunk.chunks_exact_mut(c).enumerate() {
        let global = first + n;
        if job.skip.is_some_and(|s| s[global]) {
            continue;
        }
        let (e, p) = (global / hw, global % hw);
        let edge = job.edges[e];
        let fi = &job.fmaps.frame(edge.i)[p * d..(p + 1) * d];
        let Some(pyr) = job.pooled[edge.j].as_ref() else {
            out_px.fill(0.0);
            continue;
        };
        let (x, y) = (job.coords[2 * global], job.coords[2 * global + 1]);
        let mut done = false;
        let level0 = job.fmaps.frame(edge.j);
        for (k, fj) in std::iter::once(level0)
            .chain(pyr.iter().map(Vec::as_slice))
            .enumerate()
        {
            let win = &mut out_px[k * wl..(k + 1) * wl];
            if done {
                win.fill(0.0);
                continue;
            }
            let (h2, w2) = level_shape(h, w, k);
            match Placement::new(&config, k, x, y, h2, w2) {
                None => win.fill(0.0),
                Some(pl) => {
                    let grid = &mut grid[..g * g];
                    gather_dots(grid, pl.bx, pl.by, h2, w2, fi, fj, job.scale);
                    interpolate(&config, &pl, grid, 0, g, win, None);
                }
            }
            done = job.levels == AltLevels::UntilInteriorPeak
                && peak_is_interior(window_peak(win).0, config.radius);
        }
    }
}

/// Cells correlated together by [`dots_run`]: their accumulators are independent, so the
/// additions of one cell do not wait on each other, and each `a` chunk is loaded once.
const DOT_CELLS: usize = 8;

/// The on-the-fly gather grid (`g x g`, `g = sqrt(grid.len())`, row-major, y rows) with top-left
/// cell `(bx, by)`: `scale · <fi, fj(cell)>` for cells inside the `h2 x w2` map `fj`
/// (`[h2·w2, D]`), 0 outside. Each grid row is one contiguous run of cells of `fj`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn gather_dots(
    grid: &mut [f32],
    bx: i64,
    by: i64,
    h2: usize,
    w2: usize,
    fi: &[f32],
    fj: &[f32],
    scale: f32,
) {
    let d = fi.len();
    let g = grid.len().isqrt();
    for (gy, row) in grid.chunks_exact_mut(g).enumerate() {
        let cy = by + gy as i64;
        let lo = bx.max(0);
        let hi = (bx + g as i64).min(w2 as i64);
        if cy < 0 || cy >= h2 as i64 || lo >= hi {
            row.fill(0.0);
            continue;
        }
        let (a, b) = ((lo - bx) as usize, (hi - bx) as usize);
        row[..a].fill(0.0);
        row[b..].fill(0.0);
        let first = cy as usize * w2 + lo as usize;
        let cells = &fj[first * d..(first + b - a) * d];
        dots_run(fi, cells, &mut row[a..b], scale);
    }
}

/// `out[c] = scale · <a, cells[c]>` for the consecutive cells `cells` (`[out.len(), D]`), each
/// summed exactly as [`dot`] sums it.
#[inline(always)]
fn dots_run(a: &[f32], cells: &[f32], out: &mut [f32], scale: f32) {
    let d = a.len();
    let mut groups = out.chunks_exact_mut(DOT_CELLS);
    for (n, o) in groups.by_ref().enumerate() {
        dot_group::<DOT_CELLS>(a, &cells[n * DOT_CELLS * d..], o, scale);
    }
    let done = out.len() - out.len() % DOT_CELLS;
    for (c, o) in out[done..].iter_mut().enumerate() {
        *o = dot(a, &cells[(done + c) * d..(done + c + 1) * d]) * scale;
    }
}

/// [`dots_run`] for `N` cells: the same per-cell arithmetic as [`dot`] (lane partial sums in
/// chunk order, their sum, then the tail), with the cells interleaved.
#[inline(always)]
fn dot_group<const N: usize>(a: &[f32], cells: &[f32], out: &mut [f32], scale: f32) {
    let d = a.len();
    let full = d - d % DOT_LANES;
    let mut acc = [[0.0f32; DOT_LANES]; N];
    for k in (0..full).step_by(DOT_LANES) {
        let x = &a[k..k + DOT_LANES];
        for (c, acc_c) in acc.iter_mut().enumerate() {
            let y = &cells[c * d + k..c * d + k + DOT_LANES];
            for l in 0..DOT_LANES {
                acc_c[l] += x[l] * y[l];
            }
        }
    }
    for (c, (o, acc_c)) in out.iter_mut().zip(&acc).enumerate() {
        let mut tail = 0.0;
        for k in full..d {
            tail += a[k] * cells[c * d + k];
        }
        *o = (acc_c.iter().sum::<f32>() + tail) * scale;
    }
}

/// `Σ a·b` with [`DOT_LANES`] independent accumulators.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; DOT_LANES];
    let (ac, bc) = (a.chunks_exact(DOT_LANES), b.chunks_exact(DOT_LANES));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for l in 0..DOT_LANES {
            acc[l] += x[l] * y[l];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ar.iter().zip(br) {
        tail += x * y;
    }
    acc.iter().sum::<f32>() + tail
}

/// Fills the `(2r + 2)²` gather grid (row-major, y rows) with cells of a stored row, 0 outside.
#[inline]
fn gather_row(
    grid: &mut [f32],
    bx: i64,
    by: i64,
    h2: usize,
    w2: usize,
    radius: usize,
    row: &[f32],
) {
    let g = 2 * radius + 2;
    let x_lo = bx.clamp(0, w2 as i64);
    let x_hi = (bx + g as i64).clamp(0, w2 as i64);
    for gy in 0..g {
        let dst = &mut grid[gy * g..(gy + 1) * g];
        let cy = by + gy as i64;
        if cy < 0 || cy >= h2 as i64 || x_lo >= x_hi {
            dst.fill(0.0);
            continue;
        }
        let start = (x_lo - bx) as usize;
        let end = (x_hi - bx) as usize;
        dst[..start].fill(0.0);
        dst[end..].fill(0.0);
        let base = cy as usize * w2;
        dst[start..end].copy_from_slice(&row[base + x_lo as usize..base + x_hi as usize]);
    }
}

/// Which sampling path the stored lookup takes (the fast one everywhere in production; the
/// gather path is the plain reference the fast one is tested against, bit for bit).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Path {
    /// Interior windows read the level row in place, after a software prefetch of the cells
    /// of the pixels ahead.
    Fast,
    /// Every window is first gathered into a zero-padded grid, one cell at a time.
    #[cfg_attr(not(test), allow(dead_code))]
    Gather,
}

/// Where one level's window sits for one coordinate: the `(2r + 2)²` gather grid starts at
/// cell `(bx, by)`, and every sample shares the fractional weights `(fx, fy)`.
#[derive(Clone, Copy, Debug)]
struct Placement {
    /// Column of the grid's left edge, cells.
    bx: i64,
    /// Row of the grid's top edge, cells.
    by: i64,
    /// Fractional x of the coordinate, `[0, 1)`.
    fx: f32,
    /// Fractional y of the coordinate, `[0, 1)`.
    fy: f32,
    /// `2^-k`, the derivative of the level coordinate with respect to the level-0 one.
    inv: f32,
}

impl Placement {
    /// The placement at level `k`, or None when every sample reads 0 (a far or non-finite
    /// coordinate, or an empty level).
    #[inline]
    fn new(
        config: &CorrConfig,
        level: usize,
        x: f32,
        y: f32,
        h2: usize,
        w2: usize,
    ) -> Option<Self> {
        let far = !(x.abs() < FAR_COORD_PX && y.abs() < FAR_COORD_PX);
        if far || h2 == 0 || w2 == 0 {
            return None;
        }
        let inv = 1.0 / (1u32 << level) as f32;
        let (xk, yk) = (x * inv, y * inv);
        let (x0, y0) = (xk.floor(), yk.floor());
        let r = config.radius as i64;
        Some(Self {
            bx: x0 as i64 - r,
            by: y0 as i64 - r,
            fx: xk - x0,
            fy: yk - y0,
            inv,
        })
    }

    /// True when the whole `g × g` grid lies inside the `h2 × w2` map (no cell reads 0).
    #[inline]
    fn interior(&self, g: usize, h2: usize, w2: usize) -> bool {
        self.bx >= 0
            && self.by >= 0
            && self.bx + g as i64 <= w2 as i64
            && self.by + g as i64 <= h2 as i64
    }

    /// Prefetches the cells of the grid that lie inside the map (`row`: one pixel's level).
    #[inline]
    fn prefetch(&self, row: &[f32], h2: usize, w2: usize, g: usize) {
        let x_lo = self.bx.clamp(0, w2 as i64) as usize;
        let x_hi = (self.bx + g as i64).clamp(0, w2 as i64) as usize;
        let y_lo = self.by.clamp(0, h2 as i64) as usize;
        let y_hi = (self.by + g as i64).clamp(0, h2 as i64) as usize;
        if x_lo >= x_hi {
            return;
        }
        for cy in y_lo..y_hi {
            // A grid row spans at most 2·MAX_RADIUS + 2 = 16 cells = 64 bytes, so its first
            // and last cells cover every cache line it touches.
            prefetch_cell(row, cy * w2 + x_lo);
            prefetch_cell(row, cy * w2 + x_hi - 1);
        }
    }
}

/// Hints the CPU to bring the cache line holding `data[index]` into L1 (no-op off x86-64).
#[inline(always)]
fn prefetch_cell(data: &[f32], index: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_MM_HINT_T0, _mm_prefetch};
        if let Some(cell) = data.get(index) {
            // SAFETY: `_mm_prefetch` is only a hint: it never faults and does not change
            // memory; the pointer comes from a live reference, and SSE (the intrinsic's target
            // feature) is part of the x86-64 baseline.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(std::ptr::from_ref(cell).cast::<i8>()) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (data, index);
    }
}

/// Window side of the default radius (DROID-SLAM r = 3), which gets a fixed-size
/// interpolation the compiler vectorises.
const DEFAULT_SIDE: usize = 2 * super::DEFAULT_RADIUS + 1;

/// [`interpolate`] without the Jacobian for a window side `S` known at compile time: each
/// grid row of `S` samples is computed with fixed-length (vectorisable) loops into a row-major
/// scratch window, then stored in channel order (x offset major). Same expressions, same
/// bits.
#[inline]
fn interpolate_fixed<const S: usize>(src: &[f32], stride: usize, w: [f32; 4], out: &mut [f32]) {
    let [w00, w01, w10, w11] = w;
    let mut rows = [[0.0f32; S]; S];
    for (b, row) in rows.iter_mut().enumerate() {
        let top = &src[b * stride..b * stride + S + 1];
        let bottom = &src[(b + 1) * stride..(b + 1) * stride + S + 1];
        let (t0, t1) = (&top[..S], &top[1..]);
        let (b0, b1) = (&bottom[..S], &bottom[1..]);
        for a in 0..S {
            row[a] = w00 * t0[a] + w01 * t1[a] + w10 * b0[a] + w11 * b1[a];
        }
    }
    let out = &mut out[..S * S];
    for (a, col) in out.chunks_exact_mut(S).enumerate() {
        for (b, o) in col.iter_mut().enumerate() {
            *o = rows[b][a];
        }
    }
}

/// Zeroes one level's window (and its Jacobian).
#[inline]
fn zero_window(out: &mut [f32], jac: Option<&mut [f32]>) {
    out.fill(0.0);
    if let Some(j) = jac {
        j.fill(0.0);
    }
}

/// Writes one level's `(2r + 1)²` window (and its coordinate Jacobian) in channel order from
/// grid cells `(gx, gy) = src[base + gy·stride + gx]` (the padded gather grid, or the level
/// row itself for an interior window): every sample is a bilinear mix of four cells with the
/// shared weights of `pl`.
#[inline]
fn interpolate(
    config: &CorrConfig,
    pl: &Placement,
    src: &[f32],
    base: usize,
    stride: usize,
    out: &mut [f32],
    jac: Option<&mut [f32]>,
) {
    let s = config.window_side();
    let (fx, fy, inv) = (pl.fx, pl.fy, pl.inv);
    let (w00, w01) = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy));
    let (w10, w11) = ((1.0 - fx) * fy, fx * fy);
    let src = &src[base..base + s * stride + s + 1];
    if jac.is_none() && s == DEFAULT_SIDE {
        interpolate_fixed::<DEFAULT_SIDE>(src, stride, [w00, w01, w10, w11], out);
        return;
    }
    match jac {
        None => {
            for b in 0..s {
                let top = &src[b * stride..b * stride + s + 1];
                let bottom = &src[(b + 1) * stride..(b + 1) * stride + s + 1];
                for a in 0..s {
                    out[a * s + b] =
                        w00 * top[a] + w01 * top[a + 1] + w10 * bottom[a] + w11 * bottom[a + 1];
                }
            }
        }
        Some(jac) => {
            for b in 0..s {
                let top = &src[b * stride..b * stride + s + 1];
                let bottom = &src[(b + 1) * stride..(b + 1) * stride + s + 1];
                for a in 0..s {
                    let (g00, g01, g10, g11) = (top[a], top[a + 1], bottom[a], bottom[a + 1]);
                    let o = a * s + b;
                    out[o] = w00 * g00 + w01 * g01 + w10 * g10 + w11 * g11;
                    jac[2 * o] = inv * ((1.0 - fy) * (g01 - g00) + fy * (g11 - g10));
                    jac[2 * o + 1] = inv * ((1.0 - fx) * (g10 - g00) + fx * (g11 - g01));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::corr::reference;

    /// Shapes with interior and border windows at every level (and one where level 3 is empty).
    const SHAPES: [(usize, usize, usize); 3] = [(24, 32, 8), (13, 11, 12), (7, 9, 4)];

    fn edges() -> Vec<Edge> {
        vec![Edge::new(0, 1), Edge::new(2, 0), Edge::new(1, 1)]
    }

    /// Each pixel plus a flow of up to ±`flow` pixels, with some far and non-finite values.
    fn coords(seed: u64, edges: usize, h: usize, w: usize) -> Vec<f32> {
        let mut c = reference::stress_coords(seed, edges, h, w);
        let smooth = crate::corr::reference::bench_coords(edges, h, w);
        // Half the pixels get a smooth flow (mostly interior windows), half the stress set.
        for (n, v) in c.chunks_exact_mut(2).enumerate() {
            if n % 2 == 0 {
                v.copy_from_slice(&smooth[2 * n..2 * n + 2]);
            }
        }
        c
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn fast_paths_equal_the_gather_paths_bit_for_bit() {
        for (n, &(h, w, d)) in SHAPES.iter().enumerate() {
            for config in [
                CorrConfig::default(),
                CorrConfig {
                    levels: 2,
                    radius: 1,
                },
            ] {
                let feats = reference::random_features(n as u64, 3, h, w, d);
                let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
                let cpu = CpuCorr::new(config).unwrap();
                let pyr = cpu.build(&fmaps, &edges()).unwrap();
                let xy = coords(7 + n as u64, 3, h, w);
                let len = 3 * h * w * config.channels();
                let (mut fast, mut slow) = (vec![0.0; len], vec![0.0; len]);
                let (mut jf, mut js) = (vec![0.0; 2 * len], vec![0.0; 2 * len]);
                cpu.sample_stored_impl(&pyr, &xy, &mut fast, Some(&mut jf), Path::Fast);
                cpu.sample_stored_impl(&pyr, &xy, &mut slow, Some(&mut js), Path::Gather);
                assert!(fast.iter().any(|&v| v != 0.0), "{h}x{w}: all zero");
                assert_eq!(bits(&fast), bits(&slow), "{h}x{w} {config:?}: values");
                assert_eq!(bits(&jf), bits(&js), "{h}x{w} {config:?}: jacobian");
                let mut plain = vec![0.0; len];
                cpu.sample_stored_impl(&pyr, &xy, &mut plain, None, Path::Fast);
                assert_eq!(bits(&plain), bits(&slow), "{h}x{w} {config:?}: no-jac path");
                // The fused VJP equals the reduction of the full Jacobian.
                let grad_out = reference::random_features(99, 1, 3 * h * w, config.channels(), 1);
                let vjp = cpu.lookup_vjp_coords(&pyr, &xy, &grad_out).unwrap();
                let reduced: Vec<f32> = grad_out
                    .chunks_exact(config.channels())
                    .zip(js.chunks_exact(2 * config.channels()))
                    .flat_map(|(g, j)| {
                        let (mut gx, mut gy) = (0.0f32, 0.0f32);
                        for (gc, jc) in g.iter().zip(j.chunks_exact(2)) {
                            gx += gc * jc[0];
                            gy += gc * jc[1];
                        }
                        [gx, gy]
                    })
                    .collect();
                assert_eq!(bits(&vjp), bits(&reduced), "{h}x{w} {config:?}: vjp");
            }
        }
    }
}
