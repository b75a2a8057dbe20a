//! KITTI odometry devkit metrics (`evaluate_odometry.cpp` of the KITTI odometry benchmark), the
//! t_rel / r_rel numbers of the ORB-SLAM2 paper's tables.
//!
//! With the ground-truth path length `d(i) = Σ_{k≤i} ‖t(Q_k) − t(Q_{k−1})‖`, for every first frame
//! `f = 0, 10, 20, …` ([`KITTI_STEP_SIZE`]) and every segment length `L ∈ {100, …, 800}` m
//! ([`KITTI_SEGMENT_LENGTHS`]), the last frame `l` is the first with `d(l) > d(f) + L`
//! (segments that run past the end are skipped). The segment error is
//! `E = (P_f⁻¹ P_l)⁻¹ (Q_f⁻¹ Q_l)` (general 4x4 inverses, as the devkit), with `t_err = ‖t(E)‖ / L` and
//! `r_err = acos(clamp((tr R(E) − 1)/2, −1, 1)) / L` (the devkit's formula).
//! Reported: `t_rel = 100 · mean(t_err)` in % and `r_rel = 100 · mean(r_err)` in degrees per
//! 100 m, averaged over all segments of all lengths (the devkit's overall average).

use crate::{EvalError, Result};
use serde::Serialize;
use ssp_geometry::{Mat4, Se3, Vec3};

/// Segment lengths of the KITTI odometry benchmark (metres).
pub const KITTI_SEGMENT_LENGTHS: [f64; 8] =
    [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0];
/// The devkit evaluates a segment start every 10 frames.
pub const KITTI_STEP_SIZE: usize = 10;

/// KITTI devkit odometry metrics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct KittiMetrics {
    /// Mean translational error, in % of the segment length.
    pub t_rel: f64,
    /// Mean rotational error, in degrees per 100 m.
    pub r_rel: f64,
    /// Number of evaluated segments.
    pub segments: usize,
}

/// General 4x4 inverse, as the devkit's `Matrix::inv` (not the rigid-body transpose formula:
/// file rotations are not exactly orthonormal and `acos` near 1 amplifies the difference).
fn inv(p: &Se3, index: usize) -> Result<Mat4> {
    p.to_matrix()
        .try_inverse()
        .ok_or_else(|| EvalError::Invalid(format!("pose {index} is singular")))
}

/// KITTI devkit t_rel / r_rel of `estimate` against `reference` (same length, by index).
pub fn kitti_odometry(reference: &[Se3], estimate: &[Se3]) -> Result<KittiMetrics> {
    if reference.len() != estimate.len() {
        return Err(EvalError::Mismatch(format!(
            "KITTI metrics need one estimated pose per ground-truth pose: {} vs {}",
            reference.len(),
            estimate.len()
        )));
    }
    for (index, p) in reference.iter().chain(estimate).enumerate() {
        if !p
            .rotation
            .iter()
            .chain(p.translation.iter())
            .all(|v| v.is_finite())
        {
            return Err(EvalError::NonFinite {
                what: "pose",
                index: index % reference.len().max(1),
            });
        }
    }
    let dist = crate::metrics::accumulated_distances(reference);
    let (mut t_sum, mut r_sum, mut count) = (0.0, 0.0, 0usize);
    for first in (0..reference.len()).step_by(KITTI_STEP_SIZE) {
        for &len in &KITTI_SEGMENT_LENGTHS {
            let Some(last) = (first..dist.len()).find(|&i| dist[i] > dist[first] + len) else {
                continue;
            };
            let dq = inv(&reference[first], first)? * reference[last].to_matrix();
            let dp = inv(&estimate[first], first)? * estimate[last].to_matrix();
            let e = dp.try_inverse().ok_or_else(|| {
                EvalError::Invalid(format!("singular relative pose {first}..{last}"))
            })? * dq;
            let d = 0.5 * (e[(0, 0)] + e[(1, 1)] + e[(2, 2)] - 1.0);
            r_sum += d.clamp(-1.0, 1.0).acos() / len;
            t_sum += Vec3::new(e[(0, 3)], e[(1, 3)], e[(2, 3)]).norm() / len;
            count += 1;
        }
    }
    if count == 0 {
        return Err(EvalError::Invalid(format!(
            "ground truth path is {:.1} m long: no KITTI segment of {} m or more fits",
            dist.last().copied().unwrap_or(0.0),
            KITTI_SEGMENT_LENGTHS[0]
        )));
    }
    let n = count as f64;
    Ok(KittiMetrics {
        t_rel: 100.0 * t_sum / n,
        r_rel: 100.0 * (r_sum / n).to_degrees(),
        segments: count,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use ssp_geometry::{so3, Mat3};

    #[test]
    fn straight_line_with_scale_error() {
        // 1 m per frame along z for 1000 frames; the estimate travels 1.02 m per frame:
        // every segment has t_err = 2 % and no rotation error.
        let gt: Vec<Se3> = (0..1000)
            .map(|i| Se3::new(Mat3::identity(), Vec3::new(0.0, 0.0, i as f64)))
            .collect();
        let est: Vec<Se3> = (0..1000)
            .map(|i| Se3::new(Mat3::identity(), Vec3::new(0.0, 0.0, 1.02 * i as f64)))
            .collect();
        let m = kitti_odometry(&gt, &est).unwrap();
        // Segment (first, L) ends at the first frame with d > d(first) + L, i.e. L + 1 frames on:
        // t_err = 0.02 (L + 1) / L. Average over the segments that fit.
        let mut sum = 0.0;
        let mut n = 0;
        for first in (0..1000).step_by(10) {
            for l in [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0] {
                if first as f64 + l + 1.0 <= 999.0 {
                    sum += 0.02 * (l + 1.0) / l;
                    n += 1;
                }
            }
        }
        assert_eq!(m.segments, n);
        assert!((m.t_rel - 100.0 * sum / n as f64).abs() < 1e-9, "{m:?}");
        assert!(m.r_rel.abs() < 1e-9);
    }

    #[test]
    fn constant_yaw_drift() {
        // The estimate turns by an extra 1e-4 rad per frame about y (gt: straight line).
        let gt: Vec<Se3> = (0..400)
            .map(|i| Se3::new(Mat3::identity(), Vec3::new(0.0, 0.0, i as f64)))
            .collect();
        let est: Vec<Se3> = (0..400)
            .map(|i| {
                Se3::new(
                    so3::exp(&Vec3::new(0.0, 1e-4 * i as f64, 0.0)),
                    Vec3::new(0.0, 0.0, i as f64),
                )
            })
            .collect();
        let m = kitti_odometry(&gt, &est).unwrap();
        // Rotation error over a segment of L m is 1e-4 (L + 1) rad.
        let mut sum = 0.0;
        let mut n = 0;
        for first in (0..400).step_by(10) {
            for l in [100.0, 200.0, 300.0] {
                if first as f64 + l + 1.0 <= 399.0 {
                    sum += 1e-4 * (l + 1.0) / l;
                    n += 1;
                }
            }
        }
        assert!(
            (m.r_rel - 100.0 * (sum / n as f64).to_degrees()).abs() < 1e-9,
            "{m:?}"
        );
    }

    #[test]
    fn short_or_mismatched_is_error() {
        let gt: Vec<Se3> = (0..50)
            .map(|i| Se3::new(Mat3::identity(), Vec3::new(0.0, 0.0, i as f64)))
            .collect();
        assert!(matches!(
            kitti_odometry(&gt, &gt),
            Err(EvalError::Invalid(_))
        ));
        assert!(matches!(
            kitti_odometry(&gt, &gt[..49]),
            Err(EvalError::Mismatch(_))
        ));
    }
}
