//! GPU tests: the WGSL geometry preludes (f32) agree with `densa::geometry` (f64); typed buffers
//! round-trip; 2D-split dispatch indexes correctly; the kernel cache builds once; timestamps.
//!
//! Run on lavapipe:
//! `VK_DRIVER_FILES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json DENSA_REQUIRE_GPU=1
//!  cargo test --test gpu_geometry`. Without an adapter (and without `DENSA_REQUIRE_GPU=1`) each
//! test prints `skipping ...` and passes.
//!
//! Tolerance: for each output vector `g` (GPU) against `c` (CPU, f64, computed from the same
//! f32-rounded inputs), every component must satisfy `|g_i − c_i| ≤ ABS_TOL + REL_TOL · ‖c‖∞`.
//! The scale is the vector's largest component, so that a component that is small only by
//! cancellation (e.g. `u = fx x/z + cx ≈ 0`) is judged on the vector's magnitude.

use densa::geometry::{Intrinsics, Se3, Vec6, mat6_mul_vec};
use densa::gpu::geometry_check::GeometryCheck;
use densa::gpu::gpu_data::{GeometryCheckInput, GeometryCheckOutput, Se3Gpu};
use densa::gpu::test_support::{context_or_skip, context_with_options_or_skip};
use densa::gpu::{GpuBuffer, GpuError, GpuOptions, GpuTimer, LimitsRequest};
use glam::{DVec2, DVec3, DVec4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Absolute tolerance (units of the output: metres, radians, pixels, unitless).
const ABS_TOL: f64 = 1e-5;
/// Relative tolerance, against the vector's infinity norm.
const REL_TOL: f64 = 1e-5;
/// Records per run: not a multiple of the workgroup size (64).
const N_RECORDS: usize = 203;
/// RNG seed.
const SEED: u64 = 0xD5A_2024;
/// Rotation angles (radians) every record family cycles through: zero, tiny (both small-angle
/// branches), the Taylor/closed-form switch of J_l and J_l⁻¹ (1.0), and near π.
const SPECIAL_ANGLES: [f64; 8] = [0.0, 1e-7, 1e-4, 0.3, 1.0 - 1e-4, 1.0 + 1e-4, 2.0, PI - 1e-3];
/// Test camera.
const INTRINSICS: Intrinsics = Intrinsics::new(525.0, 520.0, 319.5, 239.5);
/// Image size for random pixels.
const IMAGE_WH_PX: (f64, f64) = (640.0, 480.0);

fn round_f32(v: f64) -> f64 {
    f64::from(v as f32)
}

fn random_unit(rng: &mut ChaCha8Rng) -> DVec3 {
    loop {
        let v = DVec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let n = v.length();
        if n > 0.1 && n <= 1.0 {
            return v / n;
        }
    }
}

fn random_vec(rng: &mut ChaCha8Rng, half_range: f64) -> DVec3 {
    DVec3::new(
        rng.random_range(-half_range..half_range),
        rng.random_range(-half_range..half_range),
        rng.random_range(-half_range..half_range),
    )
}

/// Tangent with rotation angle `angle` (random axis) and random translation part.
fn tangent(rng: &mut ChaCha8Rng, angle: f64) -> Vec6 {
    let phi = random_unit(rng) * angle;
    let tau = random_vec(rng, 2.0);
    [tau.x, tau.y, tau.z, phi.x, phi.y, phi.z]
}

fn round_tangent(xi: Vec6) -> Vec6 {
    xi.map(round_f32)
}

fn pose_from_gpu(p: &Se3Gpu) -> Se3 {
    Se3::from_storage(p.to_storage())
}

fn v3(a: [f32; 3]) -> DVec3 {
    DVec3::new(a[0].into(), a[1].into(), a[2].into())
}

/// Builds the records: angles cycle through SPECIAL_ANGLES for the tangent and (shifted) for the
/// pose, every third record uses random angles in [0, π).
fn make_inputs(rng: &mut ChaCha8Rng) -> Vec<GeometryCheckInput> {
    (0..N_RECORDS)
        .map(|i| {
            let (xi_angle, pose_angle) = if i % 3 == 2 {
                (rng.random_range(0.0..PI), rng.random_range(0.0..PI))
            } else {
                (
                    SPECIAL_ANGLES[i % SPECIAL_ANGLES.len()],
                    SPECIAL_ANGLES[(i / 3 + 3) % SPECIAL_ANGLES.len()],
                )
            };
            let pose = Se3::exp(&tangent(rng, pose_angle));
            let other_angle = rng.random_range(0.0..PI);
            let other = Se3::exp(&tangent(rng, other_angle));
            let xi = round_tangent(tangent(rng, xi_angle));
            let pose_gpu = Se3Gpu::from_se3(&pose);
            // A world point in front of the camera: p_cam with z in [1, 4].
            let p_cam = DVec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(1.0..4.0),
            );
            let p_world = pose_from_gpu(&pose_gpu).inverse().act(p_cam);
            let w: f64 = rng.random_range(0.5..2.0);
            GeometryCheckInput {
                pose: pose_gpu,
                other: Se3Gpu::from_se3(&other),
                tau: [xi[0] as f32, xi[1] as f32, xi[2] as f32],
                phi: [xi[3] as f32, xi[4] as f32, xi[5] as f32],
                point: [
                    (p_world.x * w) as f32,
                    (p_world.y * w) as f32,
                    (p_world.z * w) as f32,
                    w as f32,
                ],
                pixel: [
                    rng.random_range(0.0..IMAGE_WH_PX.0) as f32,
                    rng.random_range(0.0..IMAGE_WH_PX.1) as f32,
                ],
                disp: if i % 7 == 0 {
                    0.0
                } else {
                    rng.random_range(0.1..2.0) as f32
                },
                ..Default::default()
            }
        })
        .collect()
}

/// The CPU (f64) twin of one geometry_check record: named output vectors.
fn cpu_reference(rec: &GeometryCheckInput) -> Vec<(&'static str, Vec<f64>)> {
    let k = INTRINSICS;
    let pose = pose_from_gpu(&rec.pose);
    let other = pose_from_gpu(&rec.other);
    let (tau, phi) = (v3(rec.tau), v3(rec.phi));
    let xi: Vec6 = [tau.x, tau.y, tau.z, phi.x, phi.y, phi.z];
    let point = DVec4::new(
        rec.point[0].into(),
        rec.point[1].into(),
        rec.point[2].into(),
        rec.point[3].into(),
    );
    let exp = Se3::exp(&xi);
    let p_cam = pose.act(point.truncate() / point.w);
    let p_cam_h = pose.act_homogeneous(point);
    let mut jac = [[0.0; 3]; 2];
    let uv = k.proj(p_cam, Some(&mut jac));
    let uv_h = k.proj_homogeneous(p_cam_h, None);
    let iproj = k.iproj(
        DVec2::new(rec.pixel[0].into(), rec.pixel[1].into()),
        rec.disp.into(),
    );
    vec![
        ("exp", exp.to_storage().to_vec()),
        ("log", pose.log().to_vec()),
        ("compose", (pose * other).to_storage().to_vec()),
        ("inverse", pose.inverse().to_storage().to_vec()),
        ("retract", pose.retract(&xi).to_storage().to_vec()),
        ("act", p_cam.to_array().to_vec()),
        ("act_h", p_cam_h.to_array().to_vec()),
        ("adjoint", mat6_mul_vec(&pose.adjoint(), &xi).to_vec()),
        ("log_exp", exp.log().to_vec()),
        ("proj", vec![uv.x, uv.y]),
        ("proj_h", vec![uv_h.x, uv_h.y]),
        ("proj_jacobian", jac.concat()),
        ("iproj", iproj.to_array().to_vec()),
    ]
}

fn se3_vec(p: &Se3Gpu) -> Vec<f64> {
    p.to_storage().to_vec()
}

fn cat(parts: &[&[f32]]) -> Vec<f64> {
    parts
        .iter()
        .flat_map(|p| p.iter().map(|&v| f64::from(v)))
        .collect()
}

fn gpu_vectors(out: &GeometryCheckOutput) -> Vec<(&'static str, Vec<f64>)> {
    vec![
        ("exp", se3_vec(&out.exp)),
        ("log", cat(&[&out.log_tau, &out.log_phi])),
        ("compose", se3_vec(&out.compose)),
        ("inverse", se3_vec(&out.inverse)),
        ("retract", se3_vec(&out.retract)),
        ("act", cat(&[&out.act])),
        ("act_h", cat(&[&out.act_h])),
        ("adjoint", cat(&[&out.adj_tau, &out.adj_phi])),
        ("log_exp", cat(&[&out.log_exp_tau, &out.log_exp_phi])),
        ("proj", cat(&[&out.proj_uv])),
        ("proj_h", cat(&[&out.proj_h_uv])),
        ("proj_jacobian", cat(&[&out.jac_u, &out.jac_v])),
        ("iproj", cat(&[&out.iproj])),
    ]
}

/// Worst case of one output: (name, |gpu − cpu|∞, error / tolerance, record index).
type Worst = (&'static str, f64, f64, usize);

/// Compares every record; returns the worst case per output and the list of violations.
fn compare(
    inputs: &[GeometryCheckInput],
    outputs: &[GeometryCheckOutput],
) -> (Vec<Worst>, Vec<String>) {
    assert_eq!(inputs.len(), outputs.len());
    let mut worst: Vec<Worst> = Vec::new();
    let mut failures = Vec::new();
    for (i, (rec, out)) in inputs.iter().zip(outputs).enumerate() {
        let cpu = cpu_reference(rec);
        let gpu = gpu_vectors(out);
        for ((name, c), (gname, g)) in cpu.iter().zip(&gpu) {
            assert_eq!(name, gname);
            assert_eq!(c.len(), g.len(), "{name}");
            let scale = c.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let tol = ABS_TOL + REL_TOL * scale;
            let err = c
                .iter()
                .zip(g)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            let ratio = if err.is_finite() {
                err / tol
            } else {
                f64::INFINITY
            };
            match worst.iter_mut().find(|w| w.0 == *name) {
                Some(w) if ratio > w.2 => *w = (name, err, ratio, i),
                Some(_) => {}
                None => worst.push((name, err, ratio, i)),
            }
            if ratio > 1.0 {
                failures.push(format!(
                    "record {i} `{name}`: |gpu − cpu|∞ = {err:.3e} > tol {tol:.3e}\n  \
                     cpu {c:?}\n  gpu {g:?}\n  |φ| = {:.6e}, pose angle = {:.6e}",
                    v3(rec.phi).length(),
                    pose_from_gpu(&rec.pose).rotation.angle(),
                ));
            }
        }
    }
    (worst, failures)
}

fn intrinsics_f32() -> [f32; 4] {
    INTRINSICS.to_array().map(|v| v as f32)
}

#[test]
fn preludes_match_cpu_geometry() {
    let Some(ctx) = context_or_skip("preludes_match_cpu_geometry") else {
        return;
    };
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let inputs = make_inputs(&mut rng);
    let check = GeometryCheck::new(&ctx).unwrap();
    let outputs = check.run(&ctx, intrinsics_f32(), &inputs, None).unwrap();
    let (worst, failures) = compare(&inputs, &outputs);
    eprintln!("worst |gpu − cpu|∞ per output (error, error/tolerance, record):");
    for (name, err, ratio, i) in &worst {
        eprintln!("  {name:<14} {err:.3e}  {ratio:.3}  #{i}");
    }
    assert!(
        failures.is_empty(),
        "{} of {} comparisons outside tolerance:\n{}",
        failures.len(),
        inputs.len() * worst.len(),
        failures
            .iter()
            .take(10)
            .cloned()
            .collect::<Vec<_>>()
            .join("\n")
    );
}

#[test]
fn two_d_split_dispatch_covers_every_record() {
    // With at most 3 workgroups per dimension, 203 records (4 workgroups of 64) must be split
    // as [3, 2, 1]; the results must equal those of the plain 1D dispatch.
    let Some(full) = context_or_skip("two_d_split_dispatch_covers_every_record") else {
        return;
    };
    let mut limits = full.limits();
    limits.max_compute_workgroups_per_dimension = 3;
    let options = GpuOptions {
        limits: LimitsRequest::Custom(limits),
        ..Default::default()
    };
    let Some(small) =
        context_with_options_or_skip("two_d_split_dispatch_covers_every_record", &options)
    else {
        return;
    };
    let mut rng = ChaCha8Rng::seed_from_u64(SEED + 1);
    let inputs = make_inputs(&mut rng);
    let plain = GeometryCheck::new(&full)
        .unwrap()
        .run(&full, intrinsics_f32(), &inputs, None)
        .unwrap();
    let split = GeometryCheck::new(&small)
        .unwrap()
        .run(&small, intrinsics_f32(), &inputs, None)
        .unwrap();
    assert_eq!(plain.len(), split.len());
    for (i, (a, b)) in plain.iter().zip(&split).enumerate() {
        assert_eq!(a, b, "record {i} differs between 1D and 2D-split dispatch");
        assert_ne!(*b, GeometryCheckOutput::default(), "record {i} not written");
    }
}

#[test]
fn kernel_cache_builds_once() {
    let Some(ctx) = context_or_skip("kernel_cache_builds_once") else {
        return;
    };
    assert!(ctx.kernels.is_empty());
    let a = GeometryCheck::new(&ctx).unwrap();
    let b = GeometryCheck::new(&ctx).unwrap();
    assert_eq!(ctx.kernels.len(), 1);
    assert!(
        std::ptr::eq(a.kernel(), b.kernel()),
        "the cache must reuse the pipeline"
    );
    assert_eq!(
        a.kernel().workgroup_size(),
        [GeometryCheck::WORKGROUP_SIZE, 1, 1]
    );
}

#[test]
fn buffer_round_trip() {
    let Some(ctx) = context_or_skip("buffer_round_trip") else {
        return;
    };
    let data: Vec<u32> = (0..1001u32)
        .map(|i| i.wrapping_mul(2_654_435_761))
        .collect();
    let buf =
        GpuBuffer::from_slice(&ctx, "round trip", &data, wgpu::BufferUsages::empty()).unwrap();
    assert_eq!(buf.len(), data.len());
    assert_eq!(buf.size_bytes(), 4 * data.len() as u64);
    assert_eq!(buf.read(&ctx).unwrap(), data);

    let reversed: Vec<u32> = data.iter().rev().copied().collect();
    buf.write(&ctx, &reversed).unwrap();
    assert_eq!(buf.read(&ctx).unwrap(), reversed);

    let err = buf.write(&ctx, &data[..10]).unwrap_err();
    assert!(
        matches!(
            err,
            GpuError::LengthMismatch {
                expected: 1001,
                got: 10,
                ..
            }
        ),
        "{err}"
    );

    // Odd byte sizes are padded for the copy and trimmed on read.
    let halves: Vec<u16> = vec![1, 2, 3];
    let small = GpuBuffer::from_slice(&ctx, "odd", &halves, wgpu::BufferUsages::empty()).unwrap();
    assert_eq!(small.read(&ctx).unwrap(), halves);

    let zeros = GpuBuffer::<[f32; 4]>::zeroed(&ctx, "zeros", 37).unwrap();
    assert_eq!(zeros.read(&ctx).unwrap(), vec![[0.0f32; 4]; 37]);

    let empty = GpuBuffer::<u32>::zeroed(&ctx, "empty", 0).unwrap();
    assert!(empty.read(&ctx).unwrap().is_empty());
}

#[test]
fn oversized_binding_is_an_error() {
    let Some(ctx) = context_or_skip("oversized_binding_is_an_error") else {
        return;
    };
    let limit = ctx.limits().max_storage_buffer_binding_size;
    let len = usize::try_from(limit / 4 + 1).unwrap();
    let err = GpuBuffer::<u32>::zeroed(&ctx, "too big", len).unwrap_err();
    match err {
        GpuError::BufferTooLarge {
            size_bytes,
            limit_bytes,
            ..
        } => {
            assert!(size_bytes > limit_bytes);
        }
        other => panic!("expected BufferTooLarge, got {other}"),
    }
}

#[test]
fn timer_measures_a_pass() {
    let Some(ctx) = context_or_skip("timer_measures_a_pass") else {
        return;
    };
    let Some(timer) = GpuTimer::new(&ctx, "geometry_check", 1) else {
        eprintln!("skipping timer_measures_a_pass: adapter has no TIMESTAMP_QUERY");
        assert!(!ctx.has_features(wgpu::Features::TIMESTAMP_QUERY));
        return;
    };
    let mut rng = ChaCha8Rng::seed_from_u64(SEED + 2);
    let inputs = make_inputs(&mut rng);
    let check = GeometryCheck::new(&ctx).unwrap();
    check
        .run(&ctx, intrinsics_f32(), &inputs, Some(&timer))
        .unwrap();
    let secs = timer.read_secs(&ctx).unwrap();
    assert_eq!(secs.len(), 1);
    eprintln!(
        "geometry_check, {} records: {:.1} µs GPU time",
        inputs.len(),
        secs[0] * 1e6
    );
    assert!(
        secs[0] > 0.0 && secs[0] < 10.0,
        "implausible pass time {} s",
        secs[0]
    );
}
