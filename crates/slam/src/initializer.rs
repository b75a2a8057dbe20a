//! Monocular two-view initialisation (ORB-SLAM2's `Tracking::MonocularInitialization`,
//! `ORBmatcher::SearchForInitialization` and `Initializer`; Mur-Artal, Montiel & Tardós,
//! "ORB-SLAM", T-RO 2015, section IV).
//!
//! 1. **Reference frame.** The first frame with more than [`MIN_INIT_KEYPOINTS`] keypoints.
//!    Each of its keypoints carries a "previously matched" pixel, initially its own position.
//! 2. **Matching** ([`search_for_initialization`]). For each reference keypoint the keypoints
//!    of the current frame within one octave of it (ORB-SLAM2 matches octave 0 only, with twice
//!    the features during initialisation; we keep the extractor's budget and use every octave)
//!    inside a window of half size [`INIT_WINDOW`] px around its previously matched pixel are
//!    compared by descriptor
//!    distance (Hamming for binary, L2 for float descriptors, through
//!    [`crate::descriptor::DescriptorRef::distance`]); the best is kept when its distance is
//!    `≤ low` (ORB-SLAM2 `TH_LOW`) and `< 0.9 ·` the second best (ORB-SLAM2's `nnratio` 0.9).
//!    A current keypoint claimed twice keeps neither (ORB-SLAM2 erases the older match only;
//!    we erase both, which is stricter). The matched pixels become the new "previously
//!    matched" positions, so the window follows the motion over the frames.
//!    ORB-SLAM2's rotation-consistency histogram is not applied: [`crate::Keypoint`] has no
//!    orientation.
//! 3. **Two-view geometry** ([`two_view::initialize_with_fallback`]): parallel homography
//!    (normalised DLT) and fundamental (normalised 8-point) RANSAC on the same random 8-point
//!    sets (200 iterations, fixed seed), ORB-SLAM2's symmetric transfer scores (χ² 5.991 for H
//!    in each image, 3.841 for F's point–line distance, σ = 1 px), model selection
//!    `R_H = S_H / (S_H + S_F) > 0.40` → homography; reconstruction from H (Faugeras–Lustman,
//!    8 solutions) or from `E = Kᵀ F K` (4 solutions), each checked for cheirality,
//!    reprojection error, parallax ≥ 1° and at least 50 triangulated points (> 80 % of the
//!    inliers: [`MIN_GOOD_RATIO`], ORB-SLAM2 has 90 %). Deviation: when the chosen model's
//!    reconstruction is refused the other one is tried (see [`two_view::initialize_with_fallback`]).
//! 4. With fewer than [`MIN_INIT_MATCHES`] matches the reference is dropped and the current
//!    frame becomes the next candidate reference (ORB-SLAM2 deletes its initialiser); a
//!    rejected reconstruction keeps the reference and tries again with the next frame.
//!
//! The map built from an accepted result (two keyframes, global BA, median depth normalised to
//! 1) is in [`crate::system`] (`System::track_mono_features`); its scale is arbitrary.

use crate::frame::Frame;
use crate::matcher::{nearest_two, MatchThresholds};
use crate::{Result, SlamError};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ssp_geometry::two_view::{self, TwoViewParams, TwoViewResult};
use ssp_geometry::{PinholeCamera, Vec2};

/// Seed of the monocular initialiser's RANSAC (fixed: runs are reproducible).
pub const INIT_SEED: u64 = 2015;
/// Keypoints a frame needs to start or continue an initialisation (ORB-SLAM2: > 100).
pub const MIN_INIT_KEYPOINTS: usize = 100;
/// Matches needed to try the two-view reconstruction (ORB-SLAM2: 100).
pub const MIN_INIT_MATCHES: usize = 100;
/// Half size of the matching window around the previously matched pixel (ORB-SLAM2: 100 px).
pub const INIT_WINDOW: f64 = 100.0;
/// Lowe ratio of the initial matching (ORB-SLAM2 `ORBmatcher matcher(0.9, true)`).
pub const INIT_RATIO: f32 = 0.9;
/// Fraction of the model's inliers that must triangulate as good points (ORB-SLAM2: 0.9).
/// Deviation: 0.8. On the real KITTI raw sample (416x128, forward driving) 0.9 refused every
/// pair until frame 13 by a few points (e.g. 269 good of 318 inliers) and the late, 106-point
/// map that passed had a wrong translation direction (Sim3 ATE 9.7 m); with 0.8 the map is
/// made from frames 0 and 1 (140 points) and the ATE is 1.8 m (docs/RESULTS.md, issue 8).
pub const MIN_GOOD_RATIO: f64 = 0.8;
/// Octaves searched around the reference keypoint's (see the module doc).
const INIT_OCTAVE_SLACK: u32 = 1;

/// One window centre per reference keypoint, or a [`SlamError::BadInput`].
fn check_centres(reference: &Frame, prev_matched: &[Vec2]) -> Result<()> {
    if prev_matched.len() != reference.len() {
        return Err(SlamError::BadInput(format!(
            "initial matching: {} window centres for {} reference keypoints",
            prev_matched.len(),
            reference.len()
        )));
    }
    Ok(())
}

/// The current keypoints within `window` px of `centre` and one octave of `level`.
fn window_candidates(current: &Frame, level: u32, centre: Vec2, window: f64) -> Vec<usize> {
    current.grid.features_in_area(
        &current.features.keypoints,
        centre.x,
        centre.y,
        window,
        level.saturating_sub(INIT_OCTAVE_SLACK),
        level + INIT_OCTAVE_SLACK,
    )
}

/// Matches between the reference frame and the current one (ORB-SLAM2
/// `SearchForInitialization`): per reference keypoint, the index of its current keypoint.
/// `prev_matched` holds the window centre per reference keypoint and is updated with the
/// matched positions. Returns the matches and their count.
pub fn search_for_initialization(
    reference: &Frame,
    current: &Frame,
    prev_matched: &mut [Vec2],
    window: f64,
    thresholds: &MatchThresholds,
) -> Result<(Vec<Option<usize>>, usize)> {
    check_centres(reference, prev_matched)?;
    let mut matches12: Vec<Option<usize>> = vec![None; reference.len()];
    // Per current keypoint: (reference keypoint, distance) of the match claiming it.
    let mut matches21: Vec<Option<(usize, f32)>> = vec![None; current.len()];
    let mut clashed = vec![false; current.len()];
    for (i1, kp1) in reference.features.keypoints.iter().enumerate() {
        let level = u32::from(kp1.octave);
        let Some(d1) = reference.features.descriptors.row(i1) else {
            continue;
        };
        let candidates = window_candidates(current, level, prev_matched[i1], window);
        let table = &current.features.descriptors;
        let (best, second) = nearest_two(&d1, table, candidates.iter().copied());
        let Some((i2, d)) = best else { continue };
        if d > thresholds.low || d >= INIT_RATIO * second {
            continue;
        }
        if clashed[i2] {
            continue;
        }
        if let Some((other, _)) = matches21[i2] {
            // Two reference keypoints want the same current one: ambiguous, drop both.
            matches12[other] = None;
            matches21[i2] = None;
            clashed[i2] = true;
            continue;
        }
        matches12[i1] = Some(i2);
        matches21[i2] = Some((i1, d));
    }
    let mut n = 0;
    for (i1, m) in matches12.iter().enumerate() {
        if let Some(i2) = m {
            let k = &current.features.keypoints[*i2];
            prev_matched[i1] = Vec2::new(f64::from(k.x), f64::from(k.y));
            n += 1;
        }
    }
    Ok((matches12, n))
}

/// How the initialiser matches the reference frame's keypoints to the current frame's.
///
/// The default is ORB-SLAM2's ratio test for every descriptor kind. Mutual nearest neighbours
/// (the matching of SuperPoint's demo) were measured as the default for float descriptors and
/// not kept (docs/RESULTS.md, "Monocular SLAM"): a few more initial matches on the real KITTI
/// raw sample (95 against 88 for sp-v1), but worse maps after them (the demo sequence,
/// deterministic: sp-v1 0.45 → 57.3 m with 170 frames lost, `ssp` 4.16 → 8.64 m; the KITTI
/// raw sample at input scale 2: `sp` 0.87 → 1.11 m). Without the ratio test more ambiguous
/// pairs reach the two-view reconstruction, which accepts them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InitMatching {
    /// ORB-SLAM2's recipe ([`search_for_initialization`]): best within the window, distance
    /// `≤ low` and `< 0.9 ·` the second best; a current keypoint claimed twice keeps neither.
    #[default]
    RatioTest,
    /// Mutual nearest neighbours ([`search_for_initialization_mutual`]): the reference
    /// keypoint's best in its window is the current keypoint whose best, among the reference
    /// keypoints whose window holds it, is that reference keypoint, at distance `≤ low`; no
    /// ratio test (the matching of SuperPoint's demo and of the learned-feature SLAMs).
    MutualNearest,
}

/// Matches between the reference frame and the current one by mutual nearest neighbour within
/// the window (see [`InitMatching::MutualNearest`]); same arguments and results as
/// [`search_for_initialization`].
pub fn search_for_initialization_mutual(
    reference: &Frame,
    current: &Frame,
    prev_matched: &mut [Vec2],
    window: f64,
    thresholds: &MatchThresholds,
) -> Result<(Vec<Option<usize>>, usize)> {
    check_centres(reference, prev_matched)?;
    // Per reference keypoint its best current one; per current keypoint its best reference.
    let mut forward: Vec<Option<(usize, f32)>> = vec![None; reference.len()];
    let mut backward: Vec<Option<(usize, f32)>> = vec![None; current.len()];
    let table = &current.features.descriptors;
    for (i1, kp1) in reference.features.keypoints.iter().enumerate() {
        let level = u32::from(kp1.octave);
        let Some(d1) = reference.features.descriptors.row(i1) else {
            continue;
        };
        let candidates = window_candidates(current, level, prev_matched[i1], window);
        for i2 in candidates {
            let Some(d2) = table.row(i2) else { continue };
            let d = d1.distance(&d2).unwrap_or(f32::INFINITY);
            if forward[i1].is_none_or(|(_, b)| d < b) {
                forward[i1] = Some((i2, d));
            }
            if backward[i2].is_none_or(|(_, b)| d < b) {
                backward[i2] = Some((i1, d));
            }
        }
    }
    let mut matches12: Vec<Option<usize>> = vec![None; reference.len()];
    let mut n = 0;
    for (i1, f) in forward.iter().enumerate() {
        let Some((i2, d)) = *f else { continue };
        if d > thresholds.low || backward[i2].map(|(b, _)| b) != Some(i1) {
            continue;
        }
        matches12[i1] = Some(i2);
        let k = &current.features.keypoints[i2];
        prev_matched[i1] = Vec2::new(f64::from(k.x), f64::from(k.y));
        n += 1;
    }
    Ok((matches12, n))
}

/// What one initialisation attempt gave.
#[derive(Debug, Clone, PartialEq)]
pub enum InitAttempt {
    /// The current frame became the (new) reference.
    NewReference,
    /// The current frame has too few keypoints (at most [`MIN_INIT_KEYPOINTS`]) to start or
    /// continue an initialisation: the reference, if any, was dropped.
    TooFewKeypoints(usize),
    /// Not enough matches: the reference was dropped (the current frame is the new one when
    /// it has enough keypoints).
    TooFewMatches(usize),
    /// The two-view reconstruction was rejected (ambiguous, low parallax...): keep trying.
    Rejected(String),
    /// Success: matches (reference index → current index) and the reconstruction, whose
    /// `points_c1[k]` belongs to `pairs[k]`.
    Accepted {
        /// Matched keypoint pairs `(i_reference, i_current)`.
        pairs: Vec<(usize, usize)>,
        /// The two-view result (camera 1 = the reference frame).
        result: Box<TwoViewResult>,
    },
}

impl InitAttempt {
    /// What the attempt found, in words (the `outcome` of [`InitRecord`]).
    pub fn describe(&self) -> String {
        match self {
            Self::NewReference => "new reference frame".into(),
            Self::TooFewKeypoints(n) => {
                format!("too few keypoints: {n} (more than {MIN_INIT_KEYPOINTS} needed)")
            }
            Self::TooFewMatches(n) => format!(
                "too few matches with the reference: {n} ({MIN_INIT_MATCHES} needed); this frame \
                 is the new reference"
            ),
            Self::Rejected(why) => format!("two-view reconstruction rejected: {why}"),
            Self::Accepted { pairs, result } => format!(
                "accepted: {} matches, {:?} (R_H {:.2}), parallax {:.2}°, {} points triangulated",
                pairs.len(),
                result.model,
                result.score_h / (result.score_h + result.score_f).max(f64::MIN_POSITIVE),
                result.parallax_deg,
                result.n_triangulated
            ),
        }
    }
}

/// One monocular initialisation step of a run (`stats.json` `initialisation`): the frame, its
/// keypoints and what the step found, so that a run that does not initialise says why.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct InitRecord {
    /// Frame index.
    pub frame: usize,
    /// Keypoints of the frame.
    pub keypoints: usize,
    /// [`InitAttempt::describe`], or why the map made from an accepted pair was dropped.
    pub outcome: String,
}

/// The monocular initialiser's state between frames.
#[derive(Debug, Clone)]
pub struct Initializer {
    /// The reference frame, once chosen.
    pub reference: Option<Frame>,
    /// Window centre per reference keypoint.
    prev_matched: Vec<Vec2>,
    /// Two-view parameters (ORB-SLAM2's, except [`MIN_GOOD_RATIO`]).
    pub params: TwoViewParams,
    /// Seed of the RANSAC sampling.
    pub seed: u64,
    /// Attempts so far (varies the RANSAC seed between frames, deterministically).
    attempts: u64,
    /// The matching recipe.
    pub matching: InitMatching,
}

impl Initializer {
    /// An initialiser without a reference.
    pub fn new(seed: u64) -> Self {
        Self {
            reference: None,
            prev_matched: Vec::new(),
            params: TwoViewParams {
                min_good_ratio: MIN_GOOD_RATIO,
                ..TwoViewParams::default()
            },
            seed,
            attempts: 0,
            matching: InitMatching::default(),
        }
    }

    fn set_reference(&mut self, frame: &Frame) -> InitAttempt {
        self.prev_matched = frame
            .features
            .keypoints
            .iter()
            .map(|k| Vec2::new(f64::from(k.x), f64::from(k.y)))
            .collect();
        self.reference = Some(frame.clone());
        InitAttempt::NewReference
    }

    /// One step of ORB-SLAM2's `MonocularInitialization` with `current`.
    pub fn step(
        &mut self,
        camera: &PinholeCamera,
        current: &Frame,
        thresholds: &MatchThresholds,
    ) -> Result<InitAttempt> {
        let Some(reference) = self.reference.as_ref() else {
            if current.len() > MIN_INIT_KEYPOINTS {
                return Ok(self.set_reference(current));
            }
            return Ok(InitAttempt::TooFewKeypoints(current.len()));
        };
        if current.len() <= MIN_INIT_KEYPOINTS {
            self.reference = None;
            return Ok(InitAttempt::TooFewKeypoints(current.len()));
        }
        let search = match self.matching {
            InitMatching::RatioTest => search_for_initialization,
            InitMatching::MutualNearest => search_for_initialization_mutual,
        };
        let (matches, n) = search(
            reference,
            current,
            &mut self.prev_matched,
            INIT_WINDOW,
            thresholds,
        )?;
        if n < MIN_INIT_MATCHES {
            self.reference = None;
            self.set_reference(current);
            return Ok(InitAttempt::TooFewMatches(n));
        }
        let pairs: Vec<(usize, usize)> = matches
            .iter()
            .enumerate()
            .filter_map(|(i1, m)| m.map(|i2| (i1, i2)))
            .collect();
        let px = |f: &Frame, i: usize| {
            let k = &f.features.keypoints[i];
            Vec2::new(f64::from(k.x), f64::from(k.y))
        };
        let uv1: Vec<Vec2> = pairs.iter().map(|&(a, _)| px(reference, a)).collect();
        let uv2: Vec<Vec2> = pairs.iter().map(|&(_, b)| px(current, b)).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed.wrapping_add(self.attempts));
        self.attempts += 1;
        match two_view::initialize_with_fallback(camera, &uv1, &uv2, &self.params, &mut rng) {
            Ok(result) => Ok(InitAttempt::Accepted {
                pairs,
                result: Box::new(result),
            }),
            Err(e) => Ok(InitAttempt::Rejected(e.to_string())),
        }
    }

    /// Forgets the reference (after a failed map creation).
    pub fn reset(&mut self) {
        self.reference = None;
        self.prev_matched.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::descriptor::{DescriptorRef, Descriptors};
    use crate::map::FrameFeatures;
    use nalgebra::Vector6;
    use rand::Rng;
    use ssp_features::Keypoint;
    use ssp_geometry::two_view::TwoViewModel;
    use ssp_geometry::{Se3, Vec3};

    const DIM: usize = 16;

    fn camera() -> PinholeCamera {
        PinholeCamera::new(500.0, 500.0, 320.0, 240.0, 640, 480).unwrap()
    }

    /// Seeded points: a slanted plane (`planar`) or a volume 4..14 m deep, each with a unique
    /// random unit descriptor.
    fn world(planar: bool, seed: u64) -> (Vec<Vec3>, Vec<[f32; DIM]>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut pts = Vec::new();
        let mut desc = Vec::new();
        for _ in 0..600 {
            let (x, y) = (rng.random_range(-5.0..5.0), rng.random_range(-4.0..4.0));
            let z = if planar {
                8.0 + 0.3 * x
            } else {
                rng.random_range(4.0..14.0)
            };
            pts.push(Vec3::new(x, y, z));
            let mut d = [0.0_f32; DIM];
            d.iter_mut()
                .for_each(|v| *v = rng.random_range(-1.0f32..1.0));
            let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
            d.iter_mut().for_each(|v| *v /= n);
            desc.push(d);
        }
        (pts, desc)
    }

    /// The frame seen from `T_c_w` (pixel noise ±0.3 px, descriptor noise ±0.02).
    fn frame(
        index: usize,
        pts: &[Vec3],
        desc: &[[f32; DIM]],
        T_c_w: &Se3,
        rng: &mut ChaCha8Rng,
    ) -> Frame {
        let cam = camera();
        let mut kps = Vec::new();
        let mut data = Vec::new();
        for (w, (p, d)) in pts.iter().zip(desc).enumerate() {
            let Some(uv) = cam.project(&T_c_w.transform_point(p)) else {
                continue;
            };
            if !cam.contains(&uv, 2.0) {
                continue;
            }
            kps.push(Keypoint {
                x: (uv.x + rng.random_range(-0.3..0.3)) as f32,
                y: (uv.y + rng.random_range(-0.3..0.3)) as f32,
                // The world point's index, to check the matches.
                score: w as f32,
                octave: 0,
                class: None,
            });
            data.extend(d.iter().map(|v| v + rng.random_range(-0.02f32..0.02)));
        }
        let n = kps.len();
        let features = FrameFeatures {
            keypoints: kps,
            descriptors: Descriptors::Float { dim: DIM, data },
            stereo: vec![None; n],
        };
        Frame::new(index, index as f64 * 0.1, 640, 480, features).unwrap()
    }

    /// Runs the initialiser over a reference at the origin and `T_c2_c1`; returns the result.
    fn run(planar: bool, T_c2_c1: Se3) -> (Frame, Frame, Vec<(usize, usize)>, TwoViewResult) {
        let (pts, desc) = world(planar, 7);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let f1 = frame(0, &pts, &desc, &Se3::identity(), &mut rng);
        let f2 = frame(1, &pts, &desc, &T_c2_c1, &mut rng);
        let th = MatchThresholds::for_kind(crate::DescriptorKind::Float);
        let mut init = Initializer::new(5);
        assert_eq!(
            init.step(&camera(), &f1, &th).unwrap(),
            InitAttempt::NewReference
        );
        match init.step(&camera(), &f2, &th).unwrap() {
            InitAttempt::Accepted { pairs, result } => (f1, f2, pairs, *result),
            other => panic!("not accepted: {other:?}"),
        }
    }

    /// Rotation angle error (rad) and translation direction angle (rad) to the truth.
    fn errors(est: &Se3, gt: &Se3) -> (f64, f64) {
        let dr = (est.rotation.transpose() * gt.rotation).trace();
        let rot = ((dr - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
        let cos_t = est.translation.normalize().dot(&gt.translation.normalize());
        (rot, cos_t.clamp(-1.0, 1.0).acos())
    }

    #[test]
    fn general_scene_selects_the_fundamental_matrix() {
        // 0.6 m sideways and forward with a small yaw: parallax of several degrees.
        let gt = Se3::exp(&Vector6::new(-0.6, 0.05, -0.3, 0.01, -0.04, 0.005));
        let (f1, f2, pairs, r) = run(false, gt);
        assert_eq!(
            r.model,
            TwoViewModel::Fundamental,
            "S_H {} S_F {}",
            r.score_h,
            r.score_f
        );
        assert!(r.score_h / (r.score_h + r.score_f) <= 0.40);
        let (rot, dir) = errors(&r.T_c2_c1, &gt);
        assert!(rot < 2e-3, "rotation error {rot} rad");
        assert!(dir < 0.03, "translation direction error {dir} rad");
        assert!(r.n_triangulated > 300, "{} points", r.n_triangulated);
        // Every match pairs the same world point (the keypoint score holds its index).
        let correct = pairs
            .iter()
            .filter(|&&(a, b)| f1.features.keypoints[a].score == f2.features.keypoints[b].score)
            .count();
        assert_eq!(correct, pairs.len());
        assert!(pairs.len() > 400, "{} matches", pairs.len());
        // Triangulated points agree with the world (frame 1) up to the scale of |t| = 1,
        // within 5 % (0.3 px noise over a 0.67 m baseline at up to 14 m).
        let scale = gt.translation.norm();
        let (pts, _) = world(false, 7);
        let mut close = 0;
        for (&(a, _), p) in pairs.iter().zip(&r.points_c1) {
            let Some(p) = p else { continue };
            let q = pts[f1.features.keypoints[a].score as usize];
            if (p * scale - q).norm() < 0.05 * q.norm() {
                close += 1;
            }
        }
        assert!(
            close as f64 > 0.95 * r.n_triangulated as f64,
            "{close} of {}",
            r.n_triangulated
        );
    }

    #[test]
    fn mutual_matching_pairs_the_same_points_and_refuses_a_shared_best() {
        let (pts, desc) = world(false, 7);
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let gt = Se3::exp(&Vector6::new(-0.6, 0.05, -0.3, 0.01, -0.04, 0.005));
        let f1 = frame(0, &pts, &desc, &Se3::identity(), &mut rng);
        let f2 = frame(1, &pts, &desc, &gt, &mut rng);
        let th = MatchThresholds::for_kind(crate::DescriptorKind::Float);
        let centres = |f: &Frame| -> Vec<Vec2> {
            f.features
                .keypoints
                .iter()
                .map(|k| Vec2::new(f64::from(k.x), f64::from(k.y)))
                .collect()
        };
        let mut prev = centres(&f1);
        let (m, n) =
            search_for_initialization_mutual(&f1, &f2, &mut prev, INIT_WINDOW, &th).unwrap();
        let same =
            |a: usize, b: usize| f1.features.keypoints[a].score == f2.features.keypoints[b].score;
        let pairs: Vec<(usize, usize)> = m
            .iter()
            .enumerate()
            .filter_map(|(a, b)| b.map(|b| (a, b)))
            .collect();
        assert_eq!(pairs.len(), n);
        assert!(n > 400, "{n} matches");
        assert!(pairs.iter().all(|&(a, b)| same(a, b)));
        // The window centres moved to the matched pixels.
        for &(a, b) in &pairs {
            let k = &f2.features.keypoints[b];
            assert_eq!(prev[a], Vec2::new(f64::from(k.x), f64::from(k.y)));
        }
        // Two reference keypoints with the same descriptor as one current keypoint: only the
        // closer in descriptor space is its mutual match, the other gets none.
        let mut f1b = f1.clone();
        let (a0, b0) = pairs[0];
        if let (Descriptors::Float { dim, data }, Some(d2)) = (
            &mut f1b.features.descriptors,
            f2.features.descriptors.row(b0),
        ) {
            let DescriptorRef::Float(d2) = d2 else {
                panic!("float descriptors")
            };
            let a1 = pairs[1].0;
            let d2 = d2.to_vec();
            data[a0 * *dim..(a0 + 1) * *dim].copy_from_slice(&d2);
            let far: Vec<f32> = d2.iter().map(|v| v + 0.01).collect();
            data[a1 * *dim..(a1 + 1) * *dim].copy_from_slice(&far);
            // a1's window must hold b0 for the two to compete: put it on a0's keypoint.
            f1b.features.keypoints[a1] = f1b.features.keypoints[a0];
        }
        let mut prev = centres(&f1b);
        let (m, _) =
            search_for_initialization_mutual(&f1b, &f2, &mut prev, INIT_WINDOW, &th).unwrap();
        assert_eq!(m[a0], Some(b0));
        assert_ne!(m[pairs[1].0], Some(b0));
        // The initialiser uses it when asked, and the ratio test by default.
        let mut init = Initializer::new(5);
        assert_eq!(init.matching, InitMatching::RatioTest);
        init.matching = InitMatching::MutualNearest;
        init.step(&camera(), &f1, &th).unwrap();
        assert!(matches!(
            init.step(&camera(), &f2, &th).unwrap(),
            InitAttempt::Accepted { .. }
        ));
    }

    #[test]
    fn planar_scene_selects_the_homography() {
        // Sideways: the two physically valid H solutions then differ in which points they put
        // behind a camera (as in ssp_geometry's planar test).
        let gt = Se3::exp(&Vector6::new(-1.0, 0.05, 0.0, 0.0, -0.03, 0.0));
        let (_, _, _, r) = run(true, gt);
        assert_eq!(
            r.model,
            TwoViewModel::Homography,
            "S_H {} S_F {}",
            r.score_h,
            r.score_f
        );
        assert!(r.score_h / (r.score_h + r.score_f) > 0.40);
        let (rot, dir) = errors(&r.T_c2_c1, &gt);
        assert!(rot < 2e-3, "rotation error {rot} rad");
        assert!(dir < 0.03, "translation direction error {dir} rad");
    }

    #[test]
    fn too_few_matches_and_no_parallax() {
        let th = MatchThresholds::for_kind(crate::DescriptorKind::Float);
        let (pts, desc) = world(false, 7);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let f1 = frame(0, &pts, &desc, &Se3::identity(), &mut rng);
        // Another world: no descriptor matches → the current frame becomes the reference.
        let (pts2, desc2) = world(false, 8);
        let f2 = frame(1, &pts2, &desc2, &Se3::identity(), &mut rng);
        let mut init = Initializer::new(1);
        init.step(&camera(), &f1, &th).unwrap();
        assert!(matches!(
            init.step(&camera(), &f2, &th).unwrap(),
            InitAttempt::TooFewMatches(n) if n < MIN_INIT_MATCHES
        ));
        assert_eq!(init.reference.as_ref().map(|f| f.index), Some(1));
        // Same pose again: matches but no parallax → rejected, reference kept.
        let f3 = frame(2, &pts2, &desc2, &Se3::identity(), &mut rng);
        let rejected = init.step(&camera(), &f3, &th).unwrap();
        assert!(matches!(rejected, InitAttempt::Rejected(_)));
        assert!(
            rejected
                .describe()
                .starts_with("two-view reconstruction rejected: "),
            "{}",
            rejected.describe()
        );
        assert_eq!(init.reference.as_ref().map(|f| f.index), Some(1));
        // A frame with 60 keypoints cannot continue: it is named as such, and the reference
        // is dropped.
        let few = frame(3, &pts2[..60], &desc2[..60], &Se3::identity(), &mut rng);
        let n = few.len();
        assert!(n <= MIN_INIT_KEYPOINTS);
        let attempt = init.step(&camera(), &few, &th).unwrap();
        assert_eq!(attempt, InitAttempt::TooFewKeypoints(n));
        assert_eq!(
            attempt.describe(),
            format!("too few keypoints: {n} (more than 100 needed)")
        );
        assert!(init.reference.is_none());
    }
}
