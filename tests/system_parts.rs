//! Tests of the SLAM-system building blocks that do not need correlation or BA: the
//! weight-free descriptor (`features`), the configuration (`config`), the factor graph
//! (`graph`) and the RGB-D depth warp (`slam::warp_depth`).

use densa::config::{ConfigError, InputResize, Preset, SlamConfig};
use densa::features::{FeatureConfig, FeatureExtractor, FeatureMap, correlation};
use densa::geometry::{Intrinsics, Se3};
use densa::graph::{FactorGraph, ProximityParams};
use densa::sim::{SimConfig, SimFrame, SimScene};
use glam::DVec3;
use image::RgbImage;

// ---------------------------------------------------------------------------------------------
// features
// ---------------------------------------------------------------------------------------------

/// Window half-size of the match search, cells (7x7 window).
const SEARCH_HALF_CELLS: i64 = 3;
/// Frames between the two views of the matching test.
const VIEW_GAP_FRAMES: usize = 3;
/// Half-size of the luma window for the texture test, pixels.
const TEXTURE_HALF_PX: i64 = 8;
/// Luma standard deviation (in `[0, 1]`) above which a cell counts as textured.
const TEXTURE_MIN_STD: f64 = 0.03;
/// Relative depth agreement for visibility (occlusion) and depth-edge checks.
const DEPTH_REL_TOL: f64 = 0.03;

fn luma(img: &RgbImage, x: i64, y: i64) -> f64 {
    let x = x.clamp(0, img.width() as i64 - 1) as u32;
    let y = y.clamp(0, img.height() as i64 - 1) as u32;
    let p = img.get_pixel(x, y);
    (0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64) / 255.0
}

fn local_std(img: &RgbImage, cx: i64, cy: i64) -> f64 {
    let (mut s, mut s2, mut n) = (0.0, 0.0, 0.0);
    for y in cy - TEXTURE_HALF_PX..cy + TEXTURE_HALF_PX {
        for x in cx - TEXTURE_HALF_PX..cx + TEXTURE_HALF_PX {
            let v = luma(img, x, y);
            s += v;
            s2 += v * v;
            n += 1.0;
        }
    }
    (s2 / n - (s / n) * (s / n)).max(0.0).sqrt()
}

/// Matching statistics of cells of frame `a` against frame `b` with the true geometry.
#[derive(Debug, Default)]
struct MatchStats {
    /// Textured, visible cells with a full search window.
    tested: usize,
    /// Bilinear lookup (DROID's correlation lookup): offset (0, 0) is the argmax of 7x7.
    lookup_ok: usize,
    /// Integer cells: the argmax cell is within one cell (Chebyshev) of the projection.
    nearest_ok: usize,
    /// Mean correlation of the true (bilinear) match.
    mean_true_corr: f64,
    /// Mean best correlation among the other lookup offsets.
    mean_best_other: f64,
}

fn match_stats(
    scene: &SimScene,
    fa: &SimFrame,
    fb: &SimFrame,
    ma: &FeatureMap,
    mb: &FeatureMap,
    stride: u32,
) -> MatchStats {
    let k = scene.intrinsics();
    let s = stride as f64;
    let half = (s - 1.0) / 2.0;
    let b_from_a = fb.world_from_cam.inverse() * fa.world_from_cam;
    let mut st = MatchStats::default();
    let mut buf = vec![0.0f32; mb.dim];
    for y in 0..ma.height {
        for x in 0..ma.width {
            let (u, v) = (x as f64 * s + half, y as f64 * s + half);
            // Depth at the cell centre: the four central pixels must agree (no depth edge).
            let (u0, v0) = (u.floor() as u32, v.floor() as u32);
            let ds: Vec<f64> = [(0, 0), (1, 0), (0, 1), (1, 1)]
                .iter()
                .filter_map(|(dx, dy)| fa.depth.get(u0 + dx, v0 + dy))
                .map(|d| d as f64)
                .collect();
            if ds.len() != 4 || ds.iter().any(|d| *d <= 0.0) {
                continue;
            }
            let z = ds.iter().sum::<f64>() / 4.0;
            if ds.iter().any(|d| (d - z).abs() > DEPTH_REL_TOL * z) {
                continue;
            }
            if local_std(&fa.rgb, u.round() as i64, v.round() as i64) < TEXTURE_MIN_STD {
                continue;
            }
            let p_a = DVec3::new((u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z);
            let p_b = b_from_a.act(p_a);
            if p_b.z <= 0.0 {
                continue;
            }
            let uv = k.proj(p_b, None);
            let Some(db) = fb
                .depth
                .get(uv.x.round().max(0.0) as u32, uv.y.round().max(0.0) as u32)
            else {
                continue;
            };
            if ((db as f64) - p_b.z).abs() > DEPTH_REL_TOL * p_b.z {
                continue; // occluded in b
            }
            let (gx, gy) = ((uv.x - half) / s, (uv.y - half) / s);
            let r = SEARCH_HALF_CELLS as f64;
            if gx < r + 1.0
                || gy < r + 1.0
                || gx > (mb.width - 1) as f64 - r - 1.0
                || gy > (mb.height - 1) as f64 - r - 1.0
            {
                continue;
            }
            let fa_cell = ma.cell(x, y).unwrap();
            st.tested += 1;
            // Bilinear lookup window.
            let mut best = (f32::MIN, 0, 0);
            let mut true_corr = 0.0;
            let mut best_other = f32::MIN;
            for dy in -SEARCH_HALF_CELLS..=SEARCH_HALF_CELLS {
                for dx in -SEARCH_HALF_CELLS..=SEARCH_HALF_CELLS {
                    assert!(mb.sample_bilinear(gx + dx as f64, gy + dy as f64, &mut buf));
                    let c = correlation(fa_cell, &buf);
                    if c > best.0 {
                        best = (c, dx, dy);
                    }
                    if dx == 0 && dy == 0 {
                        true_corr = c;
                    } else {
                        best_other = best_other.max(c);
                    }
                }
            }
            if best.1 == 0 && best.2 == 0 {
                st.lookup_ok += 1;
            }
            st.mean_true_corr += true_corr as f64;
            st.mean_best_other += best_other as f64;
            // Integer window around the nearest cell.
            let (nx, ny) = (gx.round() as i64, gy.round() as i64);
            let mut best_cell = (f32::MIN, 0i64, 0i64);
            for cy in ny - SEARCH_HALF_CELLS..=ny + SEARCH_HALF_CELLS {
                for cx in nx - SEARCH_HALF_CELLS..=nx + SEARCH_HALF_CELLS {
                    let c = correlation(fa_cell, mb.cell(cx as usize, cy as usize).unwrap());
                    if c > best_cell.0 {
                        best_cell = (c, cx, cy);
                    }
                }
            }
            if (best_cell.1 as f64 - gx).abs() < 1.0 && (best_cell.2 as f64 - gy).abs() < 1.0 {
                st.nearest_ok += 1;
            }
        }
    }
    if st.tested > 0 {
        st.mean_true_corr /= st.tested as f64;
        st.mean_best_other /= st.tested as f64;
    }
    st
}

fn sim_scene() -> SimScene {
    SimScene::new(&SimConfig::default()).unwrap()
}

fn check_matching(config: &FeatureConfig, frames: &[usize], min_rate: f64) {
    let scene = sim_scene();
    let fx = FeatureExtractor::new(config).unwrap();
    let (mut tested, mut lookup_ok, mut nearest_ok) = (0, 0, 0);
    for &a in frames {
        let fa = scene.render(a).unwrap();
        let fb = scene.render(a + VIEW_GAP_FRAMES).unwrap();
        let ma = fx.extract_rgb(&fa.rgb).unwrap();
        let mb = fx.extract_rgb(&fb.rgb).unwrap();
        let st = match_stats(&scene, &fa, &fb, &ma, &mb, config.stride);
        println!(
            "stride {} dim {} frames {a}->{}: {st:?} lookup {:.3} nearest {:.3}",
            config.stride,
            config.dim,
            a + VIEW_GAP_FRAMES,
            st.lookup_ok as f64 / st.tested.max(1) as f64,
            st.nearest_ok as f64 / st.tested.max(1) as f64
        );
        tested += st.tested;
        lookup_ok += st.lookup_ok;
        nearest_ok += st.nearest_ok;
    }
    assert!(tested > 100, "too few textured visible cells: {tested}");
    let lookup_rate = lookup_ok as f64 / tested as f64;
    let nearest_rate = nearest_ok as f64 / tested as f64;
    assert!(
        lookup_rate > min_rate,
        "bilinear lookup argmax rate {lookup_rate:.3} <= {min_rate}"
    );
    assert!(
        nearest_rate > min_rate,
        "nearest-cell argmax rate {nearest_rate:.3} <= {min_rate}"
    );
}

/// Required fraction of textured cells whose true match is the argmax of a 7x7 window.
const MIN_MATCH_RATE: f64 = 0.7;

#[test]
fn features_true_match_is_argmax_on_sim_frames() {
    check_matching(&FeatureConfig::default(), &[0, 40], MIN_MATCH_RATE);
}

#[test]
fn features_dim64_and_stride4_also_match() {
    let d64 = FeatureConfig {
        dim: 64,
        ..FeatureConfig::default()
    };
    check_matching(&d64, &[20], MIN_MATCH_RATE);
    let s4 = FeatureConfig {
        stride: 4,
        ..FeatureConfig::default()
    };
    check_matching(&s4, &[20], MIN_MATCH_RATE);
}

#[test]
fn features_are_unit_norm_deterministic_and_exposure_invariant() {
    let scene = sim_scene();
    let frame = scene.render(10).unwrap();
    let fx = FeatureExtractor::new(&FeatureConfig::default()).unwrap();
    let t0 = std::time::Instant::now();
    let m = fx.extract_rgb(&frame.rgb).unwrap();
    println!(
        "descriptor time per {}x{} frame (this build profile): {:.1} ms",
        frame.rgb.width(),
        frame.rgb.height(),
        t0.elapsed().as_secs_f64() * 1e3
    );
    assert_eq!((m.width, m.height, m.dim), (40, 30, 128));
    for c in m.data.chunks(m.dim) {
        let n: f32 = c.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-4, "norm {n}");
    }
    assert_eq!(m, fx.extract_rgb(&frame.rgb).unwrap(), "not deterministic");

    let mut dark = frame.rgb.clone();
    for p in dark.pixels_mut() {
        for c in p.0.iter_mut() {
            *c = (0.7 * *c as f32 + 20.0).round().clamp(0.0, 255.0) as u8;
        }
    }
    let md = fx.extract_rgb(&dark).unwrap();
    let (mut sum, mut min, mut n) = (0.0f64, f32::MAX, 0usize);
    for y in 0..m.height {
        for x in 0..m.width {
            let s = (frame.rgb.width() / m.width as u32) as i64;
            let (cx, cy) = (x as i64 * s + s / 2, y as i64 * s + s / 2);
            if local_std(&frame.rgb, cx, cy) < TEXTURE_MIN_STD {
                continue;
            }
            let c = correlation(m.cell(x, y).unwrap(), md.cell(x, y).unwrap());
            sum += c as f64;
            min = min.min(c);
            n += 1;
        }
    }
    let mean = sum / n as f64;
    println!("exposure 0.7x+20: mean cosine {mean:.4}, min {min:.4} over {n} textured cells");
    assert!(n > 100);
    assert!(mean > 0.99, "mean cosine {mean}");
    assert!(min > 0.95, "min cosine {min}");
}

#[test]
fn features_reject_bad_config_and_image() {
    for bad in [
        FeatureConfig {
            stride: 6,
            ..FeatureConfig::default()
        },
        FeatureConfig {
            dim: 66,
            ..FeatureConfig::default()
        },
        FeatureConfig {
            contrast_floor: 0.0,
            ..FeatureConfig::default()
        },
    ] {
        let e = FeatureExtractor::new(&bad).unwrap_err().to_string();
        assert!(e.contains("FeatureConfig."), "{e}");
    }
    let fx = FeatureExtractor::new(&FeatureConfig::default()).unwrap();
    assert!(fx.extract_luma(4, 4, &[0.0; 16]).is_err());
    assert!(fx.extract_luma(16, 16, &[0.0; 10]).is_err());
}

// ---------------------------------------------------------------------------------------------
// config
// ---------------------------------------------------------------------------------------------

#[test]
fn config_presets_validate_and_differ_where_droid_scripts_differ() {
    for p in [Preset::Droid, Preset::Tum, Preset::Euroc, Preset::Kitti] {
        p.config()
            .validate()
            .unwrap_or_else(|e| panic!("{p:?}: {e}"));
    }
    let (demo, tum, euroc) = (
        SlamConfig::default(),
        SlamConfig::tum(),
        SlamConfig::euroc(),
    );
    assert_eq!(demo.frontend.thresh_px, 16.0);
    assert_eq!(tum.frontend.thresh_px, 12.0);
    assert_eq!(euroc.frontend.window, 20);
    assert_eq!(demo.backend.nms, 3);
    assert_eq!(euroc.backend.nms, 2);
    assert_eq!(tum.input.stride, 2);
    // TUM: 640x480 -> 352x256 -> crop 320x240.
    let lo = tum.input.load_options(640, 480);
    assert_eq!(
        lo.resize,
        Some(densa::io::Resize::To {
            width: 352,
            height: 256
        })
    );
    assert_eq!(lo.crop.map(|c| (c.width, c.height)), Some((320, 240)));
    // Only the TUM preset (the Kinect's rolling shutter) has a readout time.
    assert_eq!(lo.readout_s, densa::config::TUM_READOUT_S);
    assert_eq!(demo.input.readout_s, 0.0);
    assert_eq!(euroc.input.readout_s, 0.0);
    for bad in [-0.01, 1.0, f64::NAN] {
        let mut c = SlamConfig::tum();
        c.input.readout_s = bad;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("input.readout_s"), "{e}");
    }
    // demo.py's area rule on a KITTI frame: about 384*512 pixels, aspect kept.
    let (w, h) = SlamConfig::kitti().input.resize.target(1241, 376).unwrap();
    assert!(
        (w * h) as f64 > 0.98 * 196608.0 && w * h <= 196608,
        "{w}x{h}"
    );
    assert!(((w as f64 / h as f64) - 1241.0 / 376.0).abs() < 0.02);
    // Round trip through TOML.
    let text = euroc.to_toml_string().unwrap();
    assert_eq!(
        SlamConfig::from_toml_str(&text, Preset::Droid).unwrap(),
        euroc
    );
}

#[test]
fn config_toml_overlay_changes_only_given_fields() {
    let text = "[frontend]\nthresh_px = 14.5\n[input]\nstride = 3\nresize = { exact = { width = 320, height = 240 } }\n";
    let c = SlamConfig::from_toml_str(text, Preset::Tum).unwrap();
    let mut expected = SlamConfig::tum();
    expected.frontend.thresh_px = 14.5;
    expected.input.stride = 3;
    expected.input.resize = InputResize::Exact {
        width: 320,
        height: 240,
    };
    assert_eq!(c, expected);
    // From a file, on another preset.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("densa.toml");
    std::fs::write(&path, "[backend]\nnms = 5\n").unwrap();
    let c = SlamConfig::from_toml_file(&path, Preset::Euroc).unwrap();
    let mut expected = SlamConfig::euroc();
    expected.backend.nms = 5;
    assert_eq!(c, expected);
}

#[test]
fn frontend_rounds_are_unset_by_default_and_a_toml_value_round_trips() {
    // Unset: each mode takes its own default (`Slam` picks 2 rounds in rgbd, 4 elsewhere).
    assert_eq!(SlamConfig::tum().system.frontend_iters, None);
    let c = SlamConfig::from_toml_str("[system]\nfrontend_iters = 3\n", Preset::Tum).unwrap();
    assert_eq!(c.system.frontend_iters, Some(3));
    let text = c.to_toml_string().unwrap();
    assert_eq!(SlamConfig::from_toml_str(&text, Preset::Droid).unwrap(), c);
}

#[test]
fn optional_settings_are_unset_by_default_and_toml_values_round_trip() {
    // Unset: each mode takes its own default (`Slam` reuses over 0.1 cells in rgbd, 0.05
    // elsewhere), and the backend's period is half the keyframe buffer.
    let tum = SlamConfig::tum();
    assert_eq!(tum.system.reuse_tol_cells, None);
    assert_eq!(tum.backend.every, None);
    assert_eq!(tum.backend.period(tum.video.buffer), 256);
    assert_eq!(SlamConfig::kitti().backend.period(1024), 512);
    assert_eq!(tum.backend.period(1), 1);
    for (text, check) in [
        (
            "[system]\nreuse_tol_cells = 0.02\n",
            (|c: &SlamConfig| c.system.reuse_tol_cells == Some(0.02)) as fn(&SlamConfig) -> bool,
        ),
        ("[backend]\nevery = 0\n", |c| {
            c.backend.every == Some(0) && c.backend.period(512) == 0
        }),
        // The learned operator's settings are known keys too.
        ("[update]\nweights = \"models/droid\"\nthreads = 2\n", |c| {
            c.update.weights.as_deref() == Some(std::path::Path::new("models/droid"))
                && c.update.threads == Some(2)
        }),
        ("[input]\nmax_frames = 7\n", |c| {
            c.input.max_frames == Some(7)
        }),
    ] {
        let c = SlamConfig::from_toml_str(text, Preset::Tum).unwrap();
        assert!(check(&c), "{text}");
        let back = c.to_toml_string().unwrap();
        assert_eq!(SlamConfig::from_toml_str(&back, Preset::Droid).unwrap(), c);
    }
}

#[test]
fn config_unknown_key_names_key_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, "[frontend]\nthresh_px = 1.0\nthreshold = 2.0\n").unwrap();
    let e = SlamConfig::from_toml_file(&path, Preset::Droid).unwrap_err();
    match &e {
        ConfigError::UnknownKey { file, key } => {
            assert_eq!(key, "frontend.threshold");
            assert!(file.ends_with("bad.toml"));
        }
        other => panic!("expected UnknownKey, got {other}"),
    }
    let e = SlamConfig::from_toml_str("[nope]\na = 1\n", Preset::Droid).unwrap_err();
    assert!(e.to_string().contains("`nope`"), "{e}");
    // Wrong type: a parse error with the line.
    let e = SlamConfig::from_toml_str("[frontend]\nwindow = \"big\"\n", Preset::Droid).unwrap_err();
    assert!(matches!(e, ConfigError::Parse { .. }), "{e}");
    assert!(e.to_string().contains("line 2"), "{e}");
    assert!(SlamConfig::from_toml_file(&dir.path().join("missing.toml"), Preset::Droid).is_err());
}

#[test]
fn config_out_of_range_value_in_a_file_names_the_file_and_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("range.toml");
    for text in ["[input]\nreadout_s = inf\n", "[backend]\nthresh_px = 0\n"] {
        std::fs::write(&path, text).unwrap();
        let e = SlamConfig::from_toml_file(&path, Preset::Droid).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(e, ConfigError::InvalidInFile { .. }), "{msg}");
        assert!(msg.contains("range.toml"), "{msg}");
        let field = if text.contains("readout") {
            "input.readout_s"
        } else {
            "backend.thresh_px"
        };
        assert!(msg.contains(field), "{msg}");
    }
}

#[test]
fn config_commented_toml_round_trips_for_every_preset_and_mode() {
    for p in Preset::ALL {
        for c in [
            p.config(),
            p.config().resolved_for(densa::slam::SlamMode::Rgbd),
            p.config().resolved_for(densa::slam::SlamMode::Mono),
        ] {
            let text = c.to_commented_toml().unwrap();
            assert_eq!(SlamConfig::from_toml_str(&text, p).unwrap(), c, "{p:?}");
            // The file holds every setting: over the default preset it gives the same.
            assert_eq!(
                SlamConfig::from_toml_str(&text, Preset::Droid).unwrap(),
                c,
                "{p:?} over droid"
            );
        }
    }
    // Resolving for a mode fills in the mode's defaults and nothing else.
    let rgbd = SlamConfig::tum().resolved_for(densa::slam::SlamMode::Rgbd);
    assert_eq!(rgbd.system.frontend_iters, Some(2));
    assert_eq!(rgbd.system.reuse_tol_cells, Some(0.1));
    let mono = SlamConfig::tum().resolved_for(densa::slam::SlamMode::Mono);
    assert_eq!(mono.system.frontend_iters, Some(4));
    assert_eq!(mono.system.reuse_tol_cells, Some(0.05));
    assert_eq!(rgbd.system.backend_iters, Some(6));
    assert_eq!(mono.system.backend_iters, Some(20));
    assert_eq!(rgbd.backend.proximity, Some(true));
    assert_eq!(mono.backend.proximity, Some(false));
    assert_eq!(mono.backend.retrieval, Some(false));
    let mut back = mono.clone();
    back.system.frontend_iters = None;
    back.system.reuse_tol_cells = None;
    back.system.backend_iters = None;
    back.backend.proximity = None;
    back.backend.retrieval = None;
    assert_eq!(back, SlamConfig::tum());
}

#[test]
fn config_removed_keys_are_refused_with_a_message_naming_them() {
    for (key, _) in densa::config::REMOVED_KEYS {
        let (section, field) = key.split_once('.').unwrap();
        let text = format!("[{section}]\n{field} = 1\n");
        let e = SlamConfig::from_toml_str(&text, Preset::Droid).unwrap_err();
        match &e {
            ConfigError::RemovedKey { key: k, .. } => assert_eq!(k, key),
            other => panic!("{key}: expected RemovedKey, got {other}"),
        }
        assert!(e.to_string().contains(&format!("`{key}`")), "{e}");
    }
    // A moved setting names its new key, which is read.
    let e = SlamConfig::from_toml_str("[ba]\nalpha_depth = 3.0\n", Preset::Droid).unwrap_err();
    assert!(e.to_string().contains("system.alpha_depth"), "{e}");
    let c = SlamConfig::from_toml_str("[system]\nalpha_depth = 3.0\n", Preset::Droid).unwrap();
    assert_eq!(c.system.alpha_depth, 3.0);
    let e = SlamConfig::from_toml_str("[system]\nhuber_px = 0.2\n", Preset::Droid).unwrap_err();
    assert!(e.to_string().contains("ba.huber_px"), "{e}");
    let c = SlamConfig::from_toml_str("[ba]\nhuber_px = 0.2\n", Preset::Droid).unwrap();
    assert_eq!(c.ba.huber_px, Some(0.2));
    // The BA section is the solver's own config, with DROID's values and densa's Huber loss.
    let ba = SlamConfig::default().ba;
    assert_eq!(
        ba,
        densa::ba::BaConfig {
            huber_px: Some(densa::config::DEFAULT_HUBER_PX),
            ..densa::ba::BaConfig::default()
        }
    );
}

#[test]
fn config_invalid_values_name_the_field() {
    let cases = [
        ("[graph]\nbeta = 1.5\n", "graph.beta"),
        ("[frontend]\nwarmup = 1\n", "frontend.warmup"),
        (
            "[features]\nstride = 4\n[input]\ncrop_to_multiple_of = 6\n",
            "input.crop_to_multiple_of",
        ),
        ("[features]\ndim = 30\n", "features.dim"),
        ("[video]\nbuffer = 2\n", "video.buffer"),
        ("[ba]\nlm = -1.0\n", "ba.lm"),
        ("[ba]\nhuber_px = 0.0\n", "ba.huber_px"),
        ("[corr]\nradius = 8\n", "corr.radius"),
        ("[system]\nalpha_depth = -1.0\n", "system.alpha_depth"),
    ];
    for (text, field) in cases {
        let e = SlamConfig::from_toml_str(text, Preset::Droid).unwrap_err();
        match &e {
            ConfigError::Invalid { field: f, .. } => assert_eq!(f, field, "{text}"),
            other => panic!("{text}: expected Invalid, got {other}"),
        }
    }
    assert!(Preset::from_name("tum").is_ok());
    assert!(Preset::from_name("tumm").is_err());
}

// ---------------------------------------------------------------------------------------------
// graph
// ---------------------------------------------------------------------------------------------

fn pairs<P>(g: &FactorGraph<P>) -> Vec<(usize, usize)> {
    g.edges().iter().map(|e| (e.ii, e.jj)).collect()
}

#[test]
fn graph_neighborhood_sorted_deduplicated_and_order_independent() {
    let mut g: FactorGraph = FactorGraph::new();
    assert_eq!(g.add_neighborhood_factors(0, 4, 1), 6);
    assert_eq!(
        pairs(&g),
        vec![(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)]
    );
    assert_eq!(g.add_neighborhood_factors(0, 4, 1), 0, "duplicates added");
    // Insertion order does not matter.
    let mut a: FactorGraph = FactorGraph::new();
    let mut b: FactorGraph = FactorGraph::new();
    let es = [(3, 1), (0, 2), (2, 0), (1, 3), (0, 2)];
    a.add_edges(&es, None);
    let mut rev = es;
    rev.reverse();
    b.add_edges(&rev, None);
    assert_eq!(a, b);
    assert_eq!(a.len(), 4);
    assert_eq!(a.edges_touching(2), vec![0, 2]);
}

#[test]
fn graph_proximity_revisits_and_gap() {
    // 16 keyframes on a line, positions x(k): out to 7 and back (a revisit of 0..=7), while
    // the frame distance of a forward motion shrinks again far away (its near points leave
    // the view), so it is no test of a revisit on its own.
    let x = |k: usize| -> f64 { if k <= 8 { k as f64 } else { 16.0 - k as f64 } };
    let motion = |j: usize, k: usize| (x(k) - x(j)).abs();
    let dist = |i: usize, j: usize| -> f64 {
        let d = motion(j, i);
        if d > 5.0 { 10.0 - d } else { 3.0 * d }
    };
    let run = |params: &ProximityParams, m: Option<&dyn Fn(usize, usize) -> f64>| {
        let mut g: FactorGraph = FactorGraph::new();
        g.add_proximity_factors_with(params, &dist, m).unwrap();
        pairs(&g)
            .into_iter()
            .filter(|(i, j)| i.abs_diff(*j) > 2)
            .collect::<Vec<_>>()
    };
    let mut p = ProximityParams::new(0, 0, 16, 1, 0, 7.0);
    let droid = run(&p, None);
    // DROID's rule takes the far pairs of the outward leg (distance 10 - 6 = 4 < 7).
    assert!(droid.contains(&(6, 0)), "{droid:?}");
    p.revisit_factor = Some(1.5);
    let revisits = run(&p, Some(&motion));
    assert!(!revisits.is_empty());
    for &(i, j) in &revisits {
        let (a, b) = (i.min(j), i.max(j));
        assert!(b > 8 && a < 8, "({i}, {j}) is no revisit: {revisits:?}");
    }
    // Back at 14 -> x = 2, next to keyframe 2 (and its neighbours), after going out to 8.
    assert!(
        revisits.contains(&(14, 2)) || revisits.contains(&(14, 1)) || revisits.contains(&(14, 3)),
        "{revisits:?}"
    );
    // The gap: no candidate nearer than 10 keyframes.
    p.revisit_factor = None;
    p.min_gap = 10;
    assert!(run(&p, None).iter().all(|(i, j)| i.abs_diff(*j) >= 10));
}

#[test]
fn graph_proximity_follows_droid_rule() {
    // 12 keyframes; distance = |i - j| except a loop: 11 is close to 0..=2.
    let dist = |i: usize, j: usize| -> f64 {
        if i >= 10 && j <= 2 {
            1.0 + j as f64 * 0.1
        } else {
            3.0 * i.abs_diff(j) as f64
        }
    };
    let mut g: FactorGraph = FactorGraph::new();
    let p = ProximityParams::new(0, 0, 12, 1, 1, 7.0);
    g.add_proximity_factors(&p, &dist).unwrap();
    let e = pairs(&g);
    // Neighbourhood: |i - j| <= radius + 1 = 2, both directions.
    for i in 0..12usize {
        for j in 0..12usize {
            let d = i.abs_diff(j);
            if d == 1 || d == 2 {
                assert!(e.contains(&(i, j)), "missing neighbour ({i}, {j})");
            }
        }
    }
    // No candidate at distance 3 (cost 9 > 7) except the loop pairs.
    assert!(!e.contains(&(5, 2)));
    // Loop: candidates by distance (10,0)=(11,0) < (10,1)=(11,1) < (10,2)=(11,2). (10, 0)
    // is accepted (both directions); NMS radius min(|i-j|-2, nms) = 1 suppresses its
    // 4-neighbours (11, 0) and (10, 1); (11, 1) is accepted and suppresses (11, 2); (10, 2) is
    // two steps from both and is accepted.
    assert!(e.contains(&(10, 0)) && e.contains(&(0, 10)));
    assert!(!e.contains(&(11, 0)) && !e.contains(&(10, 1)));
    assert!(e.contains(&(11, 1)) && e.contains(&(1, 11)), "{e:?}");
    assert!(e.contains(&(10, 2)) && !e.contains(&(11, 2)), "{e:?}");
    // 11 keyframes x 2 neighbours x 2 directions, minus the first ones' missing ones, + 3 x 2.
    assert_eq!(e.len(), 2 * (11 + 10) + 6);
    // Deterministic.
    let mut g2: FactorGraph = FactorGraph::new();
    g2.add_proximity_factors(&p, &dist).unwrap();
    assert_eq!(g, g2);
    // Existing edges suppress: rerunning adds nothing.
    assert_eq!(g.add_proximity_factors(&p, &dist).unwrap(), 0);
    // Bad window.
    assert!(
        g.add_proximity_factors(&ProximityParams::new(5, 0, 3, 1, 1, 7.0), &dist)
            .is_err()
    );
}

#[test]
fn graph_ageing_budget_and_inactive_store() {
    let mut g: FactorGraph<u32> = FactorGraph::new();
    g.add_edges(&[(0, 1), (1, 0)], None);
    g.increment_age();
    g.increment_age();
    g.add_edges(&[(1, 2), (2, 1)], None);
    g.increment_age();
    // ages: (0,1),(1,0) = 3; (1,2),(2,1) = 1.
    assert_eq!(g.retire_older_than(2), 2);
    assert_eq!(pairs(&g), vec![(1, 2), (2, 1)]);
    assert_eq!(g.inactive().len(), 2);
    // A retired edge is not re-added.
    assert_eq!(g.add_edges(&[(0, 1)], None), 0);
    assert_eq!(g.inactive_within(1).count(), 0);
    assert_eq!(g.inactive_within(0).count(), 2);
    // Budget of 3 with 2 new edges: the oldest active edge retires, one stays.
    for (_, _, age, payload) in g.edges_mut() {
        *payload = *age;
    }
    g.increment_age();
    g.add_edges(&[(2, 3)], None);
    assert_eq!(g.add_edges(&[(3, 2), (3, 4)], Some(3)), 2);
    assert_eq!(g.len(), 3);
    assert_eq!(pairs(&g), vec![(2, 3), (3, 2), (3, 4)]);
    assert!(
        g.inactive()
            .iter()
            .any(|e| (e.ii, e.jj) == (2, 1) && e.payload == 1)
    );
    assert!(g.rm_factors_mask(&[true], false).is_err());
    assert_eq!(g.rm_factors_mask(&[false, true, false], false).unwrap(), 1);
    assert_eq!(pairs(&g), vec![(2, 3), (3, 4)]);
}

#[test]
fn graph_rm_keyframe_shifts_indices_and_csr() {
    let mut g: FactorGraph = FactorGraph::new();
    g.add_neighborhood_factors(0, 5, 2);
    g.add_edges(&[(0, 4)], None);
    g.rm_factors(|e| (e.ii, e.jj) == (4, 3), true);
    g.rm_factors(|e| (e.ii, e.jj) == (2, 0), true);
    let dropped = g.rm_keyframe(2);
    // Active edges touching 2 before: (0,2),(1,2),(2,1),(2,3),(2,4),(3,2),(4,2) = 7.
    assert_eq!(dropped, 7);
    assert_eq!(
        pairs(&g),
        vec![(0, 1), (0, 3), (1, 0), (1, 2), (2, 1), (2, 3)],
        "edges (0,4),(1,3),(3,1),(3,4) shifted down"
    );
    // Inactive: (2,0) dropped, (4,3) -> (3,2).
    let inact: Vec<_> = g.inactive().iter().map(|e| (e.ii, e.jj)).collect();
    assert_eq!(inact, vec![(3, 2)]);
    let csr = g.csr_by_pose(4).unwrap();
    assert_eq!(csr.ptrs, vec![0, 3, 7, 10, 12]);
    assert_eq!(csr.of(0), &[0, 1, 2]);
    assert_eq!(csr.of(1), &[0, 2, 3, 4]);
    assert_eq!(csr.of(2), &[3, 4, 5]);
    assert_eq!(csr.of(3), &[1, 5]);
    assert!(g.csr_by_pose(3).is_err());
}

/// Not a check: prints match rates and timings for several descriptor settings
/// (`cargo test --test system_parts features_report -- --ignored --nocapture`).
#[test]
#[ignore]
fn features_report_settings() {
    for dim in [32, 64, 128] {
        let c = FeatureConfig {
            dim,
            ..FeatureConfig::default()
        };
        check_matching(&c, &[0, 20, 40, 60], 0.0);
    }
    let scene = sim_scene();
    let rgb = scene.render(10).unwrap().rgb;
    for dim in [64, 128] {
        let fx = FeatureExtractor::new(&FeatureConfig {
            dim,
            ..FeatureConfig::default()
        })
        .unwrap();
        let t0 = std::time::Instant::now();
        let reps = 10;
        for _ in 0..reps {
            std::hint::black_box(fx.extract_rgb(&rgb).unwrap());
        }
        println!(
            "dim {dim}: {:.1} ms per 320x240 frame ({} rayon threads)",
            t0.elapsed().as_secs_f64() * 1e3 / reps as f64,
            rayon::current_num_threads()
        );
    }
}

#[test]
fn warp_depth_moves_a_plane_with_the_camera() {
    use densa::io::DepthMap;
    use densa::slam::warp_depth;
    let (w, h) = (40u32, 30u32);
    let k = Intrinsics::new(50.0, 50.0, 19.5, 14.5);
    let mut plane = DepthMap::zeros(w, h);
    plane.data.iter_mut().for_each(|d| *d = 2.0);
    plane.data[5] = 0.0; // a hole stays a hole
    // Identity: the same map.
    assert_eq!(warp_depth(&plane, &k, &Se3::IDENTITY).data, plane.data);
    // The camera 0.5 m closer: the plane is at 1.5 m wherever something lands, the centre
    // pixel included, and the border (which the shrunken view no longer fills) is empty.
    let closer = warp_depth(
        &plane,
        &k,
        &Se3::from_translation(DVec3::new(0.0, 0.0, -0.5)),
    );
    let centre = (14 * w + 19) as usize;
    assert_eq!(closer.data[centre], 1.5);
    assert!(
        closer
            .data
            .iter()
            .all(|d| *d == 0.0 || (*d - 1.5).abs() < 1e-6)
    );
    assert_eq!(closer.data[0], 0.0);
    // A sideways move of 0.08 m at 2 m shifts the image by f·t/z = 2 px.
    let side = warp_depth(
        &plane,
        &k,
        &Se3::from_translation(DVec3::new(0.08, 0.0, 0.0)),
    );
    assert_eq!(side.data[centre + 2], 2.0);
    assert!(side.data[..(w as usize)].iter().take(2).all(|d| *d == 0.0));
    assert_eq!(side.data[5 + 2], 0.0, "the hole moved with the image");
}
