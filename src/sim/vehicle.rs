//! The ground-vehicle path of the street scene ([`super::SimPath::Vehicle`]): an
//! Ackermann-feasible closed loop driven at constant speed, and the camera mounted on it.
//!
//! # Planar frame
//! The vehicle state lives in a planar world frame whose origin and axes are the vehicle's pose
//! at `t = 0`: x forward, y left, z up (θ counter-clockwise seen from above). The sim world is
//! y-down (x right, y down, z forward at the first camera's heading); a planar point
//! `(x, y, z)` is the sim point `(−y, −z, x)` ([`WORLD_FROM_PLANAR`]): the road is the plane
//! sim `y = 0`, the start heading is sim +z and the loop turns left (towards sim −x).
//!
//! # Path
//! Curvature is a continuous, piecewise-linear function of arc length `s`: four identical
//! left corners, each a clothoid ramping `κ` from 0 to `1/R` over [`CLOTHOID_LENGTH_M`], an arc
//! of radius `R` = [`CORNER_RADIUS_M`], and a clothoid back to 0, joined by straights of
//! [`LONG_STRAIGHT_M`] and [`SHORT_STRAIGHT_M`] (long, short, long, short). The lap starts in
//! the middle of a long straight. Each corner turns by exactly π/2, and by the four-fold
//! symmetry the displacements cancel: the loop closes in position and heading (the numerical
//! closure error is ~1e-13 m). Heading is `θ(s) = ∫κ`, position `∫(cos θ, sin θ)` by
//! composite Gauss–Legendre quadrature (exact to rounding: θ is at most quadratic in `s`).
//!
//! The speed is constant, `v` = [`VEHICLE_SPEED_M_PER_SEC`], so `s = v t`, the yaw rate is
//! `ω = v κ` (continuous, at most `v / R`) and the lateral acceleration at most `v² / R`. The
//! path is periodic with period [`vehicle_lap_secs`]: the pose at `t + lap` is the pose at `t`
//! (the state's θ is unwrapped and gains 2π per lap).
//!
//! # Vehicle and camera
//! Vehicle frame: x forward, y left, z up, origin on the road under the middle of the rear
//! axle (the point whose velocity is along the heading: zero lateral velocity, the Ackermann
//! constraint). The camera ([`VEHICLE_FROM_CAM`]) is [`CAMERA_FORWARD_M`] ahead of it at
//! [`CAMERA_HEIGHT_M`], looking forward, pitched down by [`CAMERA_PITCH_DEG`]. The sim pose of
//! the camera is `world_from_cam(t) = world_from_vehicle(t) · VEHICLE_FROM_CAM`.

use crate::geometry::{Se3, So3};
use glam::{DQuat, DVec2, DVec3};
use std::f64::consts::{FRAC_PI_2, TAU};
use std::sync::OnceLock;

/// Constant vehicle speed (m/s): 23 cm per frame at 30 fps.
pub const VEHICLE_SPEED_M_PER_SEC: f64 = 7.0;
/// Radius of the circular part of each corner (metres).
pub const CORNER_RADIUS_M: f64 = 10.0;
/// Length of each clothoid ramp (metres): curvature goes linearly between 0 and `1/R`.
pub const CLOTHOID_LENGTH_M: f64 = 5.0;
/// Length of the two long straights (metres); the lap starts in the middle of one.
pub const LONG_STRAIGHT_M: f64 = 30.0;
/// Length of the two short straights (metres).
pub const SHORT_STRAIGHT_M: f64 = 12.0;
/// Height of the camera centre above the road (metres).
pub const CAMERA_HEIGHT_M: f64 = 1.5;
/// Distance of the camera centre ahead of the rear axle (metres).
pub const CAMERA_FORWARD_M: f64 = 1.2;
/// Downward pitch of the camera's optical axis (degrees); [`VEHICLE_FROM_CAM`] holds its
/// rotation.
pub const CAMERA_PITCH_DEG: f64 = 4.0;
/// Seconds past one lap in the demo's default frame count ([`vehicle_default_frames`]), so
/// the loop closes and the start is revisited.
pub const VEHICLE_EXTRA_SECS: f64 = 1.5;

/// `vehicle_from_cam`: the camera's mounting on the vehicle (vehicle frame x forward, y left,
/// z up; camera x right, y down, z forward). The camera centre is at
/// `(`[`CAMERA_FORWARD_M`]`, 0, `[`CAMERA_HEIGHT_M`]`)`; its axes are
/// `z_c = (cos φ, 0, −sin φ)`, `x_c = (0, −1, 0)`, `y_c = z_c × x_c = (−sin φ, 0, −cos φ)`
/// with `φ` = [`CAMERA_PITCH_DEG`] (the quaternion is that matrix's, to rounding).
pub const VEHICLE_FROM_CAM: Se3 = Se3 {
    rotation: So3::from_unit_xyzw([
        -0.517_145_161_860_798_3,
        0.517_145_161_860_798_3,
        -0.482_245_665_158_297_4,
        0.482_245_665_158_297_4,
    ]),
    translation: DVec3::new(CAMERA_FORWARD_M, 0.0, CAMERA_HEIGHT_M),
};

/// `world_from_planar`: the planar frame (x forward, y left, z up at the start) in the y-down
/// sim world: planar `(x, y, z)` is sim `(−y, −z, x)`.
pub const WORLD_FROM_PLANAR: Se3 = Se3 {
    rotation: So3::from_unit_xyzw([0.5, -0.5, 0.5, 0.5]),
    translation: DVec3::ZERO,
};

/// The exact planar state of the vehicle (planar frame, see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleState {
    /// Position of the vehicle origin along the start heading (metres).
    pub x: f64,
    /// Position of the vehicle origin to the left of the start heading (metres).
    pub y: f64,
    /// Heading, radians, counter-clockwise from planar x; unwrapped (2π more per lap).
    pub theta: f64,
    /// Speed along the heading (m/s); the lateral velocity is zero.
    pub v: f64,
    /// Yaw rate `dθ/dt = v κ` (rad/s).
    pub omega: f64,
    /// Path curvature `κ` (1/m, positive turning left).
    pub kappa: f64,
}

/// One piece of the loop: curvature linear in the arc length from `k0` to `k1`.
#[derive(Clone, Copy, Debug)]
struct Segment {
    /// Arc length at the start (metres).
    s0: f64,
    /// Length (metres).
    len: f64,
    /// Curvature at the start and the end (1/m).
    k0: f64,
    k1: f64,
    /// Position and heading at the start.
    p0: DVec2,
    th0: f64,
}

/// Gauss–Legendre nodes on `[−1, 1]` (8 points) and their weights.
const GL_NODES: [f64; 4] = [
    0.183_434_642_495_649_8,
    0.525_532_409_916_329,
    0.796_666_477_413_626_7,
    0.960_289_856_497_536_3,
];
const GL_WEIGHTS: [f64; 4] = [
    0.362_683_783_378_362,
    0.313_706_645_877_887_3,
    0.222_381_034_453_374_5,
    0.101_228_536_290_376_3,
];
/// Longest sub-interval of the composite quadrature (metres).
const GL_STEP_M: f64 = 2.0;

impl Segment {
    fn kappa(&self, ds: f64) -> f64 {
        self.k0 + (self.k1 - self.k0) * (ds / self.len)
    }

    fn heading(&self, ds: f64) -> f64 {
        self.th0 + self.k0 * ds + 0.5 * (self.k1 - self.k0) * ds * ds / self.len
    }

    /// Position after `ds` metres along the segment.
    fn position(&self, ds: f64) -> DVec2 {
        let pieces = (ds / GL_STEP_M).ceil().max(1.0);
        let h = ds / pieces;
        let mut acc = DVec2::ZERO;
        for k in 0..pieces as usize {
            let mid = (k as f64 + 0.5) * h;
            for (x, w) in GL_NODES.iter().zip(GL_WEIGHTS) {
                for u in [mid - 0.5 * h * x, mid + 0.5 * h * x] {
                    let (s, c) = self.heading(u).sin_cos();
                    acc += DVec2::new(c, s) * (0.5 * h * w);
                }
            }
        }
        self.p0 + acc
    }
}

/// The loop: its segments in order and its length.
#[derive(Debug)]
struct Loop {
    segments: Vec<Segment>,
    length_m: f64,
}

impl Loop {
    fn build() -> Self {
        let k = 1.0 / CORNER_RADIUS_M;
        let arc = CORNER_RADIUS_M * FRAC_PI_2 - CLOTHOID_LENGTH_M;
        let corner = [
            (CLOTHOID_LENGTH_M, 0.0, k),
            (arc, k, k),
            (CLOTHOID_LENGTH_M, k, 0.0),
        ];
        let mut pieces = vec![(0.5 * LONG_STRAIGHT_M, 0.0, 0.0)];
        for straight in [SHORT_STRAIGHT_M, LONG_STRAIGHT_M, SHORT_STRAIGHT_M] {
            pieces.extend(corner);
            pieces.push((straight, 0.0, 0.0));
        }
        pieces.extend(corner);
        pieces.push((0.5 * LONG_STRAIGHT_M, 0.0, 0.0));
        let mut segments = Vec::with_capacity(pieces.len());
        let (mut s0, mut p0, mut th0) = (0.0, DVec2::ZERO, 0.0f64);
        for (len, k0, k1) in pieces {
            let seg = Segment {
                s0,
                len,
                k0,
                k1,
                p0,
                th0,
            };
            p0 = seg.position(len);
            th0 = seg.heading(len);
            s0 += len;
            segments.push(seg);
        }
        Self {
            segments,
            length_m: s0,
        }
    }

    /// Segment containing arc length `s ∈ [0, length)` and the offset into it.
    fn locate(&self, s: f64) -> (&Segment, f64) {
        let i = self
            .segments
            .partition_point(|seg| seg.s0 <= s)
            .saturating_sub(1);
        let seg = &self.segments[i];
        (seg, (s - seg.s0).clamp(0.0, seg.len))
    }
}

fn the_loop() -> &'static Loop {
    static LOOP: OnceLock<Loop> = OnceLock::new();
    LOOP.get_or_init(Loop::build)
}

/// Length of one lap (metres).
pub fn vehicle_lap_length_m() -> f64 {
    the_loop().length_m
}

/// Duration of one lap (seconds): the period of the path.
pub fn vehicle_lap_secs() -> f64 {
    vehicle_lap_length_m() / VEHICLE_SPEED_M_PER_SEC
}

/// Frames of one lap plus [`VEHICLE_EXTRA_SECS`] at `fps` (the demo's default frame count
/// for the vehicle path); 1 for a non-positive or non-finite `fps`.
pub fn vehicle_default_frames(fps: f64) -> usize {
    if !(fps.is_finite() && fps > 0.0) {
        return 1;
    }
    ((vehicle_lap_secs() + VEHICLE_EXTRA_SECS) * fps).ceil() as usize
}

/// The vehicle's exact planar state at time `t` (seconds; any `t`, periodic in position).
pub fn vehicle_state(t: f64) -> VehicleState {
    let lp = the_loop();
    let s = VEHICLE_SPEED_M_PER_SEC * t;
    let laps = (s / lp.length_m).floor();
    let (seg, ds) = lp.locate(s - laps * lp.length_m);
    let p = seg.position(ds);
    let kappa = seg.kappa(ds);
    VehicleState {
        x: p.x,
        y: p.y,
        theta: seg.heading(ds) + TAU * laps,
        v: VEHICLE_SPEED_M_PER_SEC,
        omega: VEHICLE_SPEED_M_PER_SEC * kappa,
        kappa,
    }
}

/// `world_from_vehicle` at time `t` in the y-down sim world: [`WORLD_FROM_PLANAR`] times the
/// planar pose (translation `(x, y, 0)`, rotation θ about planar z).
pub fn world_from_vehicle(t: f64) -> Se3 {
    let st = vehicle_state(t);
    let planar = Se3::new(
        So3::from_quat(DQuat::from_rotation_z(st.theta)),
        DVec3::new(st.x, st.y, 0.0),
    );
    WORLD_FROM_PLANAR * planar
}

/// `world_from_cam` at time `t`: `world_from_vehicle(t) · VEHICLE_FROM_CAM`.
pub fn world_from_cam(t: f64) -> Se3 {
    world_from_vehicle(t) * VEHICLE_FROM_CAM
}

/// A planar point (x forward, y left, z up at the start) in the sim world: `(−y, −z, x)`.
pub fn planar_to_world(p: DVec3) -> DVec3 {
    DVec3::new(-p.y, -p.z, p.x)
}

/// The rounded rectangle that the loop's centre line follows (planar frame), for the road
/// layout: straights coincide with it exactly; in the corners the clothoid path stays within
/// [`RoadOutline::max_deviation_m`] of it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RoadOutline {
    /// Centre of the rectangle (planar x, y; metres).
    pub centre: DVec2,
    /// Half extents along planar x and y (metres).
    pub half_m: DVec2,
    /// Corner radius (metres): `R` plus the clothoid's shift of the arc.
    pub corner_radius_m: f64,
    /// Bound on the distance between the path and the outline (metres).
    pub max_deviation_m: f64,
}

impl RoadOutline {
    /// Signed distance from a planar point to the outline (negative inside the loop).
    pub fn signed_distance(&self, p: DVec2) -> f64 {
        let q = (p - self.centre).abs() - (self.half_m - self.corner_radius_m);
        q.max(DVec2::ZERO).length() + q.max_element().min(0.0) - self.corner_radius_m
    }

    /// Arc length along the outline from the nearest symmetry axis crossing, folded into one
    /// quadrant (metres, `0..=`[`RoadOutline::quadrant_length_m`]): a coordinate along the
    /// road for markings that are symmetric about both axes.
    pub fn along_m(&self, p: DVec2) -> f64 {
        let d = (p - self.centre).abs();
        let inner = self.half_m - self.corner_radius_m;
        let q = d - inner;
        if q.x > 0.0 && q.y > 0.0 {
            inner.y + self.corner_radius_m * q.y.atan2(q.x)
        } else if q.x > q.y {
            d.y
        } else {
            inner.y + self.corner_radius_m * FRAC_PI_2 + (inner.x - d.x).max(0.0)
        }
    }

    /// Length of one quadrant of the outline (metres).
    pub fn quadrant_length_m(&self) -> f64 {
        let inner = self.half_m - self.corner_radius_m;
        inner.x + inner.y + self.corner_radius_m * FRAC_PI_2
    }
}

/// The outline of the loop's centre line (computed from the path).
pub fn road_outline() -> RoadOutline {
    let lp = the_loop();
    // Segment 3 ends the first corner; segment 2 is its arc.
    let arc = &lp.segments[2];
    let exit = lp.segments[4].p0;
    let (s, c) = arc.th0.sin_cos();
    let arc_centre = arc.p0 + CORNER_RADIUS_M * DVec2::new(-s, c);
    let corner_radius_m = exit.x - arc_centre.x;
    let half_m = DVec2::new(exit.x, 0.5 * SHORT_STRAIGHT_M + exit.y);
    RoadOutline {
        centre: DVec2::new(0.0, half_m.y),
        half_m,
        corner_radius_m,
        max_deviation_m: corner_radius_m - CORNER_RADIUS_M,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DMat3;

    #[test]
    fn loop_closes_in_position_and_heading() {
        let lp = the_loop();
        // The end of the last segment, integrated (not wrapped), is the start.
        let last = lp.segments.last().unwrap();
        let (end_p, end_th) = (last.position(last.len), last.heading(last.len));
        assert!(end_p.length() < 1e-9, "closure {end_p}");
        assert!((end_th - TAU).abs() < 1e-12, "heading {end_th}");
        let lap = vehicle_lap_length_m();
        assert!((120.0..200.0).contains(&lap), "lap {lap} m");
        // Consecutive segments join (position continuity is by construction; curvature too).
        for w in lp.segments.windows(2) {
            assert_eq!(w[0].k1, w[1].k0);
        }
        assert_eq!(lp.segments[0].k0, lp.segments.last().unwrap().k1);
    }

    /// Finite-difference step (seconds).
    const H: f64 = 1e-5;

    #[test]
    fn path_is_periodic_and_starts_at_the_planar_origin() {
        let lap = vehicle_lap_secs();
        let s0 = vehicle_state(0.0);
        assert_eq!((s0.x, s0.y, s0.theta), (0.0, 0.0, 0.0));
        assert_eq!(world_from_vehicle(0.0), WORLD_FROM_PLANAR);
        for t in [0.0, 1.7, 9.25, 0.5 * lap, lap - 0.01] {
            for k in [1.0, 2.0, -1.0] {
                let a = world_from_cam(t);
                let b = world_from_cam(t + k * lap);
                let e = (a.inverse() * b).log();
                assert!(e.iter().all(|x| x.abs() < 1e-9), "t {t} k {k}: {e:?}");
                let (sa, sb) = (vehicle_state(t), vehicle_state(t + k * lap));
                assert!((sa.x - sb.x).abs() < 1e-9 && (sa.y - sb.y).abs() < 1e-9);
                assert!((sb.theta - sa.theta - k * TAU).abs() < 1e-9);
                assert!((sa.omega - sb.omega).abs() < 1e-9);
            }
        }
        // Continuous across the lap boundary.
        let (a, b) = (world_from_cam(lap - 1e-6), world_from_cam(lap + 1e-6));
        assert!((a.translation - b.translation).length() < 2e-5);
    }

    #[test]
    fn state_is_ackermann_consistent_and_bounded() {
        let lap = vehicle_lap_secs();
        let (mut max_omega, mut min_omega) = (0.0f64, 0.0f64);
        let n = 4000;
        for i in 0..n {
            let t = lap * (i as f64 + 0.123) / n as f64;
            let st = vehicle_state(t);
            let (a, b) = (vehicle_state(t - H), vehicle_state(t + H));
            let vel = DVec2::new(b.x - a.x, b.y - a.y) / (2.0 * H);
            let heading = DVec2::new(st.theta.cos(), st.theta.sin());
            let lateral = vel.perp_dot(heading);
            assert!(lateral.abs() < 1e-6, "t {t}: lateral velocity {lateral}");
            assert!((vel.dot(heading) - st.v).abs() < 1e-6, "t {t}: speed");
            let omega_fd = (b.theta - a.theta) / (2.0 * H);
            assert!(
                (omega_fd - st.omega).abs() < 1e-5,
                "t {t}: ω {omega_fd} {}",
                st.omega
            );
            assert_eq!(st.omega, st.v * st.kappa);
            assert!((5.0..=8.0).contains(&st.v));
            assert!(st.kappa.abs() <= 1.0 / CORNER_RADIUS_M + 1e-12);
            // Curvature is continuous: it changes by at most dκ/ds · ds.
            let dk = (b.kappa - a.kappa).abs();
            let max_dk = 2.0 * H * st.v / (CORNER_RADIUS_M * CLOTHOID_LENGTH_M);
            assert!(dk <= max_dk + 1e-12, "t {t}: κ jumps by {dk}");
            max_omega = max_omega.max(st.omega);
            min_omega = min_omega.min(st.omega);
            // The sim pose agrees: the vehicle origin moves along its own x axis, and the
            // camera stays at its height above the road.
            let (wa, wb) = (world_from_vehicle(t - H), world_from_vehicle(t + H));
            let w = world_from_vehicle(t);
            let vel_w = (wb.translation - wa.translation) / (2.0 * H);
            let vel_v = w.rotation.inverse().act(vel_w);
            assert!(
                vel_v.y.abs() < 1e-6 && vel_v.z.abs() < 1e-9,
                "t {t}: {vel_v}"
            );
            assert!((vel_v.x - st.v).abs() < 1e-6);
            let cam = w * VEHICLE_FROM_CAM;
            assert_eq!(cam, world_from_cam(t));
            assert!((cam.translation.y + CAMERA_HEIGHT_M).abs() < 1e-12);
            // The optical axis points along the heading, pitched down.
            let axis = cam.rotation.act(DVec3::Z);
            let fwd = w.rotation.act(DVec3::X);
            let pitch = axis.dot(fwd).clamp(-1.0, 1.0).acos();
            assert!((pitch - CAMERA_PITCH_DEG.to_radians()).abs() < 1e-9);
            assert!(axis.y > 0.0, "looks down (y is down)");
            // Yaw rate of the sim pose: the rotation rate about the world up axis is ω.
            let dr = (wa.rotation.inverse() * wb.rotation).log() / (2.0 * H);
            assert!((dr.z - st.omega).abs() < 1e-5 && dr.x.abs() < 1e-9 && dr.y.abs() < 1e-9);
        }
        let bound = VEHICLE_SPEED_M_PER_SEC / CORNER_RADIUS_M;
        assert!(
            (max_omega - bound).abs() < 1e-9,
            "ω reaches v/R on the arcs"
        );
        assert!(min_omega >= 0.0, "left turns only");
        assert!(vehicle_default_frames(30.0) as f64 > vehicle_lap_secs() * 30.0);
    }

    #[test]
    fn mounting_constants_match_their_definitions() {
        let phi = CAMERA_PITCH_DEG.to_radians();
        let (s, c) = phi.sin_cos();
        let want = DMat3::from_cols(
            DVec3::new(0.0, -1.0, 0.0),
            DVec3::new(-s, 0.0, -c),
            DVec3::new(c, 0.0, -s),
        );
        let got = VEHICLE_FROM_CAM.rotation.matrix();
        assert!(
            (got - want)
                .abs()
                .to_cols_array()
                .iter()
                .all(|e| *e < 1e-15)
        );
        let q = VEHICLE_FROM_CAM.rotation.quat();
        assert!((q.length_squared() - 1.0).abs() < 1e-15);
        let w = WORLD_FROM_PLANAR;
        for (planar, sim) in [
            (DVec3::X, DVec3::Z),
            (DVec3::Y, DVec3::NEG_X),
            (DVec3::Z, DVec3::NEG_Y),
        ] {
            assert!((w.act(planar) - sim).length() < 1e-15);
            assert!((planar_to_world(planar) - sim).length() < 1e-15);
        }
    }

    #[test]
    fn outline_follows_the_path() {
        let o = road_outline();
        assert!(o.max_deviation_m > 0.0 && o.max_deviation_m < 0.2);
        let n = 2000;
        for i in 0..n {
            let st = vehicle_state(vehicle_lap_secs() * i as f64 / n as f64);
            let d = o.signed_distance(DVec2::new(st.x, st.y));
            assert!(d.abs() <= o.max_deviation_m + 1e-9, "{i}: {d}");
        }
    }
}
