//! Shared fixture of the loop-closing and relocalisation tests: a drifted synthetic map of a
//! ring street driven twice (see `loop_map.rs`).
#![allow(non_snake_case, dead_code, clippy::needless_range_loop)]

use nalgebra::Vector6;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssp_features::{Descriptors, Keypoint};
use ssp_geometry::{so3, Se3, Vec2, Vec3};
use ssp_slam::bow::{DescriptorRows, Vocabulary, VocabularyParams};
use ssp_slam::map::{FrameFeatures, StereoMatch};
use ssp_slam::testing::kitti_rig;
use ssp_slam::{KeyFrameId, Map, MapPointId, ScalePyramid};
use std::collections::BTreeMap;

pub const N_POINTS: usize = 6000;
pub const PER_LAP: usize = 60;
pub const N_KF: usize = 72;
pub const RADIUS: f64 = 30.0;
pub const PIXEL_NOISE: f64 = 0.3;
pub const FLIPPED_BITS: usize = 6;
pub const MAX_DEPTH: f64 = 25.0;
pub const TRACKED_GAP: usize = 10;

/// Ground-truth camera → world pose of keyframe k: on the ring, looking along the tangent.
pub fn gt_pose(k: usize) -> Se3 {
    let a = 2.0 * std::f64::consts::PI * k as f64 / PER_LAP as f64;
    // Camera z (forward) along the tangent (−sin a, 0, cos a): a rotation of −a about y.
    let R = so3::exp(&Vec3::new(0.0, -a, 0.0));
    Se3::new(R, Vec3::new(RADIUS * a.cos(), 0.0, RADIUS * a.sin()))
}

/// Per-keyframe odometry bias of the drifting "tracker": 0.5 % of the 3.1 m step forward and
/// 0.0015 rad of yaw, in the camera frame.
pub fn bias() -> Se3 {
    Se3::exp(&Vector6::new(0.0, 0.0, 0.016, 0.0, 0.0015, 0.0))
}

/// Map (drifted) camera → world poses: the true relative motions composed with the bias.
pub fn map_poses() -> Vec<Se3> {
    map_poses_with(0.0)
}

/// Map scale at keyframe k for a per-keyframe scale drift (a monocular tracker's map shrinks
/// by `1 − drift` per keyframe): `(1 − drift)^k`.
pub fn map_scale(k: usize, drift: f64) -> f64 {
    (1.0 - drift).powi(k as i32)
}

/// [`map_poses`] with a scale drift: each relative motion (and the bias) is scaled by the map
/// scale of the keyframe it reaches.
pub fn map_poses_with(scale_drift: f64) -> Vec<Se3> {
    let mut out = vec![gt_pose(0)];
    for k in 1..N_KF {
        let s = map_scale(k, scale_drift);
        let rel = gt_pose(k - 1).inverse().compose(&gt_pose(k));
        let rel = Se3::new(rel.rotation, rel.translation * s);
        let b = bias();
        let b = Se3::new(b.rotation, b.translation * s);
        let prev = out[k - 1];
        out.push(prev.compose(&rel).compose(&b));
    }
    out
}

pub struct World {
    pub points: Vec<Vec3>,
    pub descriptors: Vec<[u8; 32]>,
}

pub fn world() -> World {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut points = Vec::with_capacity(N_POINTS);
    let mut descriptors = Vec::with_capacity(N_POINTS);
    for i in 0..N_POINTS {
        let a = rng.random_range(0.0..2.0 * std::f64::consts::PI);
        let r = if i % 2 == 0 {
            RADIUS - 8.0
        } else {
            RADIUS + 8.0
        } + rng.random_range(-1.0..1.0);
        points.push(Vec3::new(
            r * a.cos(),
            rng.random_range(-3.0..1.5),
            r * a.sin(),
        ));
        let mut d = [0u8; 32];
        rng.fill(&mut d[..]);
        descriptors.push(d);
    }
    World {
        points,
        descriptors,
    }
}

/// Indices of the world points keyframe k sees (by the ground truth).
pub fn visible(w: &World, k: usize) -> Vec<usize> {
    let rig = kitti_rig();
    let T_c_w = gt_pose(k).inverse();
    (0..w.points.len())
        .filter(|&i| {
            let p_c = T_c_w.transform_point(&w.points[i]);
            p_c.z > 1.0
                && p_c.z < MAX_DEPTH
                && rig
                    .left
                    .project(&p_c)
                    .is_some_and(|uv| rig.left.contains(&uv, 2.0))
        })
        .collect()
}

pub fn noisy(d: &[u8; 32], rng: &mut ChaCha8Rng) -> [u8; 32] {
    let mut d = *d;
    for _ in 0..FLIPPED_BITS {
        let b = rng.random_range(0..256);
        d[b / 8] ^= 1 << (b % 8);
    }
    d
}

pub struct Built {
    pub map: Map,
    pub kfs: Vec<KeyFrameId>,
    pub training: Vec<Vec<u8>>,
}

pub fn build_map(w: &World) -> Built {
    build_map_with(w, false, 0.0)
}

/// [`build_map`], monocular (no stereo match: what a monocular tracker's keyframes hold) and
/// with a per-keyframe scale drift: a point is placed at `T_w_c,map · (s_k p_c)`, s_k the map
/// scale of the keyframe that creates it ([`map_scale`]).
pub fn build_map_with(w: &World, mono: bool, scale_drift: f64) -> Built {
    let rig = kitti_rig();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let mut map = Map::new(ScalePyramid::new(1.2, 8).unwrap());
    let mut kfs = Vec::new();
    let mut training = Vec::new();
    let poses = map_poses_with(scale_drift);
    // World point → (map point, its map position, last keyframe that saw it). A point not seen
    // for more than TRACKED_GAP keyframes is lost to the tracker: seen again, it is created anew.
    let mut created: BTreeMap<usize, (MapPointId, Vec3, usize)> = BTreeMap::new();
    for k in 0..N_KF {
        let T_w_c_map = poses[k];
        let T_c_w_map = T_w_c_map.inverse();
        let T_c_w_gt = gt_pose(k).inverse();
        // Measurements are the map's own projections (a locally consistent reconstruction),
        // visibility is the ground truth's.
        let mut obs: Vec<(usize, Vec3, Option<MapPointId>)> = Vec::new();
        for i in visible(w, k) {
            match created.get(&i) {
                Some(&(m, p_map, last)) if k - last <= TRACKED_GAP => {
                    obs.push((i, T_c_w_map.transform_point(&p_map), Some(m)))
                }
                _ => obs.push((i, T_c_w_gt.transform_point(&w.points[i]), None)),
            }
        }
        let mut data = Vec::new();
        let mut keypoints = Vec::new();
        let mut stereo = Vec::new();
        let mut kept = Vec::new();
        for &(i, p_c, m) in &obs {
            let Some(uv) = rig.left.project(&p_c) else {
                continue;
            };
            if p_c.z < 1.0 || !rig.left.contains(&uv, 1.0) {
                continue;
            }
            let uv = uv
                + Vec2::new(
                    rng.random_range(-PIXEL_NOISE..PIXEL_NOISE),
                    rng.random_range(-PIXEL_NOISE..PIXEL_NOISE),
                );
            let ur = if mono {
                None
            } else {
                Some(uv.x - rig.bf() / p_c.z + rng.random_range(-PIXEL_NOISE..PIXEL_NOISE))
            };
            data.extend_from_slice(&noisy(&w.descriptors[i], &mut rng));
            keypoints.push(Keypoint {
                x: uv.x as f32,
                y: uv.y as f32,
                octave: 0,
                score: 1.0,
                class: None,
            });
            stereo.push(ur.map(|ur| StereoMatch {
                u_right: ur,
                depth: rig.bf() / (uv.x - ur),
            }));
            kept.push((i, p_c, m));
        }
        training.push(data.clone());
        let features = FrameFeatures {
            keypoints,
            descriptors: Descriptors::Binary { bytes: 32, data },
            stereo,
        };
        let kf = map
            .add_keyframe(k, k as f64 * 0.1, T_c_w_map, features)
            .unwrap();
        for (idx, &(i, p_c, m)) in kept.iter().enumerate() {
            match m {
                Some(m) => {
                    map.add_observation(kf, idx, m).unwrap();
                    if let Some(e) = created.get_mut(&i) {
                        e.2 = k;
                    }
                }
                None => {
                    let p_map = T_w_c_map.transform_point(&(p_c * map_scale(k, scale_drift)));
                    let m = map.add_map_point(p_map, kf, idx).unwrap();
                    created.insert(i, (m, p_map, k));
                }
            }
        }
        map.update_connections(kf).unwrap();
        kfs.push(kf);
    }
    let ids: Vec<MapPointId> = map.map_points().map(|p| p.id).collect();
    for m in ids {
        map.compute_descriptor(m).unwrap();
        map.update_normal_and_depth(m).unwrap();
    }
    Built { map, kfs, training }
}

/// Camera-centre error of keyframe k against the ground truth.
pub fn centre_error(map: &Map, kf: KeyFrameId, k: usize) -> f64 {
    (map.keyframe(kf).unwrap().camera_center() - gt_pose(k).translation).norm()
}

/// A small vocabulary (k = 8, L = 3) trained on the fixture's keyframe descriptors.
pub fn vocabulary(training: &[Vec<u8>]) -> Vocabulary {
    let rows: Vec<DescriptorRows> = training
        .iter()
        .map(|d| DescriptorRows::binary(32, d).unwrap())
        .collect();
    Vocabulary::build(
        &rows,
        "orb",
        &VocabularyParams {
            k: 8,
            levels: 3,
            ..Default::default()
        },
        &|_, _| {},
    )
    .unwrap()
}

/// Stereo features of a view from the true pose `T_w_c` (fresh noise), for query frames.
pub fn view_features(w: &World, T_w_c: &Se3, seed: u64) -> FrameFeatures {
    let rig = kitti_rig();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let T_c_w = T_w_c.inverse();
    let mut data = Vec::new();
    let mut keypoints = Vec::new();
    let mut stereo = Vec::new();
    for (i, p) in w.points.iter().enumerate() {
        let p_c = T_c_w.transform_point(p);
        if p_c.z < 1.0 || p_c.z > MAX_DEPTH {
            continue;
        }
        let Some(uv) = rig.left.project(&p_c) else {
            continue;
        };
        if !rig.left.contains(&uv, 1.0) {
            continue;
        }
        let uv = uv
            + Vec2::new(
                rng.random_range(-PIXEL_NOISE..PIXEL_NOISE),
                rng.random_range(-PIXEL_NOISE..PIXEL_NOISE),
            );
        let ur = uv.x - rig.bf() / p_c.z;
        data.extend_from_slice(&noisy(&w.descriptors[i], &mut rng));
        keypoints.push(Keypoint {
            x: uv.x as f32,
            y: uv.y as f32,
            octave: 0,
            score: 1.0,
            class: None,
        });
        stereo.push(Some(StereoMatch {
            u_right: ur,
            depth: rig.bf() / (uv.x - ur),
        }));
    }
    FrameFeatures {
        keypoints,
        descriptors: Descriptors::Binary { bytes: 32, data },
        stereo,
    }
}

/// Feeds the ring's keyframes to `lc` in order and returns the first loop it closes, with the
/// index of the keyframe that closed it, after checking that it is a real revisit: on the
/// second lap, matched with the keyframe of the same place (within 3 of `k − PER_LAP`).
pub fn first_revisit_loop(
    lc: &mut ssp_slam::testing::LoopClosing,
    map: &mut Map,
    rig: &ssp_geometry::StereoRig,
    kfs: &[KeyFrameId],
) -> (usize, ssp_slam::testing::LoopEvent) {
    let mut events = Vec::new();
    for (k, &kf) in kfs.iter().enumerate() {
        if let Some(e) = lc.process_keyframe(map, rig, kf).unwrap() {
            events.push((k, e));
        }
    }
    assert!(!events.is_empty(), "no loop detected");
    let (k, e) = events.swap_remove(0);
    assert!(k >= PER_LAP, "false loop on the first lap at keyframe {k}");
    let loop_k = e.loop_kf.0 as usize;
    assert!(
        (loop_k as i64 - (k as i64 - PER_LAP as i64)).abs() <= 3,
        "keyframe {k} matched with {loop_k}"
    );
    (k, e)
}
