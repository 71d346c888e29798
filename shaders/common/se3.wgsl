// se3.wgsl: SO(3) / SE(3) in f32, the shader twin of src/geometry/{so3,se3}.rs.
//
// Include-only prelude (composed before a shader by src/gpu/shaders.rs); it declares no
// bindings and no entry points.
//
// Conventions (identical to densa::geometry):
// - Quaternions are vec4<f32>(x, y, z, w), Hamilton product, unit norm. q and -q are the same
//   rotation; so3_log picks the shortest one (w >= 0).
// - Se3 { t, q } acts as p -> R(q) p + t. Storage on the host is [tx, ty, tz, qx, qy, qz, qw].
// - Tangent ξ = [τ; φ] (translation part first), passed as two vec3 (Se3Tangent).
//   Exp(ξ) = (Exp_SO3(φ), J_l(φ) τ) with the SO(3) left Jacobian
//   J_l(φ) = I + a φ^ + b φ^²,  a = (1 − cos θ)/θ²,  b = (θ − sin θ)/θ³,  θ = |φ|.
//   J_l(φ)⁻¹ = I − ½ φ^ + c φ^²,  c = 1/θ² − cot(θ/2)/(2θ).
// - Retraction is on the left: se3_retract(ξ, T) = Exp(ξ) · T.
// - Adjoint: T · Exp(ξ) · T⁻¹ = Exp(Ad_T ξ), Ad_T [τ; φ] = [R τ + t × (R φ); R φ].
//
// f32 numerics: a is computed as ½ (sin(θ/2)/(θ/2))², which has no cancellation; b and c
// switch to their Taylor series below SE3_SERIES_ANGLE (where the closed forms lose digits
// in f32); so3_log uses atan2, so it stays accurate near θ = 0 and θ = π.
// No f64, no atomics (see src/gpu/mod.rs).

// Below this angle (radians) so3_exp and so3_log use their small-angle forms. Same value as
// geometry::so3::SMALL_ANGLE.
const SE3_SMALL_ANGLE: f32 = 1e-6;
// Below this angle (radians) the J_l coefficient b and the J_l⁻¹ coefficient c use Taylor
// series (truncation error < 1e-9 there); above it their closed forms lose < 1e-6 relative.
const SE3_SERIES_ANGLE: f32 = 1.0;

// A rigid transform p -> R(q) p + t.
// Keep in sync with src/gpu/gpu_data.rs (Se3Gpu): t at offset 0, pad0 at 12, q at 16; size 32.
struct Se3 {
    t: vec3<f32>,
    pad0: f32,
    q: vec4<f32>,
}

// An SE(3) tangent ξ = [τ; φ].
struct Se3Tangent {
    tau: vec3<f32>,
    phi: vec3<f32>,
}

// The identity transform.
fn se3_identity() -> Se3 {
    return Se3(vec3<f32>(0.0), 0.0, vec4<f32>(0.0, 0.0, 0.0, 1.0));
}

// Builds an Se3 from translation and quaternion (xyzw).
fn se3_new(t: vec3<f32>, q: vec4<f32>) -> Se3 {
    return Se3(t, 0.0, q);
}

// Hamilton product a ⊗ b (xyzw).
fn quat_mul(a: vec4<f32>, b: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(
        a.w * b.xyz + b.w * a.xyz + cross(a.xyz, b.xyz),
        a.w * b.w - dot(a.xyz, b.xyz),
    );
}

// Conjugate (the inverse of a unit quaternion).
fn quat_conj(q: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(-q.xyz, q.w);
}

// Rotates v by the unit quaternion q: v + w t + u × t with t = 2 u × v.
fn quat_rotate(q: vec4<f32>, v: vec3<f32>) -> vec3<f32> {
    let t = 2.0 * cross(q.xyz, v);
    return v + q.w * t + cross(q.xyz, t);
}

// Exp(φ) as a unit quaternion.
fn so3_exp(phi: vec3<f32>) -> vec4<f32> {
    let theta2 = dot(phi, phi);
    let theta = sqrt(theta2);
    var imag: f32;
    var real: f32;
    if theta < SE3_SMALL_ANGLE {
        imag = 0.5 - theta2 / 48.0;
        real = 1.0 - theta2 / 8.0;
    } else {
        let half = 0.5 * theta;
        imag = sin(half) / theta;
        real = cos(half);
    }
    return normalize(vec4<f32>(imag * phi, real));
}

// Log(q), with angle in [0, π].
fn so3_log(q_in: vec4<f32>) -> vec3<f32> {
    var q = q_in;
    if q.w < 0.0 {
        q = -q;
    }
    let v = q.xyz;
    let n = length(v);
    if n < SE3_SMALL_ANGLE {
        // θ ≈ 2 n, so φ ≈ 2 v / w (1 − n²/(3 w²)) for small n.
        return 2.0 * v / q.w * (1.0 - n * n / (3.0 * q.w * q.w));
    }
    let theta = 2.0 * atan2(n, q.w);
    return v * (theta / n);
}

// J_l(φ) v, the SO(3) left Jacobian applied to a vector.
fn so3_left_jacobian_mul(phi: vec3<f32>, v: vec3<f32>) -> vec3<f32> {
    let theta2 = dot(phi, phi);
    let theta = sqrt(theta2);
    var a: f32;
    var b: f32;
    if theta < SE3_SMALL_ANGLE {
        a = 0.5 - theta2 / 24.0;
    } else {
        let half = 0.5 * theta;
        let sinc_half = sin(half) / half;
        a = 0.5 * sinc_half * sinc_half;
    }
    if theta < SE3_SERIES_ANGLE {
        // (θ − sin θ)/θ³ = 1/6 − θ²/120 + θ⁴/5040 − θ⁶/362880 + θ⁸/39916800 − …
        b = 1.0 / 6.0 + theta2 * (-1.0 / 120.0 + theta2 * (1.0 / 5040.0
            + theta2 * (-1.0 / 362880.0 + theta2 / 39916800.0)));
    } else {
        b = (theta - sin(theta)) / (theta2 * theta);
    }
    let wv = cross(phi, v);
    return v + a * wv + b * cross(phi, wv);
}

// J_l(φ)⁻¹ v, the inverse SO(3) left Jacobian applied to a vector (θ < 2π).
fn so3_left_jacobian_inv_mul(phi: vec3<f32>, v: vec3<f32>) -> vec3<f32> {
    let theta2 = dot(phi, phi);
    let theta = sqrt(theta2);
    var c: f32;
    if theta < SE3_SERIES_ANGLE {
        // 1/θ² − cot(θ/2)/(2θ) = 1/12 + θ²/720 + θ⁴/30240 + θ⁶/1209600 + θ⁸/47900160 + …
        c = 1.0 / 12.0 + theta2 * (1.0 / 720.0 + theta2 * (1.0 / 30240.0
            + theta2 * (1.0 / 1209600.0 + theta2 / 47900160.0)));
    } else {
        let half = 0.5 * theta;
        c = 1.0 / theta2 - cos(half) / sin(half) / (2.0 * theta);
    }
    let wv = cross(phi, v);
    return v - 0.5 * wv + c * cross(phi, wv);
}

// Exp([τ; φ]).
fn se3_exp(xi: Se3Tangent) -> Se3 {
    return se3_new(so3_left_jacobian_mul(xi.phi, xi.tau), so3_exp(xi.phi));
}

// Log(T) = [τ; φ].
fn se3_log(a: Se3) -> Se3Tangent {
    let phi = so3_log(a.q);
    return Se3Tangent(so3_left_jacobian_inv_mul(phi, a.t), phi);
}

// a · b (apply b first). The quaternion is renormalised, as on the host.
fn se3_compose(a: Se3, b: Se3) -> Se3 {
    return se3_new(quat_rotate(a.q, b.t) + a.t, normalize(quat_mul(a.q, b.q)));
}

// T⁻¹ = (R⁻¹, −R⁻¹ t).
fn se3_inverse(a: Se3) -> Se3 {
    let q_inv = quat_conj(a.q);
    return se3_new(-quat_rotate(q_inv, a.t), q_inv);
}

// T · p = R p + t.
fn se3_act(a: Se3, p: vec3<f32>) -> vec3<f32> {
    return quat_rotate(a.q, p) + a.t;
}

// T · [X, Y, Z, W] = [R X + t W; W] (homogeneous point, e.g. from iproj).
fn se3_act_h(a: Se3, p: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(quat_rotate(a.q, p.xyz) + a.t * p.w, p.w);
}

// Left retraction Exp(ξ) · T.
fn se3_retract(xi: Se3Tangent, a: Se3) -> Se3 {
    return se3_compose(se3_exp(xi), a);
}

// Ad_T ξ = [R τ + t × (R φ); R φ].
fn se3_adjoint(a: Se3, xi: Se3Tangent) -> Se3Tangent {
    let r_phi = quat_rotate(a.q, xi.phi);
    return Se3Tangent(quat_rotate(a.q, xi.tau) + cross(a.t, r_phi), r_phi);
}
