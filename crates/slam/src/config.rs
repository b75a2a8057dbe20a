//! Configuration of the SLAM system ([`SlamConfig`]): the rectified stereo rig, the
//! extractor's scale pyramid, the frame rate (the most frames between keyframes), ORB-SLAM2's
//! close/far depth threshold `th_depth = ThDepth · b` (in baselines `b`), the initialisation
//! threshold, the descriptor thresholds, and the threading (threaded or deterministic) and
//! camera (stereo or monocular) modes.
//!
//! **Point-count thresholds for learned keypoints.** ORB-SLAM2's counts (500 stereo points to
//! initialise, 100 tracked / 70 untracked close points in the keyframe decision) were set for
//! 2000 ORB features. (Its 100 new points per keyframe are not scaled: scaling them to 20 took
//! the demo sequence's deterministic ATE from 0.40 to 0.53 m, docs/RESULTS.md.) With
//! [`SlamConfig::threshold_feature_count`] = `Some(N)` each count `c` becomes
//! `ceil(c · f)`, `f = clamp(n / N, F_MIN, 1)`, `n` = the frame's keypoints and
//! `F_MIN` = [`MIN_THRESHOLD_SCALE`]: a SuperPoint frame with 600 keypoints initialises with
//! 150 stereo points and asks for a keyframe when fewer than 30 close points are tracked. `None`
//! (ORB) keeps ORB-SLAM2's counts as they are.
//!
//! **Backpressure** ([`SlamConfig::wait_for_mapper`], the offline default): in the threaded
//! stereo mode a frame waits, before it is tracked, until local mapping has finished the last
//! keyframe (the map lock is not held meanwhile), so tracking never sees a half-processed map
//! (new points not yet fused or culled, a local BA not yet applied), its keyframe decision sees
//! an idle mapper and the local BA is never interrupted. Mapping then overlaps the extraction of the next frames, which the
//! application runs in its own thread, rather than tracking. On a rendered KITTI sequence
//! waiting only at the keyframe decision left one threaded `ssp` run 10x worse than the
//! deterministic one (0.89 against 0.09 m: a frame tracked on a half-processed map, then 8
//! keyframes in a row from drifting poses; docs/RESULTS.md), for the same frames/s. The
//! monocular mode waits after each keyframe ([`crate::tracking`]). The queue never holds more
//! than one keyframe; `false` is ORB-SLAM2's policy, for input that arrives in real time.

use crate::map::ScalePyramid;
use crate::matcher::MatchThresholds;
use crate::stereo_rows::RowStereoOptions;
use ssp_geometry::StereoRig;

/// Smallest factor of the scaled point-count thresholds: a frame with very few keypoints still
/// needs `0.2 · 500 = 100` stereo points to initialise (the demo's former hand-set value).
pub const MIN_THRESHOLD_SCALE: f64 = 0.2;

/// The feature count ORB-SLAM2's point-count thresholds were set for (its KITTI settings:
/// `ORBextractor.nFeatures: 2000`).
pub const ORB_SLAM2_FEATURES: usize = 2000;

/// How a stereo frame's left keypoints get their right-image match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StereoMatching {
    /// ORB-SLAM2's: the right image's keypoints and descriptors along the row, refined by SAD
    /// ([`crate::frame::stereo_match`]); the extractor runs on both images.
    Descriptors,
    /// The left keypoints found in the right image by patch correlation along the row
    /// ([`crate::stereo_rows`]); the extractor runs on the left image only.
    Rows(RowStereoOptions),
}

/// Configuration of the system.
#[derive(Debug, Clone, PartialEq)]
pub struct SlamConfig {
    /// Rectified stereo rig.
    pub rig: StereoRig,
    /// Pyramid of the extractor (ORB: 1.2 / 8; SuperPoint: 1 / 1).
    pub pyramid: ScalePyramid,
    /// Camera frame rate: the maximum number of frames between keyframes (ORB-SLAM2).
    pub fps: f64,
    /// Close/far threshold in baselines (ORB-SLAM2 `ThDepth`, KITTI: 35).
    pub th_depth_baselines: f64,
    /// Stereo keypoints needed to initialise (ORB-SLAM2: 500), for
    /// [`SlamConfig::threshold_feature_count`] features when that is set.
    pub min_init_points: usize,
    /// The feature count for which the point-count thresholds are given (see the module doc):
    /// `Some(2000)` scales them to the frame's keypoints (learned extractors), `None` keeps them
    /// absolute (ORB, ORB-SLAM2's behaviour).
    pub threshold_feature_count: Option<usize>,
    /// Stereo matching (default: [`StereoMatching::Descriptors`], ORB-SLAM2's).
    pub stereo_matching: StereoMatching,
    /// Threaded stereo mode: each frame waits for a busy mapper before it is tracked instead of
    /// tracking on beside it (see the module doc; default `true`, `false` = ORB-SLAM2's
    /// real-time policy).
    pub wait_for_mapper: bool,
    /// Descriptor thresholds; `None` = [`MatchThresholds::for_kind`] of the extractor's kind.
    pub thresholds: Option<MatchThresholds>,
    /// Run local mapping inline after each keyframe (bitwise reproducible) instead of in its
    /// own thread (ORB-SLAM2's concurrent design, the default).
    pub deterministic: bool,
    /// Monocular mode ([`crate::System::track_mono`]): two-view initialisation, monocular
    /// observations only, arbitrary scale (see the crate's `initializer`). Only the left camera
    /// of `rig` is used.
    pub monocular: bool,
    /// The monocular initialiser's matching (default: ORB-SLAM2's ratio test).
    pub init_matching: crate::initializer::InitMatching,
    /// How local mapping's bundle adjustment iterates (default: ORB-SLAM2's 5 + 10).
    pub local_ba: crate::local_mapping::LocalBaSchedule,
    /// Debug: delays injected into the threads ([`crate::contention`]; default none).
    pub inject_delays: Option<crate::contention::DelayInjection>,
    /// Keypoints of movable classes removed from each frame ([`crate::semantic`]; default
    /// off: the application turns it on for extractors with a semantic head).
    pub semantic_filter: crate::semantic::SemanticFilter,
}

impl SlamConfig {
    /// Defaults for a rig and pyramid (KITTI: 10 fps, ThDepth 35, 500 initial points,
    /// threaded local mapping).
    pub fn new(rig: StereoRig, pyramid: ScalePyramid) -> Self {
        Self {
            rig,
            pyramid,
            fps: 10.0,
            th_depth_baselines: 35.0,
            min_init_points: 500,
            threshold_feature_count: None,
            wait_for_mapper: true,
            stereo_matching: StereoMatching::Descriptors,
            thresholds: None,
            deterministic: false,
            monocular: false,
            init_matching: crate::initializer::InitMatching::RatioTest,
            local_ba: crate::local_mapping::LocalBaSchedule::OrbSlam2,
            inject_delays: None,
            semantic_filter: crate::semantic::SemanticFilter::Off,
        }
    }

    /// The factor `f` of the point-count thresholds for a frame with `n_keypoints` (module doc).
    pub fn threshold_scale(&self, n_keypoints: usize) -> f64 {
        match self.threshold_feature_count {
            Some(n_ref) if n_ref > 0 => {
                (n_keypoints as f64 / n_ref as f64).clamp(MIN_THRESHOLD_SCALE, 1.0)
            }
            _ => 1.0,
        }
    }

    /// A point-count threshold `count` (given for ORB-SLAM2's 2000 features) scaled for a frame
    /// with `n_keypoints`: `ceil(count · f)`.
    pub fn scaled_count(&self, count: usize, n_keypoints: usize) -> usize {
        let f = self.threshold_scale(n_keypoints);
        if f >= 1.0 {
            return count;
        }
        (count as f64 * f).ceil() as usize
    }

    /// Depth below which a stereo point is "close" (metres).
    pub fn th_depth(&self) -> f64 {
        self.th_depth_baselines * self.rig.baseline
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ssp_geometry::PinholeCamera;

    fn config() -> SlamConfig {
        let cam = PinholeCamera::new(718.856, 718.856, 607.19, 185.2, 1241, 376).unwrap();
        let rig = StereoRig::new(cam, 0.537).unwrap();
        SlamConfig::new(rig, ScalePyramid::new(1.0, 1).unwrap())
    }

    #[test]
    fn point_thresholds_scale_with_the_keypoints_only_when_asked() {
        let mut c = config();
        // ORB: ORB-SLAM2's counts, whatever the frame holds.
        assert_eq!(c.scaled_count(500, 300), 500);
        c.threshold_feature_count = Some(ORB_SLAM2_FEATURES);
        assert_eq!(c.scaled_count(500, 600), 150);
        assert_eq!(c.scaled_count(100, 600), 30);
        assert_eq!(c.scaled_count(70, 1000), 35);
        // Never above ORB-SLAM2's, never below a fifth of them.
        assert_eq!(c.scaled_count(500, 4000), 500);
        assert_eq!(c.scaled_count(500, 40), 100);
        assert_eq!(c.scaled_count(500, 0), 100);
    }
}
