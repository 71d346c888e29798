//! Timestamp association between a reference and an estimated trajectory, exactly as evo's
//! `sync.associate_trajectories` (nearest-time method, evo 1.38).
//!
//! - The trajectory with **fewer** poses is the "short" one (on a tie, the estimate); each of
//!   its stamps is matched to the nearest stamp of the "long" one if they differ by at most
//!   `max_diff_secs`. Every short pose is used at most once; a long pose may be matched by
//!   two short poses (evo does not enforce one-to-one on the long side).
//! - `offset_secs` is added to the **estimate** stamps before matching (evo's `offset_2`):
//!   when the estimate is the short one, `-offset_secs` is added to the reference instead.
//! - Tie rule, for the insertion index `j` (first long stamp `> s`): the upper neighbour wins
//!   when `ub <= max_diff && ub < lb`, else the lower one when `lb <= max_diff && lb <= ub`,
//!   with `ub = long[j] − s`, `lb = s − long[j−1]`.
//! - Pairs come out ordered by the short trajectory's index, as `(reference, estimate)`.

use crate::Trajectory;

/// evo's default maximum time difference for association, in seconds (`--t_max_diff`).
pub const DEFAULT_MAX_DIFF_SECS: f64 = 0.01;

/// Matches `stamps_1` against `stamps_2 + offset_2`, as evo's `sync.matching_time_indices`.
///
/// Returns the matched indices into `stamps_1` and `stamps_2`, ordered by the first. When
/// `stamps_2` (after the offset) is not sorted, every stamp of `stamps_1` is matched to the
/// first nearest stamp by a linear search, as evo does.
pub fn matching_time_indices(
    stamps_1: &[f64],
    stamps_2: &[f64],
    max_diff_secs: f64,
    offset_2_secs: f64,
) -> (Vec<usize>, Vec<usize>) {
    let mut idx_1 = Vec::new();
    let mut idx_2 = Vec::new();
    let shifted: Vec<f64> = stamps_2.iter().map(|s| s + offset_2_secs).collect();
    let (Some(&first), Some(&last)) = (shifted.first(), shifted.last()) else {
        return (idx_1, idx_2);
    };
    // `np.all(np.diff(stamps_2) >= 0)`: NaN differences count as unsorted.
    let sorted = shifted.windows(2).all(|w| w[1] - w[0] >= 0.0);
    if !sorted {
        for (i1, &s1) in stamps_1.iter().enumerate() {
            let mut best = 0;
            let mut best_diff = f64::INFINITY;
            for (i2, &s2) in shifted.iter().enumerate() {
                let d = (s2 - s1).abs();
                if d < best_diff {
                    best = i2;
                    best_diff = d;
                }
            }
            if best_diff <= max_diff_secs {
                idx_1.push(i1);
                idx_2.push(best);
            }
        }
        return (idx_1, idx_2);
    }

    for (i1, &s1) in stamps_1.iter().enumerate() {
        if s1 < first - max_diff_secs || s1 > last + max_diff_secs {
            continue;
        }
        // `np.searchsorted(stamps_2, s1, side="right")`, clamped to the last index.
        let insert = shifted.partition_point(|&s2| s2 <= s1);
        let j = insert.min(shifted.len() - 1);
        let diff_ub = shifted[j] - s1;
        let diff_lb = if j > 0 {
            s1 - shifted[j - 1]
        } else {
            f64::INFINITY
        };
        let best = if diff_ub <= max_diff_secs && diff_ub < diff_lb {
            j
        } else if diff_lb <= max_diff_secs && diff_lb <= diff_ub {
            j - 1
        } else {
            continue;
        };
        idx_1.push(i1);
        idx_2.push(best);
    }
    (idx_1, idx_2)
}

/// Associates `reference` and `estimate` poses by timestamp, as evo's
/// `associate_trajectories(reference, estimate, max_diff, offset_2)` (see the module docs).
///
/// Returns `(reference_index, estimate_index)` pairs; empty when nothing matches.
pub fn associate(
    reference: &Trajectory,
    estimate: &Trajectory,
    max_diff_secs: f64,
    offset_secs: f64,
) -> Vec<(usize, usize)> {
    let estimate_longer = estimate.len() > reference.len();
    if estimate_longer {
        let (r, e) = matching_time_indices(
            &reference.stamps_secs,
            &estimate.stamps_secs,
            max_diff_secs,
            offset_secs,
        );
        r.into_iter().zip(e).collect()
    } else {
        let (e, r) = matching_time_indices(
            &estimate.stamps_secs,
            &reference.stamps_secs,
            max_diff_secs,
            -offset_secs,
        );
        r.into_iter().zip(e).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Se3;

    fn traj(stamps: &[f64]) -> Trajectory {
        Trajectory {
            stamps_secs: stamps.to_vec(),
            world_from_cam: vec![Se3::IDENTITY; stamps.len()],
        }
    }

    #[test]
    fn nearest_within_max_diff() {
        let reference = traj(&[0.0, 0.1, 0.2, 0.3, 0.4]);
        let estimate = traj(&[0.004, 0.098, 0.35, 0.409]);
        let pairs = associate(&reference, &estimate, 0.01, 0.0);
        assert_eq!(pairs, vec![(0, 0), (1, 1), (4, 3)]);
    }

    #[test]
    fn tie_prefers_lower_neighbour() {
        // Integers make the tie exact: 5 is 1 from both 4 and 6; evo takes the lower one.
        let (a, b) = matching_time_indices(&[5.0], &[4.0, 6.0], 1.0, 0.0);
        assert_eq!((a, b), (vec![0], vec![0]));
    }

    #[test]
    fn long_side_may_repeat() {
        let reference = traj(&[0.0, 1.0, 2.0]);
        let estimate = traj(&[0.995, 1.004]);
        let pairs = associate(&reference, &estimate, 0.01, 0.0);
        assert_eq!(pairs, vec![(1, 0), (1, 1)]);
    }

    #[test]
    fn offset_applies_to_estimate() {
        let reference = traj(&[0.0, 1.0, 2.0]);
        let estimate = traj(&[10.0, 11.0, 12.0, 13.0]);
        // Estimate longer: its stamps are shifted by the offset.
        let pairs = associate(&reference, &estimate, 0.01, -10.0);
        assert_eq!(pairs, vec![(0, 0), (1, 1), (2, 2)]);
        // Estimate shorter: the reference is shifted by -offset instead, same pairs.
        let short = traj(&[10.0, 11.0]);
        assert_eq!(
            associate(&reference, &short, 0.01, -10.0),
            vec![(0, 0), (1, 1)]
        );
        assert!(associate(&reference, &short, 0.01, 0.0).is_empty());
    }

    #[test]
    fn unsorted_falls_back_to_linear_search() {
        let (a, b) = matching_time_indices(&[1.0, 2.0], &[2.001, 0.999, 5.0], 0.01, 0.0);
        assert_eq!((a, b), (vec![0, 1], vec![1, 0]));
    }
}
