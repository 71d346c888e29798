//! Smooth 6-DoF camera paths: `world_from_cam(t)` as a closed-form function of time.
//!
//! Camera frame: x right, y down, z forward. World frame: the same axes at the identity pose
//! (y down). Each preset is a look-at construction plus sinusoidal wobble:
//!
//! - the eye `e(t)` and the look-at target `g(t)` are sums of sinusoids;
//! - the camera's z axis is `f = (g − e)/|g − e|`, its x axis `x = (f × u)/|f × u|` with
//!   `u = (0, −1, 0)` the world up, its y axis `y = f × x`; the rotation
//!   `world_from_cam = [x y f] · Rz(roll(t))`, `roll(t)` a sinusoid.
//!
//! All terms are smooth (C^∞) and periodic, so the path is defined for any `t` and per-frame
//! motion scales with `1 / fps`. Bounds over all `t` (checked numerically in the tests):
//! linear speed ≤ [`MAX_SPEED_M_PER_SEC`], angular speed ≤ [`MAX_ANGULAR_SPEED_RAD_PER_SEC`], and
//! the eye keeps at least [`MIN_CLEARANCE_M`] from every wall and object of the room.

use crate::geometry::{Se3, So3};
use glam::{DMat3, DVec3};
use std::f64::consts::TAU;

/// Upper bound of the camera's linear speed on every moving preset (m/s): 4 cm per frame at
/// 30 fps.
pub const MAX_SPEED_M_PER_SEC: f64 = 1.2;
/// Upper bound of the camera's angular speed on every moving preset (rad/s): 1.34° per frame
/// at 30 fps.
pub const MAX_ANGULAR_SPEED_RAD_PER_SEC: f64 = 0.7;
/// Lower bound of the eye's distance to every surface on every preset (metres).
pub const MIN_CLEARANCE_M: f64 = 0.5;

/// World up (y is down).
const WORLD_UP: DVec3 = DVec3::new(0.0, -1.0, 0.0);

/// One sinusoid `amplitude · sin(2π t / period + phase)`.
#[derive(Clone, Copy, Debug)]
struct Wave {
    amplitude: f64,
    period_secs: f64,
    phase_rad: f64,
}

impl Wave {
    const fn new(amplitude: f64, period_secs: f64, phase_rad: f64) -> Self {
        Self {
            amplitude,
            period_secs,
            phase_rad,
        }
    }

    fn eval(&self, t: f64) -> f64 {
        self.amplitude * (TAU * t / self.period_secs + self.phase_rad).sin()
    }
}

/// Sum of waves.
fn sum(waves: &[Wave], t: f64) -> f64 {
    waves.iter().map(|w| w.eval(t)).sum()
}

/// Handheld eye: mean position (metres).
const HANDHELD_EYE_MEAN_M: [f64; 3] = [0.0, -0.05, -1.4];
/// Handheld eye wobble per axis.
const HANDHELD_EYE: [&[Wave]; 3] = [
    &[Wave::new(0.55, 7.0, 0.0), Wave::new(0.08, 2.3, 1.3)],
    &[Wave::new(0.15, 4.1, 0.7), Wave::new(0.04, 1.7, 2.9)],
    &[Wave::new(0.35, 8.3, 2.1), Wave::new(0.05, 2.9, 0.4)],
];
/// Handheld look-at target: mean position (metres), on the textured back half of the room.
const HANDHELD_TARGET_MEAN_M: [f64; 3] = [0.0, 0.35, 2.0];
/// Handheld target wobble per axis.
const HANDHELD_TARGET: [&[Wave]; 3] = [
    &[Wave::new(0.9, 6.1, 1.9), Wave::new(0.15, 2.7, 0.2)],
    &[Wave::new(0.3, 5.3, 0.3), Wave::new(0.08, 2.1, 1.1)],
    &[Wave::new(0.4, 9.7, 0.9)],
];
/// Handheld roll (radians).
const HANDHELD_ROLL: &[Wave] = &[Wave::new(0.06, 4.6, 1.1), Wave::new(0.015, 1.9, 0.5)];

/// Orbit: the fixed look-at target (metres), the pedestal sphere region.
const ORBIT_TARGET_M: [f64; 3] = [0.0, 0.45, 1.6];
/// Orbit radius in the xz-plane (metres).
const ORBIT_RADIUS_M: f64 = 2.1;
/// Orbit eye height (y, metres; negative is above the room centre).
const ORBIT_EYE_Y_M: f64 = -0.15;
/// Orbit azimuth swing: `θ(t)`, radians (0 = looking along +z).
const ORBIT_AZIMUTH: &[Wave] = &[Wave::new(0.75, 10.0, 0.0)];
/// Orbit height wobble (metres).
const ORBIT_HEIGHT: &[Wave] = &[Wave::new(0.1, 6.0, 0.5)];
/// Orbit roll (radians).
const ORBIT_ROLL: &[Wave] = &[Wave::new(0.03, 5.0, 0.8)];

/// Look-at rotation `world_from_cam` (x right, y down, z towards `target`), rolled by `roll`.
fn look_at(eye: DVec3, target: DVec3, roll_rad: f64) -> Se3 {
    let f = (target - eye).normalize();
    let x = f.cross(WORLD_UP).normalize();
    let y = f.cross(x);
    let r = DMat3::from_cols(x, y, f) * DMat3::from_rotation_z(roll_rad);
    Se3::new(So3::from_matrix(r), eye)
}

/// The handheld preset at time `t` (seconds).
pub fn handheld(t: f64) -> Se3 {
    let eye = DVec3::from_array(HANDHELD_EYE_MEAN_M)
        + DVec3::new(
            sum(HANDHELD_EYE[0], t),
            sum(HANDHELD_EYE[1], t),
            sum(HANDHELD_EYE[2], t),
        );
    let target = DVec3::from_array(HANDHELD_TARGET_MEAN_M)
        + DVec3::new(
            sum(HANDHELD_TARGET[0], t),
            sum(HANDHELD_TARGET[1], t),
            sum(HANDHELD_TARGET[2], t),
        );
    look_at(eye, target, sum(HANDHELD_ROLL, t))
}

/// The orbit preset at time `t` (seconds): an arc around a fixed target.
pub fn orbit(t: f64) -> Se3 {
    let theta = sum(ORBIT_AZIMUTH, t);
    let target = DVec3::from_array(ORBIT_TARGET_M);
    let eye = DVec3::new(
        target.x - ORBIT_RADIUS_M * theta.sin(),
        ORBIT_EYE_Y_M + sum(ORBIT_HEIGHT, t),
        target.z - ORBIT_RADIUS_M * theta.cos(),
    );
    look_at(eye, target, sum(ORBIT_ROLL, t))
}
