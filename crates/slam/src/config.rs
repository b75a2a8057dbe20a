//! Configuration of the SLAM system ([`SlamConfig`]): the rectified stereo rig, the
//! extractor's scale pyramid, the frame rate (the most frames between keyframes), ORB-SLAM2's
//! close/far depth threshold `th_depth = ThDepth · b` (in baselines `b`), the initialisation
//! threshold, the descriptor thresholds, and the threading (threaded or deterministic) and
//! camera (stereo or monocular) modes.

use crate::map::ScalePyramid;
use crate::matcher::MatchThresholds;
use ssp_geometry::StereoRig;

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
    /// Stereo keypoints needed to initialise (ORB-SLAM2: 500).
    pub min_init_points: usize,
    /// Descriptor thresholds; `None` = [`MatchThresholds::for_kind`] of the extractor's kind.
    pub thresholds: Option<MatchThresholds>,
    /// Run local mapping inline after each keyframe (bitwise reproducible) instead of in its
    /// own thread (ORB-SLAM2's concurrent design, the default).
    pub deterministic: bool,
    /// Monocular mode ([`crate::System::track_mono`]): two-view initialisation, monocular
    /// observations only, arbitrary scale (see the crate's `initializer`). Only the left camera
    /// of `rig` is used.
    pub monocular: bool,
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
            thresholds: None,
            deterministic: false,
            monocular: false,
        }
    }

    /// Depth below which a stereo point is "close" (metres).
    pub fn th_depth(&self) -> f64 {
        self.th_depth_baselines * self.rig.baseline
    }
}
