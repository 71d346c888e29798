//! Per-pixel ray casting of the room or the street (parallel over rows with rayon).
//!
//! For pixel `(u, v)` (centre of the top-left pixel at (0, 0)) the camera-frame ray is
//! `d_c = ((u − cx)/fx, (v − cy)/fy, 1)`; in the world `o = t_wc`, `d = R_wc d_c`. Because
//! `d_c.z = 1`, the hit parameter is the z-depth along the optical axis.
//!
//! - Depth: the z-depth of the pixel-centre ray, metres (`f32`), 0 where nothing is hit (never
//!   the case for a camera inside the room; the street's sky).
//! - Colour: `albedo · shading` ([`super::texture`]; the street prefilters its albedo by the
//!   pixel footprint, [`super::street`]) of the centre ray, or, with supersampling,
//!   the mean of the 2x2 rays at offsets `(±¼, ±¼)` px; then `round(255 c)` clamped to u8.
//!
//! - Rolling shutter: with one pose per row, row `v` is cast from its own pose (the sim's
//!   [`super::SimConfig::readout_s`]); with a single pose every row shares it.
//!
//! Each pixel is computed independently in f64 from the pose, so images are bit-identical
//! across runs and thread counts.

use super::scene::World;
use super::texture::shading;
use crate::geometry::{Intrinsics, Se3};
use glam::{DMat3, DVec3};
use image::RgbImage;
use rayon::prelude::*;

pub use crate::io::DepthMap;

/// Sub-pixel offsets of the 2x2 supersampling pattern (pixels).
pub const SUPERSAMPLE_OFFSETS_PX: [[f64; 2]; 4] =
    [[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]];
/// Scale from linear `[0, 1]` colour to u8.
const U8_SCALE: f64 = 255.0;

/// Everything needed to cast the rays of one view.
struct View<'a> {
    world: &'a World,
    light: DVec3,
    intrinsics: Intrinsics,
    rotation: DMat3,
    origin: DVec3,
}

impl View<'_> {
    /// World ray direction through pixel `(u, v)`.
    #[inline]
    fn dir(&self, u: f64, v: f64) -> DVec3 {
        let k = &self.intrinsics;
        self.rotation * DVec3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0)
    }

    /// Colour (linear `[0, 1]`) and z-depth of the ray through `(u, v)`.
    #[inline]
    fn cast(&self, u: f64, v: f64) -> (DVec3, f64) {
        let d = self.dir(u, v);
        match self.world {
            World::Room(room) => match room.intersect(self.origin, d) {
                Some(hit) => {
                    let p = self.origin + d * hit.t;
                    let albedo = room.materials[hit.material].albedo(p);
                    (albedo * shading(hit.normal, self.light), hit.t)
                }
                None => (DVec3::ZERO, 0.0),
            },
            World::Street(street) => {
                street.cast(self.origin, d, self.light, 1.0 / self.intrinsics.fx)
            }
        }
    }

    /// z-depth only, for the centre ray when supersampling.
    #[inline]
    fn depth(&self, u: f64, v: f64) -> f64 {
        self.world
            .intersect(self.origin, self.dir(u, v))
            .map_or(0.0, |h| h.t)
    }
}

/// Linear `[0, 1]` to u8, rounding to nearest.
#[inline]
fn to_u8(c: f64) -> u8 {
    (c * U8_SCALE + 0.5).clamp(0.0, U8_SCALE) as u8
}

/// Renders one view: RGB and z-depth. `world_from_cam_rows` holds one pose for a global
/// shutter, or one per row (top to bottom) for a rolling shutter; it must not be empty.
pub fn render_view(
    world: &World,
    light: DVec3,
    intrinsics: Intrinsics,
    world_from_cam_rows: &[Se3],
    width: u32,
    height: u32,
    supersample: bool,
) -> (RgbImage, DepthMap) {
    let view_of = |pose: &Se3| View {
        world,
        light,
        intrinsics,
        rotation: pose.rotation.matrix(),
        origin: pose.translation,
    };
    let shared = view_of(&world_from_cam_rows[0]);
    let w = width as usize;
    let h = height as usize;
    let mut image = RgbImage::new(width, height);
    let mut depth = vec![0f32; w * h];
    let rgb: &mut [u8] = &mut image;
    rgb.par_chunks_mut(w * 3)
        .zip(depth.par_chunks_mut(w))
        .enumerate()
        .for_each(|(y, (rgb_row, depth_row))| {
            let own;
            let view = if world_from_cam_rows.len() > 1 {
                own = view_of(&world_from_cam_rows[y.min(world_from_cam_rows.len() - 1)]);
                &own
            } else {
                &shared
            };
            let v = y as f64;
            for (x, (px, d)) in rgb_row.chunks_exact_mut(3).zip(depth_row).enumerate() {
                let u = x as f64;
                let (colour, z) = if supersample {
                    let mut acc = DVec3::ZERO;
                    for [du, dv] in SUPERSAMPLE_OFFSETS_PX {
                        acc += view.cast(u + du, v + dv).0;
                    }
                    (acc / SUPERSAMPLE_OFFSETS_PX.len() as f64, view.depth(u, v))
                } else {
                    view.cast(u, v)
                };
                px[0] = to_u8(colour.x);
                px[1] = to_u8(colour.y);
                px[2] = to_u8(colour.z);
                *d = z as f32;
            }
        });
    (
        image,
        DepthMap {
            width,
            height,
            data: depth,
        },
    )
}
