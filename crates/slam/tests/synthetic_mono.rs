//! End-to-end monocular SLAM on a synthetic world (issue 8, "Monocular mode").
//!
//! Test fixture, not an extractor: a seeded set of 3-D points is projected into the left camera
//! of the KITTI rig along a known trajectory (1 m per frame forward with a slow weave); every
//! point carries a unique random unit descriptor (plus per-observation noise), the keypoints get
//! ±0.3 px noise, and random clutter keypoints are added. The system gets these features
//! through `track_mono_features`, so what is tested is the two-view initialisation, monocular
//! tracking, keyframe insertion, epipolar-search triangulation and local BA. The trajectory has
//! an arbitrary scale: it is compared after a Sim(3) (Umeyama) alignment, as evo's
//! `--align --correct_scale`.
#![allow(non_snake_case)]

mod point_world;

use point_world::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssp_features::Features;
use ssp_geometry::{umeyama, Se3, Vec3};
use ssp_slam::testing::kitti_rig;
use ssp_slam::{DescriptorKind, ScalePyramid, SlamConfig, SlamError, System, TrackState};

const N_POINTS: usize = 9000;
const PIXEL_NOISE: f32 = 0.3;
const DESCRIPTOR_NOISE: f32 = 0.03;
const CLUTTER: usize = 60;

/// Left-image features of frame `t`.
fn render(world: &World, t: usize, rng: &mut ChaCha8Rng) -> Features {
    let cam = kitti_rig().left;
    let T_c_w = weave_pose(t).inverse();
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut kps = Vec::new();
    let mut data = Vec::new();
    let mut push = |x: f32, y: f32, d: &[f32]| {
        kps.push(keypoint(x, y));
        data.extend_from_slice(d);
    };
    for (p, d) in world.points.iter().zip(&world.descriptors) {
        let p_c = T_c_w.transform_point(p);
        if !(1.0..80.0).contains(&p_c.z) {
            continue;
        }
        let Some(uv) = cam.project(&p_c) else {
            continue;
        };
        if !cam.contains(&uv, 2.0) {
            continue;
        }
        let mut n = *d;
        n.iter_mut()
            .for_each(|v| *v += rng.random_range(-DESCRIPTOR_NOISE..DESCRIPTOR_NOISE));
        let (nx, ny) = (
            rng.random_range(-PIXEL_NOISE..PIXEL_NOISE),
            rng.random_range(-PIXEL_NOISE..PIXEL_NOISE),
        );
        push(uv.x as f32 + nx, uv.y as f32 + ny, &n);
    }
    for _ in 0..CLUTTER {
        let d = unit(rng);
        push(
            rng.random_range(0.0..w as f32),
            rng.random_range(0.0..h as f32),
            &d,
        );
    }
    float_features(w, h, kps, data)
}

fn config(deterministic: bool) -> SlamConfig {
    let mut c = SlamConfig::new(kitti_rig(), ScalePyramid::new(1.0, 1).unwrap());
    c.deterministic = deterministic;
    c.monocular = true;
    c
}

/// Sim(3)-aligned translation RMSE of `est` against `gt` and the path length of `gt`.
fn sim3_rmse(est: &[Se3], gt: &[Se3]) -> (f64, f64) {
    let x: Vec<Vec3> = est.iter().map(|p| p.translation).collect();
    let y: Vec<Vec3> = gt.iter().map(|p| p.translation).collect();
    let s = umeyama(&x, &y, true).unwrap();
    let sse: f64 = x
        .iter()
        .zip(&y)
        .map(|(a, b)| (s.transform_point(a) - b).norm_squared())
        .sum();
    let path: f64 = y.windows(2).map(|w| (w[1] - w[0]).norm()).sum();
    ((sse / x.len() as f64).sqrt(), path)
}

#[test]
fn monocular_slam_initialises_early_and_tracks_within_two_percent() {
    mono_run(true);
}

/// The default mode (local mapping in its own thread): the frame after each keyframe waits for
/// the mapper, so the threaded run tracks as well as the inline one.
#[test]
fn threaded_monocular_slam_tracks_within_two_percent() {
    mono_run(false);
}

fn mono_run(deterministic: bool) {
    let n = 40;
    let w = box_world(3, N_POINTS);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut sys = System::without_extractor(config(deterministic), DescriptorKind::Float).unwrap();
    let mut states = Vec::new();
    for t in 0..n {
        let r = sys
            .track_mono_features(render(&w, t, &mut rng), t as f64 * 0.1)
            .unwrap();
        states.push(r.state);
    }
    sys.shutdown().unwrap();
    let first = states
        .iter()
        .position(|&s| s == TrackState::Ok)
        .expect("never initialised");
    assert!(first < 30, "initialised at frame {first}");
    assert!(
        states[first..].iter().all(|&s| s == TrackState::Ok),
        "{states:?}"
    );
    let traj = sys.trajectory().unwrap();
    assert_eq!(traj.len(), n);
    // The tracked frames (from the initialisation on; the reference frame is keyframe 0).
    let tracked: Vec<usize> = (0..n)
        .filter(|&i| traj[i].state == TrackState::Ok)
        .collect();
    assert!(tracked.len() >= n - first, "{} tracked", tracked.len());
    let T_w_c0 = weave_pose(0);
    let est: Vec<Se3> = tracked.iter().map(|&i| traj[i].T_w_c).collect();
    let gt: Vec<Se3> = tracked
        .iter()
        .map(|&i| T_w_c0.inverse().compose(&weave_pose(i)))
        .collect();
    let (rmse, path) = sim3_rmse(&est, &gt);
    let n_kf = sys.with_map(|m| m.num_keyframes());
    let n_mp = sys.with_map(|m| m.num_map_points());
    println!(
        "synthetic mono (deterministic {deterministic}): initialised at frame {first}, {} tracked, {n_kf} keyframes, {n_mp} \
         points, path {path:.1} m, Sim3 ATE {rmse:.4} m ({:.3} %)",
        tracked.len(),
        100.0 * rmse / path
    );
    assert!(rmse < 0.02 * path, "Sim3 ATE {rmse} m over a {path} m path");
    // Epipolar-search triangulation keeps the map growing past the initial two keyframes.
    assert!(n_kf >= 4, "{n_kf} keyframes");
}

#[test]
fn monocular_calls_need_the_monocular_config() {
    let mut c = config(true);
    c.monocular = false;
    let mut sys = System::without_extractor(c, DescriptorKind::Float).unwrap();
    let w = box_world(3, N_POINTS);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let e = sys
        .track_mono_features(render(&w, 0, &mut rng), 0.0)
        .unwrap_err();
    assert!(
        matches!(
            e,
            SlamError::Config {
                field: "monocular",
                ..
            }
        ),
        "{e}"
    );
}
