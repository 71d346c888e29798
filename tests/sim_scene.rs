//! Tests of the synthetic scene generator (`densa::sim`): determinism, photometric consistency
//! under the true motion (and its failure under a wrong one), depth and stereo sanity, texture
//! content and camera-path bounds.
//!
//! Images are small (160x120) so the suite stays fast in debug builds.

use densa::geometry::{Intrinsics, Se3, So3};
use densa::sim::path::{MAX_ANGULAR_SPEED_RAD_PER_SEC, MAX_SPEED_M_PER_SEC, MIN_CLEARANCE_M};
use densa::sim::{DepthMap, RenderOptions, SimConfig, SimPath, SimScene};
use glam::{DVec2, DVec3};
use image::RgbImage;

/// Test image width (pixels).
const W: u32 = 160;
/// Test image height (pixels).
const H: u32 = 120;
/// Relative depth difference above which a warped pixel counts as occluded.
const OCCLUSION_REL: f64 = 0.03;
/// Border (pixels) excluded from the warp comparison.
const BORDER_PX: f64 = 1.0;

fn config(seed: u64, path: SimPath) -> SimConfig {
    SimConfig {
        width: W,
        height: H,
        frames: 100,
        seed,
        path,
        ..Default::default()
    }
}

/// Luma of an RGB image, row-major f64 (grey levels 0..255).
fn grey(img: &RgbImage) -> Vec<f64> {
    img.pixels()
        .map(|p| 0.299 * f64::from(p[0]) + 0.587 * f64::from(p[1]) + 0.114 * f64::from(p[2]))
        .collect()
}

/// Bilinear sample of a row-major image at `(u, v)`; `None` outside `[0, w-1] x [0, h-1]`.
fn bilinear(img: &[f64], w: usize, h: usize, u: f64, v: f64) -> Option<f64> {
    if !(u >= 0.0 && v >= 0.0 && u <= (w - 1) as f64 && v <= (h - 1) as f64) {
        return None;
    }
    let x0 = (u.floor() as usize).min(w - 2);
    let y0 = (v.floor() as usize).min(h - 2);
    let fx = u - x0 as f64;
    let fy = v - y0 as f64;
    let at = |x: usize, y: usize| img[y * w + x];
    let top = at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx;
    let bot = at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx;
    Some(top * (1.0 - fy) + bot * fy)
}

/// Mean absolute grey difference between image `i` and image `j` sampled at the projection of
/// each pixel of `i` (with `depth_i`) through `j_from_i`, over pixels that land inside `j` and
/// are not occluded there (checked with the true `depth_j`). Returns (mean error, valid count).
fn warp_error(
    k: &Intrinsics,
    img_i: &RgbImage,
    depth_i: &DepthMap,
    img_j: &RgbImage,
    depth_j: &DepthMap,
    j_from_i: &Se3,
) -> (f64, usize) {
    let (w, h) = (img_i.width() as usize, img_i.height() as usize);
    let gi = grey(img_i);
    let gj = grey(img_j);
    let dj: Vec<f64> = depth_j.data.iter().map(|&d| f64::from(d)).collect();
    let mut sum = 0.0;
    let mut n = 0;
    for y in 0..h {
        for x in 0..w {
            let z = f64::from(depth_i.data[y * w + x]);
            let p_i = k.backproject(DVec2::new(x as f64, y as f64), 1.0 / z, None, None);
            let p_j = j_from_i.act(p_i);
            if p_j.z <= 0.0 {
                continue;
            }
            let uv = k.proj(p_j, None);
            let (u, v) = (uv.x, uv.y);
            if u < BORDER_PX || v < BORDER_PX {
                continue;
            }
            if u > (w - 1) as f64 - BORDER_PX || v > (h - 1) as f64 - BORDER_PX {
                continue;
            }
            // Occlusion: the surface seen in j at (u, v) must be at the warped depth. Use
            // the nearest pixel, and skip depth edges (any 2x2 neighbour disagreeing).
            let xs = [u.floor() as usize, u.ceil() as usize];
            let ys = [v.floor() as usize, v.ceil() as usize];
            let occluded = xs.iter().any(|&xx| {
                ys.iter()
                    .any(|&yy| (dj[yy * w + xx] - p_j.z).abs() > OCCLUSION_REL * p_j.z)
            });
            if occluded {
                continue;
            }
            if let Some(g) = bilinear(&gj, w, h, u, v) {
                sum += (g - gi[y * w + x]).abs();
                n += 1;
            }
        }
    }
    (sum / n.max(1) as f64, n)
}

/// Central-difference gradient magnitude (grey levels per pixel), 0 on the border.
fn gradient_magnitude(g: &[f64], w: usize, h: usize) -> Vec<f64> {
    let mut out = vec![0.0; w * h];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let gx = 0.5 * (g[y * w + x + 1] - g[y * w + x - 1]);
            let gy = 0.5 * (g[(y + 1) * w + x] - g[(y - 1) * w + x]);
            out[y * w + x] = (gx * gx + gy * gy).sqrt();
        }
    }
    out
}

/// Mean warp error and its valid-pixel count between frames `i` and `j` of `scene` under
/// `j_from_i` perturbed on the left by `delta`.
fn pair_error(scene: &SimScene, i: usize, j: usize, delta: &Se3) -> (f64, usize) {
    let fi = scene.render(i).unwrap();
    let fj = scene.render(j).unwrap();
    let j_from_i = fj.world_from_cam.inverse() * fi.world_from_cam;
    warp_error(
        &scene.intrinsics(),
        &fi.rgb,
        &fi.depth,
        &fj.rgb,
        &fj.depth,
        &(*delta * j_from_i),
    )
}

#[test]
fn same_config_renders_identical_bytes() {
    let cfg = config(7, SimPath::Handheld);
    let a = SimScene::new(&cfg)
        .unwrap()
        .render_with(12, RenderOptions { right: true })
        .unwrap();
    let b = SimScene::new(&cfg)
        .unwrap()
        .render_with(12, RenderOptions { right: true })
        .unwrap();
    assert_eq!(a.rgb.as_raw(), b.rgb.as_raw());
    let bits = |d: &DepthMap| d.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.depth), bits(&b.depth));
    assert_eq!(
        a.right_rgb.as_ref().unwrap().as_raw(),
        b.right_rgb.as_ref().unwrap().as_raw()
    );
    assert_eq!(a, b);
}

#[test]
fn different_seeds_give_different_images_on_the_same_geometry() {
    let a = SimScene::new(&config(0, SimPath::Handheld))
        .unwrap()
        .render(5)
        .unwrap();
    let b = SimScene::new(&config(1, SimPath::Handheld))
        .unwrap()
        .render(5)
        .unwrap();
    let differing = a
        .rgb
        .pixels()
        .zip(b.rgb.pixels())
        .filter(|(p, q)| p != q)
        .count();
    let total = (W * H) as usize;
    assert!(
        differing > total / 2,
        "only {differing} of {total} pixels differ between seeds"
    );
    // The seed drives textures only: layout and path are shared.
    assert_eq!(a.depth, b.depth);
    assert_eq!(a.world_from_cam, b.world_from_cam);
}

#[test]
fn true_motion_warps_with_small_error_and_wrong_motion_does_not() {
    /// Mean absolute grey difference allowed under the true motion.
    const MAX_TRUE_ERR: f64 = 3.0;
    /// Factor by which a 5 cm or 2 degree pose error must raise the warp error.
    const MIN_WRONG_RATIO: f64 = 3.0;
    let wrong_t = Se3::from_translation(DVec3::new(0.05, 0.0, 0.0));
    let wrong_r = Se3::new(
        So3::exp(DVec3::new(0.0, 2f64.to_radians(), 0.0)),
        DVec3::ZERO,
    );
    for (path, i) in [
        (SimPath::Handheld, 10),
        (SimPath::Handheld, 70),
        (SimPath::Orbit, 40),
    ] {
        let scene = SimScene::new(&config(0, path)).unwrap();
        let (err, n) = pair_error(&scene, i, i + 3, &Se3::IDENTITY);
        assert!(
            n > (W * H) as usize / 2,
            "{path:?} {i}: only {n} valid pixels"
        );
        assert!(err < MAX_TRUE_ERR, "{path:?} {i}: true-pose error {err:.3}");
        for (name, delta) in [("5 cm", &wrong_t), ("2 deg", &wrong_r)] {
            let (bad, _) = pair_error(&scene, i, i + 3, delta);
            assert!(
                bad > MIN_WRONG_RATIO * err,
                "{path:?} {i}: {name} off gives {bad:.3}, true {err:.3}"
            );
        }
    }
}

#[test]
fn depth_is_positive_finite_and_lies_on_surfaces() {
    for path in [SimPath::Handheld, SimPath::Orbit, SimPath::Static] {
        let scene = SimScene::new(&config(3, path)).unwrap();
        for i in [0, 49, 99] {
            let f = scene.render(i).unwrap();
            assert_eq!((f.depth.width, f.depth.height), (W, H));
            assert_eq!(f.depth.data.len(), (W * H) as usize);
            assert!(
                f.depth.data.iter().all(|d| d.is_finite() && *d > 0.0),
                "{path:?} {i}: non-positive or non-finite depth"
            );
            // Depth bounded by the room diagonal.
            assert!(f.depth.data.iter().all(|&d| d < 8.0));
            let (pts, _) = scene.points_from_depth(&f, 7).unwrap();
            for p in pts {
                let c = scene.clearance_m(p);
                assert!(
                    c.abs() < 1e-4,
                    "{path:?} {i}: point {p} is {c} m off any surface"
                );
            }
        }
    }
}

#[test]
fn right_image_equals_left_warped_by_the_baseline() {
    /// Mean absolute grey difference allowed for the true stereo warp.
    const MAX_TRUE_ERR: f64 = 3.0;
    let scene = SimScene::new(&config(0, SimPath::Handheld)).unwrap();
    let f = scene
        .render_with(20, RenderOptions { right: true })
        .unwrap();
    let right = f.right_rgb.as_ref().unwrap();
    let right_depth = f.right_depth.as_ref().unwrap();
    let k = scene.intrinsics();
    let right_from_left = scene.right_from_left();
    assert_eq!(right_from_left.translation, DVec3::new(-0.1, 0.0, 0.0));
    let (err, n) = warp_error(&k, &f.rgb, &f.depth, right, right_depth, &right_from_left);
    assert!(n > (W * H) as usize / 2, "only {n} valid pixels");
    assert!(err < MAX_TRUE_ERR, "stereo warp error {err:.3}");
    // The right camera is really displaced: the sign-flipped baseline fails.
    let wrong = right_from_left.inverse();
    let (bad, _) = warp_error(&k, &f.rgb, &f.depth, right, right_depth, &wrong);
    assert!(
        bad > 3.0 * err,
        "wrong baseline gives {bad:.3}, true {err:.3}"
    );
    // And the right camera pose is the left one moved by +baseline along its x axis.
    let world_from_right = f.world_from_cam * right_from_left.inverse();
    let expected = f.world_from_cam.act(DVec3::new(0.1, 0.0, 0.0));
    assert!((world_from_right.translation - expected).length() < 1e-12);
}

#[test]
fn texture_is_rich_except_the_documented_low_texture_regions() {
    /// Gradient (grey levels per pixel) above which a pixel counts as textured.
    const TEXTURED_GRAD: f64 = 2.0;
    /// Minimum fraction of textured pixels per frame.
    const MIN_TEXTURED_FRACTION: f64 = 0.6;
    /// Gradient below which a pixel counts as low texture.
    const LOW_GRAD: f64 = 0.5;
    /// Minimum fraction of the image covered by the (eroded) back-wall panel.
    const MIN_PANEL_FRACTION: f64 = 0.005;
    /// Margin by which the panel is shrunk before testing its interior (metres).
    const PANEL_MARGIN_M: f64 = 0.12;
    let panel_lo = DVec3::from_array(densa::sim::scene::PANEL_MIN_M) + PANEL_MARGIN_M;
    let panel_hi = DVec3::from_array(densa::sim::scene::PANEL_MAX_M) - PANEL_MARGIN_M;
    let scene = SimScene::new(&config(0, SimPath::Handheld)).unwrap();
    let k = scene.intrinsics();
    let (w, h) = (W as usize, H as usize);
    for i in [0, 33, 66, 99] {
        let f = scene.render(i).unwrap();
        let grad = gradient_magnitude(&grey(&f.rgb), w, h);
        let inner = (w - 2) * (h - 2);
        let textured = grad.iter().filter(|&&g| g > TEXTURED_GRAD).count() as f64 / inner as f64;
        assert!(
            textured > MIN_TEXTURED_FRACTION,
            "frame {i}: only {textured:.3} of pixels textured"
        );
        // Pixels on the panel interior (back-projected with the true depth) are flat.
        let mut panel = 0;
        let mut panel_low = 0;
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let z = f64::from(f.depth.data[y * w + x]);
                let p_cam = k.backproject(DVec2::new(x as f64, y as f64), 1.0 / z, None, None);
                let p = f.world_from_cam.act(p_cam);
                let on_panel = p.x > panel_lo.x
                    && p.x < panel_hi.x
                    && p.y > panel_lo.y
                    && p.y < panel_hi.y
                    && p.z > 2.99;
                if on_panel {
                    panel += 1;
                    if grad[y * w + x] < LOW_GRAD {
                        panel_low += 1;
                    }
                }
            }
        }
        assert!(
            panel as f64 > MIN_PANEL_FRACTION * inner as f64,
            "frame {i}: the low-texture panel covers only {panel} pixels"
        );
        assert_eq!(panel_low, panel, "frame {i}: textured pixels on the panel");
        let low = grad.iter().filter(|&&g| g < LOW_GRAD).count();
        assert!(low >= panel_low);
    }
}

/// Per-frame twist `log(pose_i⁻¹ pose_{i+1})` split into (translation m, rotation rad).
fn step(a: &Se3, b: &Se3) -> (DVec3, DVec3) {
    let xi = (a.inverse() * *b).log();
    (
        DVec3::new(xi[0], xi[1], xi[2]),
        DVec3::new(xi[3], xi[4], xi[5]),
    )
}

#[test]
fn path_motion_is_smooth_bounded_and_inside_the_room() {
    /// Frames checked per preset (20 s at 30 fps: beyond the default 100 frames).
    const FRAMES: usize = 600;
    /// Smallest mean per-frame translation of a moving preset (metres).
    const MIN_MEAN_STEP_M: f64 = 0.005;
    /// Smallest mean per-frame rotation of a moving preset (radians).
    const MIN_MEAN_STEP_RAD: f64 = 0.002;
    /// Largest change of the per-frame twist between consecutive frames (m, rad): smoothness.
    const MAX_JERK: f64 = 0.004;
    let half = DVec3::from_array(densa::sim::scene::ROOM_HALF_EXTENTS_M);
    for path in [SimPath::Handheld, SimPath::Orbit] {
        let cfg = SimConfig {
            frames: FRAMES,
            ..config(0, path)
        };
        let scene = SimScene::new(&cfg).unwrap();
        let fps = cfg.fps;
        let poses: Vec<Se3> = (0..=FRAMES).map(|i| scene.pose(i)).collect();
        let steps: Vec<(DVec3, DVec3)> = poses.windows(2).map(|p| step(&p[0], &p[1])).collect();
        let (mut sum_t, mut sum_r) = (0.0, 0.0);
        let (mut min_c, mut max_c) = (DVec3::splat(f64::MAX), DVec3::splat(f64::MIN));
        for (i, (t, r)) in steps.iter().enumerate() {
            assert!(
                t.length() <= MAX_SPEED_M_PER_SEC / fps,
                "{path:?} {i}: step {} m",
                t.length()
            );
            assert!(
                r.length() <= MAX_ANGULAR_SPEED_RAD_PER_SEC / fps,
                "{path:?} {i}: step {} rad",
                r.length()
            );
            sum_t += t.length();
            sum_r += r.length();
            min_c = min_c.min(*r);
            max_c = max_c.max(*r);
        }
        assert!(
            sum_t / FRAMES as f64 > MIN_MEAN_STEP_M,
            "{path:?}: barely moves"
        );
        assert!(
            sum_r / FRAMES as f64 > MIN_MEAN_STEP_RAD,
            "{path:?}: barely turns"
        );
        // Rotation varies about all three axes.
        assert!(
            (max_c - min_c).min_element() > 1e-3,
            "{path:?}: rotation range {min_c} {max_c}"
        );
        for (i, s) in steps.windows(2).enumerate() {
            let dt = (s[1].0 - s[0].0).length();
            let dr = (s[1].1 - s[0].1).length();
            assert!(
                dt < MAX_JERK && dr < MAX_JERK,
                "{path:?} {i}: jerk {dt} m, {dr} rad"
            );
        }
        for (i, p) in poses.iter().enumerate() {
            let e = p.translation;
            assert!(
                e.abs().cmplt(half).all(),
                "{path:?} {i}: eye {e} outside the room"
            );
            let c = scene.clearance_m(e);
            assert!(c >= MIN_CLEARANCE_M, "{path:?} {i}: clearance {c} m");
            // The right camera of the stereo rig is in free space too.
            let right = *p * scene.right_from_left().inverse();
            assert!(scene.clearance_m(right.translation) > 0.0);
        }
    }
    let scene = SimScene::new(&config(0, SimPath::Static)).unwrap();
    assert!((0..100).all(|i| scene.pose(i) == scene.pose(0)));
}

#[test]
fn ground_truth_matches_poses_and_stamps() {
    let scene = SimScene::new(&config(0, SimPath::Handheld)).unwrap();
    let gt = scene.ground_truth();
    assert_eq!(gt.len(), 100);
    for i in [0, 1, 50, 99] {
        assert_eq!(gt.stamps_secs[i], i as f64 / 30.0);
        assert_eq!(gt.world_from_cam[i], scene.pose(i));
        assert_eq!(scene.timestamp_secs(i), gt.stamps_secs[i]);
    }
    let f = scene.render(4).unwrap();
    assert_eq!(f.world_from_cam, gt.world_from_cam[4]);
    assert_eq!(f.tstamp_secs, gt.stamps_secs[4]);
    assert_eq!(f.index, 4);
}

#[test]
fn rolling_shutter_rows_come_from_their_own_poses() {
    let mut c = config(3, SimPath::Handheld);
    c.readout_s = 0.05;
    let scene = SimScene::new(&c).unwrap();
    let timing = scene.row_timing().unwrap();
    assert!((timing.secs_per_row - 0.05 / f64::from(c.height)).abs() < 1e-15);
    let frame = scene.render(5).unwrap();
    assert_eq!(
        frame.world_from_cam,
        scene.pose(5),
        "the frame pose is the timestamp's"
    );
    let w = c.width as usize * 3;
    for row in [0u32, c.height / 2, c.height - 1] {
        let t = scene.timestamp_secs(5) + timing.offset_secs(f64::from(row));
        let (global, _) = scene.render_pose(&scene.pose_at_secs(t));
        let r = row as usize;
        assert_eq!(
            frame.rgb.as_raw()[r * w..(r + 1) * w],
            global.as_raw()[r * w..(r + 1) * w],
            "row {row} is the global-shutter row of its own time"
        );
    }
    // The readout moves the image: the first row differs from the global-shutter frame's.
    let (global, _) = scene.render_pose(&scene.pose(5));
    assert_ne!(frame.rgb.as_raw()[..w], global.as_raw()[..w]);
    let mut bad = c.clone();
    bad.readout_s = -0.01;
    assert!(SimScene::new(&bad).is_err());
}
