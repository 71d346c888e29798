//! Image file loading with errors that name the file.
//!
//! - Colour and grayscale images (PNG, JPEG) load as 8-bit RGB; 16-bit sources are reduced to
//!   8 bits by the `image` crate's conversion, grayscale is replicated to three channels.
//! - Depth PNGs must be single-channel 16-bit; `depth_m = value / scale`, and `0` stays `0.0`
//!   (invalid).
//! - The format is guessed from the content, not the extension; a truncated or corrupt file
//!   gives [`DatasetError::Image`] with the path.

use super::{DatasetError, DepthMap};
use image::{DynamicImage, ImageReader, RgbImage};
use std::path::Path;

fn open_reader(
    path: &Path,
) -> Result<ImageReader<std::io::BufReader<std::fs::File>>, DatasetError> {
    if std::fs::metadata(path).is_err() {
        return Err(DatasetError::Missing {
            path: path.to_path_buf(),
            what: "image file".into(),
        });
    }
    let io_err = |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = crate::fsutil::open_regular(path).map_err(io_err)?;
    // As `ImageReader::open`: the extension's format unless the content says otherwise.
    let mut reader = ImageReader::new(std::io::BufReader::new(file));
    if let Ok(format) = image::ImageFormat::from_path(path) {
        reader.set_format(format);
    }
    reader.with_guessed_format().map_err(io_err)
}

/// Decodes any supported image file.
pub fn load_dynamic(path: &Path) -> Result<DynamicImage, DatasetError> {
    open_reader(path)?
        .decode()
        .map_err(|source| DatasetError::Image {
            path: path.to_path_buf(),
            source,
        })
}

/// Loads an image as 8-bit RGB (grayscale replicated).
pub fn load_rgb(path: &Path) -> Result<RgbImage, DatasetError> {
    Ok(match load_dynamic(path)? {
        DynamicImage::ImageRgb8(img) => img,
        other => other.to_rgb8(),
    })
}

/// Reads only the header to get `(width, height)`.
pub fn image_dimensions(path: &Path) -> Result<(u32, u32), DatasetError> {
    open_reader(path)?
        .into_dimensions()
        .map_err(|source| DatasetError::Image {
            path: path.to_path_buf(),
            source,
        })
}

/// Errors with [`DatasetError::ImageSize`] unless `found == expected`.
pub fn check_size(
    path: &Path,
    found: (u32, u32),
    expected: (u32, u32),
) -> Result<(), DatasetError> {
    if found == expected {
        Ok(())
    } else {
        Err(DatasetError::ImageSize {
            path: path.to_path_buf(),
            expected_w: expected.0,
            expected_h: expected.1,
            found_w: found.0,
            found_h: found.1,
        })
    }
}

/// Loads a single-channel 16-bit depth PNG as metres: `value / scale`, `0` = invalid.
pub fn load_depth_u16(path: &Path, scale: f64) -> Result<DepthMap, DatasetError> {
    let img = match load_dynamic(path)? {
        DynamicImage::ImageLuma16(img) => img,
        other => {
            return Err(DatasetError::ImageFormat {
                path: path.to_path_buf(),
                message: format!(
                    "expected a single-channel 16-bit depth image, found {:?}",
                    other.color()
                ),
            });
        }
    };
    let inv_scale = 1.0 / scale;
    let data = img
        .as_raw()
        .iter()
        .map(|&v| (f64::from(v) * inv_scale) as f32)
        .collect();
    Ok(DepthMap {
        width: img.width(),
        height: img.height(),
        data,
    })
}

/// Saves an RGB image (format from the extension) atomically.
pub fn save_rgb(path: &Path, img: &RgbImage) -> Result<(), DatasetError> {
    let format = image::ImageFormat::from_path(path).map_err(|source| DatasetError::Image {
        path: path.to_path_buf(),
        source,
    })?;
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), format)
        .map_err(|source| DatasetError::Image {
            path: path.to_path_buf(),
            source,
        })?;
    crate::fsutil::write_atomic(path, |w| w.write_all(&bytes)).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })
}
