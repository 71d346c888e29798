//! Depth initialisation of a new keyframe (DROID-SLAM §3.4 initialises a keyframe's depth from
//! its predecessor's): where the sensor (RGB-D) or the depth prior (prior mode) measured a
//! cell, its inverse depth; elsewhere the previous keyframe's depths splatted into the new
//! pose (nearest cell, nearest point wins), the rest their median ([`DEFAULT_DISP`] with no
//! depth at all); stereo keyframes take their own rectified pair's matches
//! ([`super::stereo_init`]). The `known` mask marks the cells that are not filled in.

use super::SlamError;
use super::setup::Setup;
use super::video::{FrameData, KeyframeBuffer};
use crate::geometry::{Se3, transfer};
use crate::io::Frame;
use glam::DVec2;

/// Inverse depth given to pixels without any depth information (1/m).
pub const DEFAULT_DISP: f64 = 0.5;

/// Initial inverse depths of a new keyframe: the sensor's where valid, else the previous
/// keyframe's carried over (its median for the first keyframe without depth); the mask
/// says which cells are not filled in.
pub fn initial_disp(
    setup: &Setup,
    video: &KeyframeBuffer,
    data: &FrameData,
    previous: Option<(usize, Se3)>,
) -> (Vec<f64>, Vec<bool>) {
    let mut disp = match previous {
        Some((r, pose)) => splat_disp(setup, video, r, pose, |_| true),
        None => vec![0.0f64; setup.cells()],
    };
    let mut known: Vec<bool> = disp.iter().map(|d| *d > 0.0).collect();
    let filled: Vec<f64> = disp.iter().copied().filter(|d| *d > 0.0).collect();
    let median = if filled.is_empty() {
        DEFAULT_DISP
    } else {
        let mut f = filled;
        f.sort_by(f64::total_cmp);
        f[f.len() / 2]
    };
    for d in disp.iter_mut() {
        if *d <= 0.0 {
            *d = median;
        }
    }
    if let Some(sensor) = &data.sensor_disp {
        for ((d, s), k) in disp.iter_mut().zip(sensor).zip(known.iter_mut()) {
            // With a sensor, only measured cells count as known.
            *k = *s > 0.0;
            if *s > 0.0 {
                *d = *s;
            }
        }
    }
    if previous.is_none() && data.sensor_disp.is_none() {
        // The very first keyframe without depth: everything is a guess, but tracking
        // needs pixels, so all of them take part.
        known.iter_mut().for_each(|k| *k = true);
    }
    (disp, known)
}

/// Forward-splats keyframe `r`'s inverse depths at the cells `take(k)` selects into a
/// camera at `pose`: each lands on its nearest cell, the nearest point wins, and cells
/// nothing lands on stay 0.
pub fn splat_disp(
    setup: &Setup,
    video: &KeyframeBuffer,
    r: usize,
    pose: Se3,
    take: impl Fn(usize) -> bool,
) -> Vec<f64> {
    let mut disp = vec![0.0f64; setup.cells()];
    let kf = &video[r];
    let j_from_i = pose * kf.cam_from_world.inverse();
    for y in 0..setup.gh {
        for x in 0..setup.gw {
            let k = y * setup.gw + x;
            if !take(k) {
                continue;
            }
            let q = transfer(
                &setup.grid_k,
                &j_from_i,
                DVec2::new(x as f64, y as f64),
                kf.disp[k],
            );
            if q.z <= 0.0 {
                continue;
            }
            let uv = setup.grid_k.proj(q.truncate(), None);
            let (u, v) = (uv.x.round(), uv.y.round());
            if u < 0.0 || v < 0.0 || u >= setup.gw as f64 || v >= setup.gh as f64 {
                continue;
            }
            let c = v as usize * setup.gw + u as usize;
            disp[c] = disp[c].max(q.w / q.z);
        }
    }
    disp
}

/// Keyframe `r`'s inverse depths at its known cells (measured or BA-estimated, never the
/// filled-in guesses; with a depth map, only the cells it covers, as BA refined them)
/// reprojected into a frame at `pose` (nearest cell, nearest point wins); the mask says
/// which cells received one.
pub fn carried_disp(
    setup: &Setup,
    video: &KeyframeBuffer,
    r: usize,
    pose: Se3,
) -> (Vec<f64>, Vec<bool>) {
    let kf = &video[r];
    let covered = |k: usize| kf.data.sensor_disp.as_ref().is_none_or(|s| s[k] > 0.0);
    let disp = splat_disp(setup, video, r, pose, |k| {
        kf.known[k] && covered(k) && kf.disp[k] > 0.0
    });
    let known = disp.iter().map(|d| *d > 0.0).collect();
    (disp, known)
}

/// Stereo: the keyframe's own rectified pair gives starting depths
/// ([`super::stereo_init`]): every matched cell of the first keyframe, the cells not carried over
/// for later ones.
pub fn stereo_start(
    setup: &Setup,
    data: &FrameData,
    disp: &mut [f64],
    known: &mut [bool],
    first: bool,
) {
    let (Some(rig), Some((_, right))) = (setup.rig, data.right.as_ref()) else {
        return;
    };
    let baseline_m = -rig.translation.x;
    let stereo = super::stereo_init::stereo_disp(
        &data.features,
        right,
        setup.grid_k.fx,
        baseline_m,
        &super::stereo_init::StereoInitConfig::default(),
    );
    let set = super::stereo_init::apply((&stereo.0, &stereo.1), disp, known, first);
    tracing::debug!(cells = set, first, "stereo initialisation");
}

/// The prior's metric depth for `frame` as grid inverse depths; `ba` are the BA depths
/// carried into it (`disp`, `known`).
pub fn prior_disp(
    setup: &Setup,
    prior: &mut crate::prior::DepthPrior,
    frame: &Frame,
    ba: Option<(&[f64], &[bool])>,
) -> Result<Vec<f64>, SlamError> {
    let (width, height, stride) = (setup.gw, setup.gh, setup.stride);
    let est = prior.estimate(
        frame,
        ba.map(|(disp, known)| crate::prior::BaDepths {
            width,
            height,
            stride,
            disp,
            known,
        }),
    )?;
    tracing::debug!(frame = frame.index, record = ?est.record, "depth prior");
    Ok(super::prep::grid_disp(&est.depth, stride, width, height))
}
