// proj.wgsl: pinhole projection in f32, the shader twin of src/geometry/camera.rs.
//
// Include-only prelude (composed before a shader by src/gpu/shaders.rs); it declares no
// bindings and no entry points.
//
// Conventions (identical to densa::geometry::Intrinsics):
// - Intrinsics are vec4<f32>(fx, fy, cx, cy) in pixels; the centre of the top-left pixel is
//   (0, 0).
// - proj(P) = (fx X/Z + cx, fy Y/Z + cy) for a camera-frame point P = (X, Y, Z). Projection is
//   scale-free, so proj_h projects a homogeneous point [X, Y, Z, W] (W ignored).
// - iproj(u, v, d) = [(u − cx)/fx, (v − cy)/fy, 1, d], the homogeneous point at inverse depth
//   d (DROID-SLAM §3.3); d = 0 is a point at infinity.
// - proj_jacobian returns ∂uv/∂P as mat3x2<f32> (3 columns ∂/∂X, ∂/∂Y, ∂/∂Z; 2 rows u, v).

// proj(P) for a camera-frame point.
fn proj(intrinsics: vec4<f32>, p: vec3<f32>) -> vec2<f32> {
    let inv_z = 1.0 / p.z;
    return intrinsics.xy * p.xy * inv_z + intrinsics.zw;
}

// proj of a homogeneous point [X, Y, Z, W] (W is ignored).
fn proj_h(intrinsics: vec4<f32>, p: vec4<f32>) -> vec2<f32> {
    return proj(intrinsics, p.xyz);
}

// ∂proj/∂P: rows [fx/Z, 0, −fx X/Z²] and [0, fy/Z, −fy Y/Z²].
fn proj_jacobian(intrinsics: vec4<f32>, p: vec3<f32>) -> mat3x2<f32> {
    let inv_z = 1.0 / p.z;
    let x = p.x * inv_z;
    let y = p.y * inv_z;
    let fx = intrinsics.x;
    let fy = intrinsics.y;
    return mat3x2<f32>(
        vec2<f32>(fx * inv_z, 0.0),
        vec2<f32>(0.0, fy * inv_z),
        vec2<f32>(-fx * x * inv_z, -fy * y * inv_z),
    );
}

// The homogeneous point [x, y, 1, disp] at pixel uv and inverse depth disp.
fn iproj(intrinsics: vec4<f32>, uv: vec2<f32>, disp: f32) -> vec4<f32> {
    return vec4<f32>((uv - intrinsics.zw) / intrinsics.xy, 1.0, disp);
}
