//! ONNX depth networks (Depth Anything, MiDaS, ZoeDepth) as [`DepthModel`]s, defined by their
//! I/O contract in a manifest ([`crate::net::manifest`]):
//!
//! - one input `[1, 3, H, W]` f32 with `H, W` fixed (or `meta.input_height/width`): the frame
//!   is resized to `W × H` (bilinear, identity at the same size) and normalised per channel,
//!   `x = (scale · u8 − mean[c]) / std[c]` (the entry's `normalization`; Depth Anything and
//!   MiDaS use ImageNet mean/std, ZoeDepth `[0, 1]` input);
//! - one output `[1, H', W']` or `[1, 1, H', W']` f32 whose meaning is `meta.output`:
//!   `relative_inverse_depth` (Depth Anything, MiDaS: near = large, affine-invariant) or
//!   `metric_depth` (ZoeDepth, metres). It is resized back to the frame's size (bilinear,
//!   pixel centres aligned: `src = (dst + ½) · in/out − ½`).
//!
//! A model given as a file is described by the `manifest.toml` next to it: the entry whose
//! `file` is that file name.

use super::{DepthModel, DepthPrediction, PriorError, PriorOutput};
use crate::io::Frame;
use crate::net::NetError;
use crate::net::manifest::{Manifest, ModelEntry};
use crate::net::session::{NetSession, SessionOptions, TensorInput};
use std::path::Path;

/// The meta key naming the output's meaning.
pub const META_OUTPUT: &str = "output";
/// The meta keys of the network input size (when the input shape leaves it dynamic).
pub const META_INPUT_HEIGHT: &str = "input_height";
/// See [`META_INPUT_HEIGHT`].
pub const META_INPUT_WIDTH: &str = "input_width";

/// An ONNX depth network.
pub struct OnnxDepthModel {
    session: NetSession,
    name: String,
    output: PriorOutput,
    input_hw: (usize, usize),
    scale: f32,
    mean: [f32; 3],
    std: [f32; 3],
}

impl std::fmt::Debug for OnnxDepthModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxDepthModel")
            .field("name", &self.name)
            .field("output", &self.output)
            .field("input_hw", &self.input_hw)
            .finish()
    }
}

fn contract_err(entry: &ModelEntry, what: String) -> PriorError {
    PriorError::Input(format!("model `{}`: {what}", entry.name))
}

impl OnnxDepthModel {
    /// Opens `path` with the entry of the `manifest.toml` in its folder whose `file` is it.
    pub fn from_file(path: &Path) -> Result<Self, PriorError> {
        let dir = path.parent().unwrap_or_else(|| Path::new("."));
        let manifest_path = dir.join(crate::net::manifest::MANIFEST_FILE);
        match std::fs::metadata(path) {
            Err(_) => {
                return Err(PriorError::Input(format!(
                    "{}: no such model file",
                    path.display()
                )));
            }
            Ok(meta) => {
                if let Some(kind) = crate::fsutil::non_regular_kind(&meta.file_type()) {
                    return Err(PriorError::Input(format!(
                        "{}: expected a model file, found {kind}",
                        path.display()
                    )));
                }
            }
        }
        let manifest = Manifest::load(&manifest_path)?;
        let file_name = path.file_name().map(|f| f.to_os_string());
        let entry = manifest
            .models
            .iter()
            .find(|m| m.file.file_name().map(|f| f.to_os_string()) == file_name)
            .ok_or_else(|| {
                PriorError::Input(format!(
                    "{}: no [[model]] with file = {:?} in {}",
                    path.display(),
                    path.file_name().unwrap_or_default(),
                    manifest_path.display()
                ))
            })?;
        Self::open(entry, &manifest.model_path(entry))
    }

    /// Opens the model `entry` at `path` on the CPU.
    pub fn open(entry: &ModelEntry, path: &Path) -> Result<Self, PriorError> {
        let output = match entry.meta.get(META_OUTPUT).and_then(|v| v.as_str()) {
            Some("relative_inverse_depth") => PriorOutput::RelativeInverseDepth,
            Some("metric_depth") => PriorOutput::MetricDepth,
            other => {
                return Err(contract_err(
                    entry,
                    format!(
                        "meta.output = {other:?}; expected \"relative_inverse_depth\" or \"metric_depth\""
                    ),
                ));
            }
        };
        let [input] = entry.inputs.as_slice() else {
            return Err(contract_err(
                entry,
                format!("{} inputs; expected one image", entry.inputs.len()),
            ));
        };
        let [depth] = entry.outputs.as_slice() else {
            return Err(contract_err(
                entry,
                format!("{} outputs; expected one depth map", entry.outputs.len()),
            ));
        };
        if input.shape.len() != 4 || input.shape[1].fixed() != Some(3) {
            return Err(contract_err(
                entry,
                format!(
                    "input `{}` {}; expected [1, 3, H, W]",
                    input.name,
                    input.shape_string()
                ),
            ));
        }
        if !(depth.shape.len() == 3 || depth.shape.len() == 4) {
            return Err(contract_err(
                entry,
                format!(
                    "output `{}` {}; expected [1, H, W] or [1, 1, H, W]",
                    depth.name,
                    depth.shape_string()
                ),
            ));
        }
        let meta_dim = |key: &str| {
            entry
                .meta
                .get(key)
                .and_then(|v| v.as_integer())
                .and_then(|v| usize::try_from(v).ok())
                .filter(|v| *v > 0)
        };
        let h = input.shape[2]
            .fixed()
            .or_else(|| meta_dim(META_INPUT_HEIGHT));
        let w = input.shape[3]
            .fixed()
            .or_else(|| meta_dim(META_INPUT_WIDTH));
        let (Some(h), Some(w)) = (h, w) else {
            return Err(contract_err(
                entry,
                format!(
                    "the input size is dynamic; fix it in the shape or give meta.{META_INPUT_HEIGHT} and meta.{META_INPUT_WIDTH}"
                ),
            ));
        };
        let (scale, mean, std) = match &entry.normalization {
            Some(n) => {
                let (Ok(mean), Ok(std)) = (
                    <[f32; 3]>::try_from(n.mean.as_slice()),
                    <[f32; 3]>::try_from(n.std.as_slice()),
                ) else {
                    return Err(contract_err(
                        entry,
                        "normalization needs 3 means and 3 stds (RGB)".into(),
                    ));
                };
                if std.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
                    return Err(contract_err(
                        entry,
                        format!("normalization.std {std:?}: expected values > 0"),
                    ));
                }
                (n.scale, mean, std)
            }
            None => (1.0, [0.0; 3], [1.0; 3]),
        };
        let session = NetSession::open_entry(entry, path, &SessionOptions::default())?;
        Ok(Self {
            session,
            name: entry.name.clone(),
            output,
            input_hw: (h, w),
            scale,
            mean,
            std,
        })
    }

    /// The network input size `(height, width)`.
    pub fn input_size(&self) -> (usize, usize) {
        self.input_hw
    }

    /// The normalised NCHW input for `image` (resized to the network size).
    pub fn input_tensor(&self, image: &image::RgbImage) -> Vec<f32> {
        let (h, w) = self.input_hw;
        let resized;
        let img = if image.dimensions() == (w as u32, h as u32) {
            image
        } else {
            resized = image::imageops::resize(
                image,
                w as u32,
                h as u32,
                image::imageops::FilterType::Triangle,
            );
            &resized
        };
        let mut out = vec![0.0f32; 3 * h * w];
        for (x, y, p) in img.enumerate_pixels() {
            let k = y as usize * w + x as usize;
            for c in 0..3 {
                out[c * h * w + k] = (self.scale * p[c] as f32 - self.mean[c]) / self.std[c];
            }
        }
        out
    }

    /// Runs the network on a normalised input; returns the output map and its `(h, w)`.
    pub fn run_network(&mut self, input: &[f32]) -> Result<(Vec<f32>, usize, usize), PriorError> {
        let (h, w) = self.input_hw;
        let shape = [1, 3, h, w];
        let mut outs = self.session.run(&[TensorInput::F32 {
            shape: &shape,
            data: input,
        }])?;
        let t = outs.pop().ok_or_else(|| {
            PriorError::Net(NetError::Run {
                model: self.name.clone(),
                message: "no output".into(),
            })
        })?;
        let dims: Vec<usize> = t.shape.iter().copied().filter(|d| *d != 1).collect();
        let (oh, ow) = match (dims.as_slice(), t.shape.as_slice()) {
            ([oh, ow], _) => (*oh, *ow),
            (_, [.., oh, ow]) => (*oh, *ow),
            _ => {
                return Err(PriorError::Input(format!(
                    "model `{}`: output shape {:?}; expected [1, H, W] or [1, 1, H, W]",
                    self.name, t.shape
                )));
            }
        };
        Ok((t.data, oh, ow))
    }
}

/// Bilinear resize of a single-channel map with aligned pixel centres; invalid values (0 or
/// non-finite) are not interpolated: a destination pixel touching one is invalid (0).
pub fn resize_map(src: &[f32], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<f32> {
    if (sw, sh) == (dw, dh) {
        return src.to_vec();
    }
    let valid = |v: f32| v.is_finite() && v != 0.0;
    let mut out = vec![0.0f32; dw * dh];
    let (fx, fy) = (sw as f64 / dw as f64, sh as f64 / dh as f64);
    for y in 0..dh {
        let sy = ((y as f64 + 0.5) * fy - 0.5).clamp(0.0, (sh - 1) as f64);
        let y0 = sy.floor() as usize;
        let y1 = (y0 + 1).min(sh - 1);
        let ty = (sy - y0 as f64) as f32;
        for x in 0..dw {
            let sx = ((x as f64 + 0.5) * fx - 0.5).clamp(0.0, (sw - 1) as f64);
            let x0 = sx.floor() as usize;
            let x1 = (x0 + 1).min(sw - 1);
            let tx = (sx - x0 as f64) as f32;
            let v = [
                src[y0 * sw + x0],
                src[y0 * sw + x1],
                src[y1 * sw + x0],
                src[y1 * sw + x1],
            ];
            if v.iter().all(|v| valid(*v)) {
                let top = v[0] * (1.0 - tx) + v[1] * tx;
                let bottom = v[2] * (1.0 - tx) + v[3] * tx;
                out[y * dw + x] = top * (1.0 - ty) + bottom * ty;
            }
        }
    }
    out
}

impl DepthModel for OnnxDepthModel {
    fn name(&self) -> &str {
        &self.name
    }

    fn output(&self) -> PriorOutput {
        self.output
    }

    fn predict(&mut self, frame: &Frame) -> Result<DepthPrediction, PriorError> {
        let (fw, fh) = frame.size();
        if fw == 0 || fh == 0 {
            return Err(PriorError::Input(format!(
                "frame {}: empty image",
                frame.index
            )));
        }
        let input = self.input_tensor(&frame.image);
        let (map, oh, ow) = self.run_network(&input)?;
        if map.len() != oh * ow || oh == 0 || ow == 0 {
            return Err(PriorError::Input(format!(
                "model `{}`: {} output values for {oh}x{ow}",
                self.name,
                map.len()
            )));
        }
        Ok(DepthPrediction {
            width: fw,
            height: fh,
            data: resize_map(&map, ow, oh, fw as usize, fh as usize),
            output: self.output,
        })
    }
}
