//! Synthetic bundle-adjustment problems (a test and benchmark fixture, not real data).
//!
//! A stereo camera (KITTI 00-02 calibration) moves 1 m per pose along +z with a slight yaw;
//! points are drawn uniformly in a box ahead of it and observed, with uniform pixel noise scaled
//! by a random octave's `1.2ˡ`, by a run of consecutive poses; every third observation is
//! monocular. The perturbed copy moves the free poses by up to 0.1 m / 0.01 rad and the points
//! by up to 0.2 m per axis. Everything is drawn from a seeded ChaCha8 generator.

use super::ba::{BaObservation, BaProblem};
use super::Measurement;
use nalgebra::Vector6;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssp_geometry::{PinholeCamera, Se3, StereoRig, Vec2, Vec3};

/// Longest run of keyframes observing one point in the local-BA timing problem (gives ~3.5
/// observations per point, about what ORB-SLAM2's local maps on KITTI have).
pub const LOCAL_BA_MAX_TRACK: usize = 6;

/// KITTI 00-02 rectified stereo rig (ORB-SLAM2's `KITTI00-02.yaml`: fx = 718.856,
/// cx = 607.1928, cy = 185.2157, bf = 386.1448).
pub fn kitti_rig() -> StereoRig {
    const FX: f64 = 718.856;
    const CX: f64 = 607.1928;
    const CY: f64 = 185.2157;
    const BF: f64 = 386.1448;
    StereoRig {
        left: PinholeCamera {
            fx: FX,
            fy: FX,
            cx: CX,
            cy: CY,
            width: 1241,
            height: 376,
        },
        baseline: BF / FX,
    }
}

/// A forward-moving camera looking at points spread ahead; returns ground truth and a
/// perturbed copy. Every third observation is monocular; each point is observed only by a
/// run of at most `max_track` consecutive poses (as map points are tracked in a sequence).
pub fn synthetic_problem(
    seed: u64,
    n_poses: usize,
    n_points: usize,
    pixel_noise: f64,
    max_track: usize,
) -> (BaProblem, BaProblem) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n_poses = n_poses.max(1);
    let rig = kitti_rig();
    let poses: Vec<Se3> = (0..n_poses)
        .map(|i| {
            // T_w_c: forward along z, slight yaw; T_c_w is its inverse.
            let xi = Vector6::new(
                0.05 * i as f64,
                0.0,
                1.0 * i as f64,
                0.0,
                0.01 * i as f64,
                0.0,
            );
            Se3::exp(&xi).inverse()
        })
        .collect();
    let mut points = Vec::new();
    let mut observations = Vec::new();
    while points.len() < n_points {
        let p = Vec3::new(
            rng.random_range(-15.0..15.0),
            rng.random_range(-3.0..2.0),
            rng.random_range(6.0..60.0),
        );
        let mut obs = Vec::new();
        let first = rng.random_range(0..n_poses);
        let len = rng.random_range(2..=max_track.max(2));
        for (i, T) in poses.iter().enumerate().skip(first).take(len) {
            let p_c = T.transform_point(&p);
            let Some(s) = rig.project_stereo(&p_c) else {
                continue;
            };
            if !rig.left.contains(&Vec2::new(s.x, s.y), 1.0) || p_c.z < 2.0 {
                continue;
            }
            let octave = rng.random_range(0..4);
            let info = 1.0 / 1.2_f64.powi(2 * octave);
            let sigma = pixel_noise * 1.2_f64.powi(octave);
            let n = Vec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ) * sigma;
            let z = if (points.len() + i) % 3 == 0 {
                Measurement::Mono(Vec2::new(s.x + n.x, s.y + n.y))
            } else {
                Measurement::Stereo(s + n)
            };
            obs.push(BaObservation::new(i, points.len(), z, info));
        }
        if obs.len() >= 2 {
            observations.extend(obs);
            points.push(p);
        }
    }
    let mut pose_fixed = vec![false; n_poses];
    pose_fixed[0] = true;
    let truth = BaProblem {
        rig,
        poses,
        pose_fixed,
        points,
        observations,
    };
    let mut perturbed = truth.clone();
    for (i, T) in perturbed.poses.iter_mut().enumerate() {
        if i > 0 {
            let d = Vector6::from_fn(|k, _| {
                rng.random_range(-1.0..1.0) * if k < 3 { 0.1 } else { 0.01 }
            });
            *T = T.retract_left(&d);
        }
    }
    for p in perturbed.points.iter_mut() {
        *p += Vec3::new(
            rng.random_range(-0.2..0.2),
            rng.random_range(-0.2..0.2),
            rng.random_range(-0.2..0.2),
        );
    }
    (truth, perturbed)
}
