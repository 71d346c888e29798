//! Photometric sub-pixel refinement of a flow at full resolution (the finer level the
//! weight-free operator may use).
//!
//! For a grid cell `(x, y)` with stride `s`, the source patch is the `s x s` block of image
//! pixels `[s·x, s·x + s) x [s·y, s·y + s)`, whose centre `(s·x + (s−1)/2, ...)` is where
//! [`crate::geometry::Intrinsics::scaled`] by `1/s` puts grid point `(x, y)`. A grid coordinate
//! `g` of the target maps to image pixels `s·g + (s−1)/2`.
//!
//! The refinement is inverse-compositional Lucas–Kanade on a translation with an affine
//! photometric model (gain and bias): with the zero-mean source patch `T'` and its image
//! gradients `∇T`, and the zero-mean target samples `I'` at the current position `q`,
//! `g = ΣT'I' / ΣI'I'`, `r = g·I' − T'`, `Δ = H⁻¹ Σ ∇T r` with `H = Σ ∇T ∇Tᵀ`, `q ← q − Δ`.
//! The quality is the normalised cross-correlation `ncc = ΣT'I' / sqrt(ΣT'² ΣI'²)` after the
//! last step, and the texture the smallest eigenvalue of `H / n`.

use image::RgbImage;

/// BT.601 luma weights.
const LUMA_WEIGHTS: [f32; 3] = [0.299, 0.587, 0.114];
/// u8 to `[0, 1]`.
const U8_TO_UNIT: f32 = 1.0 / 255.0;
/// Smallest patch variance (luma² units) treated as textured.
const MIN_PATCH_VARIANCE: f32 = 1e-6;
/// An LK step below this (image pixels, both axes) ends the iterations early: 1/1000 of a
/// pixel moves a 1/8-grid target by about 1e-4 cells, far below the flow noise.
const LK_CONVERGED_PX: f32 = 1e-3;

/// A luma image in `[0, 1]`, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Luma {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height · width` values.
    pub data: Vec<f32>,
}

impl Luma {
    /// BT.601 luma of an RGB image.
    pub fn from_rgb(image: &RgbImage) -> Self {
        let data = image
            .pixels()
            .map(|p| {
                (LUMA_WEIGHTS[0] * p[0] as f32
                    + LUMA_WEIGHTS[1] * p[1] as f32
                    + LUMA_WEIGHTS[2] * p[2] as f32)
                    * U8_TO_UNIT
            })
            .collect();
        Self {
            width: image.width() as usize,
            height: image.height() as usize,
            data,
        }
    }

    /// The value at integer pixel `(x, y)` (caller keeps it inside).
    #[inline]
    fn at(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// Bilinear sample at `(x, y)`; `None` when the 2x2 support leaves the image.
    #[inline]
    pub fn sample(&self, x: f32, y: f32) -> Option<f32> {
        if !(x >= 0.0 && y >= 0.0) {
            return None;
        }
        let x0 = x as usize;
        let y0 = y as usize;
        if x0 + 1 >= self.width || y0 + 1 >= self.height {
            return None;
        }
        let fx = x - x0 as f32;
        let fy = y - y0 as f32;
        let top = self.at(x0, y0) * (1.0 - fx) + self.at(x0 + 1, y0) * fx;
        let bottom = self.at(x0, y0 + 1) * (1.0 - fx) + self.at(x0 + 1, y0 + 1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
    }

    /// Bilinear samples of the `s x s` patch whose top-left sample is at `(x, y)` (samples at
    /// `(x + a, y + b)`, row-major into `out`, which holds `s²` values), and their mean. The
    /// integer offsets share one pair of fractional weights, so this is [`Self::sample`] per
    /// sample with the bounds checked once; `None` when a 2x2 support leaves the image.
    #[inline(always)]
    pub fn sample_patch(&self, x: f32, y: f32, s: usize, out: &mut [f32]) -> Option<f32> {
        if !(x >= 0.0 && y >= 0.0) || out.len() != s * s {
            return None;
        }
        // Non-negative (checked above): truncation is the floor.
        let x0 = x as usize;
        let y0 = y as usize;
        if x0 + s >= self.width || y0 + s >= self.height {
            return None;
        }
        let fx = x - x0 as f32;
        let fy = y - y0 as f32;
        let (w00, w01) = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy));
        let (w10, w11) = ((1.0 - fx) * fy, fx * fy);
        let mut sum = 0.0f32;
        for (b, row) in out.chunks_exact_mut(s).enumerate() {
            let top = &self.data[(y0 + b) * self.width + x0..][..s + 1];
            let bottom = &self.data[(y0 + b + 1) * self.width + x0..][..s + 1];
            for (a, o) in row.iter_mut().enumerate() {
                let v = w00 * top[a] + w01 * top[a + 1] + w10 * bottom[a] + w11 * bottom[a + 1];
                *o = v;
                sum += v;
            }
        }
        Some(sum / (s * s) as f32)
    }
}

/// The result of refining one cell.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Refined {
    /// Refined target position in grid pixels.
    pub coord: [f32; 2],
    /// Normalised cross-correlation after alignment, in `[−1, 1]`.
    pub ncc: f32,
    /// Smallest eigenvalue of the mean gradient structure tensor of the source patch.
    pub texture: f32,
}

/// Most patch pixels [`refine_cell`] handles (a stride of 16); larger strides are not refined.
const MAX_PATCH: usize = 256;

/// Independent accumulators of [`lane_sums`], so that the sums vectorise.
const SUM_LANES: usize = 8;

/// `Σ_k f(k)` for `k < n`, both components, with [`SUM_LANES`] partial sums (a fixed order:
/// deterministic).
#[inline(always)]
#[allow(clippy::needless_range_loop)] // `l` indexes two accumulators and the sample
fn lane_sums(n: usize, f: impl Fn(usize) -> [f32; 2]) -> [f32; 2] {
    let mut acc = [[0.0f32; SUM_LANES]; 2];
    let full = n - n % SUM_LANES;
    for base in (0..full).step_by(SUM_LANES) {
        for l in 0..SUM_LANES {
            let v = f(base + l);
            acc[0][l] += v[0];
            acc[1][l] += v[1];
        }
    }
    let mut out = [acc[0].iter().sum::<f32>(), acc[1].iter().sum::<f32>()];
    for k in full..n {
        let v = f(k);
        out[0] += v[0];
        out[1] += v[1];
    }
    out
}

/// Maps a grid coordinate to image pixels: `s·g + (s−1)/2`.
#[inline]
fn grid_to_px(g: f32, stride: usize) -> f32 {
    stride as f32 * g + 0.5 * (stride as f32 - 1.0)
}

/// Refines the target position of source cell `(cx, cy)` starting at grid coordinate
/// `start`, with `iterations` LK steps; `None` when the patches leave the images or the
/// source patch is flat.
pub fn refine_cell(
    source: &Luma,
    target: &Luma,
    stride: usize,
    cx: usize,
    cy: usize,
    start: [f32; 2],
    iterations: usize,
) -> Option<Refined> {
    // The common strides as constants, so that the patch loops unroll and vectorise and the
    // patch buffers are the patch's size (zeroing four 1 KiB buffers per cell showed in
    // profiles).
    match stride {
        8 => refine_cell_impl::<64>(source, target, 8, cx, cy, start, iterations),
        4 => refine_cell_impl::<16>(source, target, 4, cx, cy, start, iterations),
        s => refine_cell_impl::<MAX_PATCH>(source, target, s, cx, cy, start, iterations),
    }
}

#[inline(always)]
fn refine_cell_impl<const N: usize>(
    source: &Luma,
    target: &Luma,
    s: usize,
    cx: usize,
    cy: usize,
    start: [f32; 2],
    iterations: usize,
) -> Option<Refined> {
    let x0 = cx * s;
    let y0 = cy * s;
    // Central differences need one pixel of margin.
    if x0 == 0 || y0 == 0 || x0 + s + 1 > source.width || y0 + s + 1 > source.height {
        return None;
    }
    let n = s * s;
    let mut t = [0.0f32; N];
    let mut gx = [0.0f32; N];
    let mut gy = [0.0f32; N];
    if n > t.len() {
        return None;
    }
    let mut mean_t = 0.0;
    for b in 0..s {
        for a in 0..s {
            let (x, y) = (x0 + a, y0 + b);
            let k = b * s + a;
            t[k] = source.at(x, y);
            gx[k] = 0.5 * (source.at(x + 1, y) - source.at(x - 1, y));
            gy[k] = 0.5 * (source.at(x, y + 1) - source.at(x, y - 1));
            mean_t += t[k];
        }
    }
    mean_t /= n as f32;
    let (mut hxx, mut hxy, mut hyy, mut var_t) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
    for k in 0..n {
        t[k] -= mean_t;
        var_t += t[k] * t[k];
        hxx += gx[k] * gx[k];
        hxy += gx[k] * gy[k];
        hyy += gy[k] * gy[k];
    }
    if var_t / (n as f32) < MIN_PATCH_VARIANCE {
        return None;
    }
    let det = hxx * hyy - hxy * hxy;
    let tr = hxx + hyy;
    let texture = 0.5 * (tr - (tr * tr - 4.0 * det).max(0.0).sqrt()) / n as f32;
    if det <= f32::EPSILON * tr * tr {
        return None;
    }
    let half = 0.5 * (s as f32 - 1.0);
    let mut qx = grid_to_px(start[0], s);
    let mut qy = grid_to_px(start[1], s);
    let mut samples = [0.0f32; N];
    let mut ncc = 0.0;
    let mut converged = false;
    for it in 0..=iterations {
        let mean_i = target.sample_patch(qx - half, qy - half, s, &mut samples[..n])?;
        samples[..n].iter_mut().for_each(|v| *v -= mean_i);
        let [ti, ii] = lane_sums(n, |k| [t[k] * samples[k], samples[k] * samples[k]]);
        ncc = if ii > 0.0 {
            ti / (var_t * ii).sqrt()
        } else {
            0.0
        };
        if it == iterations || ii <= 0.0 || converged {
            break;
        }
        let gain = ti / ii;
        let [bx, by] = lane_sums(n, |k| {
            let r = gain * samples[k] - t[k];
            [gx[k] * r, gy[k] * r]
        });
        let dx = (hyy * bx - hxy * by) / det;
        let dy = (hxx * by - hxy * bx) / det;
        qx -= dx;
        qy -= dy;
        // One more sampling pass gives the NCC at the final position.
        converged = dx.abs().max(dy.abs()) < LK_CONVERGED_PX;
    }
    let to_grid = |q: f32| (q - half) / s as f32;
    Some(Refined {
        coord: [to_grid(qx), to_grid(qy)],
        ncc,
        texture,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth textured test image.
    fn image(width: usize, height: usize, shift: [f32; 2]) -> Luma {
        let data = (0..height)
            .flat_map(|y| {
                (0..width).map(move |x| {
                    let (u, v) = (x as f32 - shift[0], y as f32 - shift[1]);
                    0.5 + 0.2 * (0.31 * u).sin() * (0.23 * v).cos() + 0.1 * (0.17 * (u + v)).sin()
                })
            })
            .collect();
        Luma {
            width,
            height,
            data,
        }
    }

    #[test]
    fn sample_patch_matches_single_samples() {
        let img = image(40, 30, [0.0, 0.0]);
        let s = 8;
        let mut out = vec![0.0f32; s * s];
        for &(x, y) in &[
            (0.0f32, 0.0f32),
            (3.3, 7.71),
            (31.0 - 1e-3, 21.0 - 1e-3),
            (12.5, 0.25),
        ] {
            let mean = img.sample_patch(x, y, s, &mut out).expect("inside");
            let mut sum = 0.0;
            for b in 0..s {
                for a in 0..s {
                    let v = img.sample(x + a as f32, y + b as f32).expect("inside");
                    assert!(
                        (out[b * s + a] - v).abs() < 1e-6,
                        "({x}, {y}) sample {a},{b}"
                    );
                    sum += v;
                }
            }
            assert!((mean - sum / (s * s) as f32).abs() < 1e-6);
        }
        // A support that leaves the image on any side.
        for &(x, y) in &[(-0.1f32, 3.0f32), (32.0, 3.0), (3.0, 22.0), (f32::NAN, 1.0)] {
            assert!(img.sample_patch(x, y, s, &mut out).is_none(), "({x}, {y})");
        }
    }

    #[test]
    fn refine_cell_recovers_a_subpixel_shift() {
        let shift = [1.37f32, -0.62f32];
        let (source, target) = (image(96, 72, [0.0, 0.0]), image(96, 72, shift));
        let s = 8;
        let (cx, cy) = (5usize, 4usize);
        // Truth in grid cells: the target content moved by `shift` image pixels.
        let truth = [
            cx as f32 + shift[0] / s as f32,
            cy as f32 + shift[1] / s as f32,
        ];
        let start = [cx as f32 + 0.1, cy as f32 + 0.05];
        let r = refine_cell(&source, &target, s, cx, cy, start, 6).expect("textured, inside");
        // Bilinear interpolation of the target biases LK by a few hundredths of a pixel on
        // this texture: 5e-3 cells is 0.04 px, against a 1.5 px shift.
        assert!(
            (r.coord[0] - truth[0]).abs() < 5e-3,
            "{:?} vs {truth:?}",
            r.coord
        );
        assert!(
            (r.coord[1] - truth[1]).abs() < 5e-3,
            "{:?} vs {truth:?}",
            r.coord
        );
        assert!(r.ncc > 0.999, "ncc {}", r.ncc);
    }
}
