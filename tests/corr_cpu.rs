//! CPU correlation backend against the naive f64 reference, the on-the-fly path against the
//! stored one, central differences against the analytic coordinate gradient, memory
//! accounting.
//!
//! Tolerances: values are O(1) (features in [−1, 1), scale 1/sqrt(D)); f32 against f64 is
//! checked as `|a − b| / (1 + |b|) ≤ F32_TOL`.

use densa::corr::reference::{self, BackendErrors};
use densa::corr::{
    AltLevels, CorrBackend, CorrConfig, CorrError, CorrPyramid, CorrVariant, CpuCorr, Edge,
    FeatureMaps, bytes_per_edge, choose_variant, peak_is_interior, window_peak,
};
use proptest::strategy::Strategy;

/// f32 vs f64 tolerance (mixed relative/absolute, see the module docs).
const F32_TOL: f64 = 1e-5;
/// Central-difference step, pixels.
const FD_STEP: f64 = 1e-4;
/// Analytic (f32) vs central difference (f64) tolerance.
const FD_TOL: f64 = 2e-4;

/// (h, w, d): not multiples of anything, odd sizes vanish at deep levels.
const SHAPES: [(usize, usize, usize); 3] = [(7, 9, 8), (13, 11, 12), (4, 5, 4)];

fn edges() -> Vec<Edge> {
    vec![Edge::new(0, 1), Edge::new(2, 0), Edge::new(1, 1)]
}

fn check_errors(label: &str, e: &BackendErrors) {
    assert!(
        e.lookup_max_abs > 0.1,
        "{label}: reference lookup is ~0: {e:?}"
    );
    assert!(e.pyramid < F32_TOL, "{label}: pyramid {e:?}");
    assert!(e.lookup < F32_TOL, "{label}: lookup {e:?}");
    assert!(e.alt < F32_TOL, "{label}: alt {e:?}");
    assert!(e.alt_vs_stored < F32_TOL, "{label}: alt vs stored {e:?}");
}

#[test]
fn cpu_matches_f64_reference() {
    for (n, &(h, w, d)) in SHAPES.iter().enumerate() {
        for config in [
            CorrConfig::default(),
            CorrConfig {
                levels: 2,
                radius: 1,
            },
        ] {
            let feats = reference::random_features(n as u64, 3, h, w, d);
            let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
            let coords = reference::stress_coords(10 + n as u64, 3, h, w);
            let cpu = CpuCorr::new(config).unwrap();
            let e = reference::backend_errors(&cpu, &fmaps, &edges(), &coords).unwrap();
            check_errors(&format!("{h}x{w}x{d} {config:?}"), &e);
        }
    }
}

#[test]
fn reference_detects_a_wrong_channel_order() {
    // Guards the test above against being vacuous: transposing the window must be caught.
    let (h, w, d) = (7, 9, 8);
    let feats = reference::random_features(1, 3, h, w, d);
    let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
    let coords = reference::stress_coords(2, 3, h, w);
    let config = CorrConfig::default();
    let cpu = CpuCorr::new(config).unwrap();
    let out = cpu
        .lookup(&cpu.build(&fmaps, &edges()).unwrap(), &coords)
        .unwrap();
    let s = config.window_side();
    let mut transposed = out.clone();
    for px in out.chunks_exact(config.channels()).enumerate() {
        for k in 0..config.levels {
            for a in 0..s {
                for b in 0..s {
                    let base = px.0 * config.channels() + k * s * s;
                    transposed[base + a * s + b] = out[base + b * s + a];
                }
            }
        }
    }
    let r = reference::build(&fmaps, &edges(), config).unwrap();
    let ref_out =
        reference::lookup(&r, &reference::widen_coords(&coords, 3, h, w).unwrap()).unwrap();
    assert!(reference::max_mixed_error(&out, &ref_out) < F32_TOL);
    assert!(reference::max_mixed_error(&transposed, &ref_out) > 0.01);
}

#[test]
fn channel_order_is_level_then_x_offset_then_y_offset() {
    let (h, w) = (6, 8);
    let config = CorrConfig::default();
    let mut pyr = CorrPyramid::zeros(1, h, w, config);
    let hw = h * w;
    let p = 3 * w + 4; // source pixel (u, v) = (4, 3)
    // A single nonzero cell at (x, y) = (5, 2) of level 0.
    pyr.levels[0].data[p * hw + 2 * w + 5] = 1.0;
    let mut coords = vec![0.0f32; hw * 2];
    coords[2 * p] = 4.0;
    coords[2 * p + 1] = 3.0;
    let cpu = CpuCorr::new(config).unwrap();
    let out = cpu.lookup(&pyr, &coords).unwrap();
    let c = config.channels();
    let px = &out[p * c..(p + 1) * c];
    let hot: Vec<usize> = (0..c).filter(|&i| px[i] != 0.0).collect();
    // Offset (ox, oy) = (+1, −1) → channel (1 + 3)·7 + (−1 + 3) = 30.
    assert_eq!(hot, vec![config.channel(0, 1, -1)]);
    assert_eq!(config.channel(0, 1, -1), 30);
    assert_eq!(px[30], 1.0);
}

#[test]
fn jacobian_matches_central_differences() {
    let (h, w, d) = (9, 11, 8);
    let config = CorrConfig::default();
    let feats = reference::random_features(5, 2, h, w, d);
    let fmaps = FeatureMaps::new(&feats, 2, h, w, d).unwrap();
    let edges = [Edge::new(0, 1)];
    // Fractional parts in [0.2, 0.8] keep x / 2^k away from integers at every level, so the
    // central difference never straddles a kink of the bilinear interpolant.
    let mut coords = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let fx = 0.2 + 0.6 * (((u * 7 + v * 3) % 11) as f32 / 10.0);
            let fy = 0.2 + 0.6 * (((u * 5 + v * 2) % 7) as f32 / 6.0);
            coords.push((u as f32 + ((u + v) % 5) as f32 - 2.0).floor() + fx);
            coords.push((v as f32 + ((u * v) % 5) as f32 - 2.0).floor() + fy);
        }
    }
    let cpu = CpuCorr::new(config).unwrap();
    let pyr = cpu.build(&fmaps, &edges).unwrap();
    let (_, jac) = cpu.lookup_with_jacobian(&pyr, &coords).unwrap();
    let r = reference::build(&fmaps, &edges, config).unwrap();
    let c64 = reference::widen_coords(&coords, 1, h, w).unwrap();
    let c = config.channels();
    let mut checked_nonzero = 0;
    for axis in 0..2 {
        let shifted = |delta: f64| {
            let mut cc = c64.clone();
            for px in 0..h * w {
                cc[2 * px + axis] += delta;
            }
            reference::lookup(&r, &cc).unwrap()
        };
        let (plus, minus) = (shifted(FD_STEP), shifted(-FD_STEP));
        for px in 0..h * w {
            for ch in 0..c {
                let fd = (plus[px * c + ch] - minus[px * c + ch]) / (2.0 * FD_STEP);
                let an = f64::from(jac[(px * c + ch) * 2 + axis]);
                assert!(
                    (fd - an).abs() <= FD_TOL * (1.0 + fd.abs()),
                    "pixel {px} channel {ch} axis {axis}: analytic {an}, central difference {fd}"
                );
                if fd.abs() > 0.1 {
                    checked_nonzero += 1;
                }
            }
        }
    }
    assert!(
        checked_nonzero > 1000,
        "only {checked_nonzero} nonzero derivatives checked"
    );
}

#[test]
fn jacobian_at_integer_coordinates_is_one_sided_from_the_right() {
    let (h, w, d) = (8, 8, 4);
    let config = CorrConfig {
        levels: 1,
        radius: 2,
    };
    let feats = reference::random_features(9, 1, h, w, d);
    let fmaps = FeatureMaps::new(&feats, 1, h, w, d).unwrap();
    let edges = [Edge::new(0, 0)];
    let coords: Vec<f32> = (0..h * w)
        .flat_map(|p| [(p % w) as f32, (p / w) as f32])
        .collect();
    let cpu = CpuCorr::new(config).unwrap();
    let pyr = cpu.build(&fmaps, &edges).unwrap();
    let (_, jac) = cpu.lookup_with_jacobian(&pyr, &coords).unwrap();
    let r = reference::build(&fmaps, &edges, config).unwrap();
    let c64 = reference::widen_coords(&coords, 1, h, w).unwrap();
    let base = reference::lookup(&r, &c64).unwrap();
    let c = config.channels();
    for axis in 0..2 {
        let mut cc = c64.clone();
        for px in 0..h * w {
            cc[2 * px + axis] += FD_STEP;
        }
        let plus = reference::lookup(&r, &cc).unwrap();
        for i in 0..h * w * c {
            let fwd = (plus[i] - base[i]) / FD_STEP;
            let an = f64::from(jac[2 * i + axis]);
            assert!(
                (fwd - an).abs() <= FD_TOL * (1.0 + fwd.abs()),
                "{i} axis {axis}: {an} vs {fwd}"
            );
        }
    }
}

#[test]
fn vjp_matches_central_differences_of_a_scalar_loss() {
    let (h, w, d) = (7, 6, 8);
    let config = CorrConfig::default();
    let feats = reference::random_features(21, 2, h, w, d);
    let fmaps = FeatureMaps::new(&feats, 2, h, w, d).unwrap();
    let edges = [Edge::new(1, 0), Edge::new(0, 1)];
    let n = edges.len() * h * w;
    let coords: Vec<f32> = (0..n)
        .flat_map(|p| {
            let q = p % (h * w);
            [
                (q % w) as f32 + 0.3 + 0.05 * (p % 9) as f32,
                (q / w) as f32 - 0.6,
            ]
        })
        .collect();
    let grad_out: Vec<f32> = reference::random_features(22, 1, n, config.channels(), 4)
        .into_iter()
        .step_by(4)
        .collect();
    let cpu = CpuCorr::new(config).unwrap();
    let pyr = cpu.build(&fmaps, &edges).unwrap();
    let grad = cpu.lookup_vjp_coords(&pyr, &coords, &grad_out).unwrap();
    let r = reference::build(&fmaps, &edges, config).unwrap();
    let c64 = reference::widen_coords(&coords, edges.len(), h, w).unwrap();
    let c = config.channels();
    for axis in 0..2 {
        // Every pixel's output depends on its own coordinate only, so one shift of all
        // coordinates gives every pixel's partial derivative at once.
        let loss_per_px = |delta: f64| -> Vec<f64> {
            let mut cc = c64.clone();
            for px in 0..n {
                cc[2 * px + axis] += delta;
            }
            let out = reference::lookup(&r, &cc).unwrap();
            (0..n)
                .map(|px| {
                    (0..c)
                        .map(|ch| f64::from(grad_out[px * c + ch]) * out[px * c + ch])
                        .sum()
                })
                .collect()
        };
        let (lp, lm) = (loss_per_px(FD_STEP), loss_per_px(-FD_STEP));
        for px in 0..n {
            let fd = (lp[px] - lm[px]) / (2.0 * FD_STEP);
            let an = f64::from(grad[2 * px + axis]);
            assert!(
                (fd - an).abs() <= 1e-3 * (1.0 + fd.abs()),
                "pixel {px} axis {axis}: {an} vs {fd}"
            );
        }
    }
}

#[test]
fn skipped_pixels_are_left_untouched_and_the_rest_unchanged() {
    let (h, w, d) = (13, 11, 12);
    let config = CorrConfig::default();
    let c = config.channels();
    let feats = reference::random_features(5, 3, h, w, d);
    let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
    let coords = reference::stress_coords(6, 3, h, w);
    let cpu = CpuCorr::new(config).unwrap();
    let full = cpu.lookup_alt(&fmaps, &edges(), &coords).unwrap();
    let n = edges().len() * h * w;
    let skip: Vec<bool> = (0..n).map(|p| p % 3 == 1).collect();
    let mut out = vec![7.0f32; n * c];
    cpu.lookup_alt_skipping_into(
        &fmaps,
        &edges(),
        &coords,
        AltLevels::All,
        Some(&skip),
        &mut out,
    )
    .unwrap();
    for p in 0..n {
        let got = &out[p * c..(p + 1) * c];
        if skip[p] {
            assert!(got.iter().all(|v| *v == 7.0), "pixel {p} was written");
        } else {
            assert_eq!(got, &full[p * c..(p + 1) * c], "pixel {p}");
        }
    }
    // A mask of the wrong length is an error naming it.
    let err = cpu
        .lookup_alt_skipping_into(
            &fmaps,
            &edges(),
            &coords,
            AltLevels::All,
            Some(&skip[1..]),
            &mut out,
        )
        .unwrap_err();
    assert!(err.to_string().contains("skip mask"), "{err}");
}

#[test]
fn targets_pooled_once_give_the_same_lookup_and_are_checked() {
    let (h, w, d) = (13, 11, 12);
    let config = CorrConfig::default();
    let feats = reference::random_features(9, 3, h, w, d);
    let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
    let coords = reference::stress_coords(10, 3, h, w);
    let cpu = CpuCorr::new(config).unwrap();
    let full = cpu.lookup_alt(&fmaps, &edges(), &coords).unwrap();
    let pooled = cpu.pool_targets(&fmaps, &edges());
    assert!(pooled.memory_bytes() > 0);
    let mut out = vec![0.0f32; full.len()];
    // Twice with the same pooled maps (as the rounds of one call do): the same bits.
    for _ in 0..2 {
        cpu.lookup_alt_pooled_into(
            &fmaps,
            &edges(),
            &pooled,
            &coords,
            AltLevels::All,
            None,
            &mut out,
        )
        .unwrap();
        assert_eq!(out, full);
    }
    // Pooled for the first edge only: edge (2, 0)'s target, frame 0, is missing.
    let only_first = cpu.pool_targets(&fmaps, &edges()[..1]);
    let err = cpu
        .lookup_alt_pooled_into(
            &fmaps,
            &edges(),
            &only_first,
            &coords,
            AltLevels::All,
            None,
            &mut out,
        )
        .unwrap_err();
    assert!(err.to_string().contains("frame 0 pooled"), "{err}");
    // Pooled from maps of another shape.
    let small = FeatureMaps::new(&feats[..3 * (h - 1) * w * d], 3, h - 1, w, d).unwrap();
    let other = cpu.pool_targets(&small, &edges());
    let err = cpu
        .lookup_alt_pooled_into(
            &fmaps,
            &edges(),
            &other,
            &coords,
            AltLevels::All,
            None,
            &mut out,
        )
        .unwrap_err();
    assert!(err.to_string().contains("pooled target maps"), "{err}");
}

#[test]
fn lazy_levels_stop_at_the_first_interior_peak() {
    let (h, w, d) = (13, 11, 12);
    let config = CorrConfig::default();
    let (wl, c) = (config.window_len(), config.channels());
    let feats = reference::random_features(7, 3, h, w, d);
    let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
    let coords = reference::stress_coords(8, 3, h, w);
    let cpu = CpuCorr::new(config).unwrap();
    let mut all = vec![0.0f32; edges().len() * h * w * c];
    let mut lazy = vec![1.0f32; all.len()];
    cpu.lookup_alt_levels_into(&fmaps, &edges(), &coords, AltLevels::All, &mut all)
        .unwrap();
    cpu.lookup_alt_levels_into(
        &fmaps,
        &edges(),
        &coords,
        AltLevels::UntilInteriorPeak,
        &mut lazy,
    )
    .unwrap();
    assert_eq!(all, cpu.lookup_alt(&fmaps, &edges(), &coords).unwrap());
    let mut stopped = [0usize; 4];
    for (a, z) in all.chunks_exact(c).zip(lazy.chunks_exact(c)) {
        // The first level with an interior maximum, in the full output.
        let stop = (0..config.levels)
            .find(|&k| peak_is_interior(window_peak(&a[k * wl..(k + 1) * wl]).0, config.radius))
            .unwrap_or(config.levels - 1);
        stopped[stop] += 1;
        assert_eq!(
            a[..(stop + 1) * wl],
            z[..(stop + 1) * wl],
            "levels up to {stop}"
        );
        assert!(
            z[(stop + 1) * wl..].iter().all(|v| *v == 0.0),
            "levels after {stop}"
        );
    }
    // The case mix is exercised: pixels stop at the finest level and at coarser ones.
    assert!(
        stopped[0] > 0 && stopped[1..].iter().sum::<usize>() > 0,
        "{stopped:?}"
    );
}

#[test]
fn window_peak_and_interior_test() {
    let r = 1;
    // 3x3 window, channel (ox + 1)·3 + (oy + 1); the centre is channel 4.
    let mut win = [0.0f32; 9];
    win[4] = 2.0;
    win[7] = 2.0; // a tie: the first wins
    assert_eq!(window_peak(&win), (4, 2.0));
    assert!(peak_is_interior(4, r));
    for k in [0, 1, 2, 3, 5, 6, 7, 8] {
        assert!(!peak_is_interior(k, r), "{k}");
    }
    assert!(peak_is_interior(2 * 7 + 3, 3) && !peak_is_interior(6, 3));
}

proptest::proptest! {
    /// The lane-parallel peak search gives the running comparison's answer: the first maximum,
    /// NaN never winning, `(0, −∞)` when nothing beats −∞.
    #[test]
    fn window_peak_is_the_first_maximum(
        values in proptest::collection::vec(
            proptest::prop_oneof![
                (-4i32..4).prop_map(|v| v as f32 * 0.5),
                proptest::strategy::Just(f32::NAN),
                proptest::strategy::Just(f32::NEG_INFINITY),
            ],
            0..60,
        )
    ) {
        let naive = values.iter().enumerate().fold((0, f32::NEG_INFINITY), |acc, (k, v)| {
            if *v > acc.1 { (k, *v) } else { acc }
        });
        proptest::prop_assert_eq!(window_peak(&values), naive);
    }
}

#[test]
fn results_do_not_depend_on_thread_count() {
    let (h, w, d) = (13, 11, 12);
    let feats = reference::random_features(3, 3, h, w, d);
    let fmaps = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
    let coords = reference::stress_coords(4, 3, h, w);
    let cpu = CpuCorr::new(CorrConfig::default()).unwrap();
    let run = || {
        let pyr = cpu.build(&fmaps, &edges()).unwrap();
        (
            cpu.lookup(&pyr, &coords).unwrap(),
            cpu.lookup_alt(&fmaps, &edges(), &coords).unwrap(),
        )
    };
    let many = run();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(run);
    assert_eq!(many, one);
}

/// Maps given one slice per frame (separate allocations, as the system passes its keyframes')
/// look up exactly as the same maps in one contiguous slice; a frame of the wrong size is
/// reported with its index.
#[test]
fn per_frame_maps_match_contiguous_maps() {
    let (h, w, d) = (7, 9, 8);
    let feats = reference::random_features(3, 3, h, w, d);
    let contiguous = FeatureMaps::new(&feats, 3, h, w, d).unwrap();
    let owned: Vec<Vec<f32>> = feats.chunks_exact(h * w * d).map(<[f32]>::to_vec).collect();
    let split = FeatureMaps::from_frames(owned.iter().map(|f| &f[..]).collect(), h, w, d).unwrap();
    assert_eq!(split.frames(), 3);
    let coords = reference::stress_coords(4, 3, h, w);
    let cpu = CpuCorr::new(CorrConfig::default()).unwrap();
    let stored = |m: &FeatureMaps| {
        cpu.lookup(&cpu.build(m, &edges()).unwrap(), &coords)
            .unwrap()
    };
    assert_eq!(stored(&split), stored(&contiguous));
    let alt = |m: &FeatureMaps| cpu.lookup_alt(m, &edges(), &coords).unwrap();
    assert_eq!(alt(&split), alt(&contiguous));
    // Swapping two frames changes the lookups (the test above is not vacuous).
    let swapped =
        FeatureMaps::from_frames(vec![&owned[1][..], &owned[0][..], &owned[2][..]], h, w, d)
            .unwrap();
    assert_ne!(alt(&swapped), alt(&contiguous));
    let err = FeatureMaps::from_frames(vec![&owned[0][..], &owned[1][1..]], h, w, d).unwrap_err();
    assert!(
        matches!(
            err,
            CorrError::Shape {
                what: "feature map",
                ..
            }
        ) && err.to_string().contains("frame 1"),
        "{err}"
    );
}

#[test]
fn bad_inputs_are_reported() {
    let feats = vec![0.0f32; 2 * 3 * 4 * 6];
    let err = FeatureMaps::new(&feats, 2, 3, 4, 6).unwrap_err();
    assert!(
        matches!(
            err,
            CorrError::Config {
                field: "feature dim D",
                ..
            }
        ),
        "{err}"
    );
    let err = FeatureMaps::new(&feats[1..], 2, 3, 4, 6).unwrap_err();
    assert!(err.to_string().contains("feature dim D"), "{err}");
    let feats = vec![0.0f32; 2 * 3 * 4 * 8];
    let err = FeatureMaps::new(&feats[1..], 2, 3, 4, 8).unwrap_err();
    assert!(
        matches!(
            err,
            CorrError::Shape {
                what: "feature maps",
                ..
            }
        ),
        "{err}"
    );
    let fmaps = FeatureMaps::new(&feats, 2, 3, 4, 8).unwrap();
    let cpu = CpuCorr::new(CorrConfig::default()).unwrap();
    let err = cpu.build(&fmaps, &[Edge::new(0, 2)]).unwrap_err();
    assert!(
        matches!(err, CorrError::EdgeOutOfRange { edge: 0, j: 2, .. }),
        "{err}"
    );
    let pyr = cpu.build(&fmaps, &[Edge::new(0, 1)]).unwrap();
    let err = cpu.lookup(&pyr, &[0.0; 5]).unwrap_err();
    assert!(err.to_string().contains("coords"), "{err}");
    let err = CpuCorr::new(CorrConfig {
        levels: 0,
        radius: 3,
    })
    .unwrap_err();
    assert!(err.to_string().contains("levels"), "{err}");
    let other = CpuCorr::new(CorrConfig {
        levels: 2,
        radius: 3,
    })
    .unwrap();
    assert!(matches!(
        other.lookup(&pyr, &[0.0; 24]),
        Err(CorrError::Pyramid(_))
    ));
}

#[test]
fn memory_accounting_and_variant_choice() {
    let config = CorrConfig::default();
    let (h, w, d) = (48, 64, 128);
    let f32_b = bytes_per_edge(CorrVariant::StoredF32, h, w, d, config);
    let f16_b = bytes_per_edge(CorrVariant::StoredF16, h, w, d, config);
    let alt_b = bytes_per_edge(CorrVariant::Alternate, h, w, d, config);
    assert_eq!(f32_b, 52_568_064);
    assert_eq!(f16_b, 27_500_544);
    assert_eq!(alt_b, 2_949_120);
    // The f32 volume matches what the CPU backend really allocates, plus lookup I/O.
    let pyr = CorrPyramid::zeros(1, h, w, config);
    let io = (h * w * (config.channels() + 2) * 4) as u64;
    assert_eq!(pyr.size_bytes() + io, f32_b);
    // One 3072 × 3072 f32 volume is 36 MiB.
    assert_eq!(pyr.levels[0].data.len() * 4, 36 * 1024 * 1024);
    let edges = 10;
    assert_eq!(
        choose_variant(10 * f32_b, edges, h, w, d, config, true).unwrap(),
        CorrVariant::StoredF32
    );
    assert_eq!(
        choose_variant(10 * f32_b - 1, edges, h, w, d, config, true).unwrap(),
        CorrVariant::StoredF16
    );
    assert_eq!(
        choose_variant(10 * f32_b - 1, edges, h, w, d, config, false).unwrap(),
        CorrVariant::Alternate
    );
    assert_eq!(
        choose_variant(10 * alt_b, edges, h, w, d, config, true).unwrap(),
        CorrVariant::Alternate
    );
    let err = choose_variant(10 * alt_b - 1, edges, h, w, d, config, true).unwrap_err();
    assert!(matches!(err, CorrError::Budget { needed_bytes, .. } if needed_bytes == 10 * alt_b));
}
