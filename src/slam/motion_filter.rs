//! The motion filter (DROID-SLAM §3.4): a tracked frame becomes a keyframe when the mean
//! optical flow it induces on the newest keyframe's pixels exceeds `filter.thresh_px` (grid
//! pixels). The flow is measured at the tracked pose ([`mean_flow`]), from the keyframe's
//! reprojection into the frame.

/// The mean distance (grid px) that the valid pixels of a `gw x gh` grid moved to their
/// reprojections `coords` `[H, W, 2]`; 0 when none is valid.
pub fn mean_flow(gw: usize, gh: usize, coords: &[f32], valid: &[bool]) -> f64 {
    let mut sum = 0.0;
    let mut n = 0usize;
    for y in 0..gh {
        for x in 0..gw {
            let k = y * gw + x;
            if valid[k] {
                let dx = coords[2 * k] as f64 - x as f64;
                let dy = coords[2 * k + 1] as f64 - y as f64;
                sum += (dx * dx + dy * dy).sqrt();
                n += 1;
            }
        }
    }
    if n > 0 { sum / n as f64 } else { 0.0 }
}

/// Whether a frame tracked with mean flow `flow_px` (and not lost) becomes a keyframe.
pub fn is_keyframe(thresh_px: f64, lost: bool, flow_px: f64) -> bool {
    !lost && flow_px > thresh_px
}
