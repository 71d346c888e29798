//! Linearisation of the reprojection residuals (DROID-SLAM §3.3, eq. 4), the CPU twin of
//! `shaders/ba_linearize.wgsl`.
//!
//! For edge `e = (i → j, camera c)` and source pixel `p = (x, y)` with inverse depth `d`:
//! - `X = iproj(p, d) = [(x − cx)/fx, (y − cy)/fy, 1, d]` (homogeneous);
//! - `G_ij = C_c · G_j · G_i⁻¹` (`C_left = I`, `C_right = right_from_left`), `q = G_ij X`;
//! - residual `r = p*_ij − proj(q)`, valid when `q_z >` [`super::BaConfig::min_depth_ratio`].
//!
//! With left perturbations `G ← Exp(ξ) G` and `K = proj'(q) · [q_w I | −q^]` (2x6):
//! - `J_j = ∂proj/∂ξ_j = K · Ad(C_c)`, `J_i = ∂proj/∂ξ_i = −K · Ad(G_ij)`
//!   (from `G_ij Exp(−ξ_i) = Exp(−Ad(G_ij) ξ_i) G_ij`);
//! - `J_z = ∂proj/∂d = proj'(q) · t_ij`.
//!
//! Because `J_i` and `J_j` are `K` times per-edge matrices `A_i = −Ad(G_ij)`, `A_j = Ad(C_c)`,
//! each edge accumulates only `H_K = Σ Kᵀ W K` (6x6) and `v_K = Σ Kᵀ W r`, and each pixel stores
//! `e_K = Kᵀ W J_z`, `c = J_zᵀ W J_z` and `w = J_zᵀ W r`. The pose blocks follow as
//! `H_ab = A_aᵀ H_K A_b`, `v_a = A_aᵀ v_K`, `E_a = A_aᵀ e_K` for `a, b ∈ {i, j}`.
//!
//! `W = diag(w_x, w_y) · k`, where `k` is the Huber factor `min(1, δ / s)` of the whitened norm
//! `s = sqrt(w_x r_x² + w_y r_y²)` (1 without Huber). The cost of a pixel is `s²` (or
//! `2 δ s − δ²` above `δ`).

use super::problem::{BaConfig, DbaProblem, Edge};
use crate::geometry::{Mat6, Se3, Vec6};
use glam::{DVec2, DVec3};
use rayon::prelude::*;

/// Per-edge constants: the composite relative pose and the maps from `K` to the pose
/// Jacobians.
#[derive(Clone, Copy, Debug)]
pub struct EdgeGeometry {
    /// `G_ij = C · G_j · G_i⁻¹`.
    pub target_from_source: Se3,
    /// `A_i = −Ad(G_ij)`: `J_i = K · A_i`.
    pub a_source: Mat6,
    /// `A_j = Ad(C)`: `J_j = K · A_j`.
    pub a_target: Mat6,
}

impl EdgeGeometry {
    /// The constants of `edge` at the current poses (`None` for a right-camera edge without
    /// a rig, which [`DbaProblem::validate`] rejects).
    pub fn new(problem: &DbaProblem, edge: &Edge) -> Option<Self> {
        let c = problem.camera_from_left(edge.target_camera)?;
        let g_ij =
            c * problem.cam_from_world[edge.target] * problem.cam_from_world[edge.source].inverse();
        let mut a_source = g_ij.adjoint();
        for row in a_source.iter_mut() {
            for v in row.iter_mut() {
                *v = -*v;
            }
        }
        Some(Self {
            target_from_source: g_ij,
            a_source,
            a_target: c.adjoint(),
        })
    }
}

/// Projection of one source pixel through one edge, with `K` and `J_z`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixelProjection {
    /// `proj(q)`, pixels.
    pub uv: DVec2,
    /// `q_z`, the depth ratio `Z_target / Z_source`.
    pub depth_ratio: f64,
    /// `K = proj'(q) · [q_w I | −q^]`, 2x6 row-major.
    pub k: [[f64; 6]; 2],
    /// `J_z = ∂proj/∂d`.
    pub jz: [f64; 2],
}

/// Projects pixel `(x, y)` at inverse depth `disp` through `g_ij` (see the module docs).
#[inline]
pub fn project_pixel(
    problem: &DbaProblem,
    g_ij: &Se3,
    x: f64,
    y: f64,
    disp: f64,
) -> PixelProjection {
    let k = &problem.intrinsics;
    let q = crate::geometry::transfer(k, g_ij, DVec2::new(x, y), disp);
    projection_from_q(k, q.truncate(), q.w, g_ij.translation)
}

/// `proj(q3)`, written once so that the cost and the linearisation agree to the last bit.
#[inline]
fn uv_of(k: &crate::geometry::Intrinsics, q3: DVec3) -> DVec2 {
    let inv_z = 1.0 / q3.z;
    DVec2::new(k.fx * (q3.x * inv_z) + k.cx, k.fy * (q3.y * inv_z) + k.cy)
}

/// `proj(q)`, `K` and `J_z` of the transformed homogeneous point `[q3; q_w]` of an edge with
/// translation `t`.
#[inline]
fn projection_from_q(
    k: &crate::geometry::Intrinsics,
    q3: DVec3,
    q_w: f64,
    t: DVec3,
) -> PixelProjection {
    let inv_z = 1.0 / q3.z;
    let xz = q3.x * inv_z;
    let yz = q3.y * inv_z;
    // proj'(q) = [[fx/z, 0, −fx x/z²], [0, fy/z, −fy y/z²]].
    let p0 = DVec3::new(k.fx * inv_z, 0.0, -k.fx * xz * inv_z);
    let p1 = DVec3::new(0.0, k.fy * inv_z, -k.fy * yz * inv_z);
    let uv = uv_of(k, q3);
    let mut kk = [[0.0; 6]; 2];
    for (row, pr) in kk.iter_mut().zip([p0, p1]) {
        row[0] = q_w * pr.x;
        row[1] = q_w * pr.y;
        row[2] = q_w * pr.z;
        // Column c of −q^ is e_c × q.
        row[3] = pr.dot(DVec3::new(0.0, -q3.z, q3.y));
        row[4] = pr.dot(DVec3::new(q3.z, 0.0, -q3.x));
        row[5] = pr.dot(DVec3::new(-q3.y, q3.x, 0.0));
    }
    PixelProjection {
        uv,
        depth_ratio: q3.z,
        k: kk,
        jz: [p0.dot(t), p1.dot(t)],
    }
}

/// Explicit Jacobians of one pixel's projection (the dense reference and the Jacobian tests
/// use these; the fast path uses `K` and the per-edge `A` matrices).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixelJacobians {
    /// `proj(q)`, pixels.
    pub uv: DVec2,
    /// `q_z`.
    pub depth_ratio: f64,
    /// `∂proj/∂ξ_i`, 2x6.
    pub ji: [[f64; 6]; 2],
    /// `∂proj/∂ξ_j`, 2x6.
    pub jj: [[f64; 6]; 2],
    /// `∂proj/∂d`.
    pub jz: [f64; 2],
}

/// `m · a` for a 2x6 `m` and a 6x6 `a`.
fn mul_2x6_6x6(m: &[[f64; 6]; 2], a: &Mat6) -> [[f64; 6]; 2] {
    let mut out = [[0.0; 6]; 2];
    for (o, row) in out.iter_mut().zip(m) {
        for (c, v) in o.iter_mut().enumerate() {
            *v = (0..6).map(|k| row[k] * a[k][c]).sum();
        }
    }
    out
}

/// The projection of source pixel `(x, y)` of `edge` and its explicit Jacobians.
pub fn pixel_jacobians(
    problem: &DbaProblem,
    edge: &Edge,
    x: usize,
    y: usize,
) -> Option<PixelJacobians> {
    let geo = EdgeGeometry::new(problem, edge)?;
    let disp = problem.disps[edge.source * problem.pixels() + y * problem.width + x];
    let pp = project_pixel(problem, &geo.target_from_source, x as f64, y as f64, disp);
    Some(PixelJacobians {
        uv: pp.uv,
        depth_ratio: pp.depth_ratio,
        ji: mul_2x6_6x6(&pp.k, &geo.a_source),
        jj: mul_2x6_6x6(&pp.k, &geo.a_target),
        jz: pp.jz,
    })
}

/// The Huber factor `k` and the robust cost of a pixel with whitened squared norm `s2`.
#[inline]
pub fn robust(s2: f64, huber_px: Option<f64>) -> (f64, f64) {
    match huber_px {
        Some(delta) if s2 > delta * delta => {
            let s = s2.sqrt();
            (delta / s, 2.0 * delta * s - delta * delta)
        }
        _ => (1.0, s2),
    }
}

/// The accumulated blocks of one edge (in `K` space, see the module docs).
#[derive(Clone, Debug, Default)]
pub struct EdgeBlock {
    /// `H_K = Σ Kᵀ W K`.
    pub h: Mat6,
    /// `v_K = Σ Kᵀ W r`.
    pub v: Vec6,
    /// Robust reprojection cost of the edge.
    pub cost: f64,
    /// Number of valid pixels.
    pub valid: usize,
}

/// The linearised problem: per-edge blocks and per edge-pixel depth terms.
#[derive(Clone, Debug, Default)]
pub struct Linearization {
    /// `[E]` per-edge constants.
    pub geometry: Vec<EdgeGeometry>,
    /// `[E]` per-edge blocks.
    pub blocks: Vec<EdgeBlock>,
    /// `[E, H, W]` `e_K = Kᵀ W J_z` (zero where invalid).
    pub e_k: Vec<Vec6>,
    /// `[E, H, W]` `c = J_zᵀ W J_z`.
    pub c: Vec<f64>,
    /// `[E, H, W]` `w = J_zᵀ W r`.
    pub w: Vec<f64>,
}

impl Linearization {
    /// Bytes the buffers hold (their capacity).
    pub fn capacity_bytes(&self) -> usize {
        use std::mem::size_of;
        self.geometry.capacity() * size_of::<EdgeGeometry>()
            + self.blocks.capacity() * size_of::<EdgeBlock>()
            + self.e_k.capacity() * size_of::<Vec6>()
            + (self.c.capacity() + self.w.capacity()) * size_of::<f64>()
    }

    /// Total robust reprojection cost (without the RGB-D term).
    pub fn reprojection_cost(&self) -> f64 {
        self.blocks.iter().map(|b| b.cost).sum()
    }
}

/// Linearises every edge (parallel over edges; deterministic: each edge is summed in pixel
/// order by one thread).
pub fn linearize(problem: &DbaProblem, config: &BaConfig) -> Linearization {
    let mut lin = Linearization::default();
    linearize_into(problem, config, &mut lin);
    lin
}

/// [`linearize`] into `lin`, reusing its buffers (the solver keeps one across iterations, and
/// [`super::cpu::CpuBackend`] across solves, which spares fresh multi-megabyte allocations).
pub fn linearize_into(problem: &DbaProblem, config: &BaConfig, lin: &mut Linearization) {
    let hw = problem.pixels();
    let ne = problem.edges.len();
    lin.geometry.clear();
    lin.geometry.extend(problem.edges.iter().map(|e| {
        EdgeGeometry::new(problem, e).unwrap_or(EdgeGeometry {
            target_from_source: Se3::IDENTITY,
            a_source: [[0.0; 6]; 6],
            a_target: [[0.0; 6]; 6],
        })
    }));
    lin.e_k.resize(ne * hw, [0.0; 6]);
    lin.c.resize(ne * hw, 0.0);
    lin.w.resize(ne * hw, 0.0);
    let geometry = &lin.geometry;
    lin.blocks = lin
        .e_k
        .par_chunks_mut(hw)
        .zip(lin.c.par_chunks_mut(hw))
        .zip(lin.w.par_chunks_mut(hw))
        .enumerate()
        .map(|(ei, ((ek, cc), ww))| linearize_edge(problem, config, ei, &geometry[ei], ek, cc, ww))
        .collect();
}

fn linearize_edge(
    problem: &DbaProblem,
    config: &BaConfig,
    ei: usize,
    geo: &EdgeGeometry,
    e_k: &mut [Vec6],
    c: &mut [f64],
    w: &mut [f64],
) -> EdgeBlock {
    let hw = problem.pixels();
    let edge = &problem.edges[ei];
    let base = edge.source * hw;
    // H_K accumulated as a full 6x6 (fixed trip counts vectorise); the upper triangle is
    // mirrored at the end so the block is exactly symmetric.
    let mut h = [[0.0; 6]; 6];
    let mut v = [0.0; 6];
    let mut cost = 0.0;
    let mut valid = 0;
    let kin = &problem.intrinsics;
    let rot = geo.target_from_source.rotation.matrix();
    let t = geo.target_from_source.translation;
    for y in 0..problem.height {
        let yn = (y as f64 - kin.cy) / kin.fy;
        // R · [xn, yn, 1] = R.x_axis · xn + (R.y_axis · yn + R.z_axis).
        let row_base = rot.y_axis * yn + rot.z_axis;
        for x in 0..problem.width {
            let p = y * problem.width + x;
            e_k[p] = [0.0; 6];
            c[p] = 0.0;
            w[p] = 0.0;
            if !problem.pixel_valid(base + p) {
                continue;
            }
            let off = (ei * hw + p) * 2;
            let wt = [problem.weights[off], problem.weights[off + 1]];
            if wt[0] == 0.0 && wt[1] == 0.0 {
                continue;
            }
            let disp = problem.disps[base + p];
            let xn = (x as f64 - kin.cx) / kin.fx;
            let q3 = rot.x_axis * xn + row_base + t * disp;
            if q3.z <= config.min_depth_ratio {
                continue;
            }
            let pp = projection_from_q(kin, q3, disp, t);
            if !pp.uv.is_finite() {
                continue;
            }
            let r = [
                problem.targets[off] - pp.uv.x,
                problem.targets[off + 1] - pp.uv.y,
            ];
            let s2 = wt[0] * r[0] * r[0] + wt[1] * r[1] * r[1];
            let (kf, pix_cost) = robust(s2, config.huber_px);
            cost += pix_cost;
            valid += 1;
            let mut ek = [0.0; 6];
            let mut cz = 0.0;
            let mut wz = 0.0;
            for comp in 0..2 {
                let wc = wt[comp] * kf;
                let krow = &pp.k[comp];
                let jz = pp.jz[comp];
                for a in 0..6 {
                    let wk = wc * krow[a];
                    for b in 0..6 {
                        h[a][b] += wk * krow[b];
                    }
                    v[a] += wk * r[comp];
                    ek[a] += wk * jz;
                }
                cz += wc * jz * jz;
                wz += wc * jz * r[comp];
            }
            e_k[p] = ek;
            c[p] = cz;
            w[p] = wz;
        }
    }
    for a in 0..6 {
        for b in 0..a {
            h[a][b] = h[b][a];
        }
    }
    EdgeBlock { h, v, cost, valid }
}

/// The cost `E(G, d)` at the problem's current estimate: robust reprojection cost plus
/// `α Σ (d − d_sensor)²` over valid sensor pixels.
pub fn cost(problem: &DbaProblem, config: &BaConfig) -> f64 {
    let hw = problem.pixels();
    let reproj: f64 = problem
        .edges
        .par_iter()
        .enumerate()
        .map(|(ei, edge)| {
            let Some(geo) = EdgeGeometry::new(problem, edge) else {
                return 0.0;
            };
            let kin = &problem.intrinsics;
            let base = edge.source * hw;
            let rot = geo.target_from_source.rotation.matrix();
            let t = geo.target_from_source.translation;
            let mut sum = 0.0;
            for y in 0..problem.height {
                let yn = (y as f64 - kin.cy) / kin.fy;
                let row_base = rot.y_axis * yn + rot.z_axis;
                for x in 0..problem.width {
                    let p = y * problem.width + x;
                    if !problem.pixel_valid(base + p) {
                        continue;
                    }
                    let off = (ei * hw + p) * 2;
                    let wt = [problem.weights[off], problem.weights[off + 1]];
                    if wt[0] == 0.0 && wt[1] == 0.0 {
                        continue;
                    }
                    let xn = (x as f64 - kin.cx) / kin.fx;
                    let q3 = rot.x_axis * xn + row_base + t * problem.disps[base + p];
                    if q3.z <= config.min_depth_ratio {
                        continue;
                    }
                    let uv = uv_of(kin, q3);
                    if !uv.is_finite() {
                        continue;
                    }
                    let r = [problem.targets[off] - uv.x, problem.targets[off + 1] - uv.y];
                    sum += robust(wt[0] * r[0] * r[0] + wt[1] * r[1] * r[1], config.huber_px).1;
                }
            }
            sum
        })
        .collect::<Vec<f64>>()
        .iter()
        .sum();
    reproj + sensor_cost(problem)
}

/// `α Σ (d − d_sensor)²` over valid, unmasked sensor pixels (0 without a sensor).
pub fn sensor_cost(problem: &DbaProblem) -> f64 {
    let Some(s) = &problem.sensor else {
        return 0.0;
    };
    (0..problem.disps.len())
        .filter(|&k| s.is_valid(k) && problem.pixel_valid(k))
        .map(|k| {
            let d = problem.disps[k] - s.disps[k];
            s.alpha * d * d
        })
        .sum()
}
