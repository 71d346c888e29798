//! Rolling-shutter rectification, rotation only.
//!
//! A rolling-shutter camera exposes row `v` at `t + δ(v)`, `δ(v) = (v − v_mid) · τ`
//! ([`RowTiming`]). While the camera turns at angular velocity `ω` (camera frame:
//! `cam(t+δ)_from_cam(t) = Exp(ω δ)`), the ray `r` that a global-shutter camera at `t` sees
//! through pixel `q = π(K r)` appears in the rolling-shutter image at
//!
//! ```text
//! p = π(K · Exp(ω δ(p_v)) · r)
//! ```
//!
//! an implicit equation in the row `p_v` (`Exp(ω δ)` to second order in `ω δ`, see
//! [`rectify_map`]). [`rectify_map`] solves it per output pixel by
//! fixed-point iteration from `p_v = q_v` ([`FIXED_POINT_ITERS`] rounds: the map
//! `p_v ↦ (K Exp(ω δ(p_v)) r)_v` contracts by about `|ω| τ f ≪ 1`, `τ` the row time), and [`rectify_frame`]
//! resamples the image through it (bilinear; samples beyond the border take the nearest edge
//! pixel, since the rotation moves the border by a few pixels at most) and the depth map
//! (nearest; values kept: a rotation by `|ω δ|` about the centre changes z by a factor
//! `cos |ω δ| > 0.999` for the angles here). The result is a global-shutter frame at the
//! frame's timestamp with the same intrinsics.
//!
//! The translation during the readout is neglected (it moves near points by
//! `|v| δ f / Z`: at 0.5 m/s, 15 ms and 1 m about a pixel at 1/8 resolution of TUM's
//! largest offsets, against several pixels for the rotation), and so is the lens distortion
//! between the delivered and the sensor rows.
//!
//! # The angular velocity
//! The rolling-shutter stage keeps the last tracked poses and predicts the next frame's `ω` over the
//! last `system.rolling_shutter_span` of them, `ω = log(R_new R_old⁻¹)/Δt` (lagging by about
//! two frames). Once a frame is tracked it is rectified again with the velocity up to its own
//! pose (`system.rolling_shutter_rekey`) before it becomes a
//! keyframe or waits for the refill, when that moves some pixel by at least
//! [`crate::config::rekey_min_shift_px`]: measuring `ω` over one frame only, or skipping
//! the second rectification, lets the tracking error feed back into the next rectification.

use crate::config::{SlamMode, SystemTuning, rekey_min_shift_px};
use crate::geometry::{Intrinsics, Se3};
use crate::io::preprocess::{RemapTable, remap_bilinear, remap_depth_nearest};
use crate::io::{Frame, RowTiming};
use glam::DVec3;
use rayon::prelude::*;

/// Fixed-point rounds of [`rectify_map`]: each shrinks the row error by the factor `|ω| τ f`
/// (0.05 at TUM's fastest turns, 1.5 rad/s, at 320 x 240), so four rounds leave about
/// 1e-5 px of a few-pixel start.
pub const FIXED_POINT_ITERS: usize = 4;

/// The inverse map of the global-shutter image at the frame's timestamp: for each output
/// pixel, the rolling-shutter pixel that saw the same ray, clamped to the image. Rows run in
/// parallel, and [`MAP_LANES`] pixels of a row side by side (vectorised); every pixel takes
/// the same operations in the same order as the plain per-pixel loop (tested bit for bit).
pub fn rectify_map(
    k: &Intrinsics,
    width: u32,
    height: u32,
    timing: &RowTiming,
    omega_cam: DVec3,
) -> RemapTable {
    let w = width as usize;
    let h = height as usize;
    let max = [(width.max(1) - 1) as f32, (height.max(1) - 1) as f32];
    let mut src_px = vec![[0.0f32; 2]; w * h];
    src_px
        .par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(y, row)| {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: AVX2 is available (checked just above).
                unsafe { map_avx2::map_row(k, timing, omega_cam, y as f64, max, row) };
                return;
            }
            map_row(k, timing, omega_cam, y as f64, max, row);
        });
    RemapTable {
        width,
        height,
        src_width: width,
        src_height: height,
        src_px,
    }
}

/// Pixels of a row [`rectify_map`] solves side by side.
pub const MAP_LANES: usize = 8;

/// One row `y` of [`rectify_map`] into `row`, [`MAP_LANES`] pixels at a time (a partial last
/// group computes spare lanes that are not written). Per pixel, with `r` its ray:
/// `a = ω × r`, `b = ½ ω × a`, and from `p = (x, y)` each round sets
/// `c = r + δ(p_v) (a + δ(p_v) b)` and `p = (f_x c_x / c_z + c_x0, f_y c_y / c_z + c_y0)`,
/// stopping (keeping `p`) once `c_z ≤ 0`; the result is clamped to `[0, max]`. The
/// expressions are glam's `cross` and vector operations written out per component, in the
/// same order, so the bits are those of the per-pixel loop. The portable path
/// ([`map_avx2::map_row`] where the CPU has AVX2).
fn map_row(
    k: &Intrinsics,
    timing: &RowTiming,
    omega: DVec3,
    y: f64,
    max: [f32; 2],
    row: &mut [[f32; 2]],
) {
    const L: usize = MAP_LANES;
    let ry = (y - k.cy) / k.fy;
    for (group, out) in row.chunks_mut(L).enumerate() {
        let mut rx = [0.0f64; L];
        let (mut a, mut b) = ([[0.0f64; L]; 3], [[0.0f64; L]; 3]);
        let (mut px, mut py) = ([0.0f64; L], [y; L]);
        for l in 0..L {
            let x = (group * L + l) as f64;
            rx[l] = (x - k.cx) / k.fx;
            px[l] = x;
            // a = ω × r with r = (rx, ry, 1).
            a[0][l] = omega.y * 1.0 - ry * omega.z;
            a[1][l] = omega.z * rx[l] - 1.0 * omega.x;
            a[2][l] = omega.x * ry - rx[l] * omega.y;
            // b = ½ (ω × a).
            b[0][l] = 0.5 * (omega.y * a[2][l] - a[1][l] * omega.z);
            b[1][l] = 0.5 * (omega.z * a[0][l] - a[2][l] * omega.x);
            b[2][l] = 0.5 * (omega.x * a[1][l] - a[0][l] * omega.y);
        }
        let mut live = [true; L];
        for _ in 0..FIXED_POINT_ITERS {
            for l in 0..L {
                let d = timing.offset_secs(py[l]);
                let cx = rx[l] + d * (a[0][l] + d * b[0][l]);
                let cy = ry + d * (a[1][l] + d * b[1][l]);
                let cz = 1.0 + d * (a[2][l] + d * b[2][l]);
                // `!(cz <= 0)`: a NaN goes on, as in the per-pixel loop.
                live[l] = live[l] && (cz > 0.0 || cz.is_nan());
                let (u, v) = (k.fx * cx / cz + k.cx, k.fy * cy / cz + k.cy);
                px[l] = if live[l] { u } else { px[l] };
                py[l] = if live[l] { v } else { py[l] };
            }
        }
        for (l, o) in out.iter_mut().enumerate() {
            *o = [
                (px[l] as f32).clamp(0.0, max[0]),
                (py[l] as f32).clamp(0.0, max[1]),
            ];
        }
    }
}

/// [`map_row`] with AVX2 intrinsics, four pixels per register: the same f64 operations in
/// the same order (separate multiplies and adds, no fused multiply-add; correctly rounded
/// divisions; `as f32` is the round-to-nearest conversion), so the bits are the same
/// (tested against the per-pixel loop).
#[cfg(target_arch = "x86_64")]
mod map_avx2 {
    use super::{FIXED_POINT_ITERS, Intrinsics, RowTiming};
    use glam::DVec3;
    use std::arch::x86_64::*;

    /// Pixels per register.
    const LANES: usize = 4;
    /// Registers per block.
    const GROUPS: usize = 4;

    /// One row (see [`super::map_row`]).
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn map_row(
        k: &Intrinsics,
        timing: &RowTiming,
        omega: DVec3,
        y: f64,
        max: [f32; 2],
        row: &mut [[f32; 2]],
    ) {
        let splat = _mm256_set1_pd;
        let (fx, fy, cx0, cy0) = (splat(k.fx), splat(k.fy), splat(k.cx), splat(k.cy));
        let (wx, wy, wz) = (splat(omega.x), splat(omega.y), splat(omega.z));
        let (one, half) = (splat(1.0), splat(0.5));
        let (mid, spr) = (splat(timing.mid_row), splat(timing.secs_per_row));
        let ry_s = (y - k.cy) / k.fy;
        let ry = splat(ry_s);
        let zero = _mm256_setzero_pd();
        let clamp = |x: __m128, max: f32| {
            let z = _mm_setzero_ps();
            let x = _mm_blendv_ps(x, z, _mm_cmplt_ps(x, z));
            _mm_blendv_ps(x, _mm_set1_ps(max), _mm_cmpgt_ps(x, _mm_set1_ps(max)))
        };
        let (mul, sub, add) = (_mm256_mul_pd, _mm256_sub_pd, _mm256_add_pd);
        // GROUPS registers side by side: the fixed-point rounds are a chain of dependent
        // operations, whose latency the independent groups hide.
        for (block, out) in row.chunks_mut(LANES * GROUPS).enumerate() {
            let x0 = (block * LANES * GROUPS) as f64;
            let xs: [__m256d; GROUPS] = std::array::from_fn(|g| {
                let first = x0 + (g * LANES) as f64;
                add(splat(first), _mm256_set_pd(3.0, 2.0, 1.0, 0.0))
            });
            let rx = xs.map(|x| _mm256_div_pd(sub(x, cx0), fx));
            let a0 = [sub(mul(wy, one), mul(ry, wz)); GROUPS];
            let a1 = rx.map(|rx| sub(mul(wz, rx), mul(one, wx)));
            let a2 = rx.map(|rx| sub(mul(wx, ry), mul(rx, wy)));
            let b0: [__m256d; GROUPS] =
                std::array::from_fn(|g| mul(half, sub(mul(wy, a2[g]), mul(a1[g], wz))));
            let b1: [__m256d; GROUPS] =
                std::array::from_fn(|g| mul(half, sub(mul(wz, a0[g]), mul(a2[g], wx))));
            let b2: [__m256d; GROUPS] =
                std::array::from_fn(|g| mul(half, sub(mul(wx, a1[g]), mul(a0[g], wy))));
            let (mut px, mut py) = (xs, [splat(y); GROUPS]);
            let mut live = [_mm256_castsi256_pd(_mm256_set1_epi64x(-1)); GROUPS];
            for _ in 0..FIXED_POINT_ITERS {
                for g in 0..GROUPS {
                    let d = mul(sub(py[g], mid), spr);
                    let cx = add(rx[g], mul(d, add(a0[g], mul(d, b0[g]))));
                    let cy = add(ry, mul(d, add(a1[g], mul(d, b1[g]))));
                    let cz = add(one, mul(d, add(a2[g], mul(d, b2[g]))));
                    // `!(cz <= 0)`: a NaN goes on, as in the per-pixel loop.
                    live[g] = _mm256_and_pd(live[g], _mm256_cmp_pd::<_CMP_NLE_UQ>(cz, zero));
                    let u = add(_mm256_div_pd(mul(fx, cx), cz), cx0);
                    let v = add(_mm256_div_pd(mul(fy, cy), cz), cy0);
                    px[g] = _mm256_blendv_pd(px[g], u, live[g]);
                    py[g] = _mm256_blendv_pd(py[g], v, live[g]);
                }
            }
            let (mut us, mut vs) = ([0.0f32; LANES * GROUPS], [0.0f32; LANES * GROUPS]);
            for g in 0..GROUPS {
                let u = clamp(_mm256_cvtpd_ps(px[g]), max[0]);
                let v = clamp(_mm256_cvtpd_ps(py[g]), max[1]);
                // SAFETY: four f32 each, inside the arrays.
                unsafe {
                    _mm_storeu_ps(us.as_mut_ptr().add(g * LANES), u);
                    _mm_storeu_ps(vs.as_mut_ptr().add(g * LANES), v);
                }
            }
            for (l, o) in out.iter_mut().enumerate() {
                *o = [us[l], vs[l]];
            }
        }
    }
}

/// `frame` rectified to a global shutter at its timestamp for angular velocity `omega_cam`
/// (rad/s, camera frame); a global-shutter frame comes back unchanged. The right image of a
/// rectified stereo pair shares the left camera's orientation, so it takes the same map.
pub fn rectify_frame(frame: &Frame, omega_cam: DVec3) -> Frame {
    let Some(timing) = frame.rolling_shutter else {
        return frame.clone();
    };
    let (w, h) = frame.size();
    let map = rectify_map(&frame.intrinsics, w, h, &timing, omega_cam);
    Frame {
        index: frame.index,
        tstamp_secs: frame.tstamp_secs,
        image: remap_bilinear(&frame.image, &map),
        right: frame.right.as_ref().map(|r| remap_bilinear(r, &map)),
        intrinsics: frame.intrinsics,
        depth_m: frame.depth_m.as_ref().map(|d| remap_depth_nearest(d, &map)),
        depth_tstamp_secs: frame.depth_tstamp_secs,
        rolling_shutter: None,
    }
}

/// The rolling-shutter stage: the last tracked poses, from which the angular velocity of the
/// next frame is predicted (see the module docs).
#[derive(Debug, Default)]
pub(crate) struct RollingShutter {
    /// `(stamp, cam_from_world)` of the last tracked frames, newest last (at most
    /// `rolling_shutter_span + 1`).
    recent_poses: std::collections::VecDeque<(f64, Se3)>,
    /// The readout of the last rolling-shutter frame rectified (for the summary).
    pub rectified_readout_s: Option<f64>,
}

impl RollingShutter {
    /// Records a tracked pose, keeping the last `span + 1`.
    pub fn record(&mut self, tstamp_secs: f64, cam_from_world: Se3, span: usize) {
        self.recent_poses.push_back((tstamp_secs, cam_from_world));
        while self.recent_poses.len() > span.max(1) + 1 {
            self.recent_poses.pop_front();
        }
    }

    /// The angular velocity (camera frame, rad/s) over the last `span` tracked frames (fewer
    /// when fewer are tracked): `log(R_new R_old⁻¹)/Δt`; `None` before two frames are tracked.
    fn recent_omega(&self, span: usize) -> Option<DVec3> {
        let n = self.recent_poses.len();
        let span = span.max(1).min(n.checked_sub(1)?);
        if span == 0 {
            return None;
        }
        let (t1, new) = self.recent_poses[n - 1];
        let (t0, old) = self.recent_poses[n - 1 - span];
        (t1 > t0).then(|| (new * old.inverse()).rotation.log() / (t1 - t0))
    }

    /// The angular velocity the next frame is predicted to turn at
    /// ([`SystemTuning::rolling_shutter_span`]); zero before two frames are tracked.
    pub fn predicted_omega(&self, tuning: &SystemTuning) -> DVec3 {
        self.recent_omega(tuning.rolling_shutter_span)
            .unwrap_or(DVec3::ZERO)
    }

    /// `frame`'s rolling-shutter timing when it is rectified ([`SystemTuning::rolling_shutter`]).
    pub fn timing(tuning: &SystemTuning, frame: &Frame) -> Option<RowTiming> {
        frame.rolling_shutter.filter(|_| tuning.rolling_shutter)
    }

    /// The angular velocity up to the newest tracked pose, when rectifying with it instead of
    /// `first` moves some pixel by [`rekey_min_shift_px`] or more (`|Δω| · max|δ| · f`);
    /// `None` otherwise.
    pub fn rekey_omega(
        &self,
        mode: SlamMode,
        first: DVec3,
        timing: &RowTiming,
        frame: &Frame,
    ) -> Option<DVec3> {
        let omega = self.recent_omega(1)?;
        let h = f64::from(frame.size().1);
        let max_offset = timing
            .offset_secs(0.0)
            .abs()
            .max(timing.offset_secs(h - 1.0).abs());
        let f = frame.intrinsics.fx.max(frame.intrinsics.fy);
        ((omega - first).length() * max_offset * f >= rekey_min_shift_px(mode)).then_some(omega)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    const K: Intrinsics = Intrinsics::new(200.0, 200.0, 79.5, 59.5);

    fn timing() -> RowTiming {
        RowTiming {
            secs_per_row: 0.03 / 120.0,
            mid_row: 59.5,
        }
    }

    /// The per-pixel definition [`rectify_map`] must reproduce bit for bit; also counts the
    /// pixels whose iteration stopped early (a ray behind the camera).
    fn rectify_map_per_pixel(
        k: &Intrinsics,
        width: u32,
        height: u32,
        timing: &RowTiming,
        omega_cam: DVec3,
    ) -> (Vec<[f32; 2]>, usize) {
        let max_u = (width.max(1) - 1) as f32;
        let max_v = (height.max(1) - 1) as f32;
        let mut out = Vec::new();
        let mut stopped = 0;
        for y in 0..height {
            for x in 0..width {
                let ray = DVec3::new((x as f64 - k.cx) / k.fx, (y as f64 - k.cy) / k.fy, 1.0);
                let a = omega_cam.cross(ray);
                let b = 0.5 * omega_cam.cross(a);
                let mut p = [x as f64, y as f64];
                for _ in 0..FIXED_POINT_ITERS {
                    let d = timing.offset_secs(p[1]);
                    let c = ray + d * (a + d * b);
                    if c.z <= 0.0 {
                        stopped += 1;
                        break;
                    }
                    p = [k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy];
                }
                out.push([
                    (p[0] as f32).clamp(0.0, max_u),
                    (p[1] as f32).clamp(0.0, max_v),
                ]);
            }
        }
        (out, stopped)
    }

    #[test]
    fn the_map_is_bit_identical_to_the_per_pixel_loop() {
        // A width that is not a multiple of the lanes, a slow and a fast turn, and a turn so
        // fast (with a long readout) that some rays pass behind the camera and stop early.
        let slow = RowTiming {
            secs_per_row: 0.03 / 120.0,
            mid_row: 59.5,
        };
        let long = RowTiming {
            secs_per_row: 2.0 / 120.0,
            mid_row: 59.5,
        };
        for (timing, omega, stops) in [
            (slow, DVec3::new(0.3, -0.2, 0.1), false),
            (slow, DVec3::new(1.5, 1.2, -0.9), false),
            (long, DVec3::new(40.0, -25.0, 10.0), true),
        ] {
            let m = rectify_map(&K, 157, 120, &timing, omega);
            let (want, stopped) = rectify_map_per_pixel(&K, 157, 120, &timing, omega);
            assert_eq!(stopped > 0, stops, "pixels stopped early: {stopped}");
            assert_eq!(m.src_px.len(), want.len());
            for (i, (got, want)) in m.src_px.iter().zip(&want).enumerate() {
                assert_eq!(
                    [got[0].to_bits(), got[1].to_bits()],
                    [want[0].to_bits(), want[1].to_bits()],
                    "pixel {i}: {got:?} vs {want:?} (omega {omega})"
                );
            }
            // The portable rows too (the map above takes the AVX2 ones where the CPU has them).
            let max = [156.0f32, 119.0f32];
            for (y, want_row) in want.chunks(157).enumerate() {
                let mut row = vec![[0.0f32; 2]; 157];
                map_row(&K, &timing, omega, y as f64, max, &mut row);
                let bits = |r: &[[f32; 2]]| -> Vec<[u32; 2]> {
                    r.iter().map(|p| [p[0].to_bits(), p[1].to_bits()]).collect()
                };
                assert_eq!(
                    bits(&row),
                    bits(want_row),
                    "portable row {y} (omega {omega})"
                );
            }
        }
    }

    #[test]
    fn no_rotation_is_the_identity_map() {
        let m = rectify_map(&K, 160, 120, &timing(), DVec3::ZERO);
        for (i, p) in m.src_px.iter().enumerate() {
            assert_eq!(*p, [(i % 160) as f32, (i / 160) as f32]);
        }
    }

    #[test]
    fn the_map_solves_the_row_equation() {
        // Each source pixel must be where the rotated ray lands at *its own* row time.
        let omega = DVec3::new(1.2, -0.7, 0.3);
        let t = timing();
        let m = rectify_map(&K, 160, 120, &t, omega);
        for &(x, y) in &[(10u32, 10u32), (80, 60), (150, 110), (3, 100)] {
            let p = m.get(x, y).unwrap();
            if p[0] <= 0.0 || p[1] <= 0.0 || p[0] >= 159.0 || p[1] >= 119.0 {
                continue; // clamped
            }
            let ray = DVec3::new((x as f64 - K.cx) / K.fx, (y as f64 - K.cy) / K.fy, 1.0);
            let c = DQuat::from_scaled_axis(omega * t.offset_secs(p[1] as f64)) * ray;
            let u = K.fx * c.x / c.z + K.cx;
            let v = K.fy * c.y / c.z + K.cy;
            assert!((u - p[0] as f64).abs() < 1e-3, "u {u} vs {}", p[0]);
            assert!((v - p[1] as f64).abs() < 1e-3, "v {v} vs {}", p[1]);
        }
        // The middle row is exposed at the timestamp: it does not move.
        let mid = m.get(80, 59).unwrap();
        assert!((mid[0] - 80.0).abs() < 0.1 && (mid[1] - 59.0).abs() < 0.1);
    }

    #[test]
    fn a_pan_shears_the_rows() {
        // Turning about the camera y axis moves later rows further in x: a shear whose size
        // is f · ω · δ at the top and bottom rows.
        let omega = DVec3::new(0.0, 1.0, 0.0);
        let t = timing();
        let m = rectify_map(&K, 160, 120, &t, omega);
        let top = m.get(80, 0).unwrap()[0] - 80.0;
        let bottom = m.get(80, 119).unwrap()[0] - 80.0;
        let expect = K.fx * 1.0 * t.offset_secs(119.0);
        assert!(top < 0.0 && bottom > 0.0, "top {top} bottom {bottom}");
        assert!(
            ((bottom as f64) - expect).abs() < 0.05 * expect,
            "{bottom} vs {expect}"
        );
    }
}
