//! Recovery after a 15-frame blackout, through [`ssp_slam::System`] with the back end on.
//!
//! Fixture (feature level, not an extractor): 8000 seeded 3-D points along a 400 m street, each
//! with a unique random 32-D unit descriptor (plus per-observation noise), projected into the
//! KITTI rig along a straight drive at 1 m per frame with ±0.3 px noise. Frames 25–39 carry no
//! keypoints at all (what a black image gives). The system, fed these features, must be
//! tracking again within 5 frames after the blackout (frame 44 at the latest), and the pose
//! after recovery must be right (error below 0.3 m). The same run without the back end is
//! printed for comparison (its reference-keyframe fallback starts from the pose of frame 24).
//!
//! The same fixture checks a saved and reloaded map ([`ssp_slam::map_restore`]): a map made on
//! frames 0–24 goes through the map file format and a new system starts on it at frame 10 of
//! the drive; its first frame must be relocalised by bag of words, every pose must be in the
//! saved map's world frame (within 0.3 m of the ground truth, where a fresh system would
//! start at the origin, 10 m off), and in localisation-only mode no keyframe may be added;
//! this holds for each descriptor encoding of the file (f32, f16, q8).
#![allow(non_snake_case)]

mod point_world;

use point_world::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssp_features::Features;
use ssp_geometry::{Se3, Vec3};
use ssp_slam::bow::{DescriptorRows, Vocabulary, VocabularyParams};
use ssp_slam::map_io::{self, DescriptorEncoding, MapHeader};
use ssp_slam::testing::kitti_rig;
use ssp_slam::{
    DescriptorKind, LoadedMapMode, NoExtractor, ScalePyramid, SlamConfig, System, TrackState,
};
use std::sync::Arc;

const N_POINTS: usize = 8000;
const N_FRAMES: usize = 60;
const BLACK_FROM: usize = 25;
const BLACK_TO: usize = 39;
const MAX_FRAMES_TO_RECOVER: usize = 5;

fn world() -> World {
    world_of(21, N_POINTS, |rng| {
        let side = if rng.random_bool(0.5) { -1.0 } else { 1.0 };
        Vec3::new(
            side * rng.random_range(4.0..12.0),
            rng.random_range(-4.0..1.5),
            rng.random_range(-5.0..400.0),
        )
    })
}

fn gt_pose(t: usize) -> Se3 {
    Se3::new(nalgebra::Matrix3::identity(), Vec3::new(0.0, 0.0, t as f64))
}

fn features(w: &World, t: usize, rng: &mut ChaCha8Rng) -> (Features, Features) {
    let rig = kitti_rig();
    let (width, height) = (rig.left.width as usize, rig.left.height as usize);
    let mut lk = Vec::new();
    let mut ld = Vec::new();
    let mut rk = Vec::new();
    let mut rd = Vec::new();
    if !(BLACK_FROM..=BLACK_TO).contains(&t) {
        let T_c_w = gt_pose(t).inverse();
        for (p, d) in w.points.iter().zip(&w.descriptors) {
            let p_c = T_c_w.transform_point(p);
            if !(1.0..60.0).contains(&p_c.z) {
                continue;
            }
            let Some(s) = rig.project_stereo(&p_c) else {
                continue;
            };
            if !(s.x > 2.0 && s.x < width as f64 - 2.0 && s.y > 2.0 && s.y < height as f64 - 2.0)
                || s.z < 2.0
            {
                continue;
            }
            let ny = rng.random_range(-0.3..0.3);
            for (kps, ds, u) in [(&mut lk, &mut ld, s.x), (&mut rk, &mut rd, s.z)] {
                kps.push(keypoint(
                    (u + rng.random_range(-0.3..0.3)) as f32,
                    (s.y + ny) as f32,
                ));
                ds.extend(d.iter().map(|v| v + rng.random_range(-0.03..0.03)));
            }
        }
    }
    (
        float_features(width, height, lk, ld),
        float_features(width, height, rk, rd),
    )
}

/// A vocabulary trained on a different drive of the same kind of street (another seed).
fn vocabulary() -> Vocabulary {
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let sets: Vec<Vec<f32>> = (0..20)
        .map(|_| (0..400).flat_map(|_| unit(&mut rng)).collect())
        .collect();
    let rows: Vec<DescriptorRows> = sets
        .iter()
        .map(|s| DescriptorRows::float(DIM, s).unwrap())
        .collect();
    Vocabulary::build(
        &rows,
        "fixture",
        &VocabularyParams {
            k: 6,
            levels: 3,
            ..Default::default()
        },
        &|_, _| {},
    )
    .unwrap()
}

fn fixture_config() -> SlamConfig {
    let mut c = SlamConfig::new(kitti_rig(), ScalePyramid::new(1.0, 1).unwrap());
    c.min_init_points = 300;
    c.deterministic = true;
    c
}

fn run(back_end: bool) -> (Vec<TrackState>, Vec<Se3>, Vec<usize>, Vec<usize>) {
    run_mode(back_end, true)
}

/// [`run`] with local mapping (and loop closing) inline (`deterministic`) or in their threads.
fn run_mode(
    back_end: bool,
    deterministic: bool,
) -> (Vec<TrackState>, Vec<Se3>, Vec<usize>, Vec<usize>) {
    let w = world();
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let mut config = fixture_config();
    config.deterministic = deterministic;
    let mut sys = System::without_extractor(config, DescriptorKind::Float).unwrap();
    if back_end {
        sys.enable_back_end(Arc::new(vocabulary()), true, 0)
            .unwrap();
    }
    let mut states = Vec::new();
    let mut poses = Vec::new();
    for t in 0..N_FRAMES {
        let (l, r) = features(&w, t, &mut rng);
        let res = sys
            .track_stereo_features(l, r, None, t as f64 * 0.1)
            .unwrap_or_else(|e| panic!("frame {t}: {e}"));
        states.push(res.state);
        poses.push(res.T_w_c);
    }
    sys.shutdown().unwrap();
    let (reloc, rec) = match sys.back_end() {
        Some(b) => (
            b.relocalisations().iter().map(|r| r.0).collect(),
            b.recoveries().to_vec(),
        ),
        None => (Vec::new(), Vec::new()),
    };
    (states, poses, reloc, rec)
}

/// The first frame tracked again after the blackout, checked to be within
/// [`MAX_FRAMES_TO_RECOVER`] of its end.
fn first_tracked_after_blackout(states: &[TrackState], reloc: &[usize], rec: &[usize]) -> usize {
    let first_ok = (BLACK_TO + 1..N_FRAMES)
        .find(|&t| states[t] == TrackState::Ok)
        .expect("never tracked again");
    assert!(
        first_ok <= BLACK_TO + MAX_FRAMES_TO_RECOVER,
        "tracked again at frame {first_ok} (relocalisations {reloc:?}, predictions {rec:?})"
    );
    first_ok
}

#[test]
fn tracking_resumes_within_five_frames_after_a_blackout() {
    let (states, poses, reloc, rec) = run(true);
    assert!(states[..BLACK_FROM].iter().all(|s| *s == TrackState::Ok));
    assert!(states[BLACK_FROM..=BLACK_TO]
        .iter()
        .all(|s| *s == TrackState::Lost));
    let first_ok = first_tracked_after_blackout(&states, &reloc, &rec);
    assert!(states[first_ok..].iter().all(|s| *s == TrackState::Ok));
    for (t, pose) in poses.iter().enumerate().skip(first_ok) {
        let err = (pose.translation - gt_pose(t).translation).norm();
        assert!(err < 0.3, "frame {t}: {err} m");
    }
    assert!(!reloc.is_empty() || !rec.is_empty());
    eprintln!("recovered at frame {first_ok}: relocalisations {reloc:?}, predictions {rec:?}");
    // The baseline without the back end does not recover.
    let (states, ..) = run(false);
    eprintln!(
        "without the back end: {} of the {} frames after the blackout tracked",
        states[BLACK_TO + 1..]
            .iter()
            .filter(|s| **s == TrackState::Ok)
            .count(),
        N_FRAMES - BLACK_TO - 1
    );
}

/// The same recovery with local mapping and loop closing in their own threads: the keyframe
/// database is then filled by the loop-closing thread, and the tracker reaches the back end
/// through its lock.
#[test]
fn threaded_back_end_recovers_after_a_blackout() {
    let (states, poses, reloc, rec) = run_mode(true, false);
    let first_ok = first_tracked_after_blackout(&states, &reloc, &rec);
    assert!(!reloc.is_empty() || !rec.is_empty());
    // The threaded keyframe timing varies from run to run (errors of 0.30–0.53 m after the
    // blackout seen over 10 runs, with or without the loop-closing thread, against < 0.3 m
    // inline); a wrong recovery would be metres off.
    for (t, pose) in poses.iter().enumerate().skip(first_ok) {
        let err = (pose.translation - gt_pose(t).translation).norm();
        assert!(err < THREADED_MAX_ERROR_M, "frame {t}: {err} m");
    }
}

/// Dropping a threaded system with its loop-closing thread, without `shutdown`, returns (the
/// threads are stopped and joined, a running global BA aborted).
#[test]
fn dropping_a_threaded_system_without_shutdown_returns() {
    let w = world();
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let mut config = fixture_config();
    config.deterministic = false;
    let mut sys = System::without_extractor(config, DescriptorKind::Float).unwrap();
    sys.enable_back_end(Arc::new(vocabulary()), true, 0)
        .unwrap();
    for t in 0..BLACK_FROM {
        let (l, r) = features(&w, t, &mut rng);
        let res = sys
            .track_stereo_features(l, r, None, t as f64 * 0.1)
            .unwrap();
        assert_eq!(res.state, TrackState::Ok, "frame {t}");
    }
    assert!(sys.back_end().is_some());
    drop(sys);
}

/// Position error bound after the blackout in the threaded mode (metres).
const THREADED_MAX_ERROR_M: f64 = 1.0;

/// Frames mapped before saving, and the first frame of the drive the reloaded system sees.
const MAPPED_FRAMES: usize = BLACK_FROM;
const RELOAD_FROM: usize = 10;
const RELOAD_FRAMES: usize = 10;

#[test]
fn a_reloaded_map_relocalises_the_first_frame_and_tracks_in_its_frame() {
    let w = world();
    let vocab = Arc::new(vocabulary());
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let mut sys = System::without_extractor(fixture_config(), DescriptorKind::Float).unwrap();
    sys.enable_back_end(Arc::clone(&vocab), false, 0).unwrap();
    for t in 0..MAPPED_FRAMES {
        let (l, r) = features(&w, t, &mut rng);
        sys.track_stereo_features(l, r, None, t as f64 * 0.1)
            .unwrap();
    }
    sys.shutdown().unwrap();
    let header = MapHeader {
        extractor: "fixture".into(),
        descriptor_kind: DescriptorKind::Float,
        descriptor_dim: DIM,
        vocabulary: Some("fixture".into()),
    };
    let files: Vec<(DescriptorEncoding, Vec<u8>)> = DescriptorEncoding::ALL
        .into_iter()
        .map(|e| {
            (
                e,
                sys.with_map(|m| map_io::to_bytes_with(m, &header, e))
                    .unwrap(),
            )
        })
        .collect();
    let saved_keyframes = sys.with_map(|m| m.num_keyframes());
    drop(sys);
    // The reloaded runs all see the same frames (same noise), so that the encodings compare.
    let reload_frames: Vec<(Features, Features)> = (0..RELOAD_FRAMES)
        .map(|k| features(&w, RELOAD_FROM + k, &mut rng))
        .collect();
    // Poses of the f32 file's runs, by mode.
    let mut f32_poses: Vec<(LoadedMapMode, Vec<Vec3>)> = Vec::new();

    let modes = [
        LoadedMapMode::LocalizationOnly,
        LoadedMapMode::ContinueMapping,
    ];
    for ((encoding, bytes), mode) in files
        .iter()
        .flat_map(|f| modes.iter().map(move |&m| (f, m)))
    {
        let mode_name = format!("{mode:?}, {encoding} ({} bytes)", bytes.len());
        let (_, map) = map_io::from_bytes(bytes, "fixture.sspmap").unwrap();
        let mut sys: System<NoExtractor> =
            System::without_extractor(fixture_config(), DescriptorKind::Float)
                .unwrap()
                .load_map(map, mode)
                .unwrap();
        sys.enable_back_end(Arc::clone(&vocab), false, 0).unwrap();
        let mut poses = Vec::new();
        for (k, (l, r)) in reload_frames.iter().cloned().enumerate() {
            let t = RELOAD_FROM + k;
            let res = sys
                .track_stereo_features(l, r, None, k as f64 * 0.1)
                .unwrap();
            assert_eq!(res.state, TrackState::Ok, "{mode_name}: frame {k}");
            let err = (res.T_w_c.translation - gt_pose(t).translation).norm();
            assert!(err < 0.3, "{mode_name}: frame {k} (drive {t}): {err} m");
            poses.push(res.T_w_c.translation);
        }
        // The lossy encodings track where the exact one does.
        match f32_poses.iter().find(|(m, _)| *m == mode) {
            None => f32_poses.push((mode, poses)),
            Some((_, exact)) => {
                let diff = exact
                    .iter()
                    .zip(&poses)
                    .map(|(a, b)| (a - b).norm())
                    .fold(0.0, f64::max);
                eprintln!("{mode_name}: largest position difference to f32 {diff:.2e} m");
                assert!(
                    diff < 0.05,
                    "{mode_name}: {diff} m from the f32 file's poses"
                );
            }
        }
        sys.shutdown().unwrap();
        let b = sys.back_end().unwrap();
        assert_eq!(
            b.relocalisations().first().map(|r| r.0),
            Some(0),
            "{mode_name}"
        );
        let n_kf = sys.with_map(|m| m.num_keyframes());
        match mode {
            LoadedMapMode::LocalizationOnly => {
                assert!(sys.is_localization_only());
                assert_eq!(n_kf, saved_keyframes);
            }
            LoadedMapMode::ContinueMapping => assert!(n_kf >= saved_keyframes),
        }
    }
}
