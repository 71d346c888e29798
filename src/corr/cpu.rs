//! CPU correlation backend: the volume through faer's GEMM, pooling and lookup on rayon.
//!
//! - Volume: per edge, `C = F_i F_jᵀ · (1/sqrt(D))` with `F_i, F_j` viewed as row-major
//!   `[H·W, D]` matrices and `C` as a row-major `[H·W, H·W]` matrix; the scale is folded into
//!   the GEMM's `alpha`, so no pass over the output follows. faer parallelises each GEMM
//!   (`Par::rayon(0)`: rayon's pool).
//! - Pooling: level `k` from level `k − 1`, 2×2 average with floor sizes, rows in parallel.
//! - Lookup: per pixel and level, the `(2r + 2)²` cells around the window are gathered once
//!   (0 outside the map) and every window sample is a bilinear combination of four of them
//!   with the pixel's shared fractional weights (see [`super`] for the order of the channels
//!   and the gradient convention). Pixels run in parallel.
//! - Alternate path: the same gather, but each cell is `<f_i(p), pool_k(f_j)(cell)> / sqrt(D)`
//!   computed on the fly from the average-pooled target features.
//!
//! All functions are deterministic: every output element is computed by one task in a fixed
//! order, so results do not depend on the number of threads (faer's GEMM included, which
//! splits over output blocks, not over D).

use super::{
    CorrBackend, CorrConfig, CorrError, CorrLevel, CorrPyramid, Edge, FAR_COORD_PX, FeatureMaps,
    MAX_RADIUS, check_coords, level_shape,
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
        let c = self.config.channels();
        check_out(grad_out, "grad_out", pyramid.edges * pyramid.pixels(), c)?;
        let (_, jac) = self.lookup_with_jacobian(pyramid, coords)?;
        let grad = grad_out
            .chunks_exact(c)
            .zip(jac.chunks_exact(2 * c))
            .flat_map(|(g, j)| {
                let (mut gx, mut gy) = (0.0f32, 0.0f32);
                for (gc, jc) in g.iter().zip(j.chunks_exact(2)) {
                    gx += gc * jc[0];
                    gy += gc * jc[1];
                }
                [gx, gy]
            })
            .collect();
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
        fmaps.check_edges(edges)?;
        let (h, w, d) = (fmaps.h(), fmaps.w(), fmaps.d());
        let hw = h * w;
        check_coords(coords, edges.len(), h, w)?;
        let c = self.config.channels();
        check_out(out, "alt lookup output", edges.len() * hw, c)?;
        // Pooled target maps, once per frame used as a target.
        let mut pooled: Vec<Option<Vec<Vec<f32>>>> = vec![None; fmaps.frames()];
        for e in edges {
            if pooled[e.j].is_none() {
                pooled[e.j] = Some(pool_fmap(fmaps.frame(e.j), h, w, d, self.config.levels));
            }
        }
        let scale = fmaps.scale();
        let config = self.config;
        out.par_chunks_mut(c * ALT_PIXELS_PER_TASK)
            .enumerate()
            .for_each(|(task, chunk)| {
                let mut grid = [0.0f32; MAX_GRID];
                for (n, out_px) in chunk.chunks_exact_mut(c).enumerate() {
                    let global = task * ALT_PIXELS_PER_TASK + n;
                    let (e, p) = (global / hw, global % hw);
                    let edge = edges[e];
                    let fi = &fmaps.frame(edge.i)[p * d..(p + 1) * d];
                    let Some(levels) = pooled[edge.j].as_ref() else {
                        out_px.fill(0.0);
                        continue;
                    };
                    let (x, y) = (coords[2 * global], coords[2 * global + 1]);
                    for (k, fj) in levels.iter().enumerate() {
                        let (h2, w2) = level_shape(h, w, k);
                        let win =
                            &mut out_px[k * config.window_len()..(k + 1) * config.window_len()];
                        sample_level(
                            &config,
                            k,
                            x,
                            y,
                            h2,
                            w2,
                            &mut grid,
                            win,
                            None,
                            |g, bx, by| {
                                gather_with(g, bx, by, h2, w2, config.radius, |cell| {
                                    dot(fi, &fj[cell * d..(cell + 1) * d]) * scale
                                })
                            },
                        );
                    }
                }
            });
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
        let c = self.config.channels();
        let wl = self.config.window_len();
        let hw = pyramid.pixels();
        let config = self.config;
        let task = |(t, chunk): (usize, &mut [f32]), mut jac_chunk: Option<&mut [f32]>| {
            let mut grid = [0.0f32; MAX_GRID];
            for (n, out_px) in chunk.chunks_exact_mut(c).enumerate() {
                let global = t * LOOKUP_PIXELS_PER_TASK + n;
                let (e, p) = (global / hw, global % hw);
                let (x, y) = (coords[2 * global], coords[2 * global + 1]);
                for (k, level) in pyramid.levels.iter().enumerate() {
                    let cells = level.h2 * level.w2;
                    let row = &level.data[(e * hw + p) * cells..(e * hw + p + 1) * cells];
                    let win = &mut out_px[k * wl..(k + 1) * wl];
                    let jac_win = jac_chunk
                        .as_deref_mut()
                        .map(|j| &mut j[2 * (n * c + k * wl)..2 * (n * c + (k + 1) * wl)]);
                    sample_level(
                        &config,
                        k,
                        x,
                        y,
                        level.h2,
                        level.w2,
                        &mut grid,
                        win,
                        jac_win,
                        |g, bx, by| gather_row(g, bx, by, level.h2, level.w2, config.radius, row),
                    );
                }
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

/// Average-pools one `[h, w, d]` map into `levels` maps `[h >> k, w >> k, d]` (2×2 cascade
/// with floor sizes, the same arithmetic order as [`pool_level`]).
pub fn pool_fmap(fmap: &[f32], h: usize, w: usize, d: usize, levels: usize) -> Vec<Vec<f32>> {
    let mut out: Vec<Vec<f32>> = Vec::with_capacity(levels);
    out.push(fmap.to_vec());
    for k in 1..levels {
        let (hp, wp) = level_shape(h, w, k - 1);
        let (h2, w2) = level_shape(h, w, k);
        let prev = &out[k - 1];
        let mut next = vec![0.0f32; h2 * w2 * d];
        for y in 0..h2 {
            for x in 0..w2 {
                let at = |yy: usize, xx: usize| &prev[(yy * wp + xx) * d..(yy * wp + xx + 1) * d];
                let (a, b) = (at(2 * y, 2 * x), at(2 * y, 2 * x + 1));
                let (c, e) = (at(2 * y + 1, 2 * x), at(2 * y + 1, 2 * x + 1));
                let o = &mut next[(y * w2 + x) * d..(y * w2 + x + 1) * d];
                for ch in 0..d {
                    o[ch] = 0.25 * ((a[ch] + b[ch]) + (c[ch] + e[ch]));
                }
            }
        }
        debug_assert!(hp >= 2 * h2 && wp >= 2 * w2);
        out.push(next);
    }
    out
}

/// `Σ a·b` with [`DOT_LANES`] independent accumulators.
#[inline]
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

/// Fills the gather grid with `cell(index)` for cells inside the map, 0 outside.
#[inline]
fn gather_with(
    grid: &mut [f32],
    bx: i64,
    by: i64,
    h2: usize,
    w2: usize,
    radius: usize,
    cell: impl Fn(usize) -> f32,
) {
    let g = 2 * radius + 2;
    for gy in 0..g {
        let cy = by + gy as i64;
        for gx in 0..g {
            let cx = bx + gx as i64;
            grid[gy * g + gx] = if cy >= 0 && cy < h2 as i64 && cx >= 0 && cx < w2 as i64 {
                cell(cy as usize * w2 + cx as usize)
            } else {
                0.0
            };
        }
    }
}

/// Samples one level's window for one pixel: gathers the grid with `gather(grid, bx, by)`
/// (`bx, by`: cell of the grid's top-left corner) and writes the `(2r + 1)²` window (and its
/// coordinate Jacobian) in channel order.
#[allow(clippy::too_many_arguments)]
#[inline]
fn sample_level(
    config: &CorrConfig,
    level: usize,
    x: f32,
    y: f32,
    h2: usize,
    w2: usize,
    grid: &mut [f32],
    out: &mut [f32],
    jac: Option<&mut [f32]>,
    gather: impl FnOnce(&mut [f32], i64, i64),
) {
    let r = config.radius;
    let s = config.window_side();
    let g = s + 1;
    let far = !(x.abs() < FAR_COORD_PX && y.abs() < FAR_COORD_PX);
    if far || h2 == 0 || w2 == 0 {
        out.fill(0.0);
        if let Some(j) = jac {
            j.fill(0.0);
        }
        return;
    }
    let inv = 1.0 / (1u32 << level) as f32;
    let (xk, yk) = (x * inv, y * inv);
    let (x0, y0) = (xk.floor(), yk.floor());
    let (fx, fy) = (xk - x0, yk - y0);
    let bx = x0 as i64 - r as i64;
    let by = y0 as i64 - r as i64;
    let grid = &mut grid[..g * g];
    gather(grid, bx, by);
    let (w00, w01) = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy));
    let (w10, w11) = ((1.0 - fx) * fy, fx * fy);
    match jac {
        None => {
            for a in 0..s {
                let o = &mut out[a * s..(a + 1) * s];
                for (b, ob) in o.iter_mut().enumerate() {
                    let t = b * g + a;
                    *ob = w00 * grid[t]
                        + w01 * grid[t + 1]
                        + w10 * grid[t + g]
                        + w11 * grid[t + g + 1];
                }
            }
        }
        Some(jac) => {
            for a in 0..s {
                for b in 0..s {
                    let t = b * g + a;
                    let (g00, g01, g10, g11) = (grid[t], grid[t + 1], grid[t + g], grid[t + g + 1]);
                    out[a * s + b] = w00 * g00 + w01 * g01 + w10 * g10 + w11 * g11;
                    jac[2 * (a * s + b)] = inv * ((1.0 - fy) * (g01 - g00) + fy * (g11 - g10));
                    jac[2 * (a * s + b) + 1] = inv * ((1.0 - fx) * (g10 - g00) + fx * (g11 - g01));
                }
            }
        }
    }
}
