//! The synthetic sequences carry features a real detector finds and matches consistently with
//! the ground-truth motion.
//!
//! For consecutive frames `a`, `b` with written poses `T_w_a`, `T_w_b`, the relative motion
//! `T_b_a = T_w_b⁻¹ T_w_a = (R, t)` gives the essential matrix `E = [t]ₓ R`; a correct match
//! `(x_a, x_b)` (normalised coordinates `K⁻¹ (u, v, 1)`) satisfies `x_bᵀ E x_a = 0`. Its distance
//! to the epipolar line `l = E x_a` is `|x_bᵀ l| / ‖l₁,₂‖` (times fx for pixels).
#![allow(non_snake_case)]

use ssp_features::baselines::OrbExtractor;
use ssp_features::matching::{match_descriptors, MatchOptions, ORB_HAMMING_LOW};
use ssp_features::{Extractor, GrayImage};
use ssp_geometry::{so3, Vec3};
use ssp_synth::{self as synth, path, PathSource, Preset, SynthOptions, TextureSource};

/// ORB-SLAM2's KITTI tracking asks for 2000 ORB features; at least this many must be found.
const MIN_KEYPOINTS: usize = 500;
/// Epipolar distance (pixels) of an inlier: ORB keypoints of pyramid level 4 are quantised to
/// 1.2⁴ ≈ 2 px.
const INLIER_PX: f64 = 2.0;

#[test]
fn orb_finds_and_matches_features_consistent_with_ground_truth() {
    let Some(photos) = ssp_testdata::shared("photos") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let mut opt = SynthOptions::new(
        PathSource::Preset(Preset::Loop),
        dir.path().to_path_buf(),
        0,
        TextureSource::Photos(photos),
    );
    // Frames 80-83 drive through the first corner (radius 12 m, ≈ 4° of yaw per frame), so
    // the essential matrix tests rotation as well as translation.
    opt.frames = Some(4);
    opt.start = 80;
    let summary = synth::generate(&opt, &|_, _| true).unwrap();
    let poses = path::read_kitti_poses(&dir.path().join("poses/00.txt")).unwrap();
    let rig = synth::stereo_rig(1.0, None, None).unwrap();
    let cam = rig.left;
    let mut orb = OrbExtractor::orb_slam2_kitti().unwrap();
    let features: Vec<_> = (0..summary.frames_written)
        .map(|k| {
            let p = summary.sequence_dir.join(format!("image_0/{k:06}.png"));
            let img = image::open(&p).unwrap().to_luma8();
            let grey =
                GrayImage::from_u8(img.width() as usize, img.height() as usize, img.as_raw())
                    .unwrap();
            orb.extract(&grey).unwrap()
        })
        .collect();
    for (k, f) in features.iter().enumerate() {
        assert!(
            f.keypoints.len() >= MIN_KEYPOINTS,
            "frame {k}: only {} ORB keypoints",
            f.keypoints.len()
        );
    }
    let opts = MatchOptions {
        mutual: true,
        ratio: Some(0.8),
        max_distance: Some(ORB_HAMMING_LOW),
    };
    for k in 0..features.len() - 1 {
        let (fa, fb) = (&features[k], &features[k + 1]);
        let matches = match_descriptors(&fa.descriptors, &fb.descriptors, &opts).unwrap();
        let T_b_a = poses[k + 1].inverse().compose(&poses[k]);
        let E = so3::hat(&T_b_a.translation) * T_b_a.rotation;
        let norm = |x: f32, y: f32| {
            Vec3::new(
                (x as f64 - cam.cx) / cam.fx,
                (y as f64 - cam.cy) / cam.fy,
                1.0,
            )
        };
        let count_inliers = |E: &ssp_geometry::Mat3| {
            matches
                .iter()
                .filter(|m| {
                    let (ka, kb) = (&fa.keypoints[m.query], &fb.keypoints[m.train]);
                    let l = E * norm(ka.x, ka.y);
                    let d = norm(kb.x, kb.y).dot(&l).abs() / l.xy().norm() * cam.fx;
                    d < INLIER_PX
                })
                .count()
        };
        let inliers = count_inliers(&E);
        // The same translation without the rotation explains far fewer matches.
        let E_no_rotation = so3::hat(&T_b_a.translation);
        let wrong = count_inliers(&E_no_rotation) as f64 / matches.len().max(1) as f64;
        assert!(
            T_b_a.rotation_angle().to_degrees() > 2.0,
            "frames {k}-{} do not turn",
            k + 1
        );
        assert!(
            wrong < 0.5,
            "a wrong motion explains {wrong} of the matches"
        );
        let ratio = inliers as f64 / matches.len().max(1) as f64;
        eprintln!(
            "frames {k}-{}: {} / {} keypoints, {} matches, {inliers} epipolar inliers ({:.1} %)",
            k + 1,
            fa.keypoints.len(),
            fb.keypoints.len(),
            matches.len(),
            100.0 * ratio
        );
        assert!(matches.len() >= 200, "only {} matches", matches.len());
        assert!(ratio > 0.8, "inlier ratio {ratio} for frames {k}-{}", k + 1);
    }
}
