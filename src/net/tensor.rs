//! Tensor layout conversions between densa's images and grids and the networks' NCHW.
//!
//! - Images: HWC u8 RGB (`image::RgbImage`) → NCHW f32 with the manifest's normalisation
//!   `x[c] = (scale · v[c] − mean[c]) / std[c]` (DROID-SLAM: `scale = 1/255`, ImageNet
//!   `mean = [0.485, 0.456, 0.406]`, `std = [0.229, 0.224, 0.225]`, RGB order).
//! - Grids: densa keeps channel-last `[H, W, C]` per frame or edge ([`crate::features`],
//!   [`crate::corr`]); the networks use channel-first `[C, H, W]`. [`hwc_to_chw`] and
//!   [`chw_to_hwc`] convert one item; batches are items one after another.
//! - Sizes: the encoders downsample by 8 with `ceil` sizes, densa's grids use `floor`
//!   ([`crate::features::grid_size`]); images are cropped to `8·⌊W/8⌋ × 8·⌊H/8⌋` from the
//!   top-left corner so that both agree and grid cell `(x, y)` covers the same pixels.

use super::NetError;
use super::manifest::Normalization;
use image::RgbImage;

/// Image pixels per grid cell of the DROID encoders.
pub const NET_STRIDE: usize = 8;
/// Channels of an RGB image.
pub const RGB_CHANNELS: usize = 3;

/// The image size the encoders see for an input of `width × height`: both cropped down to a
/// multiple of [`NET_STRIDE`].
pub fn net_input_size(width: u32, height: u32) -> (usize, usize) {
    let s = NET_STRIDE;
    (width as usize / s * s, height as usize / s * s)
}

/// Appends the top-left `crop_w × crop_h` of `image` to `out` as normalised `[3, H, W]` f32.
pub fn push_image_chw(
    image: &RgbImage,
    crop: (usize, usize),
    norm: &Normalization,
    out: &mut Vec<f32>,
) -> Result<(), NetError> {
    let (cw, ch) = crop;
    if norm.mean.len() != RGB_CHANNELS {
        return Err(NetError::Tensor {
            model: "image".into(),
            message: format!(
                "normalization has {} channels, an RGB image needs {RGB_CHANNELS}",
                norm.mean.len()
            ),
        });
    }
    if cw > image.width() as usize || ch > image.height() as usize || cw == 0 || ch == 0 {
        return Err(NetError::Tensor {
            model: "image".into(),
            message: format!(
                "crop {cw}x{ch} does not fit an image of {}x{}",
                image.width(),
                image.height()
            ),
        });
    }
    let raw = image.as_raw();
    let row = image.width() as usize * RGB_CHANNELS;
    out.reserve(RGB_CHANNELS * cw * ch);
    for c in 0..RGB_CHANNELS {
        let (m, s) = (norm.mean[c], norm.std[c]);
        for y in 0..ch {
            let line = &raw[y * row..y * row + cw * RGB_CHANNELS];
            out.extend(
                line.chunks_exact(RGB_CHANNELS)
                    .map(|px| (norm.scale * f32::from(px[c]) - m) / s),
            );
        }
    }
    Ok(())
}

/// `[H, W, C]` → `[C, H, W]` for one item.
pub fn hwc_to_chw(data: &[f32], h: usize, w: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0.0; h * w * c];
    for p in 0..h * w {
        for k in 0..c {
            out[k * h * w + p] = data[p * c + k];
        }
    }
    out
}

/// `[C, H, W]` → `[H, W, C]` for one item.
pub fn chw_to_hwc(data: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0.0; h * w * c];
    for k in 0..c {
        for p in 0..h * w {
            out[p * c + k] = data[k * h * w + p];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalises_channel_first_and_crops() {
        let mut img = RgbImage::new(9, 2);
        img.put_pixel(0, 0, image::Rgb([255, 0, 51]));
        img.put_pixel(7, 1, image::Rgb([0, 255, 0]));
        let norm = Normalization {
            scale: 1.0 / 255.0,
            mean: vec![0.5, 0.0, 0.2],
            std: vec![0.5, 1.0, 2.0],
        };
        let mut out = Vec::new();
        push_image_chw(&img, (8, 2), &norm, &mut out).unwrap();
        assert_eq!(out.len(), 3 * 8 * 2);
        assert!((out[0] - 1.0).abs() < 1e-6); // R at (0,0): (1 - 0.5) / 0.5
        assert!((out[2 * 16] - 0.0).abs() < 1e-6); // B at (0,0): (0.2 - 0.2) / 2
        assert!((out[16 + 15] - 1.0).abs() < 1e-6); // G at (7,1)
        assert!((out[1] + 1.0).abs() < 1e-6); // R at (1,0): (0 - 0.5) / 0.5
        assert!(push_image_chw(&img, (10, 2), &norm, &mut out).is_err());
    }

    #[test]
    fn layout_round_trip() {
        let data: Vec<f32> = (0..2 * 3 * 4).map(|v| v as f32).collect();
        let chw = hwc_to_chw(&data, 2, 3, 4);
        assert_eq!(chw[4 * 6 - 1], data[5 * 4 + 3]);
        assert_eq!(chw[6], data[1]); // channel 1 of pixel 0
        assert_eq!(chw_to_hwc(&chw, 4, 2, 3), data);
        assert_eq!(net_input_size(517, 383), (512, 376));
    }
}
