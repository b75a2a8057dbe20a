//! Unit tests of [`super`].

use super::*;
use crate::matching::{match_descriptors, MatchOptions, ORB_HAMMING_HIGH};

fn kitti_frame() -> Option<GrayImage> {
    let dir = ssp_testdata::shared("kitti/frames")?;
    let p = std::fs::read_dir(&dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|e| e == "png"));
    match p {
        Some(p) => GrayImage::load(&p).ok(),
        None => {
            eprintln!("skipping: no KITTI frame under {}", dir.display());
            None
        }
    }
}

#[test]
fn orb_on_a_real_kitti_frame() {
    let Some(img) = kitti_frame() else { return };
    let mut orb = OrbExtractor::orb_slam2_kitti().unwrap();
    let f = orb.extract(&img).unwrap();
    assert!(f.len() > 1000 && f.len() <= 2000, "{}", f.len());
    assert_eq!(f.descriptors.len(), f.len());
    assert!(f.keypoints.iter().any(|k| k.octave > 0));
    assert!(f.keypoints.windows(2).all(|w| w[0].score >= w[1].score));
    // Matching an image with itself: every feature matches itself at distance 0.
    let opts = MatchOptions {
        max_distance: Some(ORB_HAMMING_HIGH),
        ..MatchOptions::default()
    };
    let m = match_descriptors(&f.descriptors, &f.descriptors, &opts).unwrap();
    let exact = m.iter().filter(|x| x.distance == 0.0).count();
    assert!(exact as f32 > 0.95 * f.len() as f32);
}

#[test]
fn sift_on_a_real_kitti_frame() {
    let Some(img) = kitti_frame() else { return };
    let mut sift = SiftExtractor::new().unwrap();
    let f = sift.extract(&img).unwrap();
    assert!(f.len() > 300, "{}", f.len());
    assert_eq!(f.descriptors.dim(), SIFT_DIM);
    assert_eq!(f.descriptors.len(), f.len());
}
