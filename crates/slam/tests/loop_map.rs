//! Loop detection and correction on a synthetic drifted map.
//!
//! Fixture: 6000 world points on the walls of a ring street (radius 30 m ± 8 m), each with a
//! unique random 256-bit descriptor. 72 keyframes drive around the ring (60 per lap), the last
//! 12 revisiting the places of keyframes 0–11. The map is built as a drifting tracker would:
//! the keyframe poses compose the true relative motions with a small odometry bias (0.5 %
//! forward, 0.0015 rad of yaw per keyframe), points are placed from the keyframe that first sees
//! them, the measurements are the map's own projections (a locally consistent reconstruction:
//! what local BA would leave), and on the second lap the points are created again (duplicates
//! of the first lap's: a point unseen for more than 10 keyframes is lost to the tracker), so
//! nothing but place recognition can connect the start of the first lap with the second. Keypoints
//! carry ±0.3 px noise and descriptors a few flipped bits.
//!
//! Checks: the loop is detected between a second-lap keyframe and a first-lap keyframe of the
//! same place, no loop is detected on the first lap, and after the correction (loop fusion,
//! essential graph, global BA) the drift of the second-lap keyframes falls by more than 4x.
#![allow(non_snake_case)]

mod loop_fixture;

use loop_fixture::*;
use ssp_slam::matcher::MatchThresholds;
use ssp_slam::testing::{kitti_rig, LoopClosing, LoopClosingOptions};
use ssp_slam::DescriptorKind;
use std::sync::Arc;

#[test]
fn drifted_ring_loop_is_detected_and_corrected() {
    let w = world();
    let Built {
        mut map,
        kfs,
        training,
    } = build_map(&w);
    let vocab = vocabulary(&training);
    let rig = kitti_rig();
    let mut lc = LoopClosing::new(
        Arc::new(vocab),
        MatchThresholds::for_kind(DescriptorKind::Binary),
        LoopClosingOptions::default(),
        true,
    );
    let before: Vec<f64> = (PER_LAP..N_KF)
        .map(|k| centre_error(&map, kfs[k], k))
        .collect();
    let (k, e) = first_revisit_loop(&mut lc, &mut map, &rig, &kfs);
    let loop_k = e.loop_kf.0 as usize;
    assert!(e.matches >= 40 && e.inliers >= 20, "{e:?}");
    let after: Vec<f64> = (PER_LAP..N_KF)
        .map(|k| centre_error(&map, kfs[k], k))
        .collect();
    let mb = before.iter().cloned().fold(0.0, f64::max);
    let ma = after[k - PER_LAP..].iter().cloned().fold(0.0, f64::max);
    eprintln!(
        "loop {k} ↔ {loop_k}: {} inliers, {} matches; drift {mb:.2} m → {ma:.2} m; {:?}",
        e.inliers, e.matches, e.essential
    );
    assert!(mb > 2.0, "the fixture should drift: {mb}");
    assert!(ma < mb / 4.0, "drift {mb:.2} m → {ma:.2} m after the loop");
    // The essential graph must converge before the iteration cap, not crawl on conflicting
    // edges (see `loop_closing::correct`: only links to the loop side are loop connections).
    // The fixture's odometry is biased, so the optimum keeps part of the cost (68.5 → 8.8).
    let pg = e.essential.optimiser;
    assert!(
        pg.iterations < ssp_slam::optim::pose_graph::PoseGraphOptions::default().max_iterations
            && pg.final_cost < 0.2 * pg.initial_cost,
        "essential graph stalled: {pg:?}"
    );
}
