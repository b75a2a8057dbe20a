//! End-to-end tracking on a synthetic stereo world.
//!
//! Test fixture, not an extractor: a seeded set of 3-D points is projected into both cameras of
//! the KITTI rig along a known trajectory; every point carries a unique random unit descriptor
//! (plus per-observation noise) and the keypoints get ±0.3 px noise, with some clutter
//! keypoints of random descriptors. The system is fed these features directly
//! (`track_stereo_features`), so what is tested is stereo matching, tracking, keyframe
//! insertion, local mapping and bundle adjustment — not feature extraction.
#![allow(non_snake_case)]

mod point_world;

use point_world::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssp_features::{Descriptors, Extractor, FeatureError, Features, GrayImage, Keypoint};
use ssp_geometry::Se3;
use ssp_slam::testing::kitti_rig;
use ssp_slam::{DescriptorKind, ScalePyramid, SlamConfig, System, TrackState};

const N_POINTS: usize = 9000;
const PIXEL_NOISE: f32 = 0.3;
const DESCRIPTOR_NOISE: f32 = 0.03;
const CLUTTER: usize = 60;

/// Left and right features of frame `t`.
fn render(world: &World, t: usize, rng: &mut ChaCha8Rng) -> (Features, Features) {
    let rig = kitti_rig();
    let T_c_w = weave_pose(t).inverse();
    let (w, h) = (rig.left.width as usize, rig.left.height as usize);
    let mut lk = Vec::new();
    let mut ld = Vec::new();
    let mut rk = Vec::new();
    let mut rd = Vec::new();
    let push = |kps: &mut Vec<Keypoint>, ds: &mut Vec<f32>, x: f32, y: f32, d: &[f32]| {
        kps.push(keypoint(x, y));
        ds.extend_from_slice(d);
    };
    for (p, d) in world.points.iter().zip(&world.descriptors) {
        let p_c = T_c_w.transform_point(p);
        if !(1.0..80.0).contains(&p_c.z) {
            continue;
        }
        let Some(s) = rig.project_stereo(&p_c) else {
            continue;
        };
        let margin = 2.0;
        if !(s.x > margin && s.x < w as f64 - margin && s.y > margin && s.y < h as f64 - margin)
            || s.z < margin
        {
            continue;
        }
        let noisy = |rng: &mut ChaCha8Rng| {
            let mut n = *d;
            n.iter_mut()
                .for_each(|v| *v += rng.random_range(-DESCRIPTOR_NOISE..DESCRIPTOR_NOISE));
            n
        };
        let dl = noisy(rng);
        let dr = noisy(rng);
        let (nx, ny, nr) = (
            rng.random_range(-PIXEL_NOISE..PIXEL_NOISE),
            rng.random_range(-PIXEL_NOISE..PIXEL_NOISE),
            rng.random_range(-PIXEL_NOISE..PIXEL_NOISE),
        );
        push(&mut lk, &mut ld, s.x as f32 + nx, s.y as f32 + ny, &dl);
        push(&mut rk, &mut rd, s.z as f32 + nr, s.y as f32 + ny, &dr);
    }
    for _ in 0..CLUTTER {
        let d = unit(rng);
        let (x, y) = (
            rng.random_range(0.0..w as f32),
            rng.random_range(0.0..h as f32),
        );
        push(&mut lk, &mut ld, x, y, &d);
        let d = unit(rng);
        let (x, y) = (
            rng.random_range(0.0..w as f32),
            rng.random_range(0.0..h as f32),
        );
        push(&mut rk, &mut rd, x, y, &d);
    }
    (float_features(w, h, lk, ld), float_features(w, h, rk, rd))
}

fn config() -> SlamConfig {
    let mut c = SlamConfig::new(kitti_rig(), ScalePyramid::new(1.0, 1).unwrap());
    c.min_init_points = 300;
    c.deterministic = true;
    c
}

/// Runs `n` frames (inline local mapping); returns the estimated and true camera → world poses.
fn run(n: usize, seed: u64) -> (Vec<Se3>, Vec<Se3>, Vec<TrackState>, usize) {
    run_mode(n, seed, true)
}

/// Runs `n` frames with local mapping inline (`deterministic`) or in its thread.
fn run_mode(
    n: usize,
    seed: u64,
    deterministic: bool,
) -> (Vec<Se3>, Vec<Se3>, Vec<TrackState>, usize) {
    let mut c = config();
    c.deterministic = deterministic;
    let (est, gt, states, n_kf, _) = run_config(n, seed, c);
    (est, gt, states, n_kf)
}

/// Runs `n` frames with configuration `c`; also returns the system's (mapper waits, most
/// keyframes queued at once).
#[allow(clippy::type_complexity)]
fn run_config(
    n: usize,
    seed: u64,
    c: SlamConfig,
) -> (Vec<Se3>, Vec<Se3>, Vec<TrackState>, usize, (usize, usize)) {
    let w = box_world(seed, N_POINTS);
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 1);
    let mut sys = System::without_extractor(c, DescriptorKind::Float).unwrap();
    for t in 0..n {
        let (l, r) = render(&w, t, &mut rng);
        let nk = l.keypoints.len();
        let res = sys
            .track_stereo_features(l, r, None, t as f64 * 0.1)
            .unwrap();
        if std::env::var_os("SSP_SLAM_DEBUG").is_some() {
            let gt = weave_pose(0).inverse().compose(&weave_pose(t));
            println!(
                "frame {t}: {nk} kps, err {:.3} m rot {:.4} orth {:.2e} gt_orth {:.2e} yaw {:.4}, {:?}, {} inliers, kf {:?}, {} points, {} kfs",
                (res.T_w_c.translation - gt.translation).norm(),
                res.T_w_c.compose(&gt.inverse()).rotation_angle(),
                (res.T_w_c.rotation.transpose() * res.T_w_c.rotation - nalgebra::Matrix3::identity()).abs().max(),
                (gt.rotation.transpose() * gt.rotation - nalgebra::Matrix3::identity()).abs().max(),
                gt.rotation_angle(),
                res.state,
                res.inliers,
                res.keyframe,
                sys.with_map(|m| m.num_map_points()),
                sys.with_map(|m| m.num_keyframes())
            );
        }
    }
    sys.shutdown().unwrap();
    let traj = sys.trajectory().unwrap();
    let median = |f: &dyn Fn(&ssp_slam::FrameTiming) -> f64, kf_only: bool| {
        let mut v: Vec<f64> = sys
            .timings()
            .iter()
            .filter(|t| !kf_only || t.local_ba_ms > 0.0)
            .map(f)
            .collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(0.0)
    };
    println!("culled keyframes: {}", sys.num_culled_keyframes());
    println!(
        "median ms per frame: stereo {:.2}, tracking {:.2}; per keyframe: local map {:.2}, local BA {:.2}",
        median(&|t| t.stereo_ms, false),
        median(&|t| t.tracking_ms, false),
        median(&|t| t.local_map_ms, true),
        median(&|t| t.local_ba_ms, true)
    );
    let T_w_c0 = weave_pose(0);
    let gt: Vec<Se3> = (0..n)
        .map(|t| T_w_c0.inverse().compose(&weave_pose(t)))
        .collect();
    (
        traj.iter().map(|p| p.T_w_c).collect(),
        gt,
        traj.iter().map(|p| p.state).collect(),
        sys.with_map(|m| m.num_keyframes()),
        (sys.mapper_waits().0, sys.max_mapper_queue()),
    )
}

#[test]
fn tracks_a_synthetic_stereo_sequence() {
    let n = 60;
    let (est, gt, states, n_kf) = run(n, 3);
    assert_eq!(est.len(), n);
    assert!(states.iter().all(|&s| s == TrackState::Ok), "{states:?}");
    let errs: Vec<f64> = est
        .iter()
        .zip(&gt)
        .map(|(a, b)| (a.translation - b.translation).norm())
        .collect();
    let rmse = (errs.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    let path: f64 = gt
        .windows(2)
        .map(|w| (w[1].translation - w[0].translation).norm())
        .sum();
    println!("synthetic stereo: {n} frames, {n_kf} keyframes, path {path:.1} m, translation RMSE {rmse:.4} m, max {:.4} m",
        errs.iter().cloned().fold(0.0, f64::max));
    assert!(rmse < 0.01 * path, "RMSE {rmse} m over a {path} m path");
    assert!(n_kf >= 3 && n_kf < n, "{n_kf} keyframes");
}

/// RMSE of the translations (same origin, no alignment) and the path length.
fn rmse_and_path(est: &[Se3], gt: &[Se3]) -> (f64, f64) {
    let sse: f64 = est
        .iter()
        .zip(gt)
        .map(|(a, b)| (a.translation - b.translation).norm_squared())
        .sum();
    let path: f64 = gt
        .windows(2)
        .map(|w| (w[1].translation - w[0].translation).norm())
        .sum();
    ((sse / est.len() as f64).sqrt(), path)
}

#[test]
fn threaded_local_mapping_tracks_like_the_inline_order() {
    let n = 40;
    let (inline, gt, _, _) = run_mode(n, 3, true);
    let (threaded, _, states, n_kf) = run_mode(n, 3, false);
    assert_eq!(threaded.len(), n);
    assert!(states.iter().all(|&s| s == TrackState::Ok), "{states:?}");
    let (rmse_inline, path) = rmse_and_path(&inline, &gt);
    let (rmse_threaded, _) = rmse_and_path(&threaded, &gt);
    println!("inline RMSE {rmse_inline:.4} m, threaded {rmse_threaded:.4} m, path {path:.1} m, {n_kf} keyframes");
    assert!(
        rmse_threaded < 0.01 * path,
        "threaded RMSE {rmse_threaded} m over {path} m"
    );
    // No bound relative to the inline run: in threaded mode how far the mapper lags behind
    // tracking depends on the machine's load (0.03-0.14 m seen here for the same input), so
    // only the accuracy bar (1 % of the path, above) and "never lost" are asserted.
    assert!(n_kf >= 2, "{n_kf} keyframes");
}

#[test]
fn backpressure_keeps_the_mapper_queue_at_one_keyframe() {
    let n = 60;
    let mut c = config();
    c.deterministic = false;
    assert!(c.wait_for_mapper, "backpressure is the default");
    let (est, gt, states, n_kf, (waits, max_queue)) = run_config(n, 3, c.clone());
    let (rmse, path) = rmse_and_path(&est, &gt);
    println!(
        "backpressure: RMSE {rmse:.4} m, {n_kf} keyframes, {waits} waits, queue ≤ {max_queue}"
    );
    assert!(states.iter().all(|&s| s == TrackState::Ok), "{states:?}");
    // A keyframe is only handed over once the mapper is idle: nothing ever waits behind it.
    assert!(max_queue <= 1, "{max_queue} keyframes queued at once");
    assert!(rmse < 0.01 * path, "RMSE {rmse} m over {path} m");
    // ORB-SLAM2's real-time policy queues up to 3 and never waits.
    c.wait_for_mapper = false;
    let (_, _, states, _, (waits, max_queue)) = run_config(n, 3, c);
    assert!(states.iter().all(|&s| s == TrackState::Ok), "{states:?}");
    assert_eq!(waits, 0);
    assert!(max_queue <= 3, "{max_queue}");
}

#[test]
fn deterministic_runs_are_identical() {
    let (a, _, _, _) = run(25, 9);
    let (b, _, _, _) = run(25, 9);
    assert_eq!(a, b);
}

/// Replays precomputed features; a test fixture standing in for an extractor.
struct Replay(std::collections::VecDeque<Features>);

impl Extractor for Replay {
    fn name(&self) -> &str {
        "replay"
    }
    fn descriptor_kind(&self) -> ssp_features::DescriptorKind {
        ssp_features::DescriptorKind::Float
    }
    fn extract(&mut self, image: &GrayImage) -> ssp_features::Result<Features> {
        self.0.pop_front().ok_or(FeatureError::ImageTooSmall {
            what: "replay exhausted".into(),
            width: image.width(),
            height: image.height(),
            min_width: 0,
            min_height: 0,
        })
    }
}

#[test]
fn bad_input_is_reported_and_keeps_one_pose_per_frame() {
    let w = box_world(5, N_POINTS);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut queue = std::collections::VecDeque::new();
    for t in 0..3 {
        let (l, r) = render(&w, t, &mut rng);
        queue.push_back(l);
        queue.push_back(r);
    }
    let rig = kitti_rig();
    let (iw, ih) = (rig.left.width as usize, rig.left.height as usize);
    let img = GrayImage::new(iw, ih, vec![0.0; iw * ih]).unwrap();
    let small = GrayImage::new(iw / 2, ih, vec![0.0; iw / 2 * ih]).unwrap();
    let mut sys = System::new(config(), Replay(queue)).unwrap();
    // An all-black left image is blank: a clear error before any extraction (the network
    // would find noise there), and the frame still counts.
    let e = sys.track_stereo(&img, &img, 0.0).unwrap_err().to_string();
    assert!(e.contains("left image is blank"), "{e}");
    assert_eq!(sys.trajectory().unwrap().len(), 1);
    // A right image of another size: a clear error, and the frame still counts.
    let e = sys.track_stereo(&img, &small, 0.1).unwrap_err().to_string();
    assert!(e.contains("right image is 620x376"), "{e}");
    assert_eq!(sys.trajectory().unwrap().len(), 2);
    // Frames with no features (an all-black frame with a real extractor) do not panic.
    let empty = Features {
        width: iw,
        height: ih,
        keypoints: vec![],
        descriptors: Descriptors::Float {
            dim: DIM,
            data: vec![],
        },
        labels: None,
    };
    let r = sys
        .track_stereo_features(empty.clone(), empty, None, 0.2)
        .unwrap();
    assert_eq!(r.state, TrackState::NotInitialized);
    assert_eq!(sys.trajectory().unwrap().len(), 3);
    // Descriptors that do not match the keypoints: an error naming the counts, one more entry.
    let (mut l, r) = render(&w, 0, &mut rng);
    l.keypoints.pop();
    let e = sys
        .track_stereo_features(l, r, None, 0.3)
        .unwrap_err()
        .to_string();
    assert!(e.contains("keypoints") && e.contains("descriptors"), "{e}");
    assert_eq!(sys.trajectory().unwrap().len(), 4);
}

#[test]
fn lost_and_static_frames_do_not_panic() {
    let w = box_world(7, N_POINTS);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut sys = System::without_extractor(config(), DescriptorKind::Float).unwrap();
    let (l0, r0) = render(&w, 0, &mut rng);
    for t in 0..3 {
        // The same frame three times (a frozen camera): the repeats carry no pose information,
        // so they are flagged lost with the last known pose.
        let r = sys
            .track_stereo_features(l0.clone(), r0.clone(), None, t as f64)
            .unwrap();
        let expected = if t == 0 {
            TrackState::Ok
        } else {
            TrackState::Lost
        };
        assert_eq!(r.state, expected, "frame {t}");
        assert!(r.T_w_c.translation.norm() < 1e-9, "{:?}", r.T_w_c);
    }
    // A frame without features: lost, last pose repeated.
    let empty = Features {
        width: l0.width,
        height: l0.height,
        keypoints: vec![],
        descriptors: Descriptors::Float {
            dim: DIM,
            data: vec![],
        },
        labels: None,
    };
    let r = sys
        .track_stereo_features(empty.clone(), empty, None, 3.0)
        .unwrap();
    assert_eq!(r.state, TrackState::Lost);
    // Back to the scene: recovered against the reference keyframe.
    let (l1, r1) = render(&w, 1, &mut rng);
    let r = sys.track_stereo_features(l1, r1, None, 4.0).unwrap();
    assert_eq!(r.state, TrackState::Ok);
    let traj = sys.trajectory().unwrap();
    assert_eq!(traj.len(), 5);
    assert_eq!(traj[3].state, TrackState::Lost);
    assert_eq!(traj[3].T_w_c, traj[2].T_w_c);
    let gt = weave_pose(0).inverse().compose(&weave_pose(1));
    let err = (traj[4].T_w_c.translation - gt.translation).norm();
    assert!(err < 0.05, "recovered pose off by {err} m");
}

/// A run interrupted by an empty frame and two frozen ones recovers with the motion model
/// predicted over the gap, and stays accurate.
#[test]
fn recovers_after_black_and_frozen_frames() {
    let n = 24;
    let w = box_world(11, N_POINTS);
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let mut sys = System::without_extractor(config(), DescriptorKind::Float).unwrap();
    let mut previous = None;
    for t in 0..n {
        let (l, r) = render(&w, t, &mut rng);
        let (l, r) = match t {
            8 => (
                Features {
                    keypoints: vec![],
                    descriptors: Descriptors::Float {
                        dim: DIM,
                        data: vec![],
                    },
                    ..l
                },
                Features {
                    keypoints: vec![],
                    descriptors: Descriptors::Float {
                        dim: DIM,
                        data: vec![],
                    },
                    ..r
                },
            ),
            14 | 15 => previous.clone().unwrap(),
            _ => (l, r),
        };
        if t != 8 {
            previous = Some((l.clone(), r.clone()));
        }
        sys.track_stereo_features(l, r, None, t as f64 * 0.1)
            .unwrap();
    }
    let traj = sys.trajectory().unwrap();
    assert_eq!(traj.len(), n);
    for (t, p) in traj.iter().enumerate() {
        let expected = if [8, 14, 15].contains(&t) {
            TrackState::Lost
        } else {
            TrackState::Ok
        };
        assert_eq!(p.state, expected, "frame {t}");
    }
    let gt: Vec<Se3> = (0..n)
        .map(|t| weave_pose(0).inverse().compose(&weave_pose(t)))
        .collect();
    for t in [9, 16, n - 1] {
        let err = (traj[t].T_w_c.translation - gt[t].translation).norm();
        assert!(err < 0.1, "frame {t}: {err} m");
    }
}
