//! Sim(3) loop closing on a monocular map with scale drift.
//!
//! Fixture: the ring street of `loop_map.rs` driven 1.2 times (72 keyframes, the last 12
//! revisiting keyframes 0–11), built as a *monocular* tracker would: keyframes carry no stereo
//! match, and the map shrinks by 0.5 % per keyframe (relative motions and new points scaled by
//! `0.995^k`, so the second lap is mapped at ≈ 0.72 of the first lap's scale; on top of the
//! odometry bias of `loop_map.rs`). Only a similarity can close such a loop.
//!
//! Checks: with `fix_scale = false` the loop is found between a second-lap keyframe and the
//! first-lap keyframe of the same place, the estimated loop transform carries the scale jump
//! (`S_cw.scale` within 5 % of the true ratio), and after the correction (Sim(3) correction of
//! the neighbourhood, Sim(3) essential graph, global BA on monocular observations) the local
//! scale of the second lap — mean distance between consecutive keyframes over the true 3.14 m
//! step — is within 10 % of 1 (from ≈ 0.72) and within 6 % of the first lap's, and its
//! keyframes' drift falls by more than 4x.
#![allow(non_snake_case)]

mod loop_fixture;

use loop_fixture::*;
use ssp_slam::matcher::MatchThresholds;
use ssp_slam::testing::{kitti_rig, LoopClosing, LoopClosingOptions};
use ssp_slam::{DescriptorKind, KeyFrameId, Map};
use std::sync::Arc;

/// Per-keyframe scale drift of the fixture (0.5 %).
const SCALE_DRIFT: f64 = 0.005;

/// Mean distance between consecutive keyframe centres over `ks`, relative to the ground truth.
fn local_scale(map: &Map, kfs: &[KeyFrameId], ks: std::ops::Range<usize>) -> f64 {
    let (mut est, mut gt) = (0.0, 0.0);
    for k in ks.start + 1..ks.end {
        let a = map.keyframe(kfs[k - 1]).unwrap().camera_center();
        let b = map.keyframe(kfs[k]).unwrap().camera_center();
        est += (b - a).norm();
        gt += (gt_pose(k).translation - gt_pose(k - 1).translation).norm();
    }
    est / gt
}

#[test]
fn a_monocular_loop_with_scale_drift_is_closed_in_sim3() {
    let w = world();
    let Built {
        mut map,
        kfs,
        training,
    } = build_map_with(&w, true, SCALE_DRIFT);
    assert!(map
        .keyframes()
        .all(|k| k.features.stereo.iter().all(Option::is_none)));
    let rig = kitti_rig();
    let mut lc = LoopClosing::new(
        Arc::new(vocabulary(&training)),
        MatchThresholds::for_kind(DescriptorKind::Binary),
        LoopClosingOptions {
            fix_scale: false,
            ..LoopClosingOptions::default()
        },
        true,
    );
    let scale_before = local_scale(&map, &kfs, PER_LAP..N_KF);
    let drift_before = (PER_LAP..N_KF)
        .map(|k| centre_error(&map, kfs[k], k))
        .fold(0.0, f64::max);
    let (k, e) = first_revisit_loop(&mut lc, &mut map, &rig, &kfs);
    let loop_k = e.loop_kf.0 as usize;
    // S_cw maps the loop side's world into the current camera: its scale is the ratio of the
    // current keyframe's map scale to the loop keyframe's.
    let true_ratio = map_scale(k, SCALE_DRIFT) / map_scale(loop_k, SCALE_DRIFT);
    let scale_after = local_scale(&map, &kfs, k..N_KF);
    // The scale of the second lap against the first (gauge-free: a monocular map's global
    // scale is free in the global BA).
    let consistency = scale_after / local_scale(&map, &kfs, 0..PER_LAP);
    let drift_after = (k..N_KF)
        .map(|k| centre_error(&map, kfs[k], k))
        .fold(0.0, f64::max);
    eprintln!(
        "loop {k} ↔ {loop_k}: {} inliers, {} matches, S_cw scale {:.4} (true {true_ratio:.4}); \
         local scale of the second lap {scale_before:.3} → {scale_after:.3} (against the \
         first lap {consistency:.3}); drift {drift_before:.2} m → {drift_after:.2} m; {:?}",
        e.inliers, e.matches, e.S_cw.scale, e.essential
    );
    assert!(
        (e.S_cw.scale / true_ratio - 1.0).abs() < 0.05,
        "loop scale {} vs {true_ratio}",
        e.S_cw.scale
    );
    assert!(
        scale_before < 0.8,
        "the fixture should drift in scale: {scale_before}"
    );
    assert!(
        (scale_after - 1.0).abs() < 0.1,
        "local scale {scale_before:.3} → {scale_after:.3}"
    );
    assert!(
        (consistency - 1.0).abs() < 0.06,
        "second lap / first lap scale {consistency:.3}"
    );
    // Session 5 (OptimizeSim3, translation residuals in scene-depth units): 8.26 → 0.78 m.
    assert!(
        drift_after < drift_before / 4.0,
        "drift {drift_before:.2} m → {drift_after:.2} m"
    );
}
