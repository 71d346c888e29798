//! Plausibility checks of calibration and ground truth, shared by every reader: values that
//! parse but cannot describe a real camera (a focal length of `1e-9` px, a principal point far
//! outside the image, a zero baseline, a pose whose rotation is not a rotation) are errors
//! naming the file and the field, instead of a run that finishes with a wrong answer.
//!
//! - **Focal lengths** `fx`, `fy`: finite and within [`MIN_FOCAL_PER_SIDE`] to
//!   [`MAX_FOCAL_PER_SIDE`] times the image's longer side `L` (a pinhole field of view across
//!   `L` of about 169° down to 0.6°).
//! - **Principal point** `(cx, cy)`: finite and within one image size of the image
//!   ([`PRINCIPAL_POINT_MARGIN`]): `−w ≤ cx ≤ 2w`, `−h ≤ cy ≤ 2h`.
//! - **Stereo baseline**: finite and positive (the right camera on the left camera's +x).
//! - **Rotations** (ground-truth poses, rigid transforms): `RᵀR = I` within
//!   [`ROTATION_TOLERANCE`] (largest entry) and `det R > 0`.

use super::DatasetError;
use crate::geometry::Intrinsics;
use std::path::Path;

/// Smallest focal length, as a fraction of the image's longer side (a field of view of about
/// 169° across it).
pub const MIN_FOCAL_PER_SIDE: f64 = 0.05;
/// Largest focal length, as a multiple of the image's longer side (a field of view of about
/// 0.6° across it).
pub const MAX_FOCAL_PER_SIDE: f64 = 100.0;
/// How far outside the image the principal point may lie, in image sizes.
pub const PRINCIPAL_POINT_MARGIN: f64 = 1.0;
/// Largest entry of `RᵀR − I` accepted for a rotation matrix read from a file (files print
/// about six significant digits, far inside this).
pub const ROTATION_TOLERANCE: f64 = 1e-3;

fn calibration(path: &Path, message: String) -> DatasetError {
    DatasetError::Calibration {
        path: path.to_path_buf(),
        message,
    }
}

/// Checks that `k`, read from `field` of `path`, can be the pinhole calibration of a
/// `size = (w, h)` image (module docs).
pub fn check_intrinsics(
    path: &Path,
    field: &str,
    k: &Intrinsics,
    size: (u32, u32),
) -> Result<(), DatasetError> {
    let (w, h) = (f64::from(size.0), f64::from(size.1));
    let longer = w.max(h);
    let (lo, hi) = (MIN_FOCAL_PER_SIDE * longer, MAX_FOCAL_PER_SIDE * longer);
    for (name, f) in [("fx", k.fx), ("fy", k.fy)] {
        if !(f.is_finite() && f >= lo && f <= hi) {
            return Err(calibration(
                path,
                format!(
                    "{field}: {name} = {f} px is implausible for a {}x{} image: expected \
                     {lo:.1} to {hi:.0} px (a field of view between 169° and 0.6°)",
                    size.0, size.1
                ),
            ));
        }
    }
    let m = PRINCIPAL_POINT_MARGIN;
    for (name, c, side) in [("cx", k.cx, w), ("cy", k.cy, h)] {
        if !(c.is_finite() && c >= -m * side && c <= (1.0 + m) * side) {
            return Err(calibration(
                path,
                format!(
                    "{field}: {name} = {c} px is implausible for a {}x{} image: expected the \
                     principal point within one image size of the image ({:.0} to {:.0} px)",
                    size.0,
                    size.1,
                    -m * side,
                    (1.0 + m) * side
                ),
            ));
        }
    }
    Ok(())
}

/// Checks a stereo baseline read from `field` of `path`: finite and positive.
pub fn check_baseline(path: &Path, field: &str, baseline_m: f64) -> Result<(), DatasetError> {
    if baseline_m.is_finite() && baseline_m > 0.0 {
        Ok(())
    } else {
        Err(calibration(
            path,
            format!(
                "{field}: stereo baseline {baseline_m} m: expected a finite positive baseline \
                 (the right camera on the left camera's +x axis)"
            ),
        ))
    }
}

/// What is wrong with `r` (rows of a 3x3 matrix) as a rotation, `None` when it is one within
/// [`ROTATION_TOLERANCE`].
pub fn rotation_defect(r: [[f64; 3]; 3]) -> Option<String> {
    let mut err = 0.0f64;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            let expected = if i == j { 1.0 } else { 0.0 };
            err = err.max((dot - expected).abs());
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    if !err.is_finite() || err > ROTATION_TOLERANCE {
        Some(format!(
            "the rotation is not orthonormal (largest entry of RᵀR − I: {err:.3e}, tolerance \
             {ROTATION_TOLERANCE:e})"
        ))
    } else if det <= 0.0 {
        Some(format!(
            "the rotation has determinant {det:.6} (a reflection, expected +1)"
        ))
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn implausible_intrinsics_name_the_field_and_the_range() {
        let p = Path::new("calib.txt");
        let ok = Intrinsics::new(718.9, 718.9, 607.2, 185.2);
        assert!(check_intrinsics(p, "P0", &ok, (1241, 376)).is_ok());
        for (k, what) in [
            (Intrinsics { fx: 1e-9, ..ok }, "fx = 0.000000001"),
            (Intrinsics { fy: 1e9, ..ok }, "fy = 1000000000"),
            (Intrinsics { fx: f64::NAN, ..ok }, "fx = NaN"),
            (Intrinsics { cx: 1e7, ..ok }, "cx = 10000000"),
            (Intrinsics { cy: -500.0, ..ok }, "cy = -500"),
        ] {
            let msg = check_intrinsics(p, "P0", &k, (1241, 376))
                .unwrap_err()
                .to_string();
            assert!(
                msg.starts_with("calib.txt: calibration: P0: ") && msg.contains(what),
                "{msg}"
            );
            assert!(msg.contains("1241x376"), "{msg}");
        }
        assert!(check_baseline(p, "P1", 0.54).is_ok());
        for b in [0.0, -0.5, f64::INFINITY, f64::NAN] {
            assert!(check_baseline(p, "P1", b).is_err(), "{b}");
        }
    }

    #[test]
    fn rotations_must_be_orthonormal_with_positive_determinant() {
        let c = 0.6f64;
        let s = 0.8f64;
        assert_eq!(
            rotation_defect([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
            None
        );
        assert_eq!(
            rotation_defect([[1.0, 1e-6, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
            None
        );
        assert!(
            rotation_defect([[0.0; 3]; 3])
                .unwrap()
                .contains("orthonormal")
        );
        assert!(
            rotation_defect([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
                .unwrap()
                .contains("orthonormal")
        );
        assert!(
            rotation_defect([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
                .unwrap()
                .contains("determinant")
        );
    }
}
