//! Loop closing in its own thread and the background global BA's merge through the spanning
//! tree ([`ssp_slam::testing::LoopClosingThread`], [`ssp_slam::testing::merge_global_ba`]).
//!
//! - Merge, on a hand-made chain of 4 keyframes 1 m apart along x (each the spanning-tree
//!   child of the one before, 20 points each, 5 m ahead of their keyframe): the "snapshot"
//!   holds keyframes 0–2 and the points of keyframes 0–1; keyframe 3 and the points of keyframes
//!   2–3 play the ones created during the BA. Keyframes 1 and 2 get hand-set optimised poses;
//!   keyframe 3 must follow keyframe 2 rigidly (`T_3w,corr = T_3w T_w2 T_2w,corr`), the points
//!   of the snapshot must take their optimised positions, the others must move with their
//!   reference keyframe; entries for an erased keyframe/point are ignored.
//! - Thread, on the drifted ring of `loop_map.rs` (72 keyframes, the last 12 revisiting the
//!   first): fed keyframe by keyframe to the thread, the loop is closed at the same keyframe pair
//!   as inline, one background global BA runs to the end and is merged (72 keyframes optimised,
//!   none propagated: nothing else edits the map), and the final keyframe poses equal the inline
//!   run's (same computation on the same snapshot); the drift falls by more than 4x.
//! - Spanning tree: a keyframe connected after a newer one already shares its points still
//!   takes an older parent (no cycle for the merge to get lost in).
//! - Errors: a loop-closing thread that meets a poisoned map lock ends with
//!   [`ssp_slam::SlamError::LoopClosing`], reported by `check` and `finish`, never a panic.
#![allow(non_snake_case)]

mod loop_fixture;

use loop_fixture::*;
use ssp_features::Keypoint;
use ssp_geometry::{Se3, Vec3};
use ssp_slam::loop_closing::{BackEnd, GlobalBaResult};
use ssp_slam::map::FrameFeatures;
use ssp_slam::matcher::MatchThresholds;
use ssp_slam::testing::{
    kitti_rig, merge_global_ba, LoopClosing, LoopClosingOptions, LoopClosingThread, Shared,
};
use ssp_slam::{DescriptorKind, Descriptors, KeyFrameId, Map, MapPointId, ScalePyramid, SlamError};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Points per keyframe of the hand-made chain.
const PER_KF: usize = 20;
/// Depth of the chain's points in their keyframe (metres).
const DEPTH: f64 = 5.0;

/// A turn of `a` rad about the camera's y axis (yaw for a forward-looking camera).
fn yaw(a: f64) -> Se3 {
    Se3::new(
        ssp_geometry::so3::exp(&Vec3::new(0.0, a, 0.0)),
        Vec3::zeros(),
    )
}

fn translation(x: f64, y: f64, z: f64) -> Se3 {
    Se3::new(ssp_geometry::Mat3::identity(), Vec3::new(x, y, z))
}

/// Point `i` of a keyframe, in its camera frame.
fn p_c(i: usize) -> Vec3 {
    Vec3::new(i as f64 * 0.1 - 1.0, (i % 5) as f64 * 0.2 - 0.4, DEPTH)
}

fn features() -> FrameFeatures {
    let n = 2 * PER_KF;
    FrameFeatures {
        keypoints: (0..n)
            .map(|i| Keypoint {
                x: 10.0 + i as f32,
                y: 10.0,
                octave: 0,
                score: 1.0,
                class: None,
            })
            .collect(),
        descriptors: Descriptors::Binary {
            bytes: 32,
            data: (0..n * 32).map(|b| (b * 7 % 251) as u8).collect(),
        },
        stereo: vec![None; n],
    }
}

/// The chain: keyframe k at x = k, observing the points of k − 1 (keypoints 0–19) and creating
/// its own (keypoints 20–39).
fn chain() -> (Map, Vec<KeyFrameId>, Vec<Vec<MapPointId>>) {
    let mut map = Map::new(ScalePyramid::new(1.2, 8).unwrap());
    let mut kfs = Vec::new();
    let mut points: Vec<Vec<MapPointId>> = Vec::new();
    for k in 0..4 {
        let T_w_c = translation(k as f64, 0.0, 0.0);
        let kf = map
            .add_keyframe(k, k as f64, T_w_c.inverse(), features())
            .unwrap();
        if k > 0 {
            for (i, &m) in points[k - 1].iter().enumerate() {
                map.add_observation(kf, i, m).unwrap();
            }
        }
        let own = (0..PER_KF)
            .map(|i| {
                map.add_map_point(T_w_c.transform_point(&p_c(i)), kf, PER_KF + i)
                    .unwrap()
            })
            .collect();
        points.push(own);
        map.update_connections(kf).unwrap();
        kfs.push(kf);
    }
    (map, kfs, points)
}

fn close(a: &Vec3, b: &Vec3) -> bool {
    (a - b).norm() < 1e-9
}

#[test]
fn global_ba_merge_propagates_through_the_spanning_tree() {
    let (mut map, kfs, points) = chain();
    for k in 1..4 {
        assert_eq!(map.keyframe(kfs[k]).unwrap().parent(), Some(kfs[k - 1]));
    }
    // Hand-set "optimised" values: keyframe 1 shifted, keyframe 2 turned and shifted.
    let T_w_1 = translation(1.0, 0.2, 0.0);
    let T_w_2 = translation(2.0, 0.5, 0.0).compose(&yaw(0.1));
    let mut result = GlobalBaResult::default();
    result
        .T_c_w
        .insert(kfs[0], map.keyframe(kfs[0]).unwrap().T_c_w);
    result.T_c_w.insert(kfs[1], T_w_1.inverse());
    result.T_c_w.insert(kfs[2], T_w_2.inverse());
    result.T_c_w.insert(KeyFrameId(99), Se3::identity()); // erased meanwhile: ignored
    let offset = Vec3::new(0.0, 0.0, 0.3);
    for own in &points[..2] {
        for &m in own {
            let p = map.map_point(m).unwrap().p_w;
            result.p_w.insert(m, p + offset);
        }
    }
    result.p_w.insert(MapPointId(9999), Vec3::zeros()); // erased meanwhile: ignored
    let report = merge_global_ba(&mut map, &result).unwrap();
    assert_eq!(report.optimised_keyframes, 3);
    assert_eq!(report.propagated_keyframes, 1);
    assert_eq!(report.optimised_points, 2 * PER_KF);
    assert_eq!(report.moved_points, 2 * PER_KF);
    // Snapshot keyframes: their optimised pose.
    assert!(close(
        &map.keyframe(kfs[1]).unwrap().camera_center(),
        &T_w_1.translation
    ));
    assert!(close(
        &map.keyframe(kfs[2]).unwrap().camera_center(),
        &T_w_2.translation
    ));
    // Keyframe 3 keeps its pose relative to keyframe 2 (1 m along x of keyframe 2's axes).
    let k3 = map.keyframe(kfs[3]).unwrap();
    // A turn about y by 0.1: the x axis becomes (cos 0.1, 0, −sin 0.1).
    let expected_c3 = Vec3::new(2.0 + 0.1_f64.cos(), 0.5, -0.1_f64.sin());
    assert!(
        close(&k3.camera_center(), &expected_c3),
        "{:?} vs {expected_c3:?}",
        k3.camera_center()
    );
    assert!((k3.T_w_c().rotation - T_w_2.rotation).norm() < 1e-12);
    // Points: optimised ones take their value, the others follow their reference keyframe.
    for own in &points[..2] {
        for &m in own {
            assert!(close(&map.map_point(m).unwrap().p_w, &result.p_w[&m]));
        }
    }
    for (i, &m) in points[2].iter().enumerate() {
        let expected = T_w_2.transform_point(&p_c(i));
        assert!(
            close(&map.map_point(m).unwrap().p_w, &expected),
            "point {i} of kf 2"
        );
    }
    let T_w_3 = k3.T_w_c();
    for (i, &m) in points[3].iter().enumerate() {
        let expected = T_w_3.transform_point(&p_c(i));
        assert!(
            close(&map.map_point(m).unwrap().p_w, &expected),
            "point {i} of kf 3"
        );
    }
    // Keyframe 0 (the root, fixed) did not move, nor did its points other than by the result.
    assert!(close(
        &map.keyframe(kfs[0]).unwrap().camera_center(),
        &Vec3::zeros()
    ));
}

fn thresholds() -> MatchThresholds {
    MatchThresholds::for_kind(DescriptorKind::Binary)
}

#[test]
fn the_loop_thread_closes_the_ring_like_the_inline_order() {
    let w = world();
    let Built { map, kfs, training } = build_map(&w);
    let vocab = Arc::new(vocabulary(&training));
    let rig = kitti_rig();
    // Inline (the deterministic order).
    let mut inline_map = map.clone();
    let mut lc = LoopClosing::new(
        Arc::clone(&vocab),
        thresholds(),
        LoopClosingOptions::default(),
        true,
    );
    for &kf in &kfs {
        lc.process_keyframe(&mut inline_map, &rig, kf).unwrap();
    }
    // Threaded.
    let shared = Arc::new(Shared::new(map.clone()));
    let back_end = BackEnd::new(vocab, thresholds(), LoopClosingOptions::default(), true);
    let thread = LoopClosingThread::spawn(Arc::clone(&shared), back_end, rig).unwrap();
    for &kf in &kfs {
        assert!(thread.send(kf));
    }
    let back_end = thread.finish(&shared).unwrap();
    let events = back_end.closer.events();
    assert_eq!(events.len(), lc.events().len());
    assert!(!events.is_empty(), "no loop closed");
    assert_eq!(
        (events[0].current, events[0].loop_kf),
        (lc.events()[0].current, lc.events()[0].loop_kf)
    );
    let reports = back_end.global_ba_reports();
    assert_eq!(reports.len(), events.len(), "{reports:?}");
    let r = reports[0];
    assert!(!r.aborted, "{r:?}");
    assert_eq!(r.keyframes, N_KF);
    assert_eq!(r.merge.optimised_keyframes, N_KF);
    assert_eq!(r.merge.propagated_keyframes, 0);
    assert!(r.final_cost < r.initial_cost, "{r:?}");
    let st = shared.lock_as(ssp_slam::LockRole::Report).unwrap();
    let mut max_diff: f64 = 0.0;
    for &kf in &kfs {
        let a = st.map.keyframe(kf).unwrap().camera_center();
        let b = inline_map.keyframe(kf).unwrap().camera_center();
        max_diff = max_diff.max((a - b).norm());
    }
    assert!(
        max_diff < 1e-9,
        "threaded and inline keyframes differ by {max_diff} m"
    );
    let k = events[0].current.0 as usize;
    let before = (PER_LAP..N_KF)
        .map(|k| centre_error(&map, kfs[k], k))
        .fold(0.0, f64::max);
    let after = (k..N_KF)
        .map(|k| centre_error(&st.map, kfs[k], k))
        .fold(0.0, f64::max);
    eprintln!(
        "loop {k} ↔ {:?}; drift {before:.2} m → {after:.2} m; global BA {r:?}",
        events[0].loop_kf
    );
    assert!(after < before / 4.0, "drift {before:.2} m → {after:.2} m");
}

#[test]
fn a_failing_loop_thread_is_a_typed_error() {
    let training: Vec<Vec<u8>> = (0..4)
        .map(|k| {
            (0..200 * 32)
                .map(|b| ((b * 31 + k * 17) % 256) as u8)
                .collect()
        })
        .collect();
    let vocab = Arc::new(vocabulary(&training));
    let (map, kfs, _) = chain();
    let shared = Arc::new(Shared::new(map));
    // A thread that panics while holding the map lock poisons it.
    let s = Arc::clone(&shared);
    let poisoned = std::thread::spawn(move || {
        let _guard = s.lock_as(ssp_slam::LockRole::Report).unwrap();
        panic!("poisoning the map lock on purpose");
    })
    .join();
    assert!(poisoned.is_err());
    let back_end = BackEnd::new(vocab, thresholds(), LoopClosingOptions::default(), true);
    let mut thread = LoopClosingThread::spawn(Arc::clone(&shared), back_end, kitti_rig()).unwrap();
    assert!(thread.send(kfs[0]));
    let start = Instant::now();
    let err = loop {
        if let Err(e) = thread.check() {
            break e;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "the thread never stopped"
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    assert!(
        matches!(&err, SlamError::LoopClosing(m) if m.contains("poisoned")),
        "{err:?}"
    );
}

/// In the threaded mode the tracker adds a keyframe's observations before the mapper connects
/// it, so newer keyframes may already be its best covisibles: its parent must still be older
/// (else X → Y → X cycles cut subtrees off the root, and a global-BA merge cannot reach them).
#[test]
fn a_keyframe_parent_is_always_older() {
    let mut map = Map::new(ScalePyramid::new(1.2, 8).unwrap());
    let n = 2 * PER_KF;
    let k0 = map
        .add_keyframe(0, 0.0, Se3::identity(), features())
        .unwrap();
    let k1 = map
        .add_keyframe(1, 0.1, Se3::identity(), features())
        .unwrap();
    let k2 = map
        .add_keyframe(2, 0.2, Se3::identity(), features())
        .unwrap();
    // k0–k1 share 20 points, k1–k2 share all 40 (k2 made before k1 is connected).
    for i in 0..n {
        let owner = if i < PER_KF { k0 } else { k1 };
        let m = map.add_map_point(p_c(i % PER_KF), owner, i).unwrap();
        if owner == k0 {
            map.add_observation(k1, i, m).unwrap();
        }
        map.add_observation(k2, i, m).unwrap();
    }
    map.update_connections(k0).unwrap();
    map.update_connections(k1).unwrap();
    assert_eq!(map.keyframe(k1).unwrap().covisibles()[0].0, k2);
    assert_eq!(map.keyframe(k1).unwrap().parent(), Some(k0));
    map.update_connections(k2).unwrap();
    assert_eq!(map.keyframe(k2).unwrap().parent(), Some(k1));
    assert!(map.keyframe(k0).unwrap().children().contains(&k1));
}
