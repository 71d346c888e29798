//! The dense 1/`s` grid: pixels of one frame moved into another, and per-cell statistics of an
//! image at input resolution.
//!
//! A grid pixel `(x, y)` with inverse depth `d` is the homogeneous point
//! `Π⁻¹(x, y, d) = [(x − cx)/fx, (y − cy)/fy, 1, d]` (DROID-SLAM §3.1, eq. 1's `ω` inverse
//! projection); moved by `j_from_i` it is `q = j_from_i · Π⁻¹(x, y, d)` and lands at
//! `Π(q) = [fx q_x/q_z + cx, fy q_y/q_z + cy]`, with inverse depth `q_w / q_z` there
//! ([`transfer`]). Every reprojection of the engine and the BA's linearisation start from
//! [`transfer`], so that they agree to the last bit.
//!
//! Cell `(gx, gy)` of a stride-`s` grid covers the input pixels `[gx s, gx s + s) x
//! [gy s, gy s + s)`, clipped to the image ([`cell_stats`]).

use super::{Intrinsics, Se3};
use glam::{DVec2, DVec4};
use rayon::prelude::*;

/// `j_from_i · Π⁻¹(uv, disp)`: grid pixel `uv` at inverse depth `disp` of camera `i`, as a
/// homogeneous point `[q; w]` of camera `j` (see the module docs).
#[inline]
pub fn transfer(k: &Intrinsics, j_from_i: &Se3, uv: DVec2, disp: f64) -> DVec4 {
    j_from_i.act_homogeneous(k.iproj(uv, disp))
}

/// Reprojects every pixel of a `gw`-wide grid with inverse depths `disp` from a camera at
/// `source_cam_from_world` into one at `target_cam_from_world`: `coords` `[H, W, 2]`, and
/// `valid` where the point lands in front of the target (`q_z` above `min_depth_ratio`) at
/// a finite pixel; invalid pixels keep their own position.
#[allow(clippy::too_many_arguments)]
pub fn reproject_grid(
    k: &Intrinsics,
    gw: usize,
    disp: &[f64],
    source_cam_from_world: &Se3,
    target_cam_from_world: &Se3,
    min_depth_ratio: f64,
    coords: &mut [f32],
    valid: &mut [bool],
) {
    let j_from_i = *target_cam_from_world * source_cam_from_world.inverse();
    for (n, (c, v)) in coords.chunks_exact_mut(2).zip(valid.iter_mut()).enumerate() {
        let (x, y) = ((n % gw) as f64, (n / gw) as f64);
        let q = transfer(k, &j_from_i, DVec2::new(x, y), disp[n]);
        let ok = q.z > min_depth_ratio;
        let uv = if ok {
            k.proj(q.truncate(), None)
        } else {
            DVec2::new(x, y)
        };
        c[0] = uv.x as f32;
        c[1] = uv.y as f32;
        *v = ok && uv.is_finite();
    }
}

/// The valid values of one grid cell: their median and range.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CellStats {
    /// The median (the upper one of an even count: element `n / 2` in sorted order).
    pub median: f32,
    /// The smallest value.
    pub min: f32,
    /// The largest value.
    pub max: f32,
}

/// Per cell of a `gw x gh` grid of stride `s` over the row-major `width x height` image
/// `values`: the [`CellStats`] of the values `valid` accepts, `None` unless more than half of
/// the cell's `s²` pixels are valid. Rows of cells in parallel (each cell on its own, so the
/// result does not depend on the thread count).
#[allow(clippy::too_many_arguments)]
pub fn cell_stats(
    values: &[f32],
    width: usize,
    height: usize,
    s: usize,
    gw: usize,
    gh: usize,
    valid: impl Fn(f32) -> bool + Sync,
) -> Vec<Option<CellStats>> {
    let s = s.max(1);
    let mut out = vec![None; gw * gh];
    out.par_chunks_mut(gw.max(1))
        .enumerate()
        .for_each(|(gy, row)| {
            let mut vals = Vec::with_capacity(s * s);
            for (gx, o) in row.iter_mut().enumerate() {
                vals.clear();
                for y in gy * s..(gy * s + s).min(height) {
                    for x in gx * s..(gx * s + s).min(width) {
                        let v = values[y * width + x];
                        if valid(v) {
                            vals.push(v);
                        }
                    }
                }
                if vals.len() * 2 > s * s {
                    let (min, max) = vals
                        .iter()
                        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                            (lo.min(v), hi.max(v))
                        });
                    let mid = vals.len() / 2;
                    let median = *vals.select_nth_unstable_by(mid, f32::total_cmp).1;
                    *o = Some(CellStats { median, min, max });
                }
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cell_stats_take_the_median_of_cells_more_than_half_valid() {
        // 4x2 image, stride 2: cell 0 has 3 valid values, cell 1 only 2 (not more than half).
        let values = [1.0, 5.0, 0.0, 7.0, 3.0, -1.0, 0.0, 9.0];
        let stats = cell_stats(&values, 4, 2, 2, 2, 1, |v| v > 0.0);
        assert_eq!(
            stats[0],
            Some(CellStats {
                median: 3.0,
                min: 1.0,
                max: 5.0
            })
        );
        assert_eq!(stats[1], None);
    }

    #[test]
    fn reproject_grid_is_the_identity_at_the_same_pose_and_moves_with_translation() {
        let k = Intrinsics::new(10.0, 10.0, 2.0, 1.5);
        let (gw, gh) = (4, 3);
        let disp = vec![0.5; gw * gh];
        let mut coords = vec![0.0f32; gw * gh * 2];
        let mut valid = vec![false; gw * gh];
        let pose = Se3::IDENTITY;
        reproject_grid(&k, gw, &disp, &pose, &pose, 0.2, &mut coords, &mut valid);
        for (n, c) in coords.chunks_exact(2).enumerate() {
            assert_eq!([c[0], c[1]], [(n % gw) as f32, (n / gw) as f32]);
        }
        assert!(valid.iter().all(|v| *v));
        // Moving the target camera by +0.1 m in x moves every point by −fx · 0.1 · d = −0.5 px.
        let target = Se3::from_translation(glam::DVec3::new(-0.1, 0.0, 0.0));
        reproject_grid(&k, gw, &disp, &pose, &target, 0.2, &mut coords, &mut valid);
        for (n, c) in coords.chunks_exact(2).enumerate() {
            assert!((c[0] - ((n % gw) as f32 - 0.5)).abs() < 1e-6);
        }
    }
}
