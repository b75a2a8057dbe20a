//! Pose-only optimisation for tracking (ORB-SLAM2's `Optimizer::PoseOptimization`).
//!
//! The map points are held fixed and only `T_c_w` is refined: minimise `Σ ρ(rᵢᵀ Ωᵢ rᵢ)` over
//! a left update `exp(δ) T_c_w` by damped Gauss–Newton on the 6x6 normal equations
//! `(Σ Jᵢᵀ wᵢ Ωᵢ Jᵢ + λI) δ = −Σ Jᵢᵀ wᵢ Ωᵢ rᵢ`. As ORB-SLAM2: 4 rounds of 10 iterations; after
//! each round every observation (outliers included) is re-classified by its χ² against 5.991
//! (mono) / 7.815 (stereo); outliers are left out of the next round; the Huber kernel is dropped
//! for the last two rounds.

use super::{linearize, residual, Measurement};
use nalgebra::{Matrix6, Vector6};
use ssp_geometry::{Se3, StereoRig, Vec3};

/// ORB-SLAM2 stops the rounds early when fewer than this many inliers remain.
const MIN_INLIERS_TO_CONTINUE: usize = 10;
/// ORB-SLAM2 needs at least this many correspondences to attempt a pose optimisation.
const MIN_CORRESPONDENCES: usize = 3;
/// Damping added to the 6x6 normal equations, relative to their largest diagonal entry.
const RELATIVE_DAMPING: f64 = 1e-6;
/// An update smaller than this (norm of δ) ends a round early.
const STEP_TOLERANCE: f64 = 1e-10;

/// A fixed 3-D point and its measurement in the frame being optimised.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseObservation {
    /// The map point in the world frame (held fixed).
    pub p_w: Vec3,
    /// The keypoint measurement.
    pub measurement: Measurement,
    /// Scalar information `σ⁻²` of the keypoint's octave.
    pub information: f64,
}

/// Options (defaults = ORB-SLAM2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseOptOptions {
    /// Outlier re-classification rounds.
    pub rounds: usize,
    /// Gauss–Newton iterations per round.
    pub iterations_per_round: usize,
    /// Rounds (from the first) that use the Huber kernel.
    pub robust_rounds: usize,
}

impl Default for PoseOptOptions {
    fn default() -> Self {
        // ORB-SLAM2 PoseOptimization: its[4] = {10,10,10,10}, robust kernel off when it == 2.
        Self {
            rounds: 4,
            iterations_per_round: 10,
            robust_rounds: 2,
        }
    }
}

/// The optimised pose and the inlier classification.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseOptResult {
    /// Refined `T_c_w`.
    pub T_c_w: Se3,
    /// Per observation: inlier after the last round.
    pub inliers: Vec<bool>,
    /// Number of inliers.
    pub num_inliers: usize,
}

/// Refines `T_c_w` against fixed points. With fewer than 3 observations the pose is returned
/// unchanged and every observation flagged an outlier (ORB-SLAM2 returns 0 inliers).
pub fn optimize_pose(
    rig: &StereoRig,
    T_c_w: &Se3,
    observations: &[PoseObservation],
    options: &PoseOptOptions,
) -> PoseOptResult {
    let n = observations.len();
    let mut inliers = vec![true; n];
    let mut pose = *T_c_w;
    if n < MIN_CORRESPONDENCES {
        return PoseOptResult {
            T_c_w: pose,
            inliers: vec![false; n],
            num_inliers: 0,
        };
    }
    for round in 0..options.rounds {
        let robust = round < options.robust_rounds;
        for _ in 0..options.iterations_per_round {
            let mut h = Matrix6::zeros();
            let mut b = Vector6::zeros();
            for (o, _) in observations.iter().zip(&inliers).filter(|(_, &i)| i) {
                let Some(lin) = linearize(rig, &pose, &o.p_w, &o.measurement) else {
                    continue;
                };
                let s = o.information * lin.residual.norm_squared();
                let w = o.information
                    * if robust {
                        o.measurement.huber().weight(s)
                    } else {
                        1.0
                    };
                let wj = lin.j_pose * w;
                h += lin.j_pose.transpose() * wj;
                b += wj.transpose() * lin.residual;
            }
            let max_diag = (0..6).map(|i| h[(i, i)]).fold(0.0_f64, f64::max);
            h += Matrix6::identity() * (RELATIVE_DAMPING * max_diag).max(f64::MIN_POSITIVE);
            let Some(chol) = h.cholesky() else { break };
            let delta = -chol.solve(&b);
            if !delta.iter().all(|v| v.is_finite()) {
                break;
            }
            pose = pose.retract_left(&delta);
            if delta.norm() < STEP_TOLERANCE {
                break;
            }
        }
        // Re-classify every observation, outliers included.
        let mut count = 0;
        for (o, inl) in observations.iter().zip(inliers.iter_mut()) {
            let chi2 = residual(rig, &pose, &o.p_w, &o.measurement)
                .map(|r| o.information * r.norm_squared());
            *inl = chi2.is_some_and(|c| c <= o.measurement.chi2_threshold());
            count += usize::from(*inl);
        }
        if count < MIN_INLIERS_TO_CONTINUE {
            break;
        }
    }
    let num_inliers = inliers.iter().filter(|&&i| i).count();
    PoseOptResult {
        T_c_w: pose,
        inliers,
        num_inliers,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::synthetic::kitti_rig;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use ssp_geometry::Vec2;

    #[test]
    fn recovers_pose_and_flags_outliers() {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let rig = kitti_rig();
        let truth = Se3::exp(&Vector6::new(0.2, -0.1, 1.5, 0.01, 0.03, -0.02));
        let mut obs = Vec::new();
        let mut corrupted = Vec::new();
        while obs.len() < 200 {
            let p_w = Vec3::new(
                rng.random_range(-10.0..10.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(5.0..50.0),
            );
            let p_c = truth.transform_point(&p_w);
            let Some(s) = rig.project_stereo(&p_c) else {
                continue;
            };
            if !rig.left.contains(&Vec2::new(s.x, s.y), 0.0) {
                continue;
            }
            let bad = obs.len() % 10 == 0;
            let off = if bad {
                30.0
            } else {
                rng.random_range(-0.5..0.5)
            };
            let measurement = if obs.len() % 2 == 0 {
                Measurement::Stereo(s + Vec3::new(off, -off, off))
            } else {
                Measurement::Mono(Vec2::new(s.x + off, s.y - off))
            };
            corrupted.push(bad);
            obs.push(PoseObservation {
                p_w,
                measurement,
                information: 1.0,
            });
        }
        let start = truth.retract_left(&Vector6::new(0.3, 0.1, -0.4, 0.02, -0.02, 0.01));
        let res = optimize_pose(&rig, &start, &obs, &PoseOptOptions::default());
        let e = res.T_c_w.compose(&truth.inverse()).log();
        assert!(
            e.fixed_rows::<3>(0).norm() < 0.02,
            "translation error {e:?}"
        );
        assert!(e.fixed_rows::<3>(3).norm() < 1e-3, "rotation error {e:?}");
        assert_eq!(res.inliers.len(), obs.len());
        for (k, (&inl, &bad)) in res.inliers.iter().zip(&corrupted).enumerate() {
            if bad {
                assert!(!inl, "corrupted observation {k} kept as inlier");
            }
        }
        assert!(res.num_inliers >= 170, "{} inliers", res.num_inliers);
    }

    #[test]
    fn too_few_observations_leave_pose_unchanged() {
        let rig = kitti_rig();
        let obs = [PoseObservation {
            p_w: Vec3::new(0.0, 0.0, 10.0),
            measurement: Measurement::Mono(Vec2::new(600.0, 180.0)),
            information: 1.0,
        }];
        let res = optimize_pose(&rig, &Se3::identity(), &obs, &PoseOptOptions::default());
        assert_eq!(res.T_c_w, Se3::identity());
        assert_eq!(res.num_inliers, 0);
    }
}
