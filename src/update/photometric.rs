//! Photometric sub-pixel refinement of a flow at full resolution (the finer level the
//! weight-free operator may use, issue 5 item 2).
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
        let x0 = x.floor() as usize;
        let y0 = y.floor() as usize;
        if x0 + 1 >= self.width || y0 + 1 >= self.height {
            return None;
        }
        let fx = x - x0 as f32;
        let fy = y - y0 as f32;
        let top = self.at(x0, y0) * (1.0 - fx) + self.at(x0 + 1, y0) * fx;
        let bottom = self.at(x0, y0 + 1) * (1.0 - fx) + self.at(x0 + 1, y0 + 1) * fx;
        Some(top * (1.0 - fy) + bottom * fy)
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
    let s = stride;
    let x0 = cx * s;
    let y0 = cy * s;
    // Central differences need one pixel of margin.
    if x0 == 0 || y0 == 0 || x0 + s + 1 > source.width || y0 + s + 1 > source.height {
        return None;
    }
    let n = s * s;
    let mut t = [0.0f32; 256];
    let mut gx = [0.0f32; 256];
    let mut gy = [0.0f32; 256];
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
    let mut samples = [0.0f32; 256];
    let mut ncc = 0.0;
    for it in 0..=iterations {
        let mut mean_i = 0.0;
        for b in 0..s {
            for a in 0..s {
                let v = target.sample(qx + a as f32 - half, qy + b as f32 - half)?;
                samples[b * s + a] = v;
                mean_i += v;
            }
        }
        mean_i /= n as f32;
        let (mut ti, mut ii) = (0.0f32, 0.0f32);
        for k in 0..n {
            samples[k] -= mean_i;
            ti += t[k] * samples[k];
            ii += samples[k] * samples[k];
        }
        ncc = if ii > 0.0 {
            ti / (var_t * ii).sqrt()
        } else {
            0.0
        };
        if it == iterations || ii <= 0.0 {
            break;
        }
        let gain = ti / ii;
        let (mut bx, mut by) = (0.0f32, 0.0f32);
        for k in 0..n {
            let r = gain * samples[k] - t[k];
            bx += gx[k] * r;
            by += gy[k] * r;
        }
        let dx = (hyy * bx - hxy * by) / det;
        let dy = (hxx * by - hxy * bx) / det;
        qx -= dx;
        qy -= dy;
    }
    let to_grid = |q: f32| (q - half) / s as f32;
    Some(Refined {
        coord: [to_grid(qx), to_grid(qy)],
        ncc,
        texture,
    })
}
