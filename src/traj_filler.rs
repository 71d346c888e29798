//! Poses for every input frame from the keyframe poses (DROID-SLAM's trajectory filler).
//!
//! # What DROID-SLAM does, and what this is
//! DROID-SLAM's filler initialises each non-keyframe by interpolating between the keyframes
//! around it and then refines it with **motion-only bundle adjustment** against those
//! keyframes (flow from the update operator, depths fixed). densa will do the same once the
//! BA module lands; this module is the interpolation fallback, and also accepts relative poses
//! measured by tracking.
//!
//! # Rules (poses `world_from_cam`, stamps in seconds)
//! - A frame within [`STAMP_MATCH_TOL_SECS`] of a keyframe gets that keyframe's pose.
//! - Between keyframes `a` and `b` (`t_a < t < t_b`), interpolation on SE(3) in the tangent
//!   space of the relative motion:
//!   `world_from_cam = world_from_a · Exp(s · Log(a_from_b))`, `s = (t − t_a)/(t_b − t_a)`,
//!   `a_from_b = world_from_a⁻¹ · world_from_b`. This equals DROID's
//!   `G = Exp(s · Log(G_b G_a⁻¹)) · G_a` on `cam_from_world` poses `G`, and is exact for a
//!   constant-velocity (constant body twist) motion.
//! - Before the first or after the last keyframe: the frame's measured relative pose when given
//!   (`world_from_kf · kf_from_cam`, anchored at the keyframe it names), else the nearest
//!   keyframe's pose held constant. Inside the keyframe span interpolation is used and a
//!   measured pose is ignored; [`FilledPose::source`] reports which rule gave each pose.
//!
//! Keyframe stamps must be strictly increasing and frame stamps non-decreasing, all finite.

use crate::geometry::Se3;

/// A frame stamp within this of a keyframe stamp counts as that keyframe (seconds).
pub const STAMP_MATCH_TOL_SECS: f64 = 1e-6;

/// Errors of the trajectory filler.
#[derive(Debug, thiserror::Error)]
pub enum FillerError {
    /// No keyframes to fill from.
    #[error("trajectory filler needs at least one keyframe")]
    NoKeyframes,
    /// Stamps out of order or not finite.
    #[error("{what} stamp {index} is {got}: expected a finite value {expected}")]
    Stamps {
        /// `keyframe` or `frame`.
        what: &'static str,
        /// Position in the input.
        index: usize,
        /// What was expected.
        expected: &'static str,
        /// The stamp given (and its predecessor).
        got: String,
    },
    /// A measured pose names a keyframe that does not exist.
    #[error("frame {frame}: measured pose anchored at keyframe {keyframe}, but only {len} exist")]
    BadAnchor {
        /// Frame position.
        frame: usize,
        /// The keyframe named.
        keyframe: usize,
        /// Number of keyframes.
        len: usize,
    },
}

/// A keyframe's stamp and optimised pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyframePose {
    /// Timestamp, seconds.
    pub tstamp_secs: f64,
    /// Pose.
    pub world_from_cam: Se3,
}

/// A pose measured by tracking, relative to a keyframe.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MeasuredPose {
    /// Index of the keyframe the measurement is relative to.
    pub keyframe: usize,
    /// The frame's pose in that keyframe.
    pub kf_from_cam: Se3,
}

/// A frame to give a pose to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameStamp {
    /// Timestamp, seconds.
    pub tstamp_secs: f64,
    /// Optional measured relative pose (used outside the keyframe span).
    pub measured: Option<MeasuredPose>,
}

/// Which rule gave a pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FillSource {
    /// The frame is keyframe `k`.
    Keyframe(usize),
    /// Interpolated between keyframes `a` and `a + 1` at fraction `s`.
    Interpolated {
        /// The earlier keyframe.
        a: usize,
        /// Fraction in `(0, 1)`.
        s: f64,
    },
    /// Measured relative to keyframe `k`.
    Measured(usize),
    /// Held at the nearest keyframe `k`.
    Held(usize),
}

/// A filled pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FilledPose {
    /// Timestamp, seconds.
    pub tstamp_secs: f64,
    /// Pose.
    pub world_from_cam: Se3,
    /// The rule used.
    pub source: FillSource,
}

/// Interpolation on SE(3): `world_from_a · Exp(s · Log(world_from_a⁻¹ · world_from_b))`.
pub fn interpolate(world_from_a: &Se3, world_from_b: &Se3, s: f64) -> Se3 {
    let a_from_b = world_from_a.inverse() * *world_from_b;
    let xi = a_from_b.log().map(|v| v * s);
    *world_from_a * Se3::exp(&xi)
}

fn check_stamps(
    what: &'static str,
    stamps: impl Iterator<Item = f64>,
    strict: bool,
) -> Result<(), FillerError> {
    let mut prev: Option<f64> = None;
    for (index, t) in stamps.enumerate() {
        let ordered = prev.is_none_or(|p| if strict { t > p } else { t >= p });
        if !t.is_finite() || !ordered {
            return Err(FillerError::Stamps {
                what,
                index,
                expected: if strict {
                    "greater than the previous one"
                } else {
                    "not less than the previous one"
                },
                got: match prev {
                    Some(p) => format!("{t} after {p}"),
                    None => t.to_string(),
                },
            });
        }
        prev = Some(t);
    }
    Ok(())
}

/// Poses for `frames` from `keyframes` (see the module docs for the rules).
pub fn fill_trajectory(
    keyframes: &[KeyframePose],
    frames: &[FrameStamp],
) -> Result<Vec<FilledPose>, FillerError> {
    let (Some(first), Some(last)) = (keyframes.first(), keyframes.last()) else {
        return Err(FillerError::NoKeyframes);
    };
    check_stamps("keyframe", keyframes.iter().map(|k| k.tstamp_secs), true)?;
    check_stamps("frame", frames.iter().map(|f| f.tstamp_secs), false)?;
    let n = keyframes.len();
    let mut out = Vec::with_capacity(frames.len());
    for (fi, f) in frames.iter().enumerate() {
        let t = f.tstamp_secs;
        // First keyframe with stamp >= t − tol.
        let b = keyframes.partition_point(|k| k.tstamp_secs < t - STAMP_MATCH_TOL_SECS);
        let (pose, source) =
            if b < n && (keyframes[b].tstamp_secs - t).abs() <= STAMP_MATCH_TOL_SECS {
                (keyframes[b].world_from_cam, FillSource::Keyframe(b))
            } else if b > 0 && b < n {
                let (ka, kb) = (&keyframes[b - 1], &keyframes[b]);
                let s = (t - ka.tstamp_secs) / (kb.tstamp_secs - ka.tstamp_secs);
                (
                    interpolate(&ka.world_from_cam, &kb.world_from_cam, s),
                    FillSource::Interpolated { a: b - 1, s },
                )
            } else {
                let nearest = if b == 0 { 0 } else { n - 1 };
                match f.measured {
                    Some(m) if m.keyframe >= n => {
                        return Err(FillerError::BadAnchor {
                            frame: fi,
                            keyframe: m.keyframe,
                            len: n,
                        });
                    }
                    Some(m) => (
                        keyframes[m.keyframe].world_from_cam * m.kf_from_cam,
                        FillSource::Measured(m.keyframe),
                    ),
                    None => {
                        let k = if b == 0 { first } else { last };
                        (k.world_from_cam, FillSource::Held(nearest))
                    }
                }
            };
        out.push(FilledPose {
            tstamp_secs: t,
            world_from_cam: pose,
            source,
        });
    }
    Ok(out)
}
