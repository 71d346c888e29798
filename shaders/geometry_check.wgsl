// geometry_check.wgsl: evaluates every function of the se3 and proj preludes on N records, so
// that tests/gpu_geometry.rs can compare them (f32) with densa::geometry (f64).
//
// Preludes: common/se3.wgsl, common/proj.wgsl (composed before this file).
// Dispatch: 1D, split over (x, y) when N needs more than max_compute_workgroups_per_dimension
// workgroups (gpu::pipeline::dispatch_linear); record i = gid.x + gid.y * nwg.x * WG_SIZE.

// Workgroup size along x. Keep in sync with GeometryCheck::WORKGROUP_SIZE in
// src/gpu/geometry_check.rs.
const GEOMETRY_CHECK_WG_SIZE: u32 = 64u;

// Keep in sync with src/gpu/gpu_data.rs (GeometryCheckParams).
struct GeometryCheckParams {
    // Number of valid records N.
    count: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
    // Pinhole intrinsics (fx, fy, cx, cy), pixels.
    intrinsics: vec4<f32>,
}

// Keep in sync with src/gpu/gpu_data.rs (GeometryCheckInput).
struct GeometryCheckInput {
    // The pose T under test (e.g. cam_from_world).
    pose: Se3,
    // A second pose U, for T · U.
    other: Se3,
    // A tangent ξ = [τ; φ].
    tau: vec3<f32>,
    pad0: f32,
    phi: vec3<f32>,
    pad1: f32,
    // A homogeneous point [X, Y, Z, W], W != 0 (the Euclidean point is xyz / W).
    point: vec4<f32>,
    // A pixel (u, v) and an inverse depth for iproj.
    pixel: vec2<f32>,
    disp: f32,
    pad2: f32,
}

// Keep in sync with src/gpu/gpu_data.rs (GeometryCheckOutput).
struct GeometryCheckOutput {
    // Exp(ξ).
    exp: Se3,
    // Log(T) = [τ; φ].
    log_tau: vec3<f32>,
    pad0: f32,
    log_phi: vec3<f32>,
    pad1: f32,
    // T · U.
    compose: Se3,
    // T⁻¹.
    inverse: Se3,
    // Exp(ξ) · T.
    retract: Se3,
    // T · (point.xyz / point.w), the Euclidean point.
    act: vec3<f32>,
    pad2: f32,
    // T · point (homogeneous).
    act_h: vec4<f32>,
    // Ad_T ξ.
    adj_tau: vec3<f32>,
    pad3: f32,
    adj_phi: vec3<f32>,
    pad4: f32,
    // Log(Exp(ξ)).
    log_exp_tau: vec3<f32>,
    pad5: f32,
    log_exp_phi: vec3<f32>,
    pad6: f32,
    // proj(act) and proj_h(act_h): the same pixel, two ways.
    proj_uv: vec2<f32>,
    proj_h_uv: vec2<f32>,
    // Rows u and v of ∂proj/∂P at P = act.
    jac_u: vec3<f32>,
    pad7: f32,
    jac_v: vec3<f32>,
    pad8: f32,
    // iproj(pixel, disp).
    iproj: vec4<f32>,
}

@group(0) @binding(0) var<uniform> params: GeometryCheckParams;
// [N] records.
@group(0) @binding(1) var<storage, read> inputs: array<GeometryCheckInput>;
// [N] records, one per input.
@group(0) @binding(2) var<storage, read_write> outputs: array<GeometryCheckOutput>;

@compute @workgroup_size(GEOMETRY_CHECK_WG_SIZE, 1, 1)
fn geometry_check(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = gid.x + gid.y * nwg.x * GEOMETRY_CHECK_WG_SIZE;
    if i >= params.count {
        return;
    }
    let rec = inputs[i];
    let k = params.intrinsics;
    let xi = Se3Tangent(rec.tau, rec.phi);

    var out: GeometryCheckOutput;
    out.exp = se3_exp(xi);
    let log_t = se3_log(rec.pose);
    out.log_tau = log_t.tau;
    out.log_phi = log_t.phi;
    out.compose = se3_compose(rec.pose, rec.other);
    out.inverse = se3_inverse(rec.pose);
    out.retract = se3_retract(xi, rec.pose);
    let p_cam = se3_act(rec.pose, rec.point.xyz / rec.point.w);
    out.act = p_cam;
    let p_cam_h = se3_act_h(rec.pose, rec.point);
    out.act_h = p_cam_h;
    let adj = se3_adjoint(rec.pose, xi);
    out.adj_tau = adj.tau;
    out.adj_phi = adj.phi;
    let log_exp = se3_log(out.exp);
    out.log_exp_tau = log_exp.tau;
    out.log_exp_phi = log_exp.phi;
    out.proj_uv = proj(k, p_cam);
    out.proj_h_uv = proj_h(k, p_cam_h);
    let jac = proj_jacobian(k, p_cam);
    out.jac_u = vec3<f32>(jac[0].x, jac[1].x, jac[2].x);
    out.jac_v = vec3<f32>(jac[0].y, jac[1].y, jac[2].y);
    out.iproj = iproj(k, rec.pixel, rec.disp);
    outputs[i] = out;
}
