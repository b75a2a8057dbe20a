//! Relocalisation against the drifted ring map of `loop_fixture` (see `loop_map.rs`).
//!
//! A query frame is rendered from the true pose of keyframe 30's place with fresh noise: bag of
//! words + EPnP RANSAC + pose optimisation must put it where the *map* has that place (the map
//! pose of keyframe 30, which differs from the truth by the drift); a frame of an unmapped
//! place (looking out of the ring, no mapped point in view) must not relocalise. The recovery
//! from a prediction must converge from a pose 0.36 m and 0.5° off.
#![allow(non_snake_case)]

mod loop_fixture;

use loop_fixture::*;
use nalgebra::Vector6;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ssp_geometry::{Se3, Vec3};
use ssp_slam::frame::Frame;
use ssp_slam::matcher::MatchThresholds;
use ssp_slam::testing::{
    kitti_rig, relocalise, track_from_prediction, PlaceRecognition, RelocOptions,
};
use ssp_slam::DescriptorKind;
use std::sync::Arc;

const PLACE: usize = 30;

fn frame(features: ssp_slam::map::FrameFeatures) -> Frame {
    let rig = kitti_rig();
    Frame::new(
        0,
        0.0,
        rig.left.width as usize,
        rig.left.height as usize,
        features,
    )
    .unwrap()
}

#[test]
fn a_frame_of_a_mapped_place_is_relocalised_in_the_map_frame() {
    let w = world();
    let Built { map, kfs, training } = build_map(&w);
    let mut places = PlaceRecognition::new(Arc::new(vocabulary(&training)));
    for &kf in &kfs[..PER_LAP] {
        places.insert(&map, kf).unwrap();
    }
    let rig = kitti_rig();
    let th = MatchThresholds::for_kind(DescriptorKind::Binary);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut f = frame(view_features(&w, &gt_pose(PLACE), 99));
    let r = relocalise(
        &mut f,
        &map,
        &places,
        &rig,
        &th,
        &RelocOptions::default(),
        &mut rng,
    )
    .unwrap()
    .expect("relocalised");
    assert!(r.inliers >= 50, "{r:?}");
    assert!(
        (r.keyframe.0 as i64 - PLACE as i64).abs() <= 2,
        "relocalised against {:?}",
        r.keyframe
    );
    let map_centre = map.keyframe(kfs[PLACE]).unwrap().camera_center();
    let centre = f.T_c_w.unwrap().inverse().translation;
    let truth = gt_pose(PLACE).translation;
    // The map has this place 1.7 m away from the truth (drift); the relocalised pose follows
    // the map (within its local distortion, 0.2 m), not the truth.
    assert!((map_centre - truth).norm() > 1.0);
    assert!(
        (centre - map_centre).norm() < 0.3,
        "relocalised at {centre}, the map has the place at {map_centre}"
    );
    assert!(f.map_points.iter().flatten().count() >= 50);

    // Looking outward from the ring centre at the sky: nothing mapped in view.
    let away = Se3::new(
        ssp_geometry::so3::exp(&Vec3::new(std::f64::consts::FRAC_PI_2, 0.0, 0.0)),
        Vec3::zeros(),
    );
    let mut g = frame(view_features(&w, &away, 7));
    let none = relocalise(
        &mut g,
        &map,
        &places,
        &rig,
        &th,
        &RelocOptions::default(),
        &mut rng,
    )
    .unwrap();
    assert!(none.is_none(), "{none:?}");
    assert!(g.T_c_w.is_none());
}

#[test]
fn a_predicted_pose_is_refined_against_the_local_map() {
    let w = world();
    let Built { map, kfs, .. } = build_map(&w);
    let rig = kitti_rig();
    let th = MatchThresholds::for_kind(DescriptorKind::Binary);
    let T_map = map.keyframe(kfs[PLACE]).unwrap().T_c_w;
    let off = Se3::exp(&Vector6::new(0.2, 0.0, 0.3, 0.0, 0.009, 0.0));
    let mut f = frame(view_features(&w, &gt_pose(PLACE), 3));
    let n = track_from_prediction(
        &mut f,
        &map,
        kfs[PLACE - 1],
        &off.compose(&T_map),
        &rig,
        &th,
    )
    .unwrap()
    .expect("tracked from the prediction");
    assert!(n >= 50, "{n} inliers");
    let err = (f.T_c_w.unwrap().inverse().translation - T_map.inverse().translation).norm();
    assert!(err < 0.3, "{err} m from the map pose");
}
