//! The point cloud of a run: every keyframe's grid pixels with a positive inverse depth,
//! back-projected to the world, kept where a neighbouring keyframe (the one before or after)
//! sees a depth within [`POINT_CONSISTENCY`] (relative) at the point's reprojection, coloured
//! from the keyframe's image at grid resolution.

use super::setup::Setup;
use super::video::KeyframeBuffer;
use crate::io::ply::PointCloud;
use glam::{DVec2, DVec3};

/// Relative depth agreement for a point to enter the point cloud.
pub const POINT_CONSISTENCY: f64 = 0.05;

/// Keyframe points kept where a neighbouring keyframe's depth agrees (within
/// [`POINT_CONSISTENCY`] relative) at the reprojection.
pub fn point_cloud(setup: &Setup, video: &KeyframeBuffer) -> PointCloud {
    let mut cloud = PointCloud::default();
    let n = video.len();
    for (i, kf) in video.iter().enumerate() {
        let world_from_i = kf.cam_from_world.inverse();
        let neighbours: Vec<usize> = [i.wrapping_sub(1), i + 1]
            .into_iter()
            .filter(|&j| j < n)
            .collect();
        for y in 0..setup.gh {
            for x in 0..setup.gw {
                let k = y * setup.gw + x;
                let d = kf.disp[k];
                if d <= 0.0 {
                    continue;
                }
                let p_i = setup
                    .grid_k
                    .backproject(DVec2::new(x as f64, y as f64), d, None, None);
                let p_w = world_from_i.act(p_i);
                let consistent = neighbours.is_empty()
                    || neighbours
                        .iter()
                        .any(|&j| depth_agrees(setup, video, j, p_w));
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
/// reprojection.
fn depth_agrees(setup: &Setup, video: &KeyframeBuffer, j: usize, p_w: DVec3) -> bool {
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
    let d = kf.disp[v as usize * setup.gw + u as usize];
    d > 0.0 && ((1.0 / d) - q.z).abs() < POINT_CONSISTENCY * q.z
}
