//! Stereo matching on real rectified pairs, by both matchers: [`ssp_slam::frame::stereo_match`]
//! (left and right keypoints matched by descriptor) and
//! [`ssp_slam::stereo_rows::stereo_by_rows`] (left keypoints searched for in the right image):
//!
//! - KITTI odometry 06, frame 12 (`../shared/data/kitti/frames/kitti06-12.png` + `-R.png`),
//!   KITTI 04-12 calibration (fx 707.0912, cx 601.8873, cy 183.1104, baseline 0.5372 m, as
//!   `configs/KITTI04-12.toml`), with ORB (ORB-SLAM2 KITTI settings: 2000 features, 1.2, 8
//!   levels) and with sp-v1 (Magic Leap weights, top-2000, one level). Depth `z = fx·b/d`. A
//!   street scene seen from a car: hundreds of matches, a median depth of tens of metres
//!   (8–45 m: trees, cars and facades down the road), a good share inside ORB-SLAM2's close
//!   range (< 40 b), and, where the extractor finds points on the ground (rows ≥ 50 px below
//!   cy), depths that agree with the road plane 1.65 m below the camera, `z = fx·h/(v − cy)`.
//! - The slambook2 KITTI-like pair (`../shared/data/stereo/slambook2_kitti_like`): our
//!   sub-pixel disparities at ORB keypoints against its 8-bit dense disparity map.
//!
//! The same checks hold for both. Counts and medians are printed (`--nocapture`) and reported
//! in docs/RESULTS.md.
//! Skips with a message when the data are missing (`ssp_testdata::shared`; a failure with
//! `SSP_REQUIRE_DATA=1`).

use ssp_features::baselines::OrbExtractor;
use ssp_features::superpoint::{SuperPointExtractor, SuperPointOptions};
use ssp_features::{Arch, Extractor, GrayImage, PostConfig};
use ssp_geometry::{PinholeCamera, StereoRig};
use ssp_slam::frame::{stereo_match, StereoOptions};
use ssp_slam::matcher::MatchThresholds;
use ssp_slam::stereo_rows::{stereo_by_rows, RowStereoOptions};
use ssp_slam::ScalePyramid;
use std::path::Path;

/// KITTI 04-12 left camera (ORB-SLAM2 `KITTI04-12.yaml`).
const FX: f64 = 707.0912;
const CX: f64 = 601.8873;
const CY: f64 = 183.1104;
/// KITTI 04-12 baseline (m): bf / fx = 379.8145 / 707.0912.
const BASELINE: f64 = 0.5372;
/// ORB-SLAM2's KITTI extractor settings.
const N_FEATURES: i32 = 2000;
const ORB_SCALE: f32 = 1.2;
const ORB_LEVELS: i32 = 8;
/// KITTI camera height above the road (m; Geiger et al. 2013, the car's sensor setup).
const CAMERA_HEIGHT: f64 = 1.65;
/// Ground rows: at least this many pixels below the principal point (≈ 20 m and closer) ...
const GROUND_ROWS_BELOW_CY: f64 = 50.0;
/// ... and between these columns (excludes the box on the right of frame 12 and the image
/// borders; the pole and tree trunks are thin and outvoted by the median).
const GROUND_X_MIN: f64 = 60.0;
/// See [`GROUND_X_MIN`].
const GROUND_X_MAX: f64 = 1100.0;
/// A street scene with buildings and trees down the road: hundreds of matches, median depth
/// in this range (metres). Measured: ORB 1390 matches, 22.0 m; sp-v1 567, 31.2 m; with the
/// row matcher ORB 1534, 21.6 m, sp-v1 621, 30.7 m (ground ratio 0.84).
const MEDIAN_DEPTH_RANGE_M: (f64, f64) = (8.0, 45.0);
/// See [`MEDIAN_DEPTH_RANGE_M`].
const MIN_MATCHES: usize = 300;
/// Ground points needed for the plane check.
const MIN_GROUND_POINTS: usize = 20;
/// Median stereo depth / flat-plane depth of the ground points. The flat, zero-pitch plane is
/// crude (KITTI's camera pitch and the road slope shift the horizon by a few pixels, the
/// pavement is a kerb higher): measured 0.85 with sp-v1; a wrong baseline or focal length
/// (factor 2) would fall far outside.
const GROUND_RATIO_RANGE: (f64, f64) = (0.7, 1.3);
/// The row matcher on the slambook2 pair at ORB keypoints: comparable matches, median
/// |Δd| to the dense map and share within 2 px. Measured: 1372 matches, 0.32 px, 97.4 %
/// (the two-pass matcher: 1246, 0.43 px, 94.5 %).
const ROWS_MIN_COMPARABLE: usize = 1000;
/// See [`ROWS_MIN_COMPARABLE`].
const ROWS_MAX_MEDIAN_PX: f64 = 0.6;
/// See [`ROWS_MIN_COMPARABLE`].
const ROWS_MIN_WITHIN_2PX: f64 = 0.92;
/// Close-point threshold in baselines (ORB-SLAM2 KITTI04-12 `ThDepth`: 40).
const TH_DEPTH_BASELINES: f64 = 40.0;

fn rig(width: usize, height: usize, fx: f64, cx: f64, cy: f64, b: f64) -> StereoRig {
    let cam = PinholeCamera::new(fx, fx, cx, cy, width as u32, height as u32).unwrap();
    StereoRig::new(cam, b).unwrap()
}

/// How the left keypoints get their right columns.
#[derive(Debug, Clone, Copy)]
enum Matcher {
    /// Right keypoints and descriptors, [`stereo_match`].
    TwoPass,
    /// The right image searched along the row, [`stereo_by_rows`] with its defaults.
    Rows,
}

/// Stereo matches of one pair: (left x, left y, disparity, depth) per matched keypoint.
fn matches(
    ex: &mut dyn Extractor,
    left: &GrayImage,
    right: &GrayImage,
    rig: &StereoRig,
    pyramid: &ScalePyramid,
    matcher: Matcher,
) -> Vec<(f64, f64, f64, f64)> {
    let fl = ex.extract(left).unwrap();
    let st = match matcher {
        Matcher::TwoPass => {
            let fr = ex.extract(right).unwrap();
            let th = MatchThresholds::for_kind(ex.descriptor_kind());
            stereo_match(
                &fl.keypoints,
                &fl.descriptors,
                &fr.keypoints,
                &fr.descriptors,
                Some((left, right)),
                rig,
                pyramid,
                &StereoOptions {
                    max_descriptor_distance: th.stereo(),
                },
            )
            .unwrap()
        }
        Matcher::Rows => stereo_by_rows(
            &fl.keypoints,
            left,
            right,
            rig,
            &RowStereoOptions::default(),
        )
        .unwrap(),
    };
    fl.keypoints
        .iter()
        .zip(&st)
        .filter_map(|(k, s)| {
            s.map(|s| {
                let x = f64::from(k.x);
                (x, f64::from(k.y), x - s.u_right, s.depth)
            })
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Checks the KITTI 06 pair for one extractor; returns (count, median depth).
/// `dir`: the folder of the KITTI frames.
fn check_kitti(
    name: &str,
    dir: &Path,
    ex: &mut dyn Extractor,
    pyramid: &ScalePyramid,
    matcher: Matcher,
) -> (usize, f64) {
    let name = format!("{name}, {matcher:?}");
    let left = GrayImage::load(&dir.join("kitti06-12.png")).unwrap();
    let right = GrayImage::load(&dir.join("kitti06-12-R.png")).unwrap();
    let rig = rig(left.width(), left.height(), FX, CX, CY, BASELINE);
    let m = matches(ex, &left, &right, &rig, pyramid, matcher);
    let depths: Vec<f64> = m.iter().map(|t| t.3).collect();
    let n = depths.len();
    let med = median(depths.clone());
    let th_depth = TH_DEPTH_BASELINES * BASELINE;
    let close = depths.iter().filter(|&&z| z < th_depth).count();
    // Metric check on the ground: below the horizon the scene is road, pavement and grass, a
    // plane `CAMERA_HEIGHT` below the camera, whose depth at row v is fx·h / (v − cy).
    let ground: Vec<f64> = m
        .iter()
        .filter(|t| t.1 > CY + GROUND_ROWS_BELOW_CY && t.0 > GROUND_X_MIN && t.0 < GROUND_X_MAX)
        .map(|t| t.3 / (FX * CAMERA_HEIGHT / (t.1 - CY)))
        .collect();
    let ground_ratio = if ground.is_empty() {
        f64::NAN
    } else {
        median(ground.clone())
    };
    println!(
        "KITTI 06 frame 12, {name}: {n} stereo matches, median depth {med:.2} m, {close} closer \
         than {th_depth:.1} m; ground rows: {} points, median depth / plane depth {ground_ratio:.3}",
        ground.len()
    );
    assert!(depths.iter().all(|z| z.is_finite() && *z > 0.0));
    assert!(n >= MIN_MATCHES, "{name}: only {n} stereo matches");
    assert!(
        (MEDIAN_DEPTH_RANGE_M.0..MEDIAN_DEPTH_RANGE_M.1).contains(&med),
        "{name}: median depth {med} m"
    );
    assert!(
        close as f64 > 0.3 * n as f64,
        "{name}: {close} of {n} close"
    );
    // OpenCV ORB (no ORB-SLAM2 grid) puts its 2000 corners on trees and facades, none on the
    // low-contrast ground: the plane check applies when the extractor sees the ground.
    if ground.len() >= MIN_GROUND_POINTS {
        assert!(
            (GROUND_RATIO_RANGE.0..GROUND_RATIO_RANGE.1).contains(&ground_ratio),
            "{name}: ground depth ratio {ground_ratio}"
        );
    }
    (n, med)
}

#[test]
fn kitti06_stereo_depths_orb() {
    let Some(dir) = ssp_testdata::shared("kitti/frames") else {
        return;
    };
    let mut orb = OrbExtractor::new(N_FEATURES, ORB_SCALE, ORB_LEVELS).unwrap();
    let pyramid = ScalePyramid::new(f64::from(ORB_SCALE), ORB_LEVELS as u32).unwrap();
    check_kitti("orb", &dir, &mut orb, &pyramid, Matcher::TwoPass);
}

#[test]
fn kitti06_row_stereo_depths_orb() {
    let Some(dir) = ssp_testdata::shared("kitti/frames") else {
        return;
    };
    let mut orb = OrbExtractor::new(N_FEATURES, ORB_SCALE, ORB_LEVELS).unwrap();
    let pyramid = ScalePyramid::new(f64::from(ORB_SCALE), ORB_LEVELS as u32).unwrap();
    check_kitti("orb", &dir, &mut orb, &pyramid, Matcher::Rows);
}

#[test]
fn kitti06_stereo_depths_sp_v1() {
    let Some(dir) = ssp_testdata::shared("kitti/frames") else {
        return;
    };
    let Some(weights) = ssp_testdata::shared("weights/superpoint_v1/superpoint.gguf") else {
        return;
    };
    let options = SuperPointOptions {
        post: PostConfig {
            top_k: Some(N_FEATURES as usize),
            ..PostConfig::default()
        },
        ..SuperPointOptions::default()
    };
    let mut sp = SuperPointExtractor::from_file(&weights, Some(Arch::SpV1), options).unwrap();
    let pyramid = ScalePyramid::new(1.0, 1).unwrap();
    for matcher in [Matcher::TwoPass, Matcher::Rows] {
        check_kitti("sp-v1", &dir, &mut sp, &pyramid, matcher);
    }
}

/// Our disparities at ORB keypoints against the pair's dense 8-bit disparity map (0 = none):
/// (comparable matches, median |Δd|, share within 2 px).
fn slambook2_agreement(matcher: Matcher) -> Option<(usize, f64, f64)> {
    let dir = ssp_testdata::shared("stereo/slambook2_kitti_like")?;
    let left = GrayImage::load(&dir.join("left.png")).unwrap();
    let right = GrayImage::load(&dir.join("right.png")).unwrap();
    // Grey values in [0, 1] (8-bit / 255): the map's disparity in pixels is 255 × that.
    let disp = GrayImage::load(&dir.join("disparity.png")).unwrap();
    // slambook2's KITTI-like camera (ch5 stereoVision: fx 718.856, cx 607.1928, cy 185.2157,
    // b 0.573 m); only the disparities are compared, so the values matter little.
    let rig = rig(
        left.width(),
        left.height(),
        718.856,
        607.1928,
        185.2157,
        0.573,
    );
    let mut orb = OrbExtractor::new(N_FEATURES, ORB_SCALE, ORB_LEVELS).unwrap();
    let pyramid = ScalePyramid::new(f64::from(ORB_SCALE), ORB_LEVELS as u32).unwrap();
    let m = matches(&mut orb, &left, &right, &rig, &pyramid, matcher);
    let mut diffs = Vec::new();
    for &(x, y, d, _) in &m {
        let (xi, yi) = (x.round() as usize, y.round() as usize);
        let Some(g) = disp.get(xi, yi) else { continue };
        let g = (f64::from(g) * 255.0).round();
        if g > 0.0 {
            diffs.push((d - g).abs());
        }
    }
    let n = diffs.len();
    let med = median(diffs.clone());
    let within = diffs.iter().filter(|&&e| e <= 2.0).count();
    println!(
        "slambook2 pair, {matcher:?}: {} stereo matches, {n} with a dense disparity, median \
         |Δd| {med:.2} px, {within} within 2 px",
        m.len()
    );
    Some((n, med, within as f64 / n.max(1) as f64))
}

#[test]
fn slambook2_disparities_agree_with_the_dense_map() {
    let Some((n, med, within)) = slambook2_agreement(Matcher::TwoPass) else {
        return;
    };
    assert!(n >= 200, "{n} comparable matches");
    assert!(med < 1.5, "median disparity difference {med} px");
    assert!(within > 0.7, "{within} within 2 px");
}

/// The row search agrees with the dense map more closely than the descriptor matches.
#[test]
fn slambook2_row_disparities_agree_with_the_dense_map() {
    let Some((n, med, within)) = slambook2_agreement(Matcher::Rows) else {
        return;
    };
    assert!(n >= ROWS_MIN_COMPARABLE, "{n} comparable matches");
    assert!(
        med < ROWS_MAX_MEDIAN_PX,
        "median disparity difference {med} px"
    );
    assert!(within > ROWS_MIN_WITHIN_2PX, "{within} within 2 px");
}
