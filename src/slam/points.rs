//! The point cloud of a run: every keyframe's grid cells with a measured or estimated inverse
//! depth, back-projected to the world, kept where a neighbouring keyframe (the one before or
//! after) sees a depth within [`POINT_CONSISTENCY`] (relative) at the point's reprojection,
//! coloured from the keyframe's image at grid resolution.
//!
//! A cell is a point only when its depth is one: `known` (measured by the sensor, stereo or
//! the prior, or estimated by BA; never a filled-in guess such as the default inverse depth
//! of a cell without a depth reading), in mono `estimated` (a BA edge saw it with
//! confidence: every mono cell is `known`, guesses included), and plausible: finite,
//! positive, and no farther than [`MAX_DEPTH_PER_MEDIAN`] times the median depth of the
//! keyframe's cells.

use super::setup::Setup;
use super::video::{Keyframe, KeyframeBuffer};
use crate::config::SlamMode;
use crate::io::ply::PointCloud;
use glam::{DVec2, DVec3};

/// Relative depth agreement for a point to enter the point cloud.
pub const POINT_CONSISTENCY: f64 = 0.05;

/// Farthest point kept, as a multiple of the median depth of its keyframe's cells: beyond
/// it a depth is nearly unconstrained (inverse depth near zero), not a measurement.
pub const MAX_DEPTH_PER_MEDIAN: f64 = 10.0;

/// The cells of `kf` whose inverse depth may become a point (module docs).
fn point_cells(setup: &Setup, kf: &Keyframe) -> Vec<bool> {
    // In mono every cell is `known` (tracking uses them all), guessed or not.
    let depth_cells = if setup.mode == SlamMode::Mono {
        &kf.estimated
    } else {
        &kf.known
    };
    let mut cells: Vec<bool> = kf
        .disp
        .iter()
        .zip(depth_cells)
        .map(|(d, ok)| *ok && d.is_finite() && *d > 0.0)
        .collect();
    let mut disps: Vec<f64> = kf
        .disp
        .iter()
        .zip(&cells)
        .filter_map(|(d, ok)| ok.then_some(*d))
        .collect();
    if disps.is_empty() {
        return cells;
    }
    disps.sort_by(f64::total_cmp);
    let min_disp = disps[disps.len() / 2] / MAX_DEPTH_PER_MEDIAN;
    for (ok, d) in cells.iter_mut().zip(&kf.disp) {
        *ok &= *d >= min_disp;
    }
    cells
}

/// Keyframe points kept where a neighbouring keyframe's depth agrees (within
/// [`POINT_CONSISTENCY`] relative) at the reprojection.
pub fn point_cloud(setup: &Setup, video: &KeyframeBuffer) -> PointCloud {
    let mut cloud = PointCloud::default();
    let n = video.len();
    let cells: Vec<Vec<bool>> = video.iter().map(|kf| point_cells(setup, kf)).collect();
    for (i, kf) in video.iter().enumerate() {
        let world_from_i = kf.cam_from_world.inverse();
        let neighbours: Vec<usize> = [i.wrapping_sub(1), i + 1]
            .into_iter()
            .filter(|&j| j < n)
            .collect();
        for y in 0..setup.gh {
            for x in 0..setup.gw {
                let k = y * setup.gw + x;
                if !cells[i][k] {
                    continue;
                }
                let d = kf.disp[k];
                let p_i = setup
                    .grid_k
                    .backproject(DVec2::new(x as f64, y as f64), d, None, None);
                let p_w = world_from_i.act(p_i);
                let consistent = neighbours.is_empty()
                    || neighbours
                        .iter()
                        .any(|&j| depth_agrees(setup, video, &cells[j], j, p_w));
                if consistent {
                    cloud.points.push(p_w.as_vec3().to_array());
                    let c = kf.color.get_pixel(x as u32, y as u32);
                    cloud.colors.push([c[0], c[1], c[2]]);
                }
            }
        }
    }
    cloud
}

/// Whether keyframe `j` sees a depth within [`POINT_CONSISTENCY`] of `p_w`'s at its
/// reprojection, in one of its point cells `cells_j` (a guess confirms nothing).
fn depth_agrees(
    setup: &Setup,
    video: &KeyframeBuffer,
    cells_j: &[bool],
    j: usize,
    p_w: DVec3,
) -> bool {
    let kf = &video[j];
    let q = kf.cam_from_world.act(p_w);
    if q.z <= 0.0 {
        return false;
    }
    let uv = setup.grid_k.proj(q, None);
    let (u, v) = (uv.x.round(), uv.y.round());
    if u < 0.0 || v < 0.0 || u >= setup.gw as f64 || v >= setup.gh as f64 {
        return false;
    }
    let c = v as usize * setup.gw + u as usize;
    let d = kf.disp[c];
    cells_j[c] && ((1.0 / d) - q.z).abs() < POINT_CONSISTENCY * q.z
}
