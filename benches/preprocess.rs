//! Criterion benchmark of the loader's per-frame preprocessing at the TUM preset's geometry:
//! a 640x480 RGB frame and depth map undistorted with fr1's radial-tangential coefficients,
//! resized to 352x256 and cropped to 320x240 ([`densa::io::preprocess`]).
//!
//! `pipeline_*` is the whole-image path (remap every pixel, resize the whole image, crop);
//! `plan_*` is the loader's path ([`ResizeCrop`]: only the crop's pixels, and depth as one
//! gather). Both give the same bits (`tests/io_formats.rs`).

use criterion::{Criterion, criterion_group, criterion_main};
use densa::io::DepthMap;
use densa::io::preprocess::{
    CameraModel, CropRect, ResizeCrop, crop_depth, crop_rgb, remap_bilinear, remap_bilinear_rect,
    remap_depth_nearest, resize_depth, resize_rgb, undistort_map,
};
use densa::io::tum::{TUM_FR1, TUM_IMAGE_SIZE};
use image::RgbImage;
use std::hint::black_box;

const SRC: (u32, u32) = TUM_IMAGE_SIZE;
const RESIZE: (u32, u32) = (352, 256);
const CROP: CropRect = CropRect {
    x0: 16,
    y0: 8,
    width: 320,
    height: 240,
};

/// A deterministic textured frame (smooth pattern plus a hash, so no pixel is constant).
fn frame() -> (RgbImage, DepthMap) {
    let (w, h) = SRC;
    let img = RgbImage::from_fn(w, h, |x, y| {
        let hsh = (x.wrapping_mul(73_856_093) ^ y.wrapping_mul(19_349_663)) % 64;
        let v = |k: u32| ((x * k + y * (7 - k) + hsh) % 256) as u8;
        image::Rgb([v(1), v(3), v(5)])
    });
    let data = (0..w * h)
        .map(|i| {
            if i % 17 == 0 {
                0.0
            } else {
                0.5 + (i % 997) as f32 * 0.004
            }
        })
        .collect();
    (
        img,
        DepthMap {
            width: w,
            height: h,
            data,
        },
    )
}

fn bench_preprocess(c: &mut Criterion) {
    let (img, depth) = frame();
    let cam = CameraModel {
        calibration: TUM_FR1,
        width: SRC.0,
        height: SRC.1,
    };
    let map = undistort_map(&cam);
    let plan = match ResizeCrop::new(SRC.0, SRC.1, Some(RESIZE), Some(CROP)) {
        Ok(p) => p,
        Err(e) => panic!("the TUM geometry must be valid: {e}"),
    };
    let gather = plan.depth_gather(&map);
    let mut group = c.benchmark_group("tum_preprocess_640x480");
    group.sample_size(30);
    group.bench_function("pipeline_rgb", |b| {
        b.iter(|| {
            let u = remap_bilinear(black_box(&img), &map);
            black_box(crop_rgb(&resize_rgb(&u, RESIZE.0, RESIZE.1), &CROP))
        })
    });
    group.bench_function("plan_rgb", |b| {
        b.iter(|| {
            let u = remap_bilinear_rect(
                black_box(&img),
                &map,
                plan.source_cols(),
                plan.source_rows(),
            );
            black_box(plan.rgb(&u))
        })
    });
    group.bench_function("remap_rgb", |b| {
        b.iter(|| black_box(remap_bilinear(black_box(&img), &map)))
    });
    let undistorted = remap_bilinear(&img, &map);
    group.bench_function("resize_crop_rgb", |b| {
        b.iter(|| {
            black_box(crop_rgb(
                &resize_rgb(black_box(&undistorted), RESIZE.0, RESIZE.1),
                &CROP,
            ))
        })
    });
    group.bench_function("plan_resize_crop_rgb", |b| {
        b.iter(|| black_box(plan.rgb(black_box(&undistorted))))
    });
    group.bench_function("pipeline_depth", |b| {
        b.iter(|| {
            let u = remap_depth_nearest(black_box(&depth), &map);
            black_box(crop_depth(&resize_depth(&u, RESIZE.0, RESIZE.1), &CROP))
        })
    });
    group.bench_function("plan_depth", |b| {
        b.iter(|| black_box(gather.apply(black_box(&depth))))
    });
    group.finish();
}

criterion_group!(benches, bench_preprocess);
criterion_main!(benches);
