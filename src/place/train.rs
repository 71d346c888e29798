//! Training a vocabulary from image files (`densa vocab train`): ORB features of each image
//! (the sparse pipeline's extractor with its default settings and `features_per_image`), then
//! [`Vocabulary::train`].

use super::vocab::{VocabError, VocabParams, Vocabulary};
use crate::io::folder::IMAGE_EXTENSIONS;
use crate::sparse::{Descriptor, OrbConfig, OrbExtractor};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// The image files under `inputs` (files as given; folders searched recursively for the
/// extensions of [`IMAGE_EXTENSIONS`]), sorted, so the training set does not depend on directory order.
pub fn collect_images(inputs: &[PathBuf]) -> Result<Vec<PathBuf>, VocabError> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), VocabError> {
        let entries = std::fs::read_dir(dir).map_err(|source| VocabError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out)?;
            } else if p
                .extension()
                .map(|x| x.to_string_lossy().to_ascii_lowercase())
                .is_some_and(|x| IMAGE_EXTENSIONS.contains(&x.as_str()))
            {
                out.push(p);
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    for i in inputs {
        if i.is_dir() {
            walk(i, &mut out)?;
        } else if i.is_file() {
            out.push(i.clone());
        } else {
            return Err(VocabError::Io {
                path: i.display().to_string(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or folder"),
            });
        }
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// The ORB descriptors of each image (`features_per_image` at most), in the order given.
pub fn image_descriptors(
    images: &[PathBuf],
    features_per_image: usize,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Vec<Vec<Descriptor>>, VocabError> {
    let config = OrbConfig {
        n_features: features_per_image,
        ..OrbConfig::default()
    };
    let extractor =
        OrbExtractor::new(config).map_err(|e| VocabError::Training(format!("ORB: {e}")))?;
    let done = std::sync::atomic::AtomicUsize::new(0);
    images
        .par_iter()
        .map(|p| {
            let img = image::open(p).map_err(|e| VocabError::Format {
                path: p.display().to_string(),
                what: format!("not a readable image ({e})"),
            })?;
            let f = extractor
                .extract(&img.to_luma8())
                .map_err(|e| VocabError::Format {
                    path: p.display().to_string(),
                    what: format!("{e}"),
                })?;
            progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            Ok(f.descriptors)
        })
        .collect()
}

/// Trains a vocabulary on the images under `inputs` ([`collect_images`],
/// [`image_descriptors`]); `progress(stage, fraction)` reports the features, then the
/// clustering.
pub fn train_from_images(
    inputs: &[PathBuf],
    params: VocabParams,
    features_per_image: usize,
    progress: &(dyn Fn(&str, f64) + Sync),
) -> Result<(Vocabulary, TrainingStats), VocabError> {
    let images = collect_images(inputs)?;
    if images.is_empty() {
        return Err(VocabError::Training(
            "no .png/.jpg images under the inputs given".into(),
        ));
    }
    let n = images.len();
    let descriptors = image_descriptors(&images, features_per_image, &|d| {
        progress("features", d as f64 / n as f64)
    })?;
    let vocab = Vocabulary::train(&descriptors, params, &|f| progress("clustering", f))?;
    Ok((
        vocab,
        TrainingStats {
            images: n,
            descriptors: descriptors.iter().map(|d| d.len()).sum(),
        },
    ))
}

/// What a training run used.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrainingStats {
    /// Images read.
    pub images: usize,
    /// Descriptors clustered.
    pub descriptors: usize,
}
